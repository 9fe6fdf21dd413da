import numpy as np

import quatsync_env as q


def test_parallel_env_runs_an_episode():
    env = q.parallel_env(max_steps=5)
    obs, _ = env.reset(seed=0)
    assert set(obs) == set(env.possible_agents)
    for _ in range(5):
        obs, rew, term, trunc, info = env.step({a: np.zeros(3) for a in env.agents})
    assert all(trunc.values()) and env.agents == []

"""The JAX twin's front ends: the Gymnasium functional env and the JaxMARL-style multi-agent env."""

from __future__ import annotations

import numpy as np
import pytest

jax = pytest.importorskip("jax")
jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402

from quatsync_env import SyncConfig, parallel_env  # noqa: E402
from quatsync_env.jax import twin  # noqa: E402
from quatsync_env.jax.func_env import QuatSyncFuncEnv  # noqa: E402
from quatsync_env.jax.marl import QuatSyncMARLEnv  # noqa: E402


def test_func_env_through_gymnasium_wrapper():
    from gymnasium.envs.functional_jax_env import FunctionalJaxEnv
    from gymnasium.wrappers import TimeLimit

    fenv = QuatSyncFuncEnv(n_agents=4, max_steps=5, mode="leader_follower", include_angular_velocity=True)
    fenv.transform(jax.jit)  # Gymnasium's functional transform: each method compiled once
    env = TimeLimit(FunctionalJaxEnv(fenv), max_episode_steps=fenv.horizon)
    obs, info = env.reset(seed=0)
    assert obs.shape == fenv.observation_space.shape == (4, fenv.default_params.obs_dim)
    assert fenv.observation_space.contains(np.asarray(obs))
    # the same layout as the ParallelEnv's rows
    pz = parallel_env(n_agents=4, mode="leader_follower", include_angular_velocity=True)
    assert pz.observation_space("agent_0").shape == obs.shape[1:]
    ends = []
    for _ in range(5):
        obs, reward, terminated, truncated, info = env.step(np.full((4, 3), 0.2))
        assert np.isfinite(reward) and reward < 0.0
        ends.append(truncated)
    assert ends == [False] * 4 + [True]
    assert set(info) >= {"agent_rewards", "max_edge_angle_deg", "leader_angle_deg"}


def test_func_env_reward_equals_the_step_reward():
    """The FuncEnv's reward, recomputed from (state, action, next_state), is the step's team reward,
    also for a terminated copy (its action ignored)."""
    fenv = QuatSyncFuncEnv(n_agents=3, init_max_rate=9.0, max_rate=10.0, w_precision=0.2)
    p = fenv.default_params

    @jax.jit
    def check(key):
        action = jnp.full((3, 3), 0.9)

        def body(state, k):
            state2, _, reward, _, _ = twin.step(k, state, action, p)
            return state2, (jnp.sum(reward), fenv.reward(state, action, state2, k), state2.terminated)

        return jax.lax.scan(body, fenv.initial(key), jax.random.split(key, 30))[1]

    r_step, r_env, terminated = jax.device_get(check(jax.random.PRNGKey(1)))
    np.testing.assert_allclose(r_env, r_step, rtol=1e-13)
    assert terminated.any() and not terminated.all()  # spun past max_rate: both branches were checked


def test_marl_env_interface_and_autoreset():
    env = QuatSyncMARLEnv(n_agents=5, max_steps=3, link_delay=1, link_loss=0.2, observe_link_age=True)
    assert env.agents == [f"agent_{i}" for i in range(5)] and env.num_agents == 5
    key = jax.random.PRNGKey(0)
    obs, state = jax.jit(env.reset)(key)
    assert set(obs) == set(env.agents)
    assert obs["agent_0"].shape == env.observation_space("agent_0").shape
    assert env.action_space("agent_1").shape == (3,)
    step = jax.jit(env.step)
    actions = {a: np.full(3, 0.1 * i) for i, a in enumerate(env.agents)}
    dones = []
    for k in np.asarray(jax.random.split(key, 4)):
        obs, state, rewards, d, infos = step(k, state, actions)
        dones.append(bool(d["__all__"]))
        assert set(rewards) == set(env.agents) and all(np.shape(v) == () for v in rewards.values())
        assert all(np.shape(v) == (5,) for v in infos.values())
    # truncated at step 3, then the automatic reset starts a new episode
    assert dones == [False, False, True, False]
    assert int(state.steps) == 1


@pytest.mark.slow
def test_marl_env_vmaps():
    env = QuatSyncMARLEnv(n_agents=5, max_steps=3, link_delay=1, link_loss=0.2, observe_link_age=True)
    key = jax.random.PRNGKey(0)
    keys = np.asarray(jax.random.split(key, 8))
    obs_b, state_b = jax.jit(jax.vmap(env.reset))(keys)
    acts_b = {a: np.zeros((8, 3)) for a in env.agents}
    obs_b, state_b, rew_b, d_b, _ = jax.jit(jax.vmap(env.step))(keys, state_b, acts_b)
    assert np.stack([obs_b[a] for a in env.agents], axis=1).shape == (8, 5, env.layout.dim)
    assert rew_b["agent_2"].shape == (8,)


@pytest.mark.slow
def test_ippo_update_runs_on_the_marl_env():
    """One update of the parameter-sharing PPO (train.jax_ppo, IPPO-style) over the MARL wrapper."""
    from train import jax_ppo

    env = QuatSyncMARLEnv(SyncConfig(n_agents=4, include_angular_velocity=True, max_steps=20))
    cfg = jax_ppo.PPOConfig(
        num_envs=4, num_steps=16, num_updates=1, num_minibatches=2, update_epochs=2, hidden=(32, 32)
    )
    train = jax.jit(jax_ppo.make_train(env, cfg))
    out = train(jax.random.PRNGKey(0))
    params0 = jax_ppo.init_params(env, cfg, jax.random.PRNGKey(0))
    metrics = jax.device_get(out["metrics"])
    assert np.isfinite(metrics["loss"]).all() and metrics["loss"].shape == (1,)
    moved = jax.tree.map(lambda a, b: float(jnp.abs(a - b).max()), out["params"], params0)
    assert max(jax.tree.leaves(moved)) > 0.0  # the update changed the shared policy
    assert np.isfinite(metrics["episode_return"]).all()


class _Bandit:
    """A two-agent contextual bandit with the MARL env's interface: observe x in [-0.5, 0.5]^3, reward
    ``-|a - x|^2``, every step a new episode. PPO must learn ``a = x``."""

    num_agents = 2
    agents = ["agent_0", "agent_1"]

    class layout:  # noqa: N801 - mimics ObsLayout's dim
        dim = 3

    def reset(self, key):
        x = jax.random.uniform(key, (2, 3), minval=-0.5, maxval=0.5)
        return {a: x[i] for i, a in enumerate(self.agents)}, x

    def batch_obs(self, obs):
        return jnp.stack([obs[a] for a in self.agents], axis=-2)

    def step(self, key, state, actions):
        a = jnp.stack([actions[k] for k in self.agents])
        r = -jnp.sum((a - state) ** 2, axis=-1)
        obs, new = self.reset(key)
        dones = dict.fromkeys([*self.agents, "__all__"], jnp.asarray(True))
        return obs, new, {k: r[i] for i, k in enumerate(self.agents)}, dones, {}


@pytest.mark.slow
def test_ppo_learns_a_contextual_bandit():
    """The trainer's algorithm (rollout, GAE, clipped surrogate, Adam) on a problem with a known answer."""
    from train import jax_ppo

    cfg = jax_ppo.PPOConfig(
        num_envs=16, num_steps=16, num_updates=40, num_minibatches=4, lr=1e-3, hidden=(32, 32), log_std_init=-1.0
    )
    m = jax.device_get(jax.jit(jax_ppo.make_train(_Bandit(), cfg))(jax.random.PRNGKey(0))["metrics"])
    # a random policy scores about -0.65 (variance of x plus exploration); learning a = x removes most of it
    assert m["mean_reward"][0] < -0.4 and m["mean_reward"][-1] > -0.15
    assert m["log_std"][-1] < -1.3  # and exploration shrinks

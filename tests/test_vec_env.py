"""The SB3 VecEnv adapter (train.vec_env): contract, truncation, seeding, equivalence, wrappers."""

from __future__ import annotations

import gymnasium
import numpy as np
import pytest
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import VecEnv, VecFrameStack, VecMonitor, VecNormalize

import quatsync_env
from quatsync_env.core import Simulator
from quatsync_env.scenarios import default_training, paper_leader_follower
from train.vec_env import QuatSyncVecEnv, VecFrameDelta, make_vec_env

N_AGENTS = 4


def small_config(**kw):
    kw.setdefault("n_agents", N_AGENTS)
    kw.setdefault("graph", "path")
    kw.setdefault("max_steps", 6)
    return default_training(**kw)


def test_vecenv_contract():
    """What SB3's own VecEnv tests check: spaces, shapes, dtypes, info list, step = async + wait."""
    cfg = small_config()
    env = make_vec_env(cfg, n_copies=3, seed=0)
    assert isinstance(env, VecEnv)
    assert env.num_envs == 3 * N_AGENTS
    assert isinstance(env.observation_space, gymnasium.spaces.Box)
    assert env.observation_space.shape == (env.sim.obs_dim,)
    assert env.action_space.shape == (3,)
    assert np.all(env.action_space.low == -1) and np.all(env.action_space.high == 1)
    obs = env.reset()
    assert obs.shape == (env.num_envs,) + env.observation_space.shape
    assert obs.dtype == np.float32
    assert all(env.observation_space.contains(o) for o in obs)
    rng = np.random.default_rng(0)
    for _ in range(cfg.horizon + 2):
        act = rng.uniform(-1, 1, (env.num_envs, 3)).astype(np.float32)
        env.step_async(act)
        obs, rew, done, infos = env.step_wait()
        assert obs.shape == (env.num_envs, env.sim.obs_dim) and obs.dtype == np.float32
        assert rew.shape == (env.num_envs,) and rew.dtype == np.float32
        assert done.shape == (env.num_envs,) and done.dtype == bool
        assert isinstance(infos, list) and len(infos) == env.num_envs
        assert all(isinstance(i, dict) for i in infos)
        assert all(env.observation_space.contains(o) for o in obs)
    with pytest.raises(RuntimeError):
        env.step_wait()  # no pending step_async
    # attribute / method plumbing
    assert env.get_attr("n_agents") == [N_AGENTS] * env.num_envs
    assert env.get_attr("horizon", indices=[0, 1]) == [cfg.horizon] * 2
    with pytest.raises(AttributeError):
        env.get_attr("no_such_attribute")
    env.set_attr("render_mode", None)
    with pytest.raises(ValueError):
        env.set_attr("render_mode", None, indices=[0])
    states = env.env_method("state", indices=[0, 5])
    assert len(states) == 2 and states[0].shape == (3, 7 * N_AGENTS)
    assert env.env_is_wrapped(Monitor) == [False] * env.num_envs
    assert env.get_images() == [None] * 3
    env.close()


def test_bad_arguments():
    with pytest.raises(ValueError, match="n_copies"):
        make_vec_env(small_config(), n_copies=0)
    with pytest.raises(ValueError, match="render_mode"):
        make_vec_env(small_config(), n_copies=1, render_mode="human")


def test_truncation_flags_and_terminal_observation():
    cfg = small_config(max_steps=5)
    env = make_vec_env(cfg, n_copies=2, seed=11)
    ref = Simulator(cfg, n_envs=2)
    ref.reset(seed=11)
    env.reset()
    act = np.full((env.num_envs, 3), 0.3, dtype=np.float32)
    for k in range(5):
        obs, rew, done, infos = env.step(act)
        ref_obs, ref_rew, ref_trunc, _ = ref.step(act.reshape(2, N_AGENTS, 3))
        if k < 4:
            assert not done.any() and not ref_trunc.any()
            assert all("terminal_observation" not in i for i in infos)
            np.testing.assert_array_equal(obs, ref_obs.reshape(env.num_envs, -1).astype(np.float32))
    assert done.all()
    for k, info in enumerate(infos):
        assert info["TimeLimit.truncated"] is True
        b, i = divmod(k, N_AGENTS)
        np.testing.assert_array_equal(info["terminal_observation"], ref_obs[b, i].astype(np.float32))
        assert info["terminal_observation"].dtype == np.float32
    np.testing.assert_array_equal(rew, ref_rew.reshape(-1).astype(np.float32))
    # the returned observation is the first of the next episode (generators continue)
    nxt = ref.reset().reshape(env.num_envs, -1).astype(np.float32)
    np.testing.assert_array_equal(obs, nxt)
    assert not np.array_equal(obs, np.stack([i["terminal_observation"] for i in infos]))


def test_copy_b_matches_parallel_env_seeded_seed_plus_b():
    """Identical dynamics to the ParallelEnv for the same seed and actions (copy b <-> seed + b)."""
    cfg = paper_leader_follower(max_steps=8, init_quat=None, init_omega=None)  # random draws
    seed, B, N = 40, 3, cfg.n_agents
    env = make_vec_env(cfg, n_copies=B)
    env.seed(seed)
    obs = env.reset()
    pes = [quatsync_env.parallel_env(config=cfg) for _ in range(B)]
    pobs = [pe.reset(seed=seed + b)[0] for b, pe in enumerate(pes)]
    rng = np.random.default_rng(3)
    for step in range(cfg.horizon):
        for b in range(B):
            for i, a in enumerate(pes[b].possible_agents):
                np.testing.assert_array_equal(obs[b * N + i], pobs[b][a], err_msg=f"step {step} copy {b} {a}")
        act = rng.uniform(-1, 1, (B * N, 3)).astype(np.float32)
        obs, rew, done, infos = env.step(act)
        for b, pe in enumerate(pes):
            pobs[b], prew, _, ptrunc, _ = pe.step({a: act[b * N + i] for i, a in enumerate(pe.possible_agents)})
            for i, a in enumerate(pe.possible_agents):
                assert rew[b * N + i] == np.float32(prew[a])
                assert done[b * N + i] == ptrunc[a]
                if ptrunc[a]:
                    np.testing.assert_array_equal(infos[b * N + i]["terminal_observation"], pobs[b][a])


def test_seed_semantics():
    cfg = small_config()
    a = make_vec_env(cfg, 2, seed=5).reset()
    b = make_vec_env(cfg, 2, seed=5).reset()
    np.testing.assert_array_equal(a, b)
    c = make_vec_env(cfg, 2, seed=6).reset()
    assert not np.array_equal(a, c)
    # seed() before reset() wins; the seed is used once
    env = make_vec_env(cfg, 2)
    assert env.seed(5)[::N_AGENTS] == [5, 6]
    np.testing.assert_array_equal(env.reset(), a)
    assert not np.array_equal(env.reset(), a)  # second reset continues the generators
    # without any seed: fresh entropy
    assert not np.array_equal(make_vec_env(cfg, 2).reset(), make_vec_env(cfg, 2).reset())


def _tiny_ppo(seed: int) -> list[np.ndarray]:
    torch.set_num_threads(1)
    env = make_vec_env(small_config(max_steps=7), n_copies=2)
    model = PPO("MlpPolicy", env, n_steps=8, batch_size=32, n_epochs=2, seed=seed, device="cpu")
    model.learn(total_timesteps=2 * env.num_envs * 8)
    return [p.detach().clone().numpy() for p in model.policy.parameters()]


def test_ppo_same_seed_identical_parameters():
    p1, p2, p3 = _tiny_ppo(3), _tiny_ppo(3), _tiny_ppo(4)
    assert all(np.array_equal(x, y) for x, y in zip(p1, p2, strict=True))
    assert not all(np.array_equal(x, y) for x, y in zip(p1, p3, strict=True))


def test_works_under_vecmonitor_framestack_vecnormalize():
    cfg = small_config(max_steps=5)
    base = make_vec_env(cfg, n_copies=2, seed=0)
    env = VecNormalize(VecFrameStack(VecMonitor(base), n_stack=3), norm_obs=True, norm_reward=True)
    obs = env.reset()
    d = base.sim.obs_dim
    assert obs.shape == (base.num_envs, 3 * d)
    totals = np.zeros(base.num_envs)
    act = np.zeros((base.num_envs, 3), dtype=np.float32)
    for _ in range(5):
        obs, rew, done, infos = env.step(act)
        totals += env.get_original_reward()
    assert done.all()
    for k, info in enumerate(infos):
        assert info["TimeLimit.truncated"]
        assert info["terminal_observation"].shape == (3 * d,)
        assert info["episode"]["l"] == 5
        assert info["episode"]["r"] == pytest.approx(totals[k], rel=1e-5)
    # after the episode the stack restarts: older frames are zero
    raw = env.get_original_obs()
    assert np.all(raw[:, : 2 * d] == 0.0)


def test_render_images_one_per_copy():
    env = QuatSyncVecEnv(small_config(), n_copies=2, seed=0, render_mode="rgb_array")
    env.reset()
    imgs = env.get_images()
    assert len(imgs) == 2 and imgs[0].ndim == 3 and imgs[0].shape[2] == 3
    big = env.render()
    assert big.ndim == 3
    env.close()


def test_centralised_gym_env_with_plain_sb3():
    env = gymnasium.make("QuatSync-v0", n_agents=3, graph="path", max_steps=10)
    model = PPO("MlpPolicy", env, n_steps=16, batch_size=16, n_epochs=1, seed=0, device="cpu")
    model.learn(total_timesteps=32)
    act, _ = model.predict(env.reset(seed=0)[0], deterministic=True)
    assert act.shape == (9,)


def test_frame_delta_wrapper():
    cfg = small_config(max_steps=4)
    base = make_vec_env(cfg, n_copies=2, seed=1)
    env = VecFrameDelta(base, cfg.dt)
    d = base.sim.obs_dim
    assert env.observation_space.shape == (2 * d,)
    obs = env.reset()
    np.testing.assert_array_equal(obs[:, d:], 0.0)
    prev = obs[:, :d]
    act = np.full((base.num_envs, 3), 0.5, dtype=np.float32)
    for k in range(4):
        obs, _, done, infos = env.step(act)
        assert env.observation_space.contains(obs[0])
        if k < 3:
            np.testing.assert_allclose(obs[:, d:], (obs[:, :d] - prev) / cfg.dt, rtol=1e-6)
            assert np.abs(obs[:, d:]).max() > 0
            prev = obs[:, :d]
    assert done.all()
    term = infos[0]["terminal_observation"]
    assert term.shape == (2 * d,)
    np.testing.assert_allclose(term[d:], (term[:d] - prev[0]) / cfg.dt, rtol=1e-6)
    np.testing.assert_array_equal(obs[:, d:], 0.0)  # a new episode starts with a zero difference


def test_action_scale_limits_torque_authority():
    cfg = small_config()
    env = make_vec_env(cfg, n_copies=1, seed=2, action_scale=0.5)
    ref = Simulator(cfg, n_envs=1)
    ref.reset(seed=2)
    env.reset()
    act = np.tile(np.array([1.5, -0.4, 0.2], dtype=np.float32), (N_AGENTS, 1))
    obs, rew, _, _ = env.step(act)
    ref_obs, ref_rew, _, _ = ref.step(0.5 * np.clip(act, -1, 1)[None])
    np.testing.assert_array_equal(obs, ref_obs[0].astype(np.float32))
    np.testing.assert_array_equal(rew, ref_rew[0].astype(np.float32))
    with pytest.raises(ValueError, match="action_scale"):
        make_vec_env(cfg, 1, action_scale=0.0)


def test_infos_written_by_a_consumer_do_not_leak_into_later_steps():
    venv = make_vec_env(default_training(n_agents=3, max_steps=5), n_copies=2, seed=0)
    venv.reset()
    zero = np.zeros((venv.num_envs, 3), dtype=np.float32)
    _, _, _, infos = venv.step(zero)
    assert infos == [{}] * venv.num_envs
    infos[1]["user_key"] = 1.0  # e.g. a callback annotating infos in place
    _, _, _, infos2 = venv.step(zero)
    assert all(info == {} for info in infos2)
    assert infos[1] == {"user_key": 1.0}  # the consumer's dict is left alone
    for _ in range(3):
        _, _, dones, infos3 = venv.step(zero)
    assert dones.all() and all(info["TimeLimit.truncated"] for info in infos3)
    _, _, _, infos4 = venv.step(zero)
    assert all(info == {} for info in infos4)


@pytest.mark.parametrize(
    "bad, match",
    [
        (lambda n: np.zeros((3, n)), r"actions must have shape \(12, 3\), got \(3, 12\) \(transposed\?\)"),
        (lambda n: np.zeros(3 * n), r"actions must have shape \(12, 3\), got \(36,\)"),
        (lambda n: np.ones((n, 3), dtype=bool), "actions must be numeric"),
        (lambda n: np.full((n, 3), 0.5 + 0.5j), "actions must be numeric"),
        (lambda n: np.full((n, 3), "0.5"), "actions must be numeric"),
        (lambda n: np.full((n, 3), np.nan), "action for agent_0 of environment copy 0 is not finite"),
    ],
)
def test_sb3_adapter_refuses_transposed_and_non_real_actions(bad, match):
    venv = make_vec_env(small_config(), n_copies=3, seed=0)
    venv.reset()
    venv.step_async(bad(venv.num_envs))
    with pytest.raises(ValueError, match=match):
        venv.step_wait()
    assert venv.sim.steps.tolist() == [0, 0, 0]
    with pytest.raises(RuntimeError, match="without step_async"):
        venv.step_wait()  # the refused action is not kept

    class ZeroBase:
        def act_batch(self, obs):
            return np.zeros(obs.shape[:-1] + (3,))

        def reset(self, idx=None):
            pass

    from train.vec_env import VecResidual

    res = VecResidual(venv, ZeroBase())
    res.reset()
    with pytest.raises(ValueError, match=match.replace("action for agent_0", "action for agent_.")):
        res.step(bad(venv.num_envs))


def test_sb3_adapter_refuses_rewards_beyond_float32():
    """SB3 keeps rewards as float32: a reward weight that makes a reward overflow it is an error naming the
    weights, not a reward of -inf."""
    venv = make_vec_env(small_config(w_attitude=1e42), n_copies=1, seed=0)
    venv.reset()
    with pytest.raises(ValueError, match=r"beyond float32 range.*w_attitude=1e\+42"):
        venv.step(np.zeros((venv.num_envs, 3), dtype=np.float32))
    ok = make_vec_env(small_config(w_attitude=1e30), n_copies=1, seed=0)
    ok.reset()
    _, rew, _, _ = ok.step(np.zeros((ok.num_envs, 3), dtype=np.float32))
    assert np.isfinite(rew).all() and rew.min() < -1e20

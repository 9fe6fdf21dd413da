"""The native Gymnasium vector env (``make_vec(..., vectorization_mode="vector_entry_point")``) against
Gymnasium's own ``SyncVectorEnv`` of single envs, and the registered spec."""

from __future__ import annotations

import gymnasium
import numpy as np
import pytest
from conftest import no_warnings
from gymnasium.utils.env_checker import data_equivalence
from gymnasium.vector import AutoresetMode

import quatsync_env as qs
from quatsync_env.vector_env import QuatSyncVectorEnv


def test_spec_has_max_episode_steps_and_a_vector_entry_point():
    spec = gymnasium.spec("QuatSync-v0")
    assert spec.max_episode_steps == qs.SyncConfig().horizon == 4000
    assert spec.vector_entry_point == "quatsync_env.vector_env:QuatSyncVectorEnv"
    env = gymnasium.wrappers.TimeAwareObservation(gymnasium.make("QuatSync-v0", n_agents=2))
    obs, _ = env.reset(seed=0)
    assert obs.shape == (env.unwrapped.observation_space.shape[0] + 1,)
    env.close()


def _pair(autoreset, n_envs=3, **kw):
    sync = gymnasium.make_vec(
        "QuatSync-v0", num_envs=n_envs, vectorization_mode="sync", vector_kwargs={"autoreset_mode": autoreset}, **kw
    )
    with no_warnings():  # make_vec warns when autoreset_mode metadata is missing or malformed
        native = gymnasium.make_vec(
            "QuatSync-v0", num_envs=n_envs, vectorization_mode="vector_entry_point", autoreset_mode=autoreset, **kw
        )
    assert isinstance(native.unwrapped, QuatSyncVectorEnv)
    assert native.metadata["autoreset_mode"] == autoreset == sync.metadata["autoreset_mode"]
    return sync, native


def _same(a, b, what):
    assert data_equivalence(a, b, exact=True), what


def _same_info(a: dict, b: dict, what: str):
    """Same keys, masks and values; the summed reward terms to rounding (the vector env sums them by a
    matrix product), everything else bit for bit."""
    assert sorted(a) == sorted(b), what
    for k in a:
        if isinstance(a[k], dict):
            _same_info(a[k], b[k], f"{what}, {k}")
        elif k.startswith("reward_"):
            np.testing.assert_allclose(a[k], b[k], rtol=1e-14, atol=1e-300, err_msg=f"{what}, {k}")
            assert a[k].dtype == b[k].dtype, what
        else:
            _same(a[k], b[k], f"{what}, {k}")


@pytest.mark.parametrize("autoreset", [AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP])
@pytest.mark.parametrize(
    "kw",
    [
        dict(n_agents=4, graph="star", max_steps=7, measurement_noise_std=0.05),
        dict(n_agents=3, mode="leader_follower", max_steps=9, max_episode_steps=5),
    ],
    ids=["noise", "timelimit_lf"],
)
def test_native_vector_env_equals_gymnasium_sync_vector_env(autoreset, kw):
    """Bit-identical observations, rewards, truncations and infos (masks, final_obs/final_info) through
    two episodes, autoresets and a partial reset that puts the copies out of step."""
    sync, native = _pair(autoreset, **kw)
    rng = np.random.default_rng(0)
    _same(sync.reset(seed=11), native.reset(seed=11), "reset")
    assert sync.observation_space == native.observation_space and sync.action_space == native.action_space
    n_trunc = 0
    for t in range(25):
        if t == 3:
            opts = {"reset_mask": np.array([False, True, False])}
            _same(sync.reset(seed=5, options=dict(opts)), native.reset(seed=5, options=dict(opts)), "partial")
        if t == 17:  # one seed per copy; None continues that copy's generator
            _same(sync.reset(seed=[8, None, 9]), native.reset(seed=[8, None, 9]), "seed list")
        act = rng.uniform(-1.2, 1.2, native.action_space.shape).astype(np.float32)
        out_s, out_n = sync.step(act), native.step(act)
        for name, a, b in zip(("obs", "reward", "term", "trunc"), out_s[:4], out_n[:4], strict=True):
            _same(a, b, f"{name} at step {t}")
        _same_info(out_s[4], out_n[4], f"info at step {t}")
        n_trunc += int(out_n[3].sum())
    assert n_trunc >= 6  # several episodes ended, in different steps for different copies
    sync.close()
    native.close()


def test_copy_b_is_the_single_env_seeded_seed_plus_b():
    venv = QuatSyncVectorEnv(4, n_agents=3, mode="leader_follower", max_steps=6)
    obs, _ = venv.reset(seed=20)
    acts = np.random.default_rng(1).uniform(-1, 1, (6, 4, 9))
    steps = [venv.step(a) for a in acts]
    for b in range(4):
        env = qs.QuatSyncEnv(n_agents=3, mode="leader_follower", max_steps=6)
        o, _ = env.reset(seed=20 + b)
        np.testing.assert_array_equal(o, obs[b])
        for t in range(6):
            o, r, _, tr, info = env.step(acts[t, b])
            np.testing.assert_array_equal(o, steps[t][0][b])
            assert r == steps[t][1][b] and tr == steps[t][3][b]
            assert info["max_edge_angle_deg"] == steps[t][4]["max_edge_angle_deg"][b]
        np.testing.assert_array_equal(env.state(), venv.state()[b])


def test_vector_env_bad_input_and_disabled_autoreset():
    with pytest.raises(ValueError, match="num_envs must be a positive integer, got 0"):
        QuatSyncVectorEnv(0)
    with pytest.raises(ValueError, match="autoreset_mode must be one of .* got 'sometimes'"):
        QuatSyncVectorEnv(2, autoreset_mode="sometimes")
    with pytest.raises(ValueError, match="render_mode must be None or 'rgb_array' for the vector env"):
        QuatSyncVectorEnv(2, render_mode="human")
    with pytest.raises(TypeError):
        QuatSyncVectorEnv(2, n_agnets=3)
    venv = QuatSyncVectorEnv(2, n_agents=2, max_steps=2, autoreset_mode="Disabled")
    with pytest.raises(RuntimeError, match=r"step\(\) called before reset\(\)"):
        venv.step(np.zeros((2, 6)))
    venv.reset(seed=0)
    with pytest.raises(ValueError, match=r"actions must have shape \(2, 6\), got \(6,\)"):
        venv.step(np.zeros(6))
    with pytest.raises(ValueError, match="reset_mask"):
        venv.reset(options={"reset_mask": np.zeros(2, dtype=bool)})
    venv.step(np.zeros((2, 6)))
    assert venv.step(np.zeros((2, 6)))[3].all()
    with pytest.raises(RuntimeError, match="autoreset_mode DISABLED"):
        venv.step(np.zeros((2, 6)))
    venv.reset(options={"reset_mask": np.array([True, True])})
    venv.step(np.zeros((2, 6)))
    for bad in (True, 3.5, "ab", {0: 1}):  # refused by name, never split or truncated into seeds
        with pytest.raises(ValueError, match="seed must be None, a non-negative integer or a list"):
            venv.reset(seed=bad)


def test_vector_env_renders_one_frame_per_copy():
    venv = gymnasium.make_vec("QuatSync-v0", num_envs=2, render_mode="rgb_array", n_agents=3)
    venv.reset(seed=0)
    frames = venv.render()
    assert len(frames) == 2 and frames[0].shape == (480, 480, 3) and not np.array_equal(frames[0], frames[1])
    assert venv.metadata["render_fps"] == 100.0
    venv.close()


@pytest.mark.parametrize("autoreset", [AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP])
def test_vector_env_terminations_equal_gymnasium_sync_vector_env(autoreset):
    """Copies whose bodies exceed max_rate terminate (the single env's ``termination_reason``, no
    truncation) and autoreset as in SyncVectorEnv; the other copies run on, then truncate by the time limit."""
    sync, native = _pair(autoreset, n_agents=2, graph="path", max_rate=1.0, max_steps=400, max_episode_steps=300)
    _same(sync.reset(seed=3), native.reset(seed=3), "reset")
    act = np.zeros(native.action_space.shape, dtype=np.float32)
    act[0], act[1, :3] = 1.0, -1.0  # copy 0 spins both bodies up, copy 1 one body, copy 2 rests
    n_term, n_trunc = np.zeros(3, dtype=int), np.zeros(3, dtype=int)
    for t in range(300):
        out_s, out_n = sync.step(act), native.step(act)
        for name, a, b in zip(("obs", "reward", "term", "trunc"), out_s[:4], out_n[:4], strict=True):
            _same(a, b, f"{name} at step {t}")
        _same_info(out_s[4], out_n[4], f"info at step {t}")
        term, trunc, info = out_n[2], out_n[3], out_n[4]
        assert not (term & trunc).any()
        n_term += term
        n_trunc += trunc
        for b in np.flatnonzero(term):
            where = info["final_info"] if autoreset == AutoresetMode.SAME_STEP else info
            assert where["termination_reason"][b] == "max_rate" and where["_termination_reason"][b]
    # the spun-up copies terminate (and, autoreset, again), the resting one truncates at the time limit
    assert n_term[0] >= 2 and n_term[1] >= 2 and n_term[2] == 0
    assert n_trunc.tolist() == [0, 0, 1] and out_n[3][2]
    sync.close()
    native.close()


NON_REAL_ACTIONS = {
    "bool": np.ones((2, 6), dtype=bool),
    "string": np.full((2, 6), "0.5"),
    "complex": np.full((2, 6), 0.5 + 0.5j),
    "datetime": np.full((2, 6), np.datetime64("2020-01-01")),
    "object": np.full((2, 6), 0.5, dtype=object),
    "list with a bool": [[0.5, True, 0.0, 0.0, 0.0, 0.0], [0.0] * 6],
    "transposed": np.zeros((6, 2)),
    "nan": np.array([[0.0] * 6, [0.0, 0.0, 0.0, np.nan, 0.0, 0.0]]),
}


@pytest.mark.parametrize("kind", list(NON_REAL_ACTIONS))
def test_vector_env_refuses_non_real_actions_on_every_step(kind):
    """bool, string, complex, datetime and object actions are refused by name (never coerced, the imaginary
    part never dropped), on an ordinary step and on one that only resets the copies (all ended)."""
    venv = QuatSyncVectorEnv(2, n_agents=2, graph="path", max_steps=1)
    venv.reset(seed=0)
    bad = NON_REAL_ACTIONS[kind]
    match = "agent_1 of environment copy 1 is not finite" if kind == "nan" else "actions"
    with pytest.raises(ValueError, match=match):
        venv.step(bad)
    assert venv.sim.steps.tolist() == [0, 0]
    assert venv.step(np.zeros((2, 6)))[3].all()  # both copies truncate: the next step only resets them
    with pytest.raises(ValueError, match=match):
        venv.step(bad)
    assert venv.sim.steps.tolist() == [1, 1]  # the refused action reset nothing
    obs, rew, term, trunc, _ = venv.step(np.zeros((2, 6)))
    assert venv.sim.steps.tolist() == [0, 0] and not rew.any() and not (term | trunc).any()


def test_vector_env_refused_action_keeps_a_partial_autoreset_pending():
    venv = QuatSyncVectorEnv(2, n_agents=2, graph="path", max_steps=2)
    venv.reset(seed=0)
    venv.step(np.zeros((2, 6)))
    venv.reset(options={"reset_mask": np.array([False, True])})  # copy 1 one step behind
    assert venv.step(np.zeros((2, 6)))[3].tolist() == [True, False]
    with pytest.raises(ValueError, match="actions must be numeric"):
        venv.step(np.full((2, 6), 0.5 + 0.5j))
    obs, rew, term, trunc, _ = venv.step(np.full((2, 6), 0.5))
    # copy 0 was reset (first observation, reward 0), copy 1 stepped to its time limit
    assert venv.sim.steps.tolist() == [0, 2]
    assert rew[0] == 0.0 and rew[1] != 0.0 and trunc.tolist() == [False, True]

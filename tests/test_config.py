"""SyncConfig: defaults, validation messages, overrides and the to_dict/from_dict round trip."""

from __future__ import annotations

import copy
import dataclasses
import inspect
import json
import pickle
import warnings

import gymnasium
import numpy as np
import pytest

import quatsync_env as qs
from quatsync_env import scenarios
from quatsync_env.config import SyncConfig, apply_overrides


def test_defaults():
    c = SyncConfig()
    assert c.n_agents == 10 and c.mode == "leaderless" and not c.leader_follower
    assert c.dt == 0.01 and c.substeps == 1 and c.max_torque == 1.0
    assert c.horizon == 4000  # 40 s of simulated time
    assert c.measurement_noise_std == 0.0 and c.include_angular_velocity is False
    assert c.edges == qs.graph.PAPER_TREE_EDGES
    assert c.inertia.shape == (10, 3, 3) and c.ref_vectors.shape == (2, 3) and c.n_vectors == 2
    assert SyncConfig(dt=0.02).horizon == 2000 and SyncConfig(max_steps=7).horizon == 7
    assert SyncConfig(mode="leader_follower").leader_follower


def test_frozen_and_read_only():
    c = SyncConfig()
    with pytest.raises(dataclasses.FrozenInstanceError):
        c.dt = 0.02  # type: ignore[misc]
    for arr in (c.inertia, c.ref_vectors, c.reward_vector_weights):
        assert not arr.flags.writeable
    with pytest.raises(ValueError):
        c.inertia[0, 0, 0] = 1.0


@pytest.mark.parametrize(
    "overrides, match",
    [
        (dict(dt=0.0), "dt must be a positive finite number, got 0.0"),
        (dict(dt=-0.01), r"dt must be a positive finite number, got -0.01"),
        (dict(dt=float("nan")), "dt must be a positive finite number, got nan"),
        (dict(dt=float("inf")), "dt must be a positive finite number"),
        (dict(dt="0.01"), "dt must be a positive finite number"),
        (dict(dt=True), "dt must be a positive finite number, got True"),
        (dict(w_kinetic=False), "w_kinetic must be a non-negative finite number, got False"),
        (dict(max_torque=0.0), "max_torque must be a positive"),
        (dict(n_agents=0), "n_agents must be >= 1, got 0"),
        (dict(n_agents=2.5), "n_agents must be an integer"),
        (dict(substeps=0), "substeps must be >= 1"),
        (dict(max_steps=0), "max_steps must be a positive integer or None, got 0"),
        (dict(mode="leader"), "mode must be one of .*got 'leader'"),
        (dict(init_attitude="random"), "init_attitude must be one of"),
        (dict(measurement_noise_std=-0.1), "measurement_noise_std must be a non-negative"),
        (dict(w_effort=-1.0), "w_effort must be a non-negative"),
        (dict(init_max_rate=float("nan")), "init_max_rate must be a non-negative"),
        (dict(include_angular_velocity=1), "include_angular_velocity must be a bool"),
        (dict(inertia=np.eye(2)), r"inertia must have shape \(3, 3\) or \(10, 3, 3\), got \(2, 2\)"),
        (dict(inertia=[[0.02, 0.001, 0], [0, 0.02, 0], [0, 0, 0.03]]), "inertia of agent 0 is not symmetric"),
        (dict(inertia=np.diag([0.02, -0.01, 0.03])), "inertia of agent 0 is not positive definite"),
        (dict(inertia=np.diag([0.02, 0.0, 0.03])), "not positive definite"),
        (dict(inertia=np.full((3, 3), np.nan)), "inertia must be finite"),
        (dict(inertia="heavy"), "inertia must be numeric"),
        (dict(ref_vectors=((1.0, 0, 0), (-1.0, 0, 0))), "all collinear: Assumption 1"),
        (dict(ref_vectors=((0, 1.0, 0), (0, 2.0, 0))), r"ref_vectors\[1\] = \[0.0, 2.0, 0.0\] is not a unit vector"),
        (dict(ref_vectors=((0, 1.0, 0),), reward_vector_weights=(1.0,)), r"shape \(m, 3\) with m >= 2, got \(1, 3\)"),
        (dict(ref_vectors=((0, 1.0), (1.0, 0))), r"ref_vectors must have shape \(m, 3\)"),
        (dict(reward_vector_weights=(1.0, 0.0)), "reward_vector_weights must be 2 positive numbers"),
        (dict(reward_vector_weights=(1.0, 1.0, 1.0)), "reward_vector_weights must be 2 positive"),
        (dict(init_quat=np.ones((10, 4))), r"init_quat must hold unit quaternions.*entry \(0,\) has norm 2"),
        (dict(init_quat=np.tile([0, 0, 0, 1.0], (9, 1))), r"init_quat must have shape \(10, 4\), got \(9, 4\)"),
        (dict(init_omega=np.zeros((10, 2))), r"init_omega must have shape \(10, 3\)"),
        (dict(quat_d=(0, 0, 0, 2.0)), "quat_d must hold unit quaternions"),
        (dict(graph="wheel"), "unknown graph 'wheel'"),
    ],
)
def test_bad_values_raise_naming_them(overrides, match):
    with pytest.raises(ValueError, match=match):
        SyncConfig(**overrides)


def test_per_agent_inertia_names_the_bad_agent():
    j = np.tile(np.diag([0.021, 0.018, 0.032]), (4, 1, 1))
    j[2, 0, 1] = 0.005  # not symmetric
    with pytest.raises(ValueError, match="inertia of agent 2 is not symmetric"):
        SyncConfig(n_agents=4, inertia=j)
    j = np.tile(np.diag([0.021, 0.018, 0.032]), (4, 1, 1))
    j[3] = [[0.01, 0.02, 0], [0.02, 0.01, 0], [0, 0, 0.03]]  # symmetric, eigenvalue -0.01
    with pytest.raises(ValueError, match="inertia of agent 3 is not positive definite"):
        SyncConfig(n_agents=4, inertia=j)
    j[3] = np.diag([0.05, 0.04, 0.03])
    c = SyncConfig(n_agents=4, inertia=j)
    np.testing.assert_array_equal(c.inertia[3], np.diag([0.05, 0.04, 0.03]))


def test_unit_inputs_are_renormalised():
    c = SyncConfig(ref_vectors=((0, 1.0 + 1e-9, 0), (1.0, 0, 0)), quat_d=(0, 0, 0, 1.0 - 1e-9))
    np.testing.assert_allclose(np.linalg.norm(c.ref_vectors, axis=1), 1.0, atol=1e-15)
    np.testing.assert_allclose(np.linalg.norm(c.quat_d), 1.0, atol=1e-15)


def test_unknown_key_raises_type_error_everywhere():
    with pytest.raises(TypeError, match=r"unknown SyncConfig key\(s\) \['n_agent'\]"):
        apply_overrides(None, {"n_agent": 6})
    with pytest.raises(TypeError, match="unknown SyncConfig key"):
        SyncConfig().replace(time_step=0.02)
    with pytest.raises(TypeError, match=r"\['dtt'\]"):
        qs.parallel_env(dtt=0.02)
    with pytest.raises(TypeError, match=r"\['dtt'\]"):
        qs.env(dtt=0.02)
    with pytest.raises(TypeError, match=r"\['n_agnets'\]"):
        gymnasium.make("QuatSync-v0", n_agnets=6)
    with pytest.raises(TypeError, match=r"\['graf'\]"):
        qs.QuatSyncEnv(graf="star")
    with pytest.raises(TypeError, match="unknown SyncConfig key"):
        scenarios.paper_leaderless(gains=1)
    with pytest.raises(TypeError, match="unknown SyncConfig key"):
        SyncConfig.from_dict({**SyncConfig().to_dict(), "extra": 1})
    with pytest.raises(TypeError, match="config must be a SyncConfig"):
        apply_overrides({"dt": 0.01}, {})  # type: ignore[arg-type]


def test_controller_settings_moved_out_with_a_message_naming_the_new_place():
    for where in (
        lambda: SyncConfig(aux_quat0=np.tile([0.0, 0, 0, 1], (10, 1))),
        lambda: SyncConfig().replace(aux_quat0=None),
        lambda: scenarios.paper_leaderless(aux_quat0=None),
        lambda: qs.parallel_env(aux_quat0=None),
    ):
        with pytest.raises(TypeError, match=r"aux_quat0 moved to baselines\.VelocityFreeController\(config, aux_"):
            where()
    with pytest.raises(TypeError, match=r"controller_gains moved to baselines\.VelocityFreeController\(config, gains="):
        SyncConfig(controller_gains={"k_q": 1.0})
    with pytest.raises(TypeError, match="controller_gains moved to"):
        gymnasium.make("QuatSync-v0", controller_gains=None)
    # the check keeps the constructor's signature (help(), IDEs, the API reference)
    assert list(inspect.signature(SyncConfig).parameters) == [f.name for f in dataclasses.fields(SyncConfig)]


def test_saved_configs_with_the_moved_fields_still_load():
    """Run folders written before the move hold aux_quat0 and controller_gains: they load; a value the
    controller would no longer pick up by itself is named in a warning."""
    for mode, gains in scenarios.PAPER_GAINS.items():
        saved = {**SyncConfig(mode=mode).to_dict(), "aux_quat0": [[0.0, 0.0, 0.0, 1.0]] * 10}
        saved["controller_gains"] = {k: list(v) if isinstance(v, tuple) else v for k, v in gains.items()}
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            assert SyncConfig.from_dict(json.loads(json.dumps(saved))).mode == mode
            assert SyncConfig.from_dict({**saved, "aux_quat0": None, "controller_gains": None}).mode == mode
    custom = {**SyncConfig().to_dict(), "controller_gains": {**scenarios.PAPER_GAINS["leaderless"], "k_q": 0.5}}
    with pytest.warns(UserWarning, match="ignored controller_gains .* moved to baselines.VelocityFreeController"):
        SyncConfig.from_dict(custom)
    with pytest.warns(UserWarning, match="ignored aux_quat0"):
        SyncConfig.from_dict({**SyncConfig().to_dict(), "aux_quat0": [[1.0, 0.0, 0.0, 0.0]] * 10})


def test_bad_value_via_front_ends_raises_value_error():
    with pytest.raises(ValueError, match="dt must be a positive"):
        qs.parallel_env(dt=-1.0)
    with pytest.raises(ValueError, match="dt must be a positive"):
        gymnasium.make("QuatSync-v0", dt=0.0)


def test_overrides_rederive_graph_and_drop_per_agent_arrays():
    base = scenarios.paper_leaderless()
    c = base.replace(n_agents=6)
    assert c.edges == qs.graph.path_edges(6)
    assert c.init_quat is None and c.init_omega is None
    assert c.inertia.shape == (6, 3, 3)
    np.testing.assert_array_equal(c.inertia[0], base.inertia[0])
    assert SyncConfig().replace(graph="star").edges == qs.graph.star_edges(10)
    assert SyncConfig(n_agents=5, graph="star").replace(n_agents=7).edges == qs.graph.star_edges(7)
    # replace() returns a new validated config; the original is unchanged
    assert base.n_agents == 10 and base.init_quat is not None
    assert SyncConfig().replace() is not None


def _configs_for_round_trip():
    rng = np.random.default_rng(0)
    per_agent = np.stack([np.diag(rng.uniform(0.01, 0.05, 3)) for _ in range(4)])
    return {
        "default": SyncConfig(),
        "paper_leaderless": scenarios.paper_leaderless(),
        "paper_leader_follower": scenarios.paper_leader_follower(),
        "random_tree_noise": SyncConfig(n_agents=7, graph="random_tree", graph_seed=5, measurement_noise_std=0.01),
        "per_agent_inertia_three_vectors": SyncConfig(
            n_agents=4,
            inertia=per_agent,
            ref_vectors=((1.0, 0, 0), (0, 1.0, 0), (0, 0, 1.0)),
            reward_vector_weights=(1.0, 2.0, 3.0),
            include_angular_velocity=True,
            max_steps=17,
            shared_reward=True,
        ),
    }


@pytest.mark.parametrize("name", sorted(_configs_for_round_trip()))
def test_to_dict_from_dict_round_trip_through_json(name):
    c = _configs_for_round_trip()[name]
    d = c.to_dict()
    text = json.dumps(d)  # JSON-serialisable
    c2 = SyncConfig.from_dict(json.loads(text))
    assert json.dumps(c2.to_dict()) == text
    for f in dataclasses.fields(SyncConfig):
        a, b = getattr(c, f.name), getattr(c2, f.name)
        if isinstance(a, np.ndarray):
            np.testing.assert_array_equal(a, b)
        else:
            assert a == b, f.name
    assert c2.graph_obj.n_edges == c.graph_obj.n_edges


@pytest.mark.parametrize("name", sorted(_configs_for_round_trip()))
def test_configs_pickle_and_deepcopy(name):
    """Configs travel to subprocesses (SubprocVecEnv, multiprocessing): pickle must round-trip."""
    c = _configs_for_round_trip()[name]
    c2 = pickle.loads(pickle.dumps(c))
    assert json.dumps(c2.to_dict()) == json.dumps(c.to_dict())
    assert c2.graph_obj.edges.tolist() == c.graph_obj.edges.tolist()
    assert json.dumps(copy.deepcopy(c).to_dict()) == json.dumps(c.to_dict())

"""RLlib run folders in the main environment (no Ray): ``train.rllib_policy`` loads their RLModule weights with
numpy, and ``train.compare`` takes them. ``tests/test_rllib.py`` (in .venv-rllib) checks the same loader against
RLlib's own module on a real run; here the run folder is written by hand, so this runs everywhere."""

from __future__ import annotations

import json
import pickle

import numpy as np
import pytest

from quatsync_env.core import Simulator
from train import common, compare, rllib_policy
from train.common import make_config

OVERRIDES = ["max_steps=50", "n_agents=3", "graph=path"]


def fake_rllib_run(root, frame_diff=True, hidden=(16, 16), module_id="default_policy", state=None):
    """An RLlib run folder as train.rllib leaves it, with random actor/critic weights of RLlib's layout."""
    config = make_config("default", OVERRIDES)
    d = Simulator(config, 1).obs_dim * (2 if frame_diff else 1)
    rng = np.random.default_rng(0)
    if state is None:
        state, fan_in = {}, d
        for i, h in enumerate(hidden):
            for part in ("actor", "critic"):
                state[f"encoder.{part}_encoder.net.mlp.{2 * i}.weight"] = rng.normal(size=(h, fan_in)).astype(
                    np.float32
                )
                state[f"encoder.{part}_encoder.net.mlp.{2 * i}.bias"] = rng.normal(size=h).astype(np.float32)
            fan_in = h
        state["pi.net.mlp.0.weight"] = rng.normal(size=(3, fan_in)).astype(np.float32) * 0.1
        state["pi.net.mlp.0.bias"] = np.zeros(3, np.float32)
        state["pi.log_std"] = np.full(3, -1.5, np.float32)
        state["vf.net.mlp.0.weight"] = rng.normal(size=(1, fan_in)).astype(np.float32)
        state["vf.net.mlp.0.bias"] = np.zeros(1, np.float32)
    run = root / "rllib_ppo__default__1__x"
    module = run / "final" / rllib_policy.MODULE_DIR / module_id
    module.mkdir(parents=True)
    with open(module / "module_state.pkl", "wb") as fh:
        pickle.dump(state, fh)
    meta = {
        "algo": "rllib_ppo",
        "args": {"scenario": "default", "override": OVERRIDES, "seed": 1, "frame_diff": frame_diff},
        "sync_config": config.to_dict(),
    }
    (run / "config.json").write_text(json.dumps(meta))
    return run, state


def test_rllib_policy_loads_without_ray(tmp_path):
    import importlib.util

    run, state = fake_rllib_run(tmp_path)
    pol = rllib_policy.RLlibPolicy(run, n_envs=2)
    sim = Simulator(pol.config, 2)
    obs = sim.reset(seed=0)
    a = pol.act_batch(obs)
    x = np.concatenate([obs, np.zeros_like(obs)], axis=-1).astype(np.float32)  # first step: zero delta
    h = x.reshape(6, -1)
    for i in (0, 2):
        h = np.tanh(
            h @ state[f"encoder.actor_encoder.net.mlp.{i}.weight"].T + state[f"encoder.actor_encoder.net.mlp.{i}.bias"]
        )
    ref = np.clip(h @ state["pi.net.mlp.0.weight"].T, -1, 1).reshape(2, 3, 3)
    np.testing.assert_allclose(a, ref, rtol=1e-5, atol=1e-6)
    if importlib.util.find_spec("ray") is None:  # the main environment: nothing imported Ray
        import sys

        assert "ray" not in sys.modules


def test_compare_plans_an_rllib_run(tmp_path):
    run, _ = fake_rllib_run(tmp_path)
    assert common.default_which(run) == "final"
    assert common.resolve_model(str(run))[1:] == (
        "final",
        run / "final" / rllib_policy.MODULE_DIR / "default_policy" / "module_state.pkl",
    )
    args = compare.Args(models=[str(run)], episodes=2)
    compare.check_args(args)
    configs, per_scenario, labels = compare.plan(args)
    assert list(labels.values()) == ["rllib_ppo"]
    pol = compare.load_trained(str(run), "final", 2, 3)
    assert isinstance(pol, rllib_policy.RLlibPolicy) and pol.n_envs == 2
    with pytest.raises(ValueError, match="no periodic evaluation"):
        compare.check_args(compare.Args(models=[f"{run}::best"], episodes=2))


def test_module_state_unpickler_admits_numpy_only(tmp_path):
    """A module state holding anything but numpy arrays (here a class that would run code) is refused by name."""
    run, _ = fake_rllib_run(tmp_path, state={"pi.log_std": np.zeros(3, np.float32), "x": pytest.approx(1)})
    with pytest.raises(ValueError, match="numpy arrays only"):
        rllib_policy.RLlibPolicy(run)


def test_wrong_module_layout_is_refused(tmp_path):
    run, _ = fake_rllib_run(tmp_path, frame_diff=False)
    meta = json.loads((run / "config.json").read_text())
    meta["args"]["frame_diff"] = True  # the weights take the plain observation, the run says frame difference
    (run / "config.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="inputs"):
        rllib_policy.RLlibPolicy(run)

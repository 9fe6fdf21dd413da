"""Tuned demonstrators for ``train.ppo --pretrain`` and the KL anchor of ``--anchor-coef`` (tiny budgets)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch as th

from baselines import tuned
from baselines.differentiated import DifferentiatedRateController
from baselines.saturated import SaturatedSlewController
from train import common, ppo, pretrain
from train.anchor import AnchoredPPO, anchor_kl
from train.policy import LoadedPolicy

OV = ["--override", "n_agents=4", "max_steps=30"]
TINY = [
    "--n-copies",
    "2",
    "--n-steps",
    "16",
    "--batch-size",
    "64",
    "--n-epochs",
    "2",
    "--eval-freq",
    "0",
    "--progress-bar",
    "false",
    "--net-arch",
    "16",
    "16",
]
TABLE = {
    "scenarios": {
        "default": {
            "diff_raw": {"params": {"k_q": 1.5, "k_w": 0.25}},
            "slew": {"params": {"k_e": 3.0, "a_c": 20.0, "k_w": 12.0, "filter_time": 0.0}},
        }
    }
}


@pytest.fixture
def table(monkeypatch):
    """A fixed tuned-gains table in place of baselines/tuned_gains.json (which a running search may change)."""
    monkeypatch.setattr(tuned, "_tuned_table", lambda: TABLE)


def test_tuned_experts_run_the_scenarios_tuned_gains(table):
    cfg = common.make_config("default", ["n_agents=4"])
    assert pretrain.expert_params("diff", "default") == ("diff_raw", {})
    assert pretrain.expert_params("diff_tuned", "default") == ("diff_raw", {"k_q": 1.5, "k_w": 0.25})
    assert pretrain.expert_params("slew_tuned", "default")[0] == "slew"
    plain = pretrain._expert("diff", cfg, 2, "default")
    fast = pretrain._expert("diff_tuned", cfg, 2, "default")
    assert isinstance(fast, DifferentiatedRateController) and fast.filter_time == 0.0
    assert fast.k_w == pytest.approx(0.25) and plain.k_w == pytest.approx(0.03)
    slew = pretrain._expert("slew_tuned", cfg, 2, "default")
    assert isinstance(slew, SaturatedSlewController) and slew.k_e == 3.0 and slew.a_c == 20.0
    # the same observations: the tuned expert is the tuned law, and differs from the untuned one
    rng = np.random.default_rng(0)
    from quatsync_env.core import Simulator

    sim = Simulator(cfg, n_envs=2)
    sim.reset(seed=3)
    sim.step(rng.uniform(-0.3, 0.3, (2, cfg.n_agents, 3)))
    ref = tuned.make_law("diff_raw", cfg, {"k_q": 1.5, "k_w": 0.25}, n_envs=2)
    np.testing.assert_allclose(fast.act_batch(sim.obs), ref.act_batch(sim.obs))
    assert not np.allclose(fast.act_batch(sim.obs), plain.act_batch(sim.obs))


def test_a_tuned_expert_without_tuned_gains_is_refused_by_name(table, tmp_path, capsys):
    with pytest.raises(ValueError, match="'slew' tuned for scenario 'ring'"):
        pretrain.expert_params("slew_tuned", "ring")
    with pytest.raises(ValueError, match="must be one of"):
        pretrain.expert_params("lqr", "default")
    with pytest.raises(SystemExit) as e:  # a usage error before any folder
        ppo.main(
            [
                "--scenario",
                "ring",
                *TINY,
                "--error-scaling",
                "--pretrain",
                "diff_tuned",
                "--run-dir",
                str(tmp_path / "x"),
            ]
        )
    err = capsys.readouterr().err
    assert (
        e.value.code == 2
        and "--pretrain 'diff_tuned' needs the gains of law 'diff_raw' tuned for scenario 'ring'" in err
    )
    assert not (tmp_path / "x").exists()


def test_pretrain_from_the_tuned_law_then_anchored_ppo(table, tmp_path):
    run = ppo.main(
        [
            *OV,
            *TINY,
            "--total-timesteps",
            "256",
            "--error-scaling",
            "--error-gain",
            "1",
            "--pretrain",
            "diff_tuned",
            "--pretrain-rounds",
            "2",
            "--pretrain-steps",
            "40",
            "--pretrain-epochs",
            "2",
            "--anchor-coef",
            "1",
            "--run-dir",
            str(tmp_path / "bc"),
        ]
    )
    rec = json.loads((run / "pretrain.json").read_text())
    assert rec["expert"] == "diff_tuned" and rec["law"] == "diff_raw" and rec["scenario"] == "default"
    assert rec["params"] == {"k_q": 1.5, "k_w": 0.25} and len(rec["mse"]) == 2 and all(np.isfinite(rec["mse"]))
    for which in ("pretrained", "final"):  # the anchored model loads like any PPO model
        pol = LoadedPolicy(run, which=which, n_envs=2)
        assert np.all(np.abs(pol.act_batch(np.zeros((2, 4, pol.obs_dim)))) <= 1)
    meta = json.loads((run / "config.json").read_text())
    assert meta["args"]["anchor_coef"] == 1.0 and meta["args"]["pretrain"] == "diff_tuned"


def _tiny_model(coef: float) -> AnchoredPPO:
    cfg = common.make_config("default", ["n_agents=4", "max_steps=30"])
    env = common.build_env(cfg, 2, 5, 1, False, False, 0.99, frame_diff=True)
    model = AnchoredPPO(
        "MlpPolicy",
        env,
        n_steps=32,
        batch_size=64,
        n_epochs=4,
        learning_rate=3e-3,
        seed=0,
        device="cpu",
        policy_kwargs={"net_arch": [16, 16], "log_std_init": -1.0},
    )
    model.set_anchor(model.policy, coef)
    return model


def test_the_anchor_keeps_ppo_near_its_start():
    th.manual_seed(0)
    obs = th.as_tensor(np.random.default_rng(1).normal(size=(256, _tiny_model(0.0).observation_space.shape[0])))
    kls = {}
    for coef in (0.0, 100.0):
        model = _tiny_model(coef)
        assert anchor_kl(model.anchor_policy, model.policy, obs.float()).item() == pytest.approx(0.0, abs=1e-9)
        model.learn(512)
        kls[coef] = anchor_kl(model.anchor_policy, model.policy, obs.float()).item()
        assert all(not p.requires_grad for p in model.anchor_policy.parameters())  # the anchor stays frozen
    assert kls[0.0] > 0 and kls[100.0] < 0.2 * kls[0.0], kls
    with pytest.raises(ValueError, match="anchor coefficient must be a finite number >= 0, got -1"):
        _tiny_model(0.0).set_anchor(_tiny_model(0.0).policy, -1)


def test_settled_samples_can_be_left_out(table):
    from train.features import ErrorScaling

    cfg = common.make_config("default", ["n_agents=4", "max_steps=30"])

    def fresh():  # the same initial conditions each time
        env = common.build_env(cfg, 2, 11, 1, False, False, 0.99, frame_diff=True, error_scaling=ErrorScaling(gain=1.0))
        return env, pretrain._expert("diff_tuned", cfg, 2, "default")

    x, y = pretrain.collect(None, *fresh(), 20, use_policy=False)
    assert x.shape == (20 * 8, x.shape[1]) and y.shape == (20 * 8, 3)
    env, expert = fresh()  # replay the expert-driven samples to read their error scales
    es = pretrain._find(env, "VecErrorScaling")
    env.reset()
    expert.reset()
    scales = []
    for _ in range(20):
        scales.append(es._scale.copy())
        env.step(np.clip(expert.act_batch(env.unwrapped.sim.obs).reshape(8, 3) / es._scale[:, None], -1, 1))
    scales = np.concatenate(scales)
    cut = float(np.median(scales))
    xk, yk = pretrain.collect(None, *fresh(), 20, use_policy=False, min_scale=cut)
    keep = scales >= cut
    assert 0 < len(xk) == keep.sum() < len(x)
    np.testing.assert_array_equal(xk, x[keep])
    np.testing.assert_array_equal(yk, y[keep])

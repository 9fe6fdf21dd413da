"""Ray RLlib training (the ``rllib`` extra, in .venv-rllib; skipped only when Ray RLlib is not installed)."""

from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("ray.rllib")
import ray  # noqa: E402

from quatsync_env.core import Simulator  # noqa: E402
from train import rllib, rllib_policy  # noqa: E402
from train.common import make_config  # noqa: E402

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")

TINY = [
    "--override",
    "max_steps=50",
    "n_agents=3",
    "graph=path",
    "--num-envs-per-env-runner",
    "1",
    "--train-batch-size",
    "300",
    "--minibatch-size",
    "150",
    "--num-epochs",
    "1",
    "--checkpoint-freq",
    "300",
    "--verbose",
    "0",
]


@pytest.fixture(scope="module", autouse=True)
def ray_session():
    ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield
    ray.shutdown()


def test_multi_agent_env_follows_the_simulator():
    """The RLlib env: the Simulator's observations plus the frame difference, per-agent rewards, truncation
    at the horizon; RLlib's own checker accepts it."""
    from ray.rllib.utils.pre_checks.env import check_multiagent_environments

    config = make_config("default", ["max_steps=5"])
    env = rllib.QuatSyncMultiAgentEnv({"sync_config": config.to_dict(), "frame_diff": True})
    check_multiagent_environments(env)
    sim = Simulator(config, 1)
    o_sim = sim.reset(seed=4)[0].astype(np.float32)
    obs, _ = env.reset(seed=4)
    d = sim.obs_dim
    np.testing.assert_array_equal(obs["agent_1"][:d], o_sim[1])
    np.testing.assert_array_equal(obs["agent_1"][d:], 0.0)
    assert env.observation_spaces["agent_1"].contains(obs["agent_1"])
    act = np.full((config.n_agents, 3), 0.3)
    for k in range(5):
        obs, rew, term, trunc, _ = env.step({a: act[i] for i, a in enumerate(env.possible_agents)})
        o_new, r_sim, _, _ = sim.step(act[None])
        o_new = o_new[0].astype(np.float32)
        np.testing.assert_allclose(obs["agent_2"][d:], (o_new[2] - o_sim[2]) / np.float32(config.dt), rtol=1e-5)
        o_sim = o_new
        assert rew["agent_2"] == pytest.approx(r_sim[0, 2])
        assert trunc["__all__"] == (k == 4) and not term["__all__"]
    with pytest.raises(ValueError, match="agent_0"):
        env.step({"agent_1": act[1]})


def test_train_checkpoint_resume_and_policy(tmp_path):
    """Train in the driver, resume in a new folder on one remote env runner, then load the policy."""
    run = rllib.main([*TINY, "--sampler", "multi_agent", "--total-timesteps", "600", "--num-env-runners", "0",
                      "--runs-root", str(tmp_path)])  # fmt: skip
    meta = json.loads((run / "config.json").read_text())
    assert meta["algo"] == rllib.ALGO and meta["sync_config"]["n_agents"] == 3
    ckpt, n = rllib.latest_rllib_checkpoint(run)
    assert n >= 600 and (run / "final").is_dir()
    with pytest.raises(FileExistsError):
        rllib.main([*TINY, "--total-timesteps", "300", "--run-dir", str(run)])

    run2 = rllib.main(["--resume", str(run), "--total-timesteps", str(n + 300), "--num-env-runners", "1",
                       "--runs-root", str(tmp_path), "--verbose", "0"])  # fmt: skip
    assert run2 != run and (run / "final").is_dir()
    meta2 = json.loads((run2 / "config.json").read_text())
    assert meta2["resumed_from"]["timesteps"] == n and meta2["args"]["num_env_runners"] == 1
    assert meta2["args"]["sampler"] == "multi_agent"  # the run's sampler, whose checkpoint it continues
    assert rllib.latest_rllib_checkpoint(run2)[1] >= n + 300

    assert rllib_policy.RLlibPolicy(run2, which="latest").model_path == rllib.latest_rllib_checkpoint(run2)[0]
    with pytest.raises(ValueError, match="worst"):
        rllib_policy.RLlibPolicy(run2, which="worst")
    pol = rllib_policy.RLlibPolicy(run2, n_envs=2)
    assert pol.model_path == run2 / "final"
    sim = Simulator(pol.config, 2)
    obs = sim.reset(seed=0)
    pol.reset()
    a1 = pol.act_batch(obs)
    assert a1.shape == (2, 3, 3) and np.all(np.abs(a1) <= 1.0)
    pol.reset()
    np.testing.assert_array_equal(pol.act_batch(obs), a1)  # deterministic, and reset clears the delta
    obs2, *_ = sim.step(a1)
    assert not np.array_equal(pol.act_batch(obs2), a1)
    with pytest.raises(ValueError, match="shape"):
        pol.act_batch(obs[:1])
    from train import compare

    rows = rllib_policy.evaluate(run2, episodes=2, seed=5)
    by = {r["policy"]: r for r in rows}
    # the plant limit, the paper's law, 2 differentiated, the slew law and the regulator (untuned here), zero, the run
    assert len(rows) == 8 and all(r["episodes"] == 2 for r in rows)
    assert rows[0]["policy"] == compare.LIMIT and f"{compare.SLEW} (untuned)" in by
    assert f"{compare.REGULATION} (untuned)" in by
    assert by[compare.BASELINE]["score"] == pytest.approx(1.0) and by[compare.ZERO]["score"] == pytest.approx(0.0)
    assert [r["rank"] for r in rows] == ["-", 1, 2, 3, 4, 5, 6, 7]
    assert (run2 / "eval_final_2x_seed5.md").is_file()
    first = (run2 / "eval_final_2x_seed5.json").read_text()
    rllib.main(["--evaluate", str(run2), "--eval-episodes", "2", "--eval-seed", "5"])  # same settings again
    assert (run2 / "eval_final_2x_seed5_2.md").is_file() and (run2 / "eval_final_2x_seed5.json").read_text() == first


def test_resume_rejects_another_algo(tmp_path):
    (tmp_path / "config.json").write_text(json.dumps({"algo": "ppo", "args": {}, "sync_config": {}}))
    with pytest.raises(ValueError, match="is a ppo run"):
        rllib.main(["--resume", str(tmp_path)])


@pytest.mark.parametrize("module", ["train.rllib", "train.rllib_bench"])
def test_rllib_commands_have_help(module):
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-m", module, "--help"], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    assert "usage" in out.stdout.lower()


def test_eval_seed_is_compare_held_out_stream():
    from train import compare
    from train.evaluate import EVAL_SEED

    assert rllib.Args().eval_seed == EVAL_SEED == compare.Args().seed


def test_evaluation_stem_never_clobbers(tmp_path, capsys):
    """A second evaluation with the same settings gets a new name (said on stdout), chosen before any rollout;
    a missing or unwritable folder is refused up front."""
    assert rllib_policy.evaluation_stem(tmp_path, "final", 20, 5) == tmp_path / "eval_final_20x_seed5"
    (tmp_path / "eval_final_20x_seed5.md").write_text("kept")
    stem = rllib_policy.evaluation_stem(tmp_path, "final", 20, 5)
    assert stem == tmp_path / "eval_final_20x_seed5_2" and "eval_final_20x_seed5_2.md" in capsys.readouterr().out
    (tmp_path / "eval_final_20x_seed5_2.json").write_text("kept")
    assert rllib_policy.evaluation_stem(tmp_path, "final", 20, 5).name == "eval_final_20x_seed5_3"
    assert (tmp_path / "eval_final_20x_seed5.md").read_text() == "kept"
    with pytest.raises(FileNotFoundError, match="does not exist"):
        rllib_policy.evaluation_stem(tmp_path / "nope", "final", 20, 5)


# ----------------------------------------------------------------------------------------------
# the vector sampler: one batched simulator per env runner, copies x agents single-agent slots


def test_slot_vector_env_follows_the_simulator():
    """Slot k = copy * N + agent: the simulator's per-agent observation with the frame difference, the agent's
    reward, truncation of all N slots at the horizon, then (NEXT_STEP) a reset step with reward 0; one
    synchronisation record per finished copy episode."""
    from train.slot_vector_env import QuatSyncSlotVectorEnv

    config = make_config("default", ["max_steps=4", "n_agents=3", "graph=path"])
    env = QuatSyncSlotVectorEnv(config, 2)
    sim = Simulator(config, 2)
    assert env.num_envs == 6 and env.single_action_space.shape == (3,)
    obs, _ = env.reset(seed=7)
    o_sim = sim.reset(seed=7).astype(np.float32)
    d = sim.obs_dim
    np.testing.assert_array_equal(obs[:, :d], o_sim.reshape(6, d))
    np.testing.assert_array_equal(obs[:, d:], 0.0)
    assert env.observation_space.contains(obs)
    act = np.linspace(-1, 1, 18).reshape(6, 3).astype(np.float32)
    for k in range(4):
        obs, rew, term, trunc, info = env.step(act)
        o_new, r_sim, t_sim, _ = sim.step(act.reshape(2, 3, 3).astype(np.float64))
        o_new = o_new.astype(np.float32)
        np.testing.assert_allclose(obs[:, d:], ((o_new - o_sim) / np.float32(config.dt)).reshape(6, d), rtol=1e-5)
        o_sim = o_new
        np.testing.assert_allclose(rew, r_sim.reshape(6))
        assert list(trunc) == [k == 3] * 6 and not term.any() and info == {}
    episodes = env.pop_finished_episodes()
    assert len(episodes) == 2 and set(episodes[0]) >= {"final_max_edge_deg", "success_1deg", "saturation"}
    assert env.pop_finished_episodes() == []
    obs, rew, term, trunc, _ = env.step(act)  # the reset step
    assert not rew.any() and not trunc.any() and np.all(obs[:, d:] == 0.0)
    with pytest.raises(ValueError, match="actions"):
        env.step(act.T)


def test_env_runners_get_distinct_copies():
    """RLlib resets runner k's env with seed + k: runner 1's copies and runner 2's must not share a seed."""
    config = make_config("default", ["max_steps=4", "n_agents=3", "graph=path"])
    envs = [rllib.make_slot_env({"sync_config": config.to_dict(), "num_envs": 3 * 4}) for _ in range(2)]
    # runners 1 and 2 of a run with --seed 1
    first = [env.reset(seed=2 + k)[0].reshape(4, 3, -1)[:, 0] for k, env in enumerate(envs)]
    starts = np.concatenate(first)
    assert len({row.tobytes() for row in starts}) == 8
    expected = Simulator(config, 1).reset(seed=2 * 4 + 1)[0, 0].astype(np.float32)  # runner 1, copy 1
    np.testing.assert_array_equal(first[0][1, : expected.size], expected)


def test_vector_sampler_logs_learns_the_wiring_and_compare_takes_the_run(tmp_path):
    """A tiny run on the vector sampler: every iteration ends episodes, so progress.csv has returns, PPO losses
    and the synchronisation metrics, and TensorBoard gets them; the numpy policy acts as RLlib's own module;
    ``train.compare --models RUN`` in a process without Ray ranks it."""
    import csv
    import os
    import subprocess
    from pathlib import Path

    run = rllib.main([*TINY, "--total-timesteps", "600", "--num-env-runners", "0", "--runs-root", str(tmp_path)])
    rows = list(csv.DictReader(open(run / "progress.csv")))
    assert len(rows) == 2 and tuple(rows[0]) == rllib.PROGRESS_COLUMNS
    for r in rows:
        for col in ("episode_return_mean", "policy_loss", "vf_loss", "entropy", "sync_final_max_edge_deg"):
            assert np.isfinite(float(r[col])), (col, r[col])
        assert float(r["sync_episodes"]) >= 1 and 0.0 <= float(r["sync_success_1deg"]) <= 1.0
    assert list((run / "tb").glob("events.out.tfevents.*"))
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    tags = EventAccumulator(str(run / "tb")).Reload().Tags()["scalars"]
    assert {"train/policy_loss", "rollout/episode_return_mean", "sync_train/final_max_edge_deg"} <= set(tags)

    # the numpy actor equals RLlib's RLModule.forward_inference (its Gaussian mean)
    import torch
    from ray.rllib.core.columns import Columns
    from ray.rllib.core.rl_module.rl_module import RLModule

    pol = rllib_policy.RLlibPolicy(run, n_envs=4)
    assert pol.state_file.parent.name == rllib.VECTOR_POLICY_ID
    module = RLModule.from_checkpoint(str(pol.state_file.parent))
    x = np.random.default_rng(0).normal(size=(12, 2 * pol.obs_dim)).astype(np.float32)
    with torch.no_grad():
        ref = module.forward_inference({Columns.OBS: torch.from_numpy(x)})[Columns.ACTION_DIST_INPUTS][:, :3].numpy()
    np.testing.assert_allclose(pol.actor(x), ref, rtol=1e-5, atol=1e-6)

    main_python = Path(os.environ.get("QUATSYNC_MAIN_PYTHON", Path(__file__).parents[1] / ".venv/bin/python"))
    if not main_python.is_file():
        pytest.skip(f"no main environment at {main_python} (set QUATSYNC_MAIN_PYTHON) for the compare half")
    no_ray = subprocess.run([str(main_python), "-c", "import importlib.util as u; print(u.find_spec('ray'))"],
                            capture_output=True, text=True, timeout=120)  # fmt: skip
    assert no_ray.stdout.strip() == "None", f"{main_python} has Ray: the check would prove nothing"
    out = subprocess.run(
        [str(main_python), "-m", "train.compare", "--models", str(run), "--episodes", "2",
         "--out-root", str(tmp_path / "results")],
        capture_output=True, text=True, timeout=600, cwd=Path(__file__).parents[1],
    )  # fmt: skip
    assert out.returncode == 0, out.stderr[-3000:]
    assert "rllib_ppo" in out.stdout
    tables = list((tmp_path / "results").rglob("*.md"))
    assert tables and any("rllib_ppo" in t.read_text() for t in tables)


def test_compare_refuses_a_missing_rllib_model(tmp_path):
    """RUN::best names no RLlib model, and a run without final/ says what it has instead."""
    from train import common

    (tmp_path / "config.json").write_text(json.dumps({"algo": rllib.ALGO, "args": {}, "sync_config": {}}))
    with pytest.raises(ValueError, match="no periodic evaluation"):
        common.model_files(tmp_path, "best")
    with pytest.raises(ValueError, match="final.*missing.*no checkpoint"):
        common.model_files(tmp_path, None)

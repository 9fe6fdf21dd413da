"""The BenchMARL task (the ``benchmarl`` extra; skipped only when it is not installed)."""

from __future__ import annotations

import pytest

pytest.importorskip("benchmarl")
import torch  # noqa: E402
from benchmarl.algorithms import MappoConfig  # noqa: E402
from benchmarl.experiment import Experiment, ExperimentConfig  # noqa: E402
from benchmarl.models.mlp import MlpConfig  # noqa: E402
from torchrl.envs import SerialEnv  # noqa: E402

from train.benchmarl_task import QuatSyncClass, QuatSyncTask, SyncEvalMetrics  # noqa: E402

pytestmark = pytest.mark.filterwarnings("ignore::UserWarning", "ignore::DeprecationWarning")


def test_task_specs_and_overrides():
    task = QuatSyncTask.PAPER_LEADER_FOLLOWER.get_task({"max_steps": 30, "n_agents": 4, "graph": "path"})
    assert isinstance(task, QuatSyncClass)
    assert task.sync_config().mode == "leader_follower"
    env = task.get_env_fun(num_envs=3, continuous_actions=True, seed=0, device="cpu")()
    assert env.batch_size == (3,)  # one batched env: BenchMARL then uses no SerialEnv
    assert task.max_steps(env) == 30
    assert task.group_map(env) == {"agents": [f"agent_{i}" for i in range(4)]}
    assert task.state_spec(env)["state"].dtype == torch.float32
    assert list(task.observation_spec(env)["agents"].keys()) == ["observation"]
    assert list(task.observation_spec(env).keys()) == ["agents"]  # no state, no sync metrics
    assert QuatSyncTask.DEFAULT.get_task().sync_config().horizon == 4000  # 40 s at dt = 0.01
    with pytest.raises(ValueError, match="continuous actions only"):
        task.get_env_fun(num_envs=1, continuous_actions=False, seed=0, device="cpu")


def test_mappo_experiment_runs(tmp_path):
    """Two iterations of BenchMARL MAPPO (its critic reads the global state) with an evaluation, on the
    batched env; the synchronisation metrics are in the collection and evaluation logs."""
    cfg = ExperimentConfig.get_from_yaml()
    cfg.max_n_frames = 200
    cfg.on_policy_collected_frames_per_batch = 100
    cfg.on_policy_n_envs_per_worker = 2
    cfg.on_policy_n_minibatch_iters = 2
    cfg.on_policy_minibatch_size = 50
    cfg.evaluation = True
    cfg.evaluation_interval = 100
    cfg.evaluation_episodes = 1
    cfg.loggers = ["csv"]
    cfg.checkpoint_interval = 0
    cfg.checkpoint_at_end = False
    cfg.render = False
    cfg.save_folder = str(tmp_path)
    algo = MappoConfig.get_from_yaml()
    assert algo.share_param_critic
    exp = Experiment(
        task=QuatSyncTask.DEFAULT.get_task({"max_steps": 20}),
        algorithm_config=algo,
        model_config=MlpConfig.get_from_yaml(),
        critic_model_config=MlpConfig.get_from_yaml(),
        seed=0,
        config=cfg,
        callbacks=[SyncEvalMetrics()],
    )
    env = exp.env_func()
    assert not isinstance(env.base_env, SerialEnv) and env.batch_size == (2,)
    exp.run()
    assert exp.total_frames == 200 and exp.n_iters_performed == 2
    logged = {p.stem: p for p in tmp_path.rglob("*.csv")}
    for key in ("collection_sync_max_edge_angle_deg", "collection_sync_final_error_deg", "eval_sync_success_1deg"):
        assert key in logged, sorted(logged)
    rows = [line.split(",") for line in logged["collection_sync_final_error_deg"].read_text().split()]
    assert rows and all(float(r[-1]) > 1.0 for r in rows)  # 20 steps from random attitudes: not synchronised

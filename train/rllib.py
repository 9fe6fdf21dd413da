"""Ray RLlib PPO (new API stack) with one shared policy over every agent, on any scenario.

``python -m train.rllib --help``. Needs the ``rllib`` extra, which pins gymnasium 1.2.x, so it lives in its
own virtual environment (``scripts/setup.sh`` makes ``.venv-rllib``); see docs/libraries.md.

- ``--num-env-runners K`` samples with K Ray actors (0 = sample in the driver process); each runner steps
  ``--num-envs-per-env-runner`` copies of the environment. ``--address`` joins an existing Ray cluster
  (``ray start --head`` on one machine, ``ray start --address=HEAD:6379`` on the others); without it
  Ray starts locally.
- ``--sampler vector`` (the default): each runner steps its copies with one batched simulator, presented
  to RLlib's ``SingleAgentEnvRunner`` as one Gymnasium vector env of copies x agents single-agent slots
  (:class:`train.slot_vector_env.QuatSyncSlotVectorEnv`) and one shared RLModule (``default_policy``).
  ``--sampler multi_agent``: RLlib's ``MultiAgentEnvRunner`` over :class:`QuatSyncMultiAgentEnv`, one
  simulator per copy, stepped one after the other, and the RLModule ``shared`` that every agent maps to
  (slower: per-agent episode bookkeeping in Python).
- Logs: ``progress.csv`` (one line per iteration: returns, PPO losses, synchronisation metrics of the
  training episodes) and the same values as TensorBoard scalars in ``tb/``.
- The run folder is the one of :mod:`train.common` (never overwritten): ``config.json``,
  ``checkpoints/ckpt_<n>_steps/`` (RLlib algorithm checkpoints, n = agent-steps), ``final/`` and
  ``timing.txt``. ``--resume RUN`` continues from RUN's latest checkpoint in a new folder, with RUN's
  settings (only the budget, runner count and address may change).
- Timesteps count agent-steps, as in :mod:`train.ppo`. Observations get the frame difference
  ``(o_t - o_{t-1}) / dt`` like ``train.ppo --frame-diff`` (the default).

:class:`train.rllib_policy.RLlibPolicy` loads a run's policy without Ray (numpy only) with ``reset()`` /
``act_batch(obs (B, N, obs_dim)) -> (B, N, 3)``, the interface of :func:`train.evaluate.rollout`, so
``train.compare --models RUN`` takes an RLlib run folder in the main environment.
"""

from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import gymnasium
import numpy as np
from numpy.typing import NDArray

try:
    from ray.rllib.algorithms.ppo.torch.default_ppo_torch_rl_module import DefaultPPOTorchRLModule
    from ray.rllib.env.multi_agent_env import MultiAgentEnv
except ImportError as e:  # pragma: no cover - depends on the venv
    raise ImportError(
        "train.rllib needs Ray RLlib, which pins gymnasium 1.2.x: use the .venv-rllib that scripts/setup.sh "
        "creates, or `pip install -c constraints.txt -e '.[rllib]'` in a venv of its own"
    ) from e

from quatsync_env.config import SyncConfig
from quatsync_env.core import Simulator, agent_name
from quatsync_env.parallel_env import observation_space_for

from . import cli, common, features
from .evaluate import EVAL_SEED
from .rllib_policy import ALGO, POLICY_ID, VECTOR_POLICY_ID, latest_rllib_checkpoint
from .slot_vector_env import QuatSyncSlotVectorEnv

SAMPLERS = ("vector", "multi_agent")
SLOT_ENV_ID = "quatsync-slots"  # the Ray registry name of make_slot_env


@dataclass
class Args:
    scenario: str = field(default="default", metadata={"help": "scenario name (quatsync_env.scenarios)"})
    override: list[str] = field(
        default_factory=list, metadata={"help": "SyncConfig overrides key=value (JSON values), e.g. max_steps=1000"}
    )
    total_timesteps: int = field(default=2_000_000, metadata={"help": "agent-steps (agents x control periods)"})
    num_env_runners: int = field(default=2, metadata={"help": "Ray env-runner actors (0 = sample in the driver)"})
    num_envs_per_env_runner: int = field(default=16, metadata={"help": "environment copies per env runner"})
    sampler: str = field(
        default="vector",
        metadata={
            "help": "vector: each runner's copies in one batched simulator, as copies x agents single-agent "
            "slots; multi_agent: RLlib's MultiAgentEnv, one simulator per copy (slower)"
        },
    )
    address: str | None = field(
        default=None, metadata={"help": "Ray cluster address (e.g. 'auto' or HEAD:6379); default: start Ray locally"}
    )
    seed: int = field(default=1, metadata={"help": "seed of RLlib, torch and the environments"})
    frame_diff: bool = field(default=True, metadata={"help": "append (o_t - o_{t-1}) / dt to each observation"})
    train_batch_size: int = field(
        default=10_240, metadata={"help": "agent-steps per PPO iteration (train.ppo: n_steps x slots = 10,240)"}
    )
    minibatch_size: int = field(default=1024, metadata={"help": "minibatch size [agent-steps]"})
    num_epochs: int = field(default=5, metadata={"help": "PPO epochs per iteration"})
    learning_rate: float = field(default=1e-4, metadata={"help": "Adam learning rate"})
    gamma: float = field(default=0.99, metadata={"help": "discount per control period"})
    gae_lambda: float = field(default=0.95, metadata={"help": "GAE lambda"})
    clip_range: float = field(default=0.2, metadata={"help": "PPO clip range"})
    ent_coef: float = field(default=0.0, metadata={"help": "entropy bonus"})
    log_std_init: float = field(
        default=-1.5, metadata={"help": "initial log std of the state-independent Gaussian std (as train.ppo)"}
    )
    net_arch: list[str] = field(default_factory=lambda: ["128", "128"], metadata={"help": "hidden layer sizes"})
    checkpoint_freq: int = field(default=500_000, metadata={"help": "checkpoint every this many agent-steps"})
    run_dir: str | None = field(default=None, metadata={"help": "explicit run folder (must not exist)"})
    runs_root: str = field(default="runs", metadata={"help": "parent of auto-named run folders"})
    resume: str | None = field(default=None, metadata={"help": "run folder to continue from its latest checkpoint"})
    max_minutes: float = field(default=0.0, metadata={"help": "stop training after this wall time (0 = no limit)"})
    eval_episodes: int = field(
        default=0, metadata={"help": "at the end, evaluate the final policy on this many full-length episodes"}
    )
    eval_seed: int = field(
        default=EVAL_SEED,
        metadata={"help": "seed of the evaluation's initial conditions (train.compare's held-out stream)"},
    )
    evaluate: str | None = field(
        default=None, metadata={"help": "only evaluate this run folder (--eval-episodes, default 20), no training"}
    )
    torch_threads: int = field(default=1, metadata={"help": "torch.set_num_threads in the driver (learner)"})
    verbose: int = field(default=1, metadata={"help": "0: quiet, 1: one line per iteration"})


# ----------------------------------------------------------------------------------------------
# the environment as an RLlib MultiAgentEnv


class QuatSyncMultiAgentEnv(MultiAgentEnv):
    """The RLlib ``MultiAgentEnv`` over one :class:`Simulator` copy (``env_config``: ``sync_config``, a
    ``SyncConfig.to_dict()``, and ``frame_diff``).

    Agents ``agent_0 ... agent_{N-1}``; observations float32 (with the frame difference when
    ``frame_diff``), actions ``Box(-1, 1, (3,))``; truncation after ``config.horizon`` control periods,
    never termination (as the PettingZoo env).
    """

    def __init__(self, env_config: dict[str, Any] | None = None):
        super().__init__()
        env_config = dict(env_config or {})
        cfg = env_config.get("sync_config")
        self.config = SyncConfig.from_dict(cfg) if isinstance(cfg, dict) else (cfg or SyncConfig())
        self.frame_diff = bool(env_config.get("frame_diff", True))
        self.sim = Simulator(self.config, n_envs=1)
        base = observation_space_for(self.sim)
        space = features.frame_delta_space(base, self.config.dt) if self.frame_diff else base
        self.possible_agents = [agent_name(i) for i in range(self.config.n_agents)]
        self.agents = list(self.possible_agents)
        self.observation_spaces = dict.fromkeys(self.possible_agents, space)
        self.action_spaces = dict.fromkeys(
            self.possible_agents, gymnasium.spaces.Box(-1.0, 1.0, (3,), dtype=np.float32)
        )
        self._prev: NDArray | None = None

    def _obs(self, obs: NDArray) -> dict[str, NDArray]:
        o = obs[0].astype(np.float32)
        if self.frame_diff:
            prev = o if self._prev is None else self._prev
            self._prev = o
            o = features.with_frame_delta(o, prev, self.config.dt)
        return dict(zip(self.possible_agents, o, strict=True))

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        obs = self.sim.reset(seed=seed, options=options)
        self._prev = None
        self.agents = list(self.possible_agents)
        return self._obs(obs), {}

    def step(self, action_dict: dict[str, Any]):
        missing = [a for a in self.possible_agents if a not in action_dict]
        if missing:
            raise ValueError(f"actions missing for agent(s) {missing}")
        act = np.stack([np.asarray(action_dict[a], dtype=np.float64) for a in self.possible_agents])[None]
        obs, reward, truncated, _info = self.sim.step(act)
        trunc = bool(truncated[0])
        observations = self._obs(obs)
        rewards = dict(zip(self.possible_agents, reward[0].tolist(), strict=True))
        terminateds = {"__all__": False}
        truncateds = {"__all__": trunc}
        return observations, rewards, terminateds, truncateds, {}


class SharedPPOModule(DefaultPPOTorchRLModule):
    """RLlib's default PPO module with a state-independent log std (``free_log_std``) starting at
    ``model_config["log_std_init"]``, like SB3's ``MlpPolicy`` (RLlib's default starts at std 1, which
    saturates the [-1, 1] torques most of the time)."""

    def setup(self):
        super().setup()
        init = self.model_config.get("log_std_init") if isinstance(self.model_config, dict) else None
        if init is not None:
            import torch

            with torch.no_grad():
                self.pi.log_std.fill_(float(init))


# ----------------------------------------------------------------------------------------------
# algorithm


def build_algo_config(args: Args, config: SyncConfig):
    """The ``PPOConfig``: one RLModule that every agent of every copy uses (parameter sharing), ``default_policy``
    on the vector sampler, ``shared`` on the multi-agent one."""
    from ray.rllib.algorithms.ppo import PPOConfig
    from ray.rllib.core.rl_module.multi_rl_module import MultiRLModuleSpec
    from ray.rllib.core.rl_module.rl_module import RLModuleSpec

    if args.num_env_runners < 0 or args.num_envs_per_env_runner < 1:
        raise ValueError(
            f"need num_env_runners >= 0 and num_envs_per_env_runner >= 1, got {args.num_env_runners} and "
            f"{args.num_envs_per_env_runner}"
        )
    if args.sampler not in SAMPLERS:
        raise ValueError(f"--sampler must be one of {SAMPLERS}, got {args.sampler!r}")
    hidden = [int(x) for x in args.net_arch]
    module = RLModuleSpec(
        module_class=SharedPPOModule,
        model_config={
            "fcnet_hiddens": hidden,
            "fcnet_activation": "tanh",
            "free_log_std": True,
            "log_std_init": args.log_std_init,
        },
    )
    env_config = {"sync_config": config.to_dict(), "frame_diff": args.frame_diff}
    algo = PPOConfig()
    if args.sampler == "vector":
        from ray.tune.registry import register_env

        # RLlib builds the runner's env with gymnasium.make_vec(num_envs=slots) through the vector entry
        # point, which calls the registered creator make_slot_env(env_config | {"num_envs": slots})
        register_env(SLOT_ENV_ID, make_slot_env)
        algo = (
            # the actions go to the env as sampled: the simulator clips them to [-1, 1] itself, and RLlib's
            # per-slot unsquash and clip (a Python call per agent and step) halved the sampling rate
            algo.environment(SLOT_ENV_ID, env_config=env_config, normalize_actions=False, clip_actions=False)
            .env_runners(
                num_env_runners=args.num_env_runners,
                num_envs_per_env_runner=args.num_envs_per_env_runner * config.n_agents,
                num_cpus_per_env_runner=1,
                gym_env_vectorize_mode="vector_entry_point",
            )
            .rl_module(rl_module_spec=module)
            .callbacks(on_sample_end=log_sync_metrics)
        )
    else:
        algo = (
            algo.environment(QuatSyncMultiAgentEnv, env_config=env_config)
            .env_runners(
                num_env_runners=args.num_env_runners,
                num_envs_per_env_runner=args.num_envs_per_env_runner,
                num_cpus_per_env_runner=1,
            )
            .multi_agent(policies={POLICY_ID}, policy_mapping_fn=_map_to_shared, count_steps_by="agent_steps")
            .rl_module(rl_module_spec=MultiRLModuleSpec(rl_module_specs={POLICY_ID: module}))
        )
    return algo.training(
        train_batch_size_per_learner=args.train_batch_size,
        minibatch_size=args.minibatch_size,
        num_epochs=args.num_epochs,
        lr=args.learning_rate,
        gamma=args.gamma,
        lambda_=args.gae_lambda,
        clip_param=args.clip_range,
        entropy_coeff=args.ent_coef,
        # as SB3's PPO (train.ppo): no KL penalty beside the clipped objective, value loss weight 0.5,
        # gradient norm clipped at 0.5
        use_kl_loss=False,
        vf_loss_coeff=0.5,
        grad_clip=0.5,
        grad_clip_by="global_norm",
    ).debugging(seed=args.seed)


def make_slot_env(env_config: dict[str, Any]) -> QuatSyncSlotVectorEnv:
    """The vector sampler's env (RLlib's env creator): ``env_config["num_envs"]`` slots, i.e. that many over N
    copies of ``env_config["sync_config"]`` in one :class:`QuatSyncSlotVectorEnv`."""
    config = SyncConfig.from_dict(env_config["sync_config"])
    slots = int(env_config.get("num_envs", config.n_agents))
    if slots < 1 or slots % config.n_agents:
        raise ValueError(f"the vector sampler needs a multiple of n_agents={config.n_agents} slots, got {slots}")
    frame_diff = bool(env_config.get("frame_diff", True))
    # RLlib resets runner k's env with seed + k: seed blocks keep the runners' copies on distinct seeds
    return QuatSyncSlotVectorEnv(config, slots // config.n_agents, frame_diff=frame_diff, seed_blocks=True)


SYNC_KEYS = ("final_error_deg", "final_max_edge_deg", "success_1deg", "time_to_1deg_s", "saturation")


def log_sync_metrics(*, env_runner: Any, metrics_logger: Any = None, **kwargs: Any) -> None:
    """``on_sample_end`` callback: log the synchronisation metrics of the copy episodes that finished in this
    sample under ``env_runners/sync/<key>``, means over the last ``metrics_num_episodes_for_smoothing``
    episodes, as RLlib's own episode metrics (``time_to_1deg_s`` over the successful ones)."""
    env = getattr(env_runner.env, "unwrapped", None)
    if metrics_logger is None or not isinstance(env, QuatSyncSlotVectorEnv):
        return
    window = env_runner.config.metrics_num_episodes_for_smoothing
    for ep in env.pop_finished_episodes():
        for key, value in ep.items():
            if np.isfinite(value):
                metrics_logger.log_value(("sync", key), float(value), window=window)
        metrics_logger.log_value(("sync", "episodes"), 1, reduce="sum")


def _map_to_shared(agent_id: Any, episode: Any = None, **kwargs: Any) -> str:
    return POLICY_ID


def _ray_init(address: str | None) -> None:
    import ray

    if ray.is_initialized():
        return
    if address:
        ray.init(address=address)
    else:
        # "local": always a new local instance (never a cluster that a stale address file points to)
        ray.init(address="local", include_dashboard=False, log_to_driver=False)


def _agent_steps(result: dict[str, Any]) -> int:
    """Agent-steps sampled so far, from an ``Algorithm.train()`` result."""
    from ray.rllib.utils.metrics import ENV_RUNNER_RESULTS, NUM_AGENT_STEPS_SAMPLED_LIFETIME

    v = result[ENV_RUNNER_RESULTS][NUM_AGENT_STEPS_SAMPLED_LIFETIME]
    return int(sum(v.values()) if isinstance(v, dict) else v)


def _versions() -> dict[str, str]:
    import ray
    import torch

    return {"ray": ray.__version__, "torch": torch.__version__}


def _prepare(args: Args) -> tuple[Args, SyncConfig, Path, Path | None, int]:
    ckpt, n_done = None, 0
    resumed_from = None
    if args.resume is not None:
        keep = {
            "total_timesteps",
            "num_env_runners",
            "address",
            "run_dir",
            "runs_root",
            "resume",
            "max_minutes",
            "eval_episodes",
            "eval_seed",
            "evaluate",
            "torch_threads",
            "verbose",
        }
        args, config = common.resumed_args(args, ALGO, keep)
        if "sampler" not in common.read_config_json(args.resume)["args"]:  # saved before --sampler existed
            args = dataclasses.replace(args, sampler="multi_agent")
        ckpt, n_done = latest_rllib_checkpoint(args.resume)
        resumed_from = {"run_dir": str(args.resume), "checkpoint": str(ckpt), "timesteps": n_done}
    else:
        config = common.make_config(args.scenario, args.override)
    run_dir = common.new_run_dir(args.runs_root, ALGO, args.scenario, args.seed, args.run_dir)
    payload = {
        "algo": ALGO,
        "args": dataclasses.asdict(args),
        "sync_config": config.to_dict(),
        "versions": _versions(),
        "resumed_from": resumed_from,
    }
    with open(run_dir / "config.json", "x") as fh:  # "x": never overwrite
        json.dump(payload, fh, indent=2)
    return args, config, run_dir, ckpt, n_done


def train(args: Args) -> Path:
    """Train; returns the run folder."""
    t0 = time.time()
    args, config, run_dir, ckpt, steps_before = _prepare(args)
    common.set_torch_threads(args.torch_threads)
    _ray_init(args.address)
    algo = build_algo_config(args, config).build_algo()
    if ckpt is not None:
        algo.restore_from_path(str(ckpt))
    deadline = t0 + 60.0 * args.max_minutes if args.max_minutes > 0 else float("inf")
    # lifetime counters restart in a new process; count this run's steps ourselves
    done = steps_before
    base = None
    next_ckpt = (steps_before // args.checkpoint_freq + 1) * args.checkpoint_freq if args.checkpoint_freq > 0 else None
    it = 0
    from torch.utils.tensorboard import SummaryWriter

    module_id = module_id_of(args.sampler)
    tb = SummaryWriter(str(run_dir / "tb"))
    with open(run_dir / "progress.csv", "x") as log:
        log.write(",".join(PROGRESS_COLUMNS) + "\n")
        while done < args.total_timesteps and time.time() < deadline:
            t_it = time.time()
            result = algo.train()
            it += 1
            life = _agent_steps(result)
            if base is None:
                # restore_from_path may bring the old run's lifetime counters back: use the first delta
                base = life - _iteration_agent_steps(result)
            done = steps_before + life - base
            rate = _iteration_agent_steps(result) / max(time.time() - t_it, 1e-9)
            row = progress_row(result, module_id)
            row.update(iteration=it, agent_steps=done, wall_s=round(time.time() - t0, 1), agent_steps_per_s=round(rate))
            log.write(",".join(str(row[c]) for c in PROGRESS_COLUMNS) + "\n")
            log.flush()
            for col, tag in TB_TAGS.items():
                if np.isfinite(row[col]):
                    tb.add_scalar(tag, row[col], done)
            tb.flush()
            if args.verbose:
                print(
                    f"[rllib] it {it}: {done} agent-steps, return {row['episode_return_mean']:.3f}, final max edge "
                    f"{row['sync_final_max_edge_deg']:.3g} deg, {rate:.0f} agent-steps/s",
                    flush=True,
                )
            if next_ckpt is not None and done >= next_ckpt:
                algo.save_to_path(str(run_dir / "checkpoints" / f"ckpt_{done}_steps"))
                next_ckpt = (done // args.checkpoint_freq + 1) * args.checkpoint_freq
    tb.close()
    last = run_dir / "checkpoints" / f"ckpt_{done}_steps"
    if not last.exists():  # not saved by the periodic checkpoint of the last iteration
        algo.save_to_path(str(last))
    algo.save_to_path(str(run_dir / "final"))
    wall = time.time() - t0
    n = done - steps_before
    with open(run_dir / "timing.txt", "x") as fh:
        fh.write(f"wall_s {wall:.1f}\nagent_steps {n}\nagent_steps_per_s {n / max(wall, 1e-9):.0f}\n")
    algo.stop()
    print(f"[rllib] run folder: {run_dir} ({n} agent-steps in {wall:.0f} s)")
    if args.eval_episodes > 0:
        from .rllib_policy import evaluate

        evaluate(run_dir, args.eval_episodes, seed=args.eval_seed)
    return run_dir


PROGRESS_COLUMNS = (
    "iteration",
    "agent_steps",
    "wall_s",
    "episode_return_mean",
    "episode_len_mean",
    "episodes",
    "policy_loss",
    "vf_loss",
    "entropy",
    "vf_explained_var",
    "total_loss",
    *(f"sync_{k}" for k in SYNC_KEYS),
    "sync_episodes",
    "agent_steps_per_s",
)
"""The columns of a run's ``progress.csv`` (NaN where an iteration has no value: no episode ended yet)."""

TB_TAGS = {
    "episode_return_mean": "rollout/episode_return_mean",
    "episode_len_mean": "rollout/episode_len_mean",
    "policy_loss": "train/policy_loss",
    "vf_loss": "train/vf_loss",
    "entropy": "train/entropy",
    "vf_explained_var": "train/vf_explained_var",
    "total_loss": "train/total_loss",
    **{f"sync_{k}": f"sync_train/{k}" for k in SYNC_KEYS},
    "agent_steps_per_s": "time/agent_steps_per_s",
}
"""``progress.csv`` column -> TensorBoard tag (``tb/`` in the run folder; the step is the agent-step count)."""


def module_id_of(sampler: str) -> str:
    """The RLModule id a run of ``--sampler sampler`` trains (and its checkpoints hold)."""
    return VECTOR_POLICY_ID if sampler == "vector" else POLICY_ID


def progress_row(result: dict[str, Any], module_id: str) -> dict[str, float]:
    """Returns, PPO losses and synchronisation metrics of one ``Algorithm.train()`` result (NaN where absent)."""
    from ray.rllib.utils.metrics import ENV_RUNNER_RESULTS, LEARNER_RESULTS

    runners = result.get(ENV_RUNNER_RESULTS, {})
    learner = result.get(LEARNER_RESULTS, {}).get(module_id, {})
    sync = runners.get("sync", {})
    nan = float("nan")
    row = {
        "episode_return_mean": runners.get("episode_return_mean", nan),
        "episode_len_mean": runners.get("episode_len_mean", nan),
        "episodes": runners.get("num_episodes", 0),
        **{k: learner.get(k, nan) for k in ("policy_loss", "vf_loss", "entropy", "vf_explained_var", "total_loss")},
        **{f"sync_{k}": sync.get(k, nan) for k in SYNC_KEYS},
        "sync_episodes": sync.get("episodes", 0),
    }
    return {k: float(v) for k, v in row.items()}


def _iteration_agent_steps(result: dict[str, Any]) -> int:
    from ray.rllib.utils.metrics import ENV_RUNNER_RESULTS, NUM_AGENT_STEPS_SAMPLED

    v = result[ENV_RUNNER_RESULTS][NUM_AGENT_STEPS_SAMPLED]
    return int(sum(v.values()) if isinstance(v, dict) else v)


def main(argv: list[str] | None = None) -> Path:
    args = cli.parse_args(Args, argv, __doc__.splitlines()[0])
    if args.evaluate is not None:
        from .rllib_policy import evaluate

        evaluate(args.evaluate, args.eval_episodes or 20, seed=args.eval_seed)
        return Path(args.evaluate)
    return train(args)


if __name__ == "__main__":
    cli.run(main)

"""PPO (or RecurrentPPO with ``--recurrent``) with one shared policy over every agent of every copy.

``python -m train.ppo --help``. Writes a run folder (see :mod:`train.common`). Timesteps count
agent-steps (one per slot per control period), as SB3 counts them over the ``n_copies * N`` slots.

TensorBoard (``tensorboard --logdir RUN/tb``): SB3's scalars plus the synchronisation metrics of
:mod:`train.tb_metrics`: ``sync_train/`` (training episodes) and ``sync_eval/`` (periodic evaluations)
``final_error_deg``, ``final_max_edge_deg``, ``success_1deg``, ``time_to_1deg_s``, ``saturation``.

The synchronising recipe (docs/training.md): ``--error-scaling --log-std-init -2 --override
w_precision=1 max_steps=1000``.

Memory: the observation is velocity-free (measurements only), so a memoryless policy cannot
see the body rate. ``--frame-diff`` (the default) appends ``(o_t - o_{t-1}) / dt``, a linear map of
a 2-frame stack; ``--frame-stack k`` stacks the last k (augmented) observations; ``--recurrent``
uses an LSTM policy (sb3-contrib RecurrentPPO, about 15x slower per agent-step here). The README
gives the measurements behind the defaults.
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import checks, common
from .atomic import save_atomic, write_atomic

ALGO = "ppo"


@dataclass
class Args:
    scenario: str = field(default="default", metadata={"help": "scenario name (quatsync_env.scenarios)"})
    override: list[str] = field(
        default_factory=list, metadata={"help": "SyncConfig overrides key=value (JSON values), e.g. max_steps=1000"}
    )
    eval_override: list[str] = field(
        default_factory=list, metadata={"help": "extra overrides for the evaluation env only"}
    )
    total_timesteps: int = field(default=2_000_000, metadata={"help": "agent-steps (slots x control periods)"})
    n_copies: int = field(default=16, metadata={"help": "environment copies; slots = n_copies x N agents"})
    seed: int = field(default=1, metadata={"help": "seed of SB3, torch and the environments"})
    frame_stack: int = field(default=1, metadata={"help": "observations stacked (1 = no stack)"})
    frame_diff: bool = field(
        default=True, metadata={"help": "append (o_t - o_{t-1}) / dt to each frame (a linear map of a 2-stack)"}
    )
    recurrent: bool = field(default=False, metadata={"help": "RecurrentPPO with an LSTM policy (sb3-contrib)"})
    action_scale: float = field(
        default=1.0, metadata={"help": "torque authority: torque = max_torque * action_scale * action"}
    )
    error_scaling: bool = field(
        default=False,
        metadata={"help": "error-scaled features and actions (train/features.py; needs --frame-diff)"},
    )
    error_gain: float = field(default=0.2, metadata={"help": "error scaling: applied action = gain * scale * a"})
    error_rate_time: float = field(default=1.0, metadata={"help": "error scaling: weight T [s] of the rates"})
    residual: str | None = field(
        default=None, metadata={"help": "residual policy over an analytic law: 'paper' (applied = law + a)"}
    )
    error_scale_cap: float = field(
        default=float("inf"), metadata={"help": "error scaling: the action uses min(scale, this) (inf: no cap)"}
    )
    pretrain: str | None = field(
        default=None,
        metadata={"help": "warm start by behaviour cloning + DAgger from an expert: 'diff' (needs --error-scaling)"},
    )
    pretrain_rounds: int = field(default=3, metadata={"help": "pretraining: 1 expert-driven + (n - 1) DAgger rounds"})
    pretrain_steps: int = field(default=4000, metadata={"help": "pretraining: control periods per round (40 s)"})
    pretrain_epochs: int = field(default=3, metadata={"help": "pretraining: epochs over the data after each round"})
    error_level_low: float = field(
        default=-2.0, metadata={"help": "error scaling: the features are scale-free below scale 10**this"}
    )
    normalize_reward: bool = field(
        default=False, metadata={"help": "VecNormalize the rewards (not decisive in our ablation: see README)"}
    )
    normalize_obs: bool = field(default=False, metadata={"help": "VecNormalize the observations"})
    n_steps: int = field(default=64, metadata={"help": "rollout length per slot"})
    batch_size: int = field(default=1024, metadata={"help": "minibatch size"})
    n_epochs: int = field(default=5, metadata={"help": "PPO epochs per rollout"})
    learning_rate: float = field(default=1e-4, metadata={"help": "Adam learning rate (3e-4 degraded after 3 M steps)"})
    gamma: float = field(default=0.99, metadata={"help": "discount per control period"})
    gae_lambda: float = field(default=0.95, metadata={"help": "GAE lambda"})
    clip_range: float = field(default=0.2, metadata={"help": "PPO clip range"})
    ent_coef: float = field(default=0.0, metadata={"help": "entropy bonus"})
    log_std_init: float = field(default=-1.5, metadata={"help": "initial log std of the Gaussian policy"})
    net_arch: list[str] = field(default_factory=lambda: ["128", "128"], metadata={"help": "hidden layer sizes"})
    eval_freq: int = field(default=200_000, metadata={"help": "evaluate every this many agent-steps (0 = never)"})
    eval_copies: int = field(default=4, metadata={"help": "copies of the evaluation env (one episode per slot)"})
    checkpoint_freq: int = field(default=500_000, metadata={"help": "checkpoint every this many agent-steps"})
    run_dir: str | None = field(default=None, metadata={"help": "explicit run folder (must not exist)"})
    runs_root: str = field(default="runs", metadata={"help": "parent of auto-named run folders"})
    resume: str | None = field(default=None, metadata={"help": "run folder to continue from its latest checkpoint"})
    max_minutes: float = field(default=0.0, metadata={"help": "stop training after this wall time (0 = no limit)"})
    torch_threads: int = field(default=1, metadata={"help": "torch.set_num_threads (1 is fastest at these sizes)"})
    progress_bar: bool = field(default=True, metadata={"help": "tqdm/rich progress bar"})
    verbose: int = field(default=0, metadata={"help": "SB3 verbosity"})


def check_args(args) -> None:
    """Every argument check that needs no environment (:func:`train.checks.validate_args`, then the scenario and
    its overrides); ``ValueError`` listing the bad flags, a usage error on the command line."""
    checks.validate_args(args)
    if getattr(args, "resume", None) is None:
        common.make_config(args.scenario, args.override)  # unknown scenario, bad override values


def _prepare(args, algo: str):
    """Config, run folder, train and eval envs (shared by PPO and SAC)."""
    check_args(args)  # every flag (incl. the training seed, train.evaluate), before any folder
    resumed_from = None
    if args.resume is not None:
        # the resumed run keeps the original settings; only the budget and bookkeeping change
        conflicts = checks.resume_conflicts(args, common.read_config_json(args.resume)["args"])
        if conflicts:
            raise ValueError(
                f"--resume {args.resume!r} continues that run with its own settings; these flags disagree "
                "with it (drop them, or start a new run):\n  " + "\n  ".join(conflicts)
            )
        args, config = common.resumed_args(args, algo, set(checks.RESUME_MAY_CHANGE))
        ckpt, vn, n_done = common.latest_checkpoint(args.resume)
        resumed_from = {"run_dir": str(args.resume), "checkpoint": str(ckpt), "timesteps": n_done}
    else:
        config = common.make_config(args.scenario, args.override)
        ckpt = vn = None
    eval_config = config.replace(**common.parse_overrides(args.eval_override)) if args.eval_override else config
    if args.run_dir is not None and Path(args.run_dir).exists():  # before building anything
        raise FileExistsError(f"run folder {args.run_dir!r} already exists; refusing to overwrite it")
    common.set_torch_threads(args.torch_threads)
    gamma = getattr(args, "gamma", 0.99)
    es = common.error_scaling_of(vars(args))
    env = common.build_env(
        config,
        args.n_copies,
        args.seed,
        args.frame_stack,
        args.normalize_reward,
        args.normalize_obs,
        gamma,
        vecnormalize_path=vn,
        frame_diff=args.frame_diff,
        action_scale=args.action_scale,
        error_scaling=es,
        residual=getattr(args, "residual", None),
    )
    eval_env = common.build_env(
        eval_config,
        args.eval_copies,
        args.seed + 1_000_003,
        args.frame_stack,
        args.normalize_reward,
        args.normalize_obs,
        gamma,
        training=False,
        frame_diff=args.frame_diff,
        action_scale=args.action_scale,
        error_scaling=es,
        residual=getattr(args, "residual", None),
    )
    # the folder comes last, once everything that can refuse the arguments has accepted them
    run_dir = common.new_run_dir(
        args.runs_root,
        algo + ("_lstm" if getattr(args, "recurrent", False) else ""),
        args.scenario,
        args.seed,
        args.run_dir,
        overrides=args.override,
    )
    common.write_config_json(
        run_dir, algo, args, config, eval_sync_config=eval_config.to_dict(), resumed_from=resumed_from
    )
    return args, config, eval_config, run_dir, env, eval_env, ckpt, resumed_from


def _callbacks(args, run_dir: Path, env, eval_env, n_agents: int):
    from stable_baselines3.common.callbacks import BaseCallback, CheckpointCallback, EvalCallback

    class SaveBestAtomically(BaseCallback):
        """On a new best evaluation: best_vecnormalize.pkl, then best_model.zip, each atomically."""

        def _on_step(self) -> bool:
            vn = self.model.get_vec_normalize_env()
            if vn is not None:
                save_atomic(run_dir / "best_vecnormalize.pkl", vn.save)
            save_atomic(run_dir / "best_model.zip", self.model.save)
            return True

    class AtomicCheckpointCallback(CheckpointCallback):
        """CheckpointCallback whose files appear complete or not at all (VecNormalize first, so a
        checkpoint zip never lacks its statistics)."""

        def _on_step(self) -> bool:
            if self.n_calls % self.save_freq == 0:
                vn = self.model.get_vec_normalize_env()
                if self.save_vecnormalize and vn is not None:
                    save_atomic(self._checkpoint_path("vecnormalize_", extension="pkl"), vn.save)
                save_atomic(self._checkpoint_path(extension="zip"), self.model.save)
            return True

    class StopOnWallTime(BaseCallback):
        def __init__(self, seconds: float):
            super().__init__()
            self.deadline = time.time() + seconds

        def _on_step(self) -> bool:
            return time.time() < self.deadline

    class SaveEvaluationsAtomically(BaseCallback):
        """After each evaluation: eval/evaluations.npz (EvalCallback's arrays) written atomically; SB3's
        own non-atomic copy goes to a scratch name that nothing reads and is removed."""

        def _on_step(self) -> bool:
            ev = self.parent
            save_atomic(
                run_dir / "eval" / "evaluations.npz",
                lambda tmp: np.savez(
                    tmp,
                    timesteps=ev.evaluations_timesteps,
                    results=ev.evaluations_results,
                    ep_lengths=ev.evaluations_length,
                ),
            )
            Path(ev.log_path + ".npz").unlink(missing_ok=True)
            return True

    n_slots = env.num_envs
    cbs = [
        AtomicCheckpointCallback(
            save_freq=max(args.checkpoint_freq // n_slots, 1),
            save_path=str(run_dir / "checkpoints"),
            name_prefix="ckpt",
            save_vecnormalize=True,
        )
    ]
    if getattr(args, "max_minutes", 0.0) > 0:
        cbs.append(StopOnWallTime(60.0 * args.max_minutes))
    if args.eval_freq > 0:
        cbs.append(
            EvalCallback(
                eval_env,
                n_eval_episodes=eval_env.num_envs,
                eval_freq=max(args.eval_freq // n_slots, 1),
                log_path=str(run_dir / "eval"),
                best_model_save_path=None,  # saved by SaveBestAtomically
                deterministic=True,
                callback_on_new_best=SaveBestAtomically(),
                callback_after_eval=SaveEvaluationsAtomically(),
                verbose=0,
            )
        )
        cbs[-1].log_path = str(run_dir / "eval" / ".evaluations_scratch")  # see SaveEvaluationsAtomically
    from .tb_metrics import sync_metric_callbacks

    cbs += sync_metric_callbacks(env, eval_env if args.eval_freq > 0 else None)
    return cbs


def _finish(model, run_dir: Path, args, t0: float, steps_before: int, algo: str = ALGO) -> Path:
    vn = model.get_vec_normalize_env()
    if vn is not None:
        save_atomic(run_dir / "vecnormalize.pkl", vn.save, overwrite=False)
    save_atomic(run_dir / "final_model.zip", model.save, overwrite=False)
    wall = time.time() - t0
    cpu = time.process_time()
    done = model.num_timesteps - steps_before
    text = f"wall_s {wall:.1f}\ncpu_s {cpu:.1f}\nagent_steps {done}\nagent_steps_per_s {done / max(wall, 1e-9):.0f}\n"
    write_atomic(run_dir / "timing.txt", lambda fh: fh.write(text), overwrite=False)
    print(f"[{algo}] run folder: {run_dir} ({done} agent-steps in {wall:.0f} s)")
    return run_dir


def _pretrain(args, model, config) -> None:
    """Behaviour cloning + DAgger (:mod:`train.pretrain`) on 40 s episodes of the training stack, seeded apart."""
    from . import pretrain
    from .evaluate import PRETRAIN_OFFSET

    bc_env = common.build_env(
        config.replace(max_steps=None),
        args.n_copies,
        args.seed + PRETRAIN_OFFSET,
        args.frame_stack,
        False,
        False,
        args.gamma,
        frame_diff=args.frame_diff,
        action_scale=args.action_scale,
        error_scaling=common.error_scaling_of(vars(args)),
        residual=args.residual,
    )
    pretrain.pretrain(
        model, bc_env, config, args.pretrain, args.pretrain_rounds, args.pretrain_steps, args.pretrain_epochs, args.seed
    )


def train(args: Args) -> Path:
    t0 = time.time()
    args, config, _eval_config, run_dir, env, eval_env, ckpt, _resumed = _prepare(args, ALGO)
    if args.recurrent:
        from sb3_contrib import RecurrentPPO as Algo

        policy = "MlpLstmPolicy"
    else:
        from stable_baselines3 import PPO as Algo

        policy = "MlpPolicy"
    net = [int(x) for x in args.net_arch]
    if ckpt is not None:
        model = Algo.load(str(ckpt), env=env, device="cpu", tensorboard_log=str(run_dir / "tb"))
        steps_before = model.num_timesteps
        remaining = max(args.total_timesteps - steps_before, 0)
        reset = False
    else:
        model = Algo(
            policy,
            env,
            n_steps=args.n_steps,
            batch_size=args.batch_size,
            n_epochs=args.n_epochs,
            learning_rate=args.learning_rate,
            gamma=args.gamma,
            gae_lambda=args.gae_lambda,
            clip_range=args.clip_range,
            ent_coef=args.ent_coef,
            policy_kwargs={"net_arch": net, "log_std_init": args.log_std_init},
            tensorboard_log=str(run_dir / "tb"),
            seed=args.seed,
            device="cpu",
            verbose=args.verbose,
        )
        steps_before, remaining, reset = 0, args.total_timesteps, True
        if args.pretrain is not None:
            _pretrain(args, model, config)
            # the clone before PPO, for comparison
            save_atomic(run_dir / "pretrained_model.zip", model.save, overwrite=False)
    cbs = _callbacks(args, run_dir, env, eval_env, config.n_agents)
    model.learn(
        total_timesteps=remaining,
        callback=cbs,
        progress_bar=args.progress_bar,
        reset_num_timesteps=reset,
        tb_log_name=ALGO,
    )
    return _finish(model, run_dir, args, t0, steps_before)


def main(argv: list[str] | None = None) -> Path:
    args = common.parse_args(Args, argv, __doc__, validate=check_args)
    return train(args)


if __name__ == "__main__":
    main(sys.argv[1:])

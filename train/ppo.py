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

import json
import time
from dataclasses import dataclass, field
from pathlib import Path

from . import cli, common
from .atomic import save_atomic, write_atomic
from .recipe import callbacks, check_args, finish, learn, prepare

ALGO = "ppo"
DEFAULT_TOTAL_TIMESTEPS = 2_000_000
"""The budget of a new run without ``--total-timesteps``."""


@dataclass
class Args:
    scenario: str = field(default="default", metadata={"help": "scenario name (quatsync_env.scenarios)"})
    override: list[str] = field(
        default_factory=list, metadata={"help": "SyncConfig overrides key=value (JSON values), e.g. max_steps=1000"}
    )
    eval_override: list[str] = field(
        default_factory=list, metadata={"help": "extra overrides for the evaluation env only"}
    )
    total_timesteps: int | None = field(
        default=None,
        metadata={
            "help": "agent-steps (slots x control periods); default 2,000,000, with --resume the resumed "
            "run's own budget"
        },
    )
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
        default=None,
        metadata={
            "help": "residual policy over an analytic law (applied = law + a): 'paper', or 'slew_tuned' / "
            "'diff_tuned' with the training scenario's tuned gains (train.common.RESIDUAL_BASES)"
        },
    )
    error_scale_cap: float = field(
        default=float("inf"), metadata={"help": "error scaling: the action uses min(scale, this) (inf: no cap)"}
    )
    pretrain: str | None = field(
        default=None,
        metadata={
            "help": "warm start by behaviour cloning + DAgger from an expert: 'diff', or 'diff_tuned' / "
            "'slew_tuned' with the scenario's tuned gains (train/pretrain.py; needs --error-scaling)"
        },
    )
    anchor_coef: float = field(
        default=0.0,
        metadata={
            "help": "PPO loss += this x KL(pi_start || pi) on the rollout states, pi_start the policy PPO starts "
            "from (the clone of --pretrain); 0 = plain PPO (train/anchor.py)"
        },
    )
    pretrain_min_scale: float = field(
        default=0.0,
        metadata={
            "help": "pretraining: leave out samples of error scale below this (settled beyond float32 resolution; "
            "0 keeps all; train/pretrain.py)"
        },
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
    resume: str | None = field(
        default=None,
        metadata={
            "help": "continue a run into a new folder: RUN (its newest checkpoint) or RUN::best|final|pretrained, "
            "with RUN's settings, to --total-timesteps (default: RUN's budget)"
        },
    )
    max_minutes: float = field(default=0.0, metadata={"help": "stop training after this wall time (0 = no limit)"})
    torch_threads: int = field(default=1, metadata={"help": "torch.set_num_threads (1 is fastest at these sizes)"})
    progress_bar: bool = field(default=True, metadata={"help": "a progress bar when the output is a terminal"})
    progress_every: int = field(
        default=100_000,
        metadata={
            "help": "without the bar (output not a terminal, or --no-progress-bar): a progress line every "
            "this many agent-steps (0 = none)"
        },
    )
    verbose: int = field(default=0, metadata={"help": "SB3 verbosity"})


def _pretrain(args, model, config, run_dir: Path) -> None:
    """Behaviour cloning + DAgger (:mod:`train.pretrain`) on 40 s episodes of the training stack, seeded apart;
    the expert, its parameters and the losses go to ``RUN/pretrain.json``."""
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
        scenario=args.scenario,
    )
    law, params = pretrain.expert_params(args.pretrain, args.scenario)
    losses = pretrain.pretrain(
        model,
        bc_env,
        config,
        args.pretrain,
        args.pretrain_rounds,
        args.pretrain_steps,
        args.pretrain_epochs,
        args.seed,
        scenario=args.scenario,
        min_scale=args.pretrain_min_scale,
    )
    record = {"expert": args.pretrain, "law": law, "params": params, "scenario": args.scenario, "mse": losses}
    write_atomic(run_dir / "pretrain.json", lambda fh: json.dump(record, fh, indent=2), overwrite=False)


def _anchor(args, model, run_dir: Path) -> None:
    """``--anchor-coef``: anchor PPO to the run's clone (``pretrained_model.zip``) or, without one, to the
    policy this ``learn`` starts from (train/anchor.py)."""
    if args.anchor_coef <= 0:
        return
    clone = run_dir / "pretrained_model.zip"
    if args.resume is not None and (Path(args.resume) / "pretrained_model.zip").is_file():
        clone = Path(args.resume) / "pretrained_model.zip"
    start = type(model).load(str(clone), device="cpu").policy if clone.is_file() else model.policy
    model.set_anchor(start, args.anchor_coef)


def train(args: Args) -> Path:
    t0 = time.time()
    args, config, _eval_config, run_dir, env, eval_env, ckpt, _resumed = prepare(args, ALGO, DEFAULT_TOTAL_TIMESTEPS)
    if args.recurrent:
        from sb3_contrib import RecurrentPPO as Algo

        policy = "MlpLstmPolicy"
    elif args.anchor_coef > 0:
        from .anchor import AnchoredPPO as Algo

        policy = "MlpPolicy"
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
            _pretrain(args, model, config, run_dir)
            # the clone before PPO, for comparison
            save_atomic(run_dir / "pretrained_model.zip", model.save, overwrite=False)
    _anchor(args, model, run_dir)
    cbs = callbacks(args, run_dir, env, eval_env, config.n_agents)
    learn(model, args, run_dir, ALGO, remaining, cbs, reset)
    return finish(model, run_dir, args, t0, steps_before, ALGO)


def main(argv: list[str] | None = None) -> Path:
    args = cli.parse_args(Args, argv, __doc__, validate=check_args)
    return train(args)


if __name__ == "__main__":
    cli.run(main)

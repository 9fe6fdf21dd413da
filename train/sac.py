"""SAC with one shared policy over every agent of every copy. ``python -m train.sac --help``.

Off-policy: every control period adds ``n_copies * N`` transitions to the replay buffer; with
``train_freq=1`` and ``gradient_steps`` updates per period. Same run folder as :mod:`train.ppo`.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

from . import cli
from .recipe import callbacks, check_args, finish, learn, prepare


@dataclass
class Args:
    scenario: str = field(default="default", metadata={"help": "scenario name (quatsync_env.scenarios)"})
    override: list[str] = field(default_factory=list, metadata={"help": "SyncConfig overrides key=value (JSON)"})
    eval_override: list[str] = field(
        default_factory=list, metadata={"help": "extra overrides for the evaluation env only"}
    )
    total_timesteps: int | None = field(
        default=None,
        metadata={
            "help": "agent-steps (slots x control periods); default 500,000, with --resume the resumed run's own budget"
        },
    )
    n_copies: int = field(default=4, metadata={"help": "environment copies; slots = n_copies x N agents"})
    seed: int = field(default=1, metadata={"help": "seed of SB3, torch and the environments"})
    frame_stack: int = field(default=1, metadata={"help": "observations stacked (1 = no stack)"})
    frame_diff: bool = field(
        default=True, metadata={"help": "append (o_t - o_{t-1}) / dt to each frame (a linear map of a 2-stack)"}
    )
    action_scale: float = field(
        default=1.0, metadata={"help": "torque authority: torque = max_torque * action_scale * action"}
    )
    normalize_reward: bool = field(
        default=False, metadata={"help": "VecNormalize the rewards (not decisive in our ablation: see README)"}
    )
    normalize_obs: bool = field(default=False, metadata={"help": "VecNormalize the observations"})
    buffer_size: int = field(default=300_000, metadata={"help": "replay buffer size (transitions)"})
    learning_starts: int = field(default=10_000, metadata={"help": "transitions before learning starts"})
    batch_size: int = field(default=512, metadata={"help": "minibatch size"})
    gradient_steps: int = field(default=2, metadata={"help": "gradient steps per control period"})
    learning_rate: float = field(default=3e-4, metadata={"help": "Adam learning rate"})
    gamma: float = field(default=0.99, metadata={"help": "discount per control period"})
    tau: float = field(default=0.005, metadata={"help": "target network soft-update rate"})
    net_arch: list[str] = field(default_factory=lambda: ["128", "128"], metadata={"help": "hidden layer sizes"})
    eval_freq: int = field(default=100_000, metadata={"help": "evaluate every this many agent-steps (0 = never)"})
    eval_copies: int = field(default=4, metadata={"help": "copies of the evaluation env (one episode per slot)"})
    checkpoint_freq: int = field(default=200_000, metadata={"help": "checkpoint every this many agent-steps"})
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
    torch_threads: int = field(default=1, metadata={"help": "torch.set_num_threads"})
    progress_bar: bool = field(default=True, metadata={"help": "a progress bar when the output is a terminal"})
    progress_every: int = field(
        default=100_000,
        metadata={
            "help": "without the bar (output not a terminal, or --no-progress-bar): a progress line every "
            "this many agent-steps (0 = none)"
        },
    )
    verbose: int = field(default=0, metadata={"help": "SB3 verbosity"})


ALGO = "sac"
DEFAULT_TOTAL_TIMESTEPS = 500_000
"""The budget of a new run without ``--total-timesteps``."""


def train(args: Args) -> Path:
    from stable_baselines3 import SAC

    t0 = time.time()
    args, config, _eval_config, run_dir, env, eval_env, ckpt, _resumed = prepare(args, ALGO, DEFAULT_TOTAL_TIMESTEPS)
    if ckpt is not None:
        # the replay buffer is not checkpointed (size); SAC refills it after resuming
        model = SAC.load(str(ckpt), env=env, device="cpu", tensorboard_log=str(run_dir / "tb"))
        steps_before = model.num_timesteps
        remaining, reset = max(args.total_timesteps - steps_before, 0), False
    else:
        model = SAC(
            "MlpPolicy",
            env,
            buffer_size=args.buffer_size,
            learning_starts=args.learning_starts,
            batch_size=args.batch_size,
            gradient_steps=args.gradient_steps,
            train_freq=1,
            learning_rate=args.learning_rate,
            gamma=args.gamma,
            tau=args.tau,
            policy_kwargs={"net_arch": [int(x) for x in args.net_arch]},
            tensorboard_log=str(run_dir / "tb"),
            seed=args.seed,
            device="cpu",
            verbose=args.verbose,
        )
        steps_before, remaining, reset = 0, args.total_timesteps, True
    cbs = callbacks(args, run_dir, env, eval_env, config.n_agents)
    learn(model, args, run_dir, ALGO, remaining, cbs, reset)
    return finish(model, run_dir, args, t0, steps_before, algo=ALGO)


def main(argv: list[str] | None = None) -> Path:
    args = cli.parse_args(Args, argv, __doc__, validate=check_args)
    return train(args)


if __name__ == "__main__":
    cli.run(main)

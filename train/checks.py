"""Validation of the training scripts' arguments, run before any folder is created.

:func:`validate_args` checks every field of a ``train.ppo.Args`` / ``train.sac.Args`` it knows (by
name; a field it does not know is left to the algorithm) and raises one ``ValueError`` listing every
bad flag with its value. :func:`resume_conflicts` lists the flags a ``--resume`` run would drop.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import Any

from .features import ErrorScaling

# flags that a resumed run may change: its budget and bookkeeping (the rest comes from the run)
RESUME_MAY_CHANGE = frozenset(
    {
        "total_timesteps",
        "run_dir",
        "runs_root",
        "resume",
        "progress_bar",
        "progress_every",
        "verbose",
        "torch_threads",
        "max_minutes",
    }
)


def _int(lo: int, hi: int | None = None) -> Callable[[Any], str | None]:
    def check(v: Any) -> str | None:
        if isinstance(v, bool) or not isinstance(v, int):
            return "must be an integer"
        if v < lo or (hi is not None and v > hi):
            return f"must be >= {lo}" + (f" and <= {hi}" if hi is not None else "")
        return None

    return check


def _float(lo: float, hi: float = math.inf, lo_open: bool = False) -> Callable[[Any], str | None]:
    def check(v: Any) -> str | None:
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            return "must be a finite number"
        if v < lo or (lo_open and v == lo) or v > hi:
            return f"must be in {'(' if lo_open else '['}{lo:g}, {hi:g}]"
        return None

    return check


def _net_arch(v: Any) -> str | None:
    if not isinstance(v, (list, tuple)) or not v:
        return "must list at least one hidden layer size"
    for x in v:
        try:
            n = int(x)
        except (TypeError, ValueError):
            return f"must hold positive integers, got {x!r}"
        if isinstance(x, bool) or n < 1 or str(n) != str(x).strip():
            return f"must hold positive integers, got {x!r}"
    return None


def _str_list(v: Any) -> str | None:
    if not isinstance(v, (list, tuple)) or not all(isinstance(x, str) for x in v):
        return "must be a list of key=value strings"
    return None


def _opt_str(v: Any) -> str | None:
    return None if v is None or (isinstance(v, str) and v) else "must be a non-empty string"


def _positive_or_inf(v: Any) -> str | None:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or math.isnan(v) or v <= 0:
        return "must be a positive number (inf for none)"
    return None


def _below(hi: float) -> Callable[[Any], str | None]:
    def check(v: Any) -> str | None:
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v >= hi:
            return f"must be a finite number below {hi:g}"
        return None

    return check


def _choice_or_none(choices: Callable[[], tuple[str, ...]]) -> Callable[[Any], str | None]:
    def check(v: Any) -> str | None:
        return None if v is None or v in choices() else f"must be one of {choices()} (or omitted)"

    return check


def _training_seed(v: Any) -> str | None:
    from .evaluate import training_seed_problem

    return training_seed_problem(v)


def _experts() -> tuple[str, ...]:
    from .pretrain import EXPERTS

    return EXPERTS


def _residual_bases() -> tuple[str, ...]:
    from .common import RESIDUAL_BASES

    return RESIDUAL_BASES


RULES: dict[str, Callable[[Any], str | None]] = {
    "total_timesteps": lambda v: None if v is None else _int(1)(v),  # None: the default or the resumed budget
    "progress_every": _int(0),
    "n_copies": _int(1, 1_000_000),
    "seed": _training_seed,  # train.evaluate.TRAIN_SEED_LIMIT (SB3's 32-bit legacy seeds are far above it)
    "frame_stack": _int(1, 1000),
    "action_scale": _float(0.0, 1.0, lo_open=True),
    "n_steps": _int(1),
    "batch_size": _int(2),
    "n_epochs": _int(1),
    "learning_rate": _float(0.0, 1.0, lo_open=True),
    "gamma": _float(0.0, 1.0, lo_open=True),
    "gae_lambda": _float(0.0, 1.0),
    "clip_range": _float(0.0, math.inf, lo_open=True),
    "ent_coef": _float(0.0),
    "log_std_init": _float(-20.0, 5.0),
    "net_arch": _net_arch,
    "eval_freq": _int(0),
    "eval_copies": _int(1, 1_000_000),
    "checkpoint_freq": _int(1),
    "max_minutes": _float(0.0),
    "torch_threads": _int(0, 1024),
    "verbose": _int(0, 2),
    "buffer_size": _int(1),
    "learning_starts": _int(0),
    "gradient_steps": _int(1),
    "tau": _float(0.0, 1.0, lo_open=True),
    "override": _str_list,
    "eval_override": _str_list,
    "run_dir": _opt_str,
    "resume": _opt_str,
    "runs_root": _opt_str,
    "scenario": _opt_str,
    # error scaling (train.features.ErrorScaling), residual policies and pretraining (train.pretrain)
    "error_gain": _float(0.0, math.inf, lo_open=True),
    "error_rate_time": _float(0.0, math.inf, lo_open=True),
    "error_scale_cap": _positive_or_inf,
    "error_level_low": _below(ErrorScaling.level_high),
    "residual": _choice_or_none(_residual_bases),
    "pretrain": _choice_or_none(_experts),
    "anchor_coef": _float(0.0),
    "pretrain_min_scale": _float(0.0),
    "pretrain_rounds": _int(1),
    "pretrain_steps": _int(1),
    "pretrain_epochs": _int(1),
}


def validate_args(args: Any) -> None:
    """Raise ``ValueError`` listing every bad argument (``--flag value: reason``); creates nothing."""
    problems = []
    for f in dataclasses.fields(args):
        rule = RULES.get(f.name)
        if rule is None:
            continue
        v = getattr(args, f.name)
        why = rule(v)
        if why is not None:
            problems.append(f"--{f.name.replace('_', '-')} {v!r}: {why}")
    if getattr(args, "pretrain", None) is not None and not getattr(args, "error_scaling", False):
        problems.append(
            f"--pretrain {args.pretrain!r}: clones the expert in error-scaled units, so it needs --error-scaling"
        )
    residual = getattr(args, "residual", None)
    if residual is not None and getattr(args, "pretrain", None) is not None:
        problems.append(
            f"--pretrain {args.pretrain!r} with --residual {residual!r}: the clone learns the expert's action, a "
            "residual policy a correction of its law; use one of them"
        )
    tuned = [("--pretrain", getattr(args, "pretrain", None)), ("--residual", residual if residual != "paper" else None)]
    for flag, name in tuned:  # a tuned expert or base needs tuned gains for the training scenario
        if name in _experts() and getattr(args, "resume", None) is None:
            from .pretrain import expert_params

            try:
                expert_params(name, getattr(args, "scenario", None), flag)
            except ValueError as e:
                problems.append(str(e))
    if getattr(args, "anchor_coef", 0.0) not in (0, 0.0) and getattr(args, "recurrent", False):
        problems.append(f"--anchor-coef {args.anchor_coef!r}: the anchor is for the MLP policy, not --recurrent")
    if problems:
        raise ValueError("invalid arguments:\n  " + "\n  ".join(problems))


def resume_conflicts(args: Any, saved: dict[str, Any]) -> list[str]:
    """Flags set on a ``--resume`` command line (different from their defaults) that disagree with the
    resumed run's saved arguments and would therefore be dropped, as ``--flag given (run: saved)``.

    A flag given with its default value cannot be told from an absent one; it is not reported.
    """
    out = []
    for f in dataclasses.fields(args):
        if f.name in RESUME_MAY_CHANGE or f.name not in saved:
            continue
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()  # type: ignore[misc]
        given = getattr(args, f.name)
        if given != default and given != saved[f.name]:
            out.append(f"--{f.name.replace('_', '-')} {given!r} (run: {saved[f.name]!r})")
    return out

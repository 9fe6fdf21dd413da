"""Shared helpers of the training scripts: scenario configs, run folders, checkpoints, env stacks.

The command line is :mod:`train.cli`; loading a trained policy is :mod:`train.policy`.

Run folder layout (``runs/<algo>__<scenario>__<seed>__<time>/``)::

    config.json           args + SyncConfig.to_dict() (+ resumed_from, versions)
    tb/                   TensorBoard logs
    checkpoints/          ckpt_<n>_steps.zip (+ ckpt_vecnormalize_<n>_steps.pkl)
    eval/evaluations.npz  EvalCallback's periodic evaluations (timesteps, results)
    monitor.csv           not written: episode stats go to TensorBoard via VecMonitor
    best_model.zip        best by periodic evaluation (+ best_vecnormalize.pkl)
    final_model.zip       at the end of learn() (+ vecnormalize.pkl)

A run folder is never overwritten: an existing name gets a ``_2``, ``_3`` ... suffix, and an
explicit ``--run-dir`` that already exists is an error.
"""

from __future__ import annotations

import contextlib
import dataclasses
import datetime as _dt
import json
import math
import os
import re
import warnings
import zipfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from quatsync_env.config import SyncConfig
from quatsync_env.scenarios import SCENARIOS, make_scenario

from .atomic import write_atomic

# ----------------------------------------------------------------------------------------------
# scenario overrides


_ROLE = re.compile(r":(?:py:)?(?:func|class|meth|mod|data|attr|obj|exc|const):`(~?)([^`]+)`")


def plain_roles(doc: str) -> str:
    """A docstring for a terminal, its lines kept: Sphinx roles as their target's name (``:func:`~a.b.c```
    -> ``c``, ``:mod:`train.common``` -> ``train.common``), double backticks dropped."""
    return _ROLE.sub(lambda m: m.group(2).rsplit(".", 1)[-1] if m.group(1) else m.group(2), doc).replace("``", "")


def plain_text(doc: str) -> str:
    """:func:`plain_roles` on one line (whitespace collapsed), as ``--list-scenarios`` prints a description."""
    return " ".join(plain_roles(doc).split())


def parse_overrides(items: list[str]) -> dict[str, Any]:
    """``["max_steps=50", "mode=leader_follower"]`` -> dict; values parsed as JSON when possible."""
    out: dict[str, Any] = {}
    for item in items:
        if "=" not in item:
            raise ValueError(f"override {item!r} must look like key=value")
        k, v = item.split("=", 1)
        try:
            out[k.strip()] = json.loads(v)
        except json.JSONDecodeError:
            out[k.strip()] = v
    return out


def make_config(scenario: str, overrides: list[str] | dict[str, Any] | None = None) -> SyncConfig:
    if scenario not in SCENARIOS:
        raise ValueError(f"unknown scenario {scenario!r}; expected one of {sorted(SCENARIOS)}")
    ov = parse_overrides(overrides) if isinstance(overrides, list) else dict(overrides or {})
    return make_scenario(scenario, **ov)


MAX_SUBSTEP_S = 0.01
"""The longest RK4 substep [s] the comparisons at another control period use (the paper's step)."""


def substeps_for(dt: float, max_substep: float = MAX_SUBSTEP_S) -> int:
    """The fewest RK4 substeps per control period ``dt`` that keep each substep ``dt / n <= max_substep``
    (``dt = 0.025`` gives 3 substeps of 0.0083 s; a ratio within 1e-9 of an integer counts as that integer)."""
    if not (dt > 0 and max_substep > 0):
        raise ValueError(f"dt and max_substep must be positive, got {dt!r}, {max_substep!r}")
    return max(1, math.ceil(dt / max_substep - 1e-9))


# ----------------------------------------------------------------------------------------------
# run folders


def _now() -> str:
    return _dt.datetime.now(_dt.UTC).strftime("%Y%m%d-%H%M%S")


def fresh_dir(root: str | os.PathLike, stem: str, explicit: str | os.PathLike | None = None, what: str = "run") -> Path:
    """Create and return a new folder, never reusing an existing one.

    ``explicit`` must not exist (``FileExistsError`` otherwise); without it the folder is
    ``<root>/<stem>__<UTC time>``, suffixed ``_2``, ``_3``... when that name is taken.
    """
    if explicit is not None:
        path = Path(explicit)
        if path.exists():
            raise FileExistsError(f"{what} folder {str(path)!r} already exists; refusing to overwrite it")
        path.mkdir(parents=True)
        return path
    base = Path(root) / f"{stem}__{_now()}"
    path, k = base, 1
    while True:
        try:
            path.mkdir(parents=True, exist_ok=False)
            return path
        except FileExistsError:
            k += 1
            path = base.with_name(f"{base.name}_{k}")


def new_run_dir(
    root: str | os.PathLike,
    algo: str,
    scenario: str,
    seed: int,
    explicit: str | None = None,
    overrides: list[str] | None = None,
) -> Path:
    """A fresh training run folder ``<root>/<algo>__<scenario>[+<overrides>]__<seed>__<time>``; never reuses one.

    The scenario's overrides other than ``max_steps`` are part of the name (``ppo__default+n_agents=5__1__...``),
    shortened to 60 characters, so runs of different scenarios are told apart at a glance.
    """
    tag = ",".join(o.replace(" ", "") for o in (overrides or []) if o.split("=", 1)[0].strip() != "max_steps")
    tag = re.sub(r"[^A-Za-z0-9_.,=+-]", "_", tag)[:60]
    name = f"{algo}__{scenario}" + (f"+{tag}" if tag else "") + f"__{seed}"
    return fresh_dir(root, name, explicit, what="run")


def new_results_dir(root: str | os.PathLike, explicit: str | None = None) -> Path:
    """A fresh results folder ``<root>/compare__<time>`` (never overwrites): ``explicit`` must not exist."""
    return fresh_dir(root, "compare", explicit, what="results")


def write_config_json(run_dir: Path, algo: str, args: Any, config: SyncConfig, **extra: Any) -> None:
    import stable_baselines3
    import torch

    payload = {
        "algo": algo,
        "args": dataclasses.asdict(args),
        "sync_config": config.to_dict(),
        "versions": {"stable_baselines3": stable_baselines3.__version__, "torch": torch.__version__},
        **extra,
    }
    write_atomic(run_dir / "config.json", lambda fh: json.dump(payload, fh, indent=2), overwrite=False)


def read_config_json(run_dir: str | os.PathLike) -> dict[str, Any]:
    path = Path(run_dir) / "config.json"
    if not path.is_file():
        raise ValueError(f"{str(run_dir)!r} is not a run folder (no config.json)")
    with open(path) as fh:
        return json.load(fh)


def resumed_args(
    args: Any, algo: str, keep: set[str], run_dir: str | os.PathLike | None = None
) -> tuple[Any, SyncConfig]:
    """``args`` with the settings of the run folder ``run_dir`` (default ``args.resume``; except the fields in
    ``keep``: budget and bookkeeping), and that run's SyncConfig. Raises if the folder is a run of another
    algorithm."""
    meta = read_config_json(args.resume if run_dir is None else run_dir)
    if meta["algo"] != algo:
        raise ValueError(f"--resume {args.resume!r} is a {meta['algo']} run, not {algo}")
    known = {f.name for f in dataclasses.fields(args)}
    args = dataclasses.replace(args, **{k: v for k, v in meta["args"].items() if k in known and k not in keep})
    return args, SyncConfig.from_dict(meta["sync_config"])


def latest_checkpoint(run_dir: str | os.PathLike) -> tuple[Path, Path | None, int]:
    """The newest ``checkpoints/ckpt_<n>_steps.zip`` of a run folder: (model, vecnormalize or None, n)."""
    ck = Path(run_dir) / "checkpoints"
    found = []
    for p in ck.glob("ckpt_*_steps.zip") if ck.is_dir() else []:
        m = re.fullmatch(r"ckpt_(\d+)_steps\.zip", p.name)
        if m:
            found.append((int(m.group(1)), p))
    if not found:
        raise ValueError(f"no checkpoint in {str(ck)!r}; nothing to resume")
    for n, path in sorted(found, reverse=True):  # newest first; skip what a killed save left behind
        problem = checkpoint_problem(path)
        if problem is None:
            vn = ck / f"ckpt_vecnormalize_{n}_steps.pkl"
            return path, (vn if vn.is_file() else None), n
        warnings.warn(f"skipping corrupt checkpoint {str(path)!r} ({problem}); trying an older one", stacklevel=2)
    raise ValueError(f"every checkpoint in {str(ck)!r} is corrupt; nothing to resume")


def checkpoint_problem(path: str | os.PathLike) -> str | None:
    """Why the SB3 model zip at ``path`` cannot be loaded (None if it looks complete): not a zip, a
    member failing its CRC, no ``data`` / ``policy.pth`` member, a ``data`` member that is no JSON object,
    or a ``policy.pth`` that torch cannot read (a valid zip with garbage inside)."""
    import io

    try:
        with zipfile.ZipFile(path) as zf:
            bad = zf.testzip()
            names = set(zf.namelist())
            missing = {"data", "policy.pth"} - names
            if bad is not None or missing:
                data = pth = b""
            else:
                data, pth = zf.read("data"), zf.read("policy.pth")
    except (zipfile.BadZipFile, OSError, EOFError) as e:
        return f"{type(e).__name__}: {e}"
    if bad is not None:
        return f"member {bad!r} fails its CRC check"
    if missing:
        return f"missing {sorted(missing)}"
    try:
        ok = isinstance(json.loads(data), dict)
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        return f"its 'data' member is not JSON ({type(e).__name__}: {e})"
    if not ok:
        return "its 'data' member is not a JSON object"
    import torch

    try:
        torch.load(io.BytesIO(pth), map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - any failure to read the weights makes the file unusable
        return f"its 'policy.pth' member cannot be read ({type(e).__name__})"
    return None


def checkpoint_timesteps(path: str | os.PathLike) -> int | None:
    """The ``num_timesteps`` an SB3 model zip records (None when it records none)."""
    with zipfile.ZipFile(path) as zf:
        n = json.loads(zf.read("data")).get("num_timesteps")
    return int(n) if isinstance(n, (int, float)) else None


# ----------------------------------------------------------------------------------------------
# model specs: RUN, RUN::best, RUN::final, RUN::pretrained

WHICH = ("best", "final", "pretrained")
"""The models of a run folder a spec can name (``RUN::WHICH``)."""
SPEC_SEP = "::"
RLLIB_ALGO = "rllib_ppo"
"""The ``algo`` of a :mod:`train.rllib` run's ``config.json`` (:data:`train.rllib_policy.ALGO`)."""
APG_ALGO = "apg"
"""The ``algo`` of a :mod:`train.apg` run's ``config.json`` (:data:`train.apg.ALGO`)."""
APG_POLICY = "policy.npz"
"""An APG run's best policy (:data:`train.apg.POLICY_FILE`)."""
APG_FINAL_POLICY = "final_policy.npz"
"""An APG run's final policy (:data:`train.apg.FINAL_POLICY_FILE`)."""
MODEL_FILES: dict[str, tuple[str, str | None]] = {
    "best": ("best_model.zip", "best_vecnormalize.pkl"),
    "final": ("final_model.zip", "vecnormalize.pkl"),
    "pretrained": ("pretrained_model.zip", None),
}
"""Each model's file in a run folder and its VecNormalize statistics (the clone has none)."""


def model_spec(spec: str | os.PathLike, default_which: str | None = None) -> tuple[str, str | None]:
    """The one parser of a model spec, for every tool that takes a model: ``RUN`` or ``RUN::WHICH`` (``best``,
    ``final``, ``pretrained``) -> ``(RUN, WHICH)``; ``RUN`` alone gives ``default_which`` (None: the tool's
    default, :func:`model_files`). ``ValueError`` naming the spec for another ``WHICH``."""
    spec = str(spec)
    path, sep, which = spec.rpartition(SPEC_SEP)
    if not sep:
        path, which = spec, default_which
    if which is not None and which not in WHICH:
        raise ValueError(f"model {spec!r}: the model after {SPEC_SEP!r} must be one of {WHICH}, got {which!r}")
    if not path:
        raise ValueError(f"model {spec!r}: no run folder before {SPEC_SEP!r}")
    return path, which


def model_files(run_dir: str | os.PathLike, which: str | None = None) -> tuple[Path, Path | None]:
    """The model zip and VecNormalize statistics (or None) of model ``which`` of a run folder, checked.

    ``which`` None: ``best_model.zip``, or ``final_model.zip`` when the run has no best model (trained without
    periodic evaluation). A named model must be there: ``ValueError`` naming the missing file (and what the run
    has), never another model in its place; a model zip that cannot be loaded (:func:`checkpoint_problem`) is a
    ``ValueError`` naming the file and the problem."""
    d = Path(run_dir)
    algo = read_config_json(d)["algo"]
    if algo == APG_ALGO:  # weights files: best (by the selection on training seeds) and final
        files = {"best": APG_POLICY, "final": APG_FINAL_POLICY}
        if which not in (None, *files):
            raise ValueError(
                f"model {str(d) + SPEC_SEP + str(which)!r}: an APG run has the models best ({APG_POLICY}) and "
                f"final ({APG_FINAL_POLICY}), not {which!r}"
            )
        policy = d / files[which or "best"]
        if not policy.is_file():
            raise ValueError(f"model {str(d)!r}: the APG run has no {policy.name} (interrupted in its first phase?)")
        return policy, None
    if algo == RLLIB_ALGO:  # its model is an RLModule state, not a zip
        from .rllib_policy import checkpoint_of, load_module_state, module_state_file

        state = module_state_file(checkpoint_of(d, which))
        load_module_state(state)  # loadable, checked before any rollout
        return state, None
    if which is not None and which not in WHICH:
        raise ValueError(f"which must be one of {WHICH} (or None), got {which!r}")
    order = [which] if which is not None else ["best", "final"]
    for k in order:
        model = d / MODEL_FILES[k][0]
        if model.is_file():
            break
    else:
        have = [f"{d / MODEL_FILES[k][0]}" for k in WHICH if (d / MODEL_FILES[k][0]).is_file()]
        try:
            have.append(f"checkpoint {latest_checkpoint(d)[0]} (python -m train.ppo --resume {d})")
        except ValueError:
            pass
        missing = " or ".join(MODEL_FILES[k][0] for k in order)
        hint = " (trained without --pretrain)" if which == "pretrained" else ""
        raise ValueError(
            f"model {str(d) + (SPEC_SEP + which if which else '')!r}: {str(d)!r} has no {missing}{hint}; the run has "
            + (", ".join(have) if have else "no model")
        )
    problem = checkpoint_problem(model)
    if problem is not None:
        raise ValueError(f"model file {str(model)!r} cannot be loaded: {problem}")
    vn_name = MODEL_FILES[k][1]
    vn = d / vn_name if vn_name is not None else None
    return model, (vn if vn is not None and vn.is_file() else None)


def default_which(run_dir: str | os.PathLike) -> str:
    """The model ``RUN`` alone names: ``best``, or ``final`` when the run has no ``best_model.zip`` (an RLlib
    run always: it has no periodic evaluation)."""
    d = Path(run_dir)
    if (d / "config.json").is_file() and read_config_json(d).get("algo") == APG_ALGO:
        return "best"
    return "best" if (d / MODEL_FILES["best"][0]).is_file() else "final"


def resolve_model(spec: str | os.PathLike, which: str | None = None) -> tuple[str, str, Path]:
    """A model spec (:func:`model_spec`) checked and resolved: ``(RUN, which, model zip)``, ``which`` the model
    :func:`model_files` picked (``best`` or ``final`` for ``RUN`` alone); ``which``: the model of a ``RUN`` alone
    (None: :func:`default_which`)."""
    run, named = model_spec(spec, which)
    model, _ = model_files(run, named)
    return run, named if named is not None else default_which(run), model


# ----------------------------------------------------------------------------------------------
# env stacks


RESIDUAL_BASES = ("paper", "slew_tuned", "diff_tuned")
"""Analytic laws a residual policy can correct (``--residual``): the paper's law at the scenario's gains, or
the slew law (:mod:`baselines.saturated`) / the raw differentiated law with the gains tuned for the
training scenario (``baselines/tuned_gains.json``, as ``--pretrain slew_tuned`` / ``diff_tuned``)."""


def residual_params(name: str | None, scenario: str | None) -> dict[str, Any] | None:
    """The :mod:`baselines.tuned` law and gains of residual base ``name`` for named scenario ``scenario``,
    ``{"law": ..., "params": {...}}`` (None for the paper's law or no residual). A run records them in its
    ``config.json`` (``residual_params``), so its base stays the same when ``baselines/tuned_gains.json``
    is re-tuned later."""
    if name is None or name == "paper":
        return None
    from .pretrain import expert_params

    law, params = expert_params(name, scenario, flag="--residual")
    return {"law": law, "params": dict(params)}


def residual_base(
    name: str, config: SyncConfig, n_envs: int, scenario: str | None = None, recorded: dict[str, Any] | None = None
):
    """The analytic law under a residual policy (:data:`RESIDUAL_BASES`): ``"paper"``, the velocity-free
    controller with the scenario's gains; ``"slew_tuned"`` / ``"diff_tuned"``, the law with the gains
    ``recorded`` by the run (:func:`residual_params`), or else those tuned for named scenario ``scenario``
    now (``ValueError`` naming the law and scenario when none are recorded)."""
    if name not in RESIDUAL_BASES:
        raise ValueError(f"residual must be one of {RESIDUAL_BASES} or None, got {name!r}")
    if name != "paper":
        from baselines.tuned import make_law

        rec = recorded if recorded is not None else residual_params(name, scenario)
        return make_law(rec["law"], config, rec["params"], n_envs=n_envs)
    import warnings

    from baselines import RepeatedEigenvalueWarning, VelocityFreeController

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RepeatedEigenvalueWarning)  # the paper's own gains; documented
        return VelocityFreeController(config, n_envs=n_envs)


def error_scaling_of(args: dict[str, Any]):
    """The :class:`train.features.ErrorScaling` a run's args ask for (``error_scaling``), or None."""
    if not args.get("error_scaling", False):
        return None
    from .features import ErrorScaling

    return ErrorScaling(
        gain=args.get("error_gain", 0.2),
        rate_time=args.get("error_rate_time", 1.0),
        level_low=args.get("error_level_low", -2.0),
        scale_cap=args.get("error_scale_cap", math.inf),
    )


def set_torch_threads(n: int, flush: bool = True) -> None:
    """``torch.set_num_threads(n)`` (n > 0); with ``flush``, subnormal floats are flushed to zero for the rest
    of the process (:func:`flush_subnormals`: for a script that owns its process, e.g. ``train.rllib``)."""
    import torch

    if n > 0:
        torch.set_num_threads(n)
    if flush:
        flush_subnormals()


def flush_subnormals() -> None:
    """Make torch flush subnormal floats to zero on the CPU, for the rest of the process.

    Near synchronisation a policy's inputs and hidden activations can reach float32 subnormals (below
    1.2e-38), where the CPU's slow path makes a ``linear``/``tanh`` call cost milliseconds. Rounding
    them to zero changes no action measurably (1e-39 contributes nothing next to O(1) features).
    The setting is the CPU thread's (MXCSR): numpy and the compiled physics flush too. Code that runs
    inside someone else's process uses :func:`subnormals_flushed` instead.
    """
    import torch

    torch.set_flush_denormal(True)


_TINY = np.float64(np.finfo(np.float64).tiny)


def _flushing() -> bool:
    """Whether this thread flushes subnormals now (the smallest normal float halved gives zero)."""
    return bool(_TINY / np.float64(2.0) == 0.0)


@contextlib.contextmanager
def subnormals_flushed() -> Iterator[None]:
    """Flush subnormals (:func:`flush_subnormals`) inside the block only: the thread's previous setting is
    restored on the way out, so loading or running a policy does not change how the caller's numpy rounds."""
    import torch

    was = _flushing()
    if not was:
        torch.set_flush_denormal(True)
    try:
        yield
    finally:
        if not was:
            torch.set_flush_denormal(False)


def build_env(
    config: SyncConfig,
    n_copies: int,
    seed: int | None,
    frame_stack: int,
    normalize_reward: bool,
    normalize_obs: bool,
    gamma: float,
    training: bool = True,
    vecnormalize_path: str | os.PathLike | None = None,
    frame_diff: bool = False,
    action_scale: float = 1.0,
    error_scaling: Any = None,
    residual: str | None = None,
    scenario: str | None = None,
    residual_recorded: dict[str, Any] | None = None,
):
    """``VecNormalize(VecFrameStack(VecErrorScaling(VecFrameDelta(VecMonitor(QuatSyncVecEnv)))))``; all but the
    innermost two are optional (``error_scaling``: a :class:`train.features.ErrorScaling`, needs ``frame_diff``).
    ``residual`` (:data:`RESIDUAL_BASES`) puts :class:`train.vec_env.VecResidual` with that law right above the
    monitor (``residual_recorded``: the gains of a tuned base, :func:`residual_params`; else those tuned for
    named scenario ``scenario`` now). With ``error_scaling`` the
    learner's correction is scaled by the error scale too, so it fades as the formation settles.

    VecNormalize is outermost (SB3's convention: off-policy algorithms store its
    ``get_original_obs()``, which must have the stacked shape).
    ``training=False`` freezes the statistics and reports raw rewards (for evaluation envs).
    """
    from stable_baselines3.common.vec_env import VecFrameStack, VecMonitor, VecNormalize

    from .vec_env import VecErrorScaling, VecFrameDelta, make_vec_env

    if frame_stack < 1:
        raise ValueError(f"frame_stack must be >= 1, got {frame_stack}")
    if error_scaling is not None and not frame_diff:
        raise ValueError("error scaling needs the frame difference (frame_diff=True)")
    env = VecMonitor(make_vec_env(config, n_copies, seed=seed, action_scale=action_scale))
    if residual is not None:
        from .vec_env import VecResidual

        env = VecResidual(env, residual_base(residual, config, n_copies, scenario, residual_recorded))
    if frame_diff:
        env = VecFrameDelta(env, config.dt)
    if error_scaling is not None:
        env = VecErrorScaling(env, env.unwrapped.layout, error_scaling)
    if frame_stack > 1:
        env = VecFrameStack(env, n_stack=frame_stack)
    if vecnormalize_path is not None:
        env = VecNormalize.load(str(vecnormalize_path), env)
        env.training = training
        if not training:
            env.norm_reward = False
    elif normalize_reward or normalize_obs:
        env = VecNormalize(
            env,
            training=training,
            norm_obs=normalize_obs,
            norm_reward=normalize_reward and training,
            gamma=gamma,
            clip_obs=10.0,
        )
    return env


def ensure_runs_root(path: str | os.PathLike) -> Path:
    p = Path(path)
    p.mkdir(parents=True, exist_ok=True)
    return p

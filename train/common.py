"""Shared helpers of the training scripts: Args parsing, run folders, env stacks, policy loading.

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

import argparse
import dataclasses
import datetime as _dt
import json
import math
import os
import re
import warnings
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from quatsync_env.config import SyncConfig
from quatsync_env.scenarios import SCENARIOS, make_scenario

from .atomic import write_atomic
from .features import error_scaled, scaled_action

# ----------------------------------------------------------------------------------------------
# Args dataclass -> argparse


def _parse_bool(s: str) -> bool:
    v = s.strip().lower()
    if v in ("1", "true", "yes", "y", "on"):
        return True
    if v in ("0", "false", "no", "n", "off"):
        return False
    raise argparse.ArgumentTypeError(f"expected a boolean, got {s!r}")


class _HelpFormatter(argparse.ArgumentDefaultsHelpFormatter, argparse.RawDescriptionHelpFormatter):
    """Defaults in the flag help; the description (a module docstring) keeps its paragraphs."""


def _parse_int(s: str) -> int:
    """An integer count, also written ``2e6`` or ``2_000_000``."""
    try:
        return int(s.replace("_", ""))
    except ValueError:
        pass
    try:
        v = float(s.replace("_", ""))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {s!r}") from None
    if not (v == v and abs(v) != float("inf") and v.is_integer()):
        raise argparse.ArgumentTypeError(f"expected an integer, got {s!r}")
    return int(v)


def scenario_lines() -> str:
    """``name: first line of its docstring`` for every named scenario."""
    out = []
    for name, fn in SCENARIOS.items():
        doc = " ".join((fn.__doc__ or "").split("\n\n")[0].split())
        out.append(f"  {name}: {doc}")
    return "\n".join(out)


class _ListScenarios(argparse.Action):
    def __init__(self, option_strings, dest, **kwargs):
        super().__init__(option_strings, dest, nargs=0, default=argparse.SUPPRESS, **kwargs)

    def __call__(self, parser, namespace, values, option_string=None):
        print(scenario_lines())
        parser.exit()


def build_parser(args_cls: type, description: str) -> argparse.ArgumentParser:
    """An argparse parser from a CleanRL-style ``Args`` dataclass: field ``foo_bar`` -> ``--foo-bar``;
    the docstring attribute comments are not available at runtime, so help text comes from
    ``field(metadata={"help": ...})``."""
    p = argparse.ArgumentParser(
        description=description, formatter_class=_HelpFormatter, epilog="scenarios:\n" + scenario_lines()
    )
    p.add_argument("--list-scenarios", action=_ListScenarios, help="print the scenario names and descriptions")
    for f in dataclasses.fields(args_cls):
        flag = "--" + f.name.replace("_", "-")
        help_ = f.metadata.get("help", "")
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()  # type: ignore[misc]
        kind = f.type if isinstance(f.type, str) else getattr(f.type, "__name__", str(f.type))
        if kind == "bool":
            p.add_argument(flag, type=_parse_bool, nargs="?", const=True, default=default, help=help_)
        elif kind == "int":
            p.add_argument(flag, type=_parse_int, default=default, help=help_)
        elif kind == "float":
            p.add_argument(flag, type=float, default=default, help=help_)
        elif kind.startswith("list"):
            p.add_argument(flag, nargs="*", default=list(default), help=help_)
        elif kind in ("str | None", "Optional[str]"):
            p.add_argument(flag, type=str, default=default, help=help_)
        elif kind in ("int | None", "Optional[int]"):
            p.add_argument(flag, type=_parse_int, default=default, help=help_)
        else:
            p.add_argument(flag, type=str, default=default, help=help_)
    return p


def parse_args(args_cls: type, argv: list[str] | None, description: str, validate: Any = None):
    """Parse ``argv`` into ``args_cls``; ``validate(args)`` raising ``ValueError`` becomes a usage error
    (the parser's usage line and the message, exit status 2), as a bad type does."""
    parser = build_parser(args_cls, description)
    ns = parser.parse_args(argv)
    if validate is not None:
        try:
            validate(args_cls(**vars(ns)))
        except (ValueError, TypeError) as e:  # TypeError: an unknown SyncConfig key in --override
            parser.error(str(e))
    return args_cls(**vars(ns))


# ----------------------------------------------------------------------------------------------
# scenario overrides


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


def resumed_args(args: Any, algo: str, keep: set[str]) -> tuple[Any, SyncConfig]:
    """``args`` with the settings of the run folder ``args.resume`` (except the fields in ``keep``: budget and
    bookkeeping), and that run's SyncConfig. Raises if the folder is a run of another algorithm."""
    meta = read_config_json(args.resume)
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
    member failing its CRC, or no ``data`` / ``policy.pth`` member."""
    try:
        with zipfile.ZipFile(path) as zf:
            bad = zf.testzip()
            names = set(zf.namelist())
    except (zipfile.BadZipFile, OSError, EOFError) as e:
        return f"{type(e).__name__}: {e}"
    if bad is not None:
        return f"member {bad!r} fails its CRC check"
    missing = {"data", "policy.pth"} - names
    if missing:
        return f"missing {sorted(missing)}"
    return None


# ----------------------------------------------------------------------------------------------
# frame difference (shared by VecFrameDelta, LoadedPolicy and the RLlib env)


def frame_delta_space(space: Any, dt: float) -> Any:
    """The Box of ``[o_t, (o_t - o_{t-1}) / dt]`` for observations in ``space`` (a Box)."""
    import gymnasium

    if not dt > 0:
        raise ValueError(f"dt must be positive, got {dt!r}")
    span = (space.high - space.low) / dt
    low = np.concatenate((space.low, -span)).astype(np.float32)
    high = np.concatenate((space.high, span)).astype(np.float32)
    return gymnasium.spaces.Box(low, high, dtype=np.float32)


def with_frame_delta(obs: NDArray, prev: NDArray, dt: float) -> NDArray:
    """``[o_t, (o_t - o_{t-1}) / dt]`` along the last axis, float32 (``prev = obs`` gives a zero delta)."""
    return np.concatenate((obs, (obs - prev) / np.float32(dt)), axis=-1).astype(np.float32)


# ----------------------------------------------------------------------------------------------
# env stacks


RESIDUAL_BASES = ("paper",)


def residual_base(name: str, config: SyncConfig, n_envs: int):
    """The analytic law under a residual policy: ``"paper"``, the velocity-free controller with the scenario's gains."""
    if name not in RESIDUAL_BASES:
        raise ValueError(f"residual must be one of {RESIDUAL_BASES} or None, got {name!r}")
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


def set_torch_threads(n: int) -> None:
    """``torch.set_num_threads(n)`` (n > 0) and flush subnormal floats to zero (:func:`flush_subnormals`)."""
    import torch

    if n > 0:
        torch.set_num_threads(n)
    flush_subnormals()


def flush_subnormals() -> None:
    """Make torch flush subnormal floats to zero on the CPU.

    Near synchronisation a policy's inputs and hidden activations can reach float32 subnormals (below
    1.2e-38), where the CPU's slow path makes a ``linear``/``tanh`` call cost milliseconds. Rounding
    them to zero changes no action measurably (1e-39 contributes nothing next to O(1) features).
    """
    import torch

    torch.set_flush_denormal(True)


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
):
    """``VecNormalize(VecFrameStack(VecErrorScaling(VecFrameDelta(VecMonitor(QuatSyncVecEnv)))))``; all but the
    innermost two are optional (``error_scaling``: a :class:`train.features.ErrorScaling`, needs ``frame_diff``).
    ``residual="paper"`` puts :class:`train.vec_env.VecResidual` with the paper's law right above the monitor.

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

        env = VecResidual(env, residual_base(residual, config, n_copies))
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


# ----------------------------------------------------------------------------------------------
# loading a trained policy for batched evaluation


class LoadedPolicy:
    """A trained SB3 policy from a run folder, acting on raw simulator observations (B, N, obs_dim).

    Applies the run's frame stack and observation normalisation (frozen VecNormalize statistics)
    exactly as ``VecFrameStack`` + ``VecNormalize`` do (zeros before the first frame), and carries
    the LSTM state of a recurrent policy, and the run's error scaling (:mod:`train.features`).
    Deterministic actions (the Gaussian mean, clipped to [-1, 1]).

    ``torch_threads`` (default 1) is applied with :func:`set_torch_threads`, which also flushes
    subnormals (None leaves torch's settings alone).
    """

    def __init__(
        self,
        run_dir: str | os.PathLike,
        which: str = "best",
        n_envs: int = 1,
        device: str = "cpu",
        n_agents: int | None = None,
        torch_threads: int | None = 1,
    ):
        self.run_dir = Path(run_dir)
        if torch_threads is not None:
            # one thread: a small MLP on a few hundred rows is fastest so, and on a loaded 2-core machine
            # torch's default (one thread per core) made each linear/tanh call 10-20x slower (spinning threads)
            set_torch_threads(int(torch_threads))
        meta = read_config_json(self.run_dir)
        self.meta = meta
        self.algo = meta["algo"]
        args = meta["args"]
        self.frame_stack = int(args.get("frame_stack", 1))
        self.recurrent = bool(args.get("recurrent", False))
        self.frame_diff = bool(args.get("frame_diff", False))
        self.action_scale = float(args.get("action_scale", 1.0))
        self.error_scaling = error_scaling_of(args)
        self.config = SyncConfig.from_dict(meta["sync_config"])
        from quatsync_env.core import ObsLayout

        self.layout = ObsLayout.from_config(self.config)
        self.residual = args.get("residual")
        # one shared per-agent policy: it can drive another network size with the same observation layout
        self.n_agents = self.config.n_agents if n_agents is None else int(n_agents)
        self.n_envs = n_envs
        self._base = None
        if self.residual is not None:
            if self.n_agents != self.config.n_agents:
                raise ValueError(
                    f"residual model {str(self.run_dir)!r} drives the paper's law of its own "
                    f"{self.config.n_agents}-agent scenario, not {self.n_agents} agents"
                )
            self._base = residual_base(self.residual, self.config, n_envs)
        model_path, vn_path = self._pick(which)
        self.model_path = model_path
        cls = self._algo_class()
        flush_subnormals()
        self.model = cls.load(str(model_path), device=device)
        self.obs_rms = None
        self.clip_obs = 10.0
        self.epsilon = 1e-8
        if vn_path is not None:
            import pickle

            with open(vn_path, "rb") as fh:
                vn = pickle.load(fh)
            if vn.norm_obs:
                self.obs_rms = vn.obs_rms
                self.clip_obs = vn.clip_obs
                self.epsilon = vn.epsilon
        self.reset()

    def _algo_class(self):
        if self.algo == "ppo" and self.recurrent:
            from sb3_contrib import RecurrentPPO

            return RecurrentPPO
        if self.algo == "ppo":
            from stable_baselines3 import PPO

            return PPO
        if self.algo == "sac":
            from stable_baselines3 import SAC

            return SAC
        raise ValueError(f"unknown algo {self.algo!r} in {self.run_dir}/config.json")

    def _pick(self, which: str) -> tuple[Path, Path | None]:
        d = self.run_dir
        cands = {
            "best": (d / "best_model.zip", d / "best_vecnormalize.pkl"),
            "final": (d / "final_model.zip", d / "vecnormalize.pkl"),
            "pretrained": (d / "pretrained_model.zip", d / "no_vecnormalize"),
        }
        if which not in cands:
            raise ValueError(f"which must be 'best', 'final' or 'pretrained', got {which!r}")
        if which == "pretrained" and not cands[which][0].is_file():
            raise ValueError(f"{str(d)!r} has no pretrained_model.zip (trained without --pretrain)")
        order = [which] + [k for k in ("best", "final") if k != which]
        for k in order:
            m, v = cands[k]
            if m.is_file():
                return m, (v if v.is_file() else None)
        m, v, _ = latest_checkpoint(d)
        return m, v

    def reset(self, env_indices: NDArray | None = None) -> None:
        """Start new episodes (all copies by default): clears the frame stack and LSTM state."""
        n = self.n_envs * self.n_agents
        frame = self.model.observation_space.shape[0] // self.frame_stack  # one (delta-augmented) frame
        obs_dim = frame // 2 if self.frame_diff else frame
        if self.error_scaling is not None:
            obs_dim = self.layout.dim
        if getattr(self, "_base", None) is not None:
            self._base.reset(env_indices)
        if env_indices is None or not hasattr(self, "_stack"):
            self._stack = np.zeros((n, frame * self.frame_stack), dtype=np.float32)
            self._prev = np.zeros((n, obs_dim), dtype=np.float32)
            self._starts = np.ones(n, dtype=bool)
            self._lstm = None
        else:
            slots = (np.asarray(env_indices)[:, None] * self.n_agents + np.arange(self.n_agents)).ravel()
            self._stack[slots] = 0.0
            self._starts[slots] = True
        self.obs_dim = obs_dim

    def _normalize(self, obs: NDArray) -> NDArray:
        if self.obs_rms is None:
            return obs
        out = np.clip(
            (obs - self.obs_rms.mean) / np.sqrt(self.obs_rms.var + self.epsilon), -self.clip_obs, self.clip_obs
        )
        return out.astype(np.float32)

    def act_batch(self, obs: NDArray) -> NDArray:
        """(B, N, obs_dim) raw observations -> (B, N, 3) actions in [-1, 1]."""
        B, N, d = obs.shape
        if B != self.n_envs or N != self.n_agents or d != self.obs_dim:
            raise ValueError(f"obs must have shape ({self.n_envs}, {self.n_agents}, {self.obs_dim}), got {obs.shape}")
        flat = obs.reshape(B * N, d).astype(np.float32)
        if self.frame_diff:
            prev = np.where(self._starts[:, None], flat, self._prev)
            self._prev = flat
            flat = with_frame_delta(flat, prev, self.config.dt)
        scale = None
        if self.error_scaling is not None:
            flat, scale = error_scaled(flat, self.layout, self.error_scaling)
        if self.frame_stack > 1:
            f = flat.shape[-1]
            self._stack[:, :-f] = self._stack[:, f:]
            self._stack[:, -f:] = flat
            flat = self._stack
        x = self._normalize(flat)
        if self.recurrent:
            act, self._lstm = self.model.predict(x, state=self._lstm, episode_start=self._starts, deterministic=True)
        else:
            act, _ = self.model.predict(x, deterministic=True)
        self._starts[:] = False
        act = np.clip(act, -1.0, 1.0)
        if scale is not None:
            act = scaled_action(act, scale, self.error_scaling)
        act = act.reshape(B, N, 3)
        if self._base is not None:
            act = np.clip(self._base.act_batch(obs) + act, -1.0, 1.0)
        return self.action_scale * act


def ensure_runs_root(path: str | os.PathLike) -> Path:
    p = Path(path)
    p.mkdir(parents=True, exist_ok=True)
    return p

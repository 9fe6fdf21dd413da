"""A trained :mod:`train.rllib` policy, loaded without Ray, and its evaluation against the analytic laws.

:class:`RLlibPolicy` has ``reset()`` / ``act_batch(obs (B, N, obs_dim)) -> (B, N, 3)``, the interface of
:func:`train.evaluate.rollout`; :func:`evaluate` is ``python -m train.rllib --evaluate RUN``. Loading needs
numpy only (no Ray, no torch): an RLlib checkpoint stores its RLModule's weights as a pickle of numpy arrays
(``learner_group/learner/rl_module/<module>/module_state.pkl``), read here with an unpickler that admits
numpy arrays and nothing else, and the actor's MLP is evaluated in numpy. So ``train.compare --models RUN``
takes an RLlib run folder in the main environment, where Ray is not installed. ``tests/test_rllib.py``
checks these actions equal RLlib's own ``RLModule.forward_inference``.
"""

from __future__ import annotations

import json
import os
import pickle
import re
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from quatsync_env.config import SyncConfig
from quatsync_env.core import Simulator

from . import common, features
from .atomic import write_atomic

ALGO = common.RLLIB_ALGO
POLICY_ID = "shared"  # the RLModule of --sampler multi_agent
VECTOR_POLICY_ID = "default_policy"  # RLlib's single-agent module id (ray.rllib.core.DEFAULT_MODULE_ID)
MODULE_DIR = Path("learner_group", "learner", "rl_module")
"""Where an RLlib algorithm checkpoint keeps its RLModules (one folder per module id)."""


def latest_rllib_checkpoint(run_dir: str | os.PathLike) -> tuple[Path, int]:
    """The newest ``checkpoints/ckpt_<n>_steps/`` folder of a run: (path, n)."""
    ck = Path(run_dir) / "checkpoints"
    found = []
    for p in ck.glob("ckpt_*_steps") if ck.is_dir() else []:
        m = re.fullmatch(r"ckpt_(\d+)_steps", p.name)
        if m and p.is_dir():
            found.append((int(m.group(1)), p))
    if not found:
        raise ValueError(f"no checkpoint in {str(ck)!r}; nothing to resume")
    n, path = max(found)
    return path, n


def checkpoint_of(run_dir: str | os.PathLike, which: str | None = "final") -> Path:
    """The algorithm checkpoint folder of model ``which`` of an RLlib run: ``final`` (the end of training,
    ``final/``; also what ``None`` names) or ``latest`` (the newest ``checkpoints/ckpt_<n>_steps/``).
    A named model that is missing is a ``ValueError`` saying what the run has, never another model in its
    place; ``best`` and ``pretrained`` are refused (an RLlib run has no periodic evaluation and no clone)."""
    d = Path(run_dir)
    if which is None:
        which = "final"
    if which not in ("final", "latest"):
        raise ValueError(
            f"model {str(d)}::{which}: an RLlib run has only its final model ('final', what the run folder alone "
            "names) and its checkpoints ('latest'); it has no periodic evaluation to pick a best model from"
        )
    if which == "latest":
        return latest_rllib_checkpoint(d)[0]
    final = d / "final"
    if not final.is_dir():
        try:
            have = f"its newest checkpoint is {latest_rllib_checkpoint(d)[0]} (python -m train.rllib --resume {d})"
        except ValueError:
            have = "it has no checkpoint either"
        raise ValueError(f"model {str(d)}::final: {str(final)!r} is missing (training was interrupted?); {have}")
    return final


def module_state_file(ckpt: str | os.PathLike) -> Path:
    """The ``module_state.pkl`` of the trained RLModule in an algorithm checkpoint folder (``default_policy``
    of the vector sampler or ``shared`` of the multi-agent one); ``ValueError`` if there is none."""
    base = Path(ckpt) / MODULE_DIR
    for module_id in (VECTOR_POLICY_ID, POLICY_ID):
        f = base / module_id / "module_state.pkl"
        if f.is_file():
            return f
    raise ValueError(
        f"{str(ckpt)!r} holds no RLModule {VECTOR_POLICY_ID!r} or {POLICY_ID!r} (no {base}/<id>/module_state.pkl)"
    )


class _NumpyOnly(pickle.Unpickler):
    """Unpickles dicts of numpy arrays and refuses any other class (a module state is nothing else)."""

    _ALLOWED = {
        ("numpy", "ndarray"),
        ("numpy", "dtype"),
        ("numpy.core.multiarray", "_reconstruct"),
        ("numpy._core.multiarray", "_reconstruct"),
        ("numpy.core.multiarray", "scalar"),
        ("numpy._core.multiarray", "scalar"),
        ("numpy._core.numeric", "_frombuffer"),
        ("numpy.core.numeric", "_frombuffer"),
        ("collections", "OrderedDict"),
    }

    def find_class(self, module: str, name: str) -> Any:
        if (module, name) not in self._ALLOWED:
            raise pickle.UnpicklingError(f"a module state holds numpy arrays only, not {module}.{name}")
        return super().find_class(module, name)


def load_module_state(path: str | os.PathLike) -> dict[str, NDArray]:
    """The weights of an RLModule checkpoint file (``module_state.pkl``): parameter name -> numpy array."""
    try:
        with open(path, "rb") as fh:
            state = _NumpyOnly(fh).load()
    except (pickle.UnpicklingError, EOFError, ValueError, AttributeError) as e:
        raise ValueError(f"RLModule state {str(path)!r} cannot be loaded: {e}") from None
    if not isinstance(state, dict) or not all(isinstance(v, np.ndarray) for v in state.values()):
        raise ValueError(f"RLModule state {str(path)!r} is not a dict of numpy arrays")
    return state


def _linear_layers(state: dict[str, NDArray], prefix: str) -> list[tuple[NDArray, NDArray]]:
    """The ``(weight, bias)`` pairs of the torch ``Sequential`` whose parameters start with ``prefix``, in order."""
    idx = sorted(int(m.group(1)) for k in state if (m := re.fullmatch(re.escape(prefix) + r"(\d+)\.weight", k)))
    return [
        (state[f"{prefix}{i}.weight"].astype(np.float32), state[f"{prefix}{i}.bias"].astype(np.float32)) for i in idx
    ]


class ActorMLP:
    """The Gaussian mean of RLlib's default PPO module (``DefaultPPOTorchRLModule``, separate actor and critic
    encoders, ``fcnet_activation="tanh"``, no head hidden layers, ``free_log_std``): ``tanh`` after every actor
    encoder layer (``encoder.actor_encoder.net.mlp``), then the linear head ``pi.net.mlp``; in numpy."""

    def __init__(self, state: dict[str, NDArray], source: str = "the module state"):
        self.encoder = _linear_layers(state, "encoder.actor_encoder.net.mlp.")
        self.head = _linear_layers(state, "pi.net.mlp.")
        if not self.encoder or len(self.head) != 1 or "pi.log_std" not in state:
            raise ValueError(
                f"{source} is not the actor of train.rllib's PPO module (separate actor encoder, one linear head, "
                f"a free log std); its parameters: {sorted(state)}"
            )
        self.obs_dim = self.encoder[0][0].shape[1]
        self.act_dim = self.head[0][0].shape[0]

    def __call__(self, x: NDArray) -> NDArray:
        h = x.astype(np.float32)
        for w, b in self.encoder:
            h = np.tanh(h @ w.T + b)
        w, b = self.head[0]
        return h @ w.T + b


class RLlibPolicy:
    """A trained :mod:`train.rllib` policy from a run folder, acting on raw simulator observations.

    ``act_batch(obs (B, N, obs_dim)) -> (B, N, 3)``: the Gaussian mean of the shared RLModule, clipped
    to [-1, 1], with the run's frame difference applied per copy (zero delta after ``reset``).
    ``which="final"`` (the end of training; ``None`` names it too) or ``"latest"`` (the newest checkpoint);
    see :func:`checkpoint_of`. The attributes ``frame_stack``, ``recurrent`` and ``action_scale`` mirror
    :class:`train.policy.LoadedPolicy`'s, ``meta`` is the run's ``config.json``. Needs no Ray.
    """

    def __init__(
        self, run_dir: str | os.PathLike, which: str | None = "final", n_envs: int = 1, n_agents: int | None = None
    ):
        self.run_dir = Path(run_dir)
        self.meta = common.read_config_json(self.run_dir)
        if self.meta["algo"] != ALGO:
            raise ValueError(f"{str(run_dir)!r} is a {self.meta['algo']} run, not {ALGO}")
        if isinstance(n_envs, bool) or not isinstance(n_envs, (int, np.integer)) or n_envs < 1:
            raise ValueError(f"n_envs must be a positive integer, got {n_envs!r}")
        self.algo = ALGO
        self.which = "final" if which is None else which
        self.config = SyncConfig.from_dict(self.meta["sync_config"])
        self.frame_diff = bool(self.meta["args"].get("frame_diff", True))
        self.frame_stack, self.recurrent, self.action_scale = 1, False, 1.0
        self.n_agents = self.config.n_agents if n_agents is None else int(n_agents)
        self.n_envs = int(n_envs)
        ckpt = checkpoint_of(self.run_dir, self.which)
        self.model_path = ckpt
        """The algorithm checkpoint folder loaded."""
        self.state_file = module_state_file(ckpt)
        self.actor = ActorMLP(load_module_state(self.state_file), str(self.state_file))
        self.obs_dim = Simulator(self.config, 1).obs_dim
        want = self.obs_dim * (2 if self.frame_diff else 1)
        if self.actor.obs_dim != want or self.actor.act_dim != 3:
            raise ValueError(
                f"{str(self.state_file)!r} maps {self.actor.obs_dim} inputs to {self.actor.act_dim} outputs; the "
                f"run's scenario needs {want} -> 3"
            )
        self.spec = f"{self.run_dir}::{self.which} ({ckpt})"
        self.reset()

    def reset(self, env_indices: NDArray | None = None) -> None:
        """Start new episodes (all copies by default): the next frame difference is zero."""
        if env_indices is None or not hasattr(self, "_starts"):
            self._prev = np.zeros((self.n_envs, self.n_agents, self.obs_dim), dtype=np.float32)
            self._starts = np.ones(self.n_envs, dtype=bool)
        else:
            self._starts[np.asarray(env_indices)] = True

    def act_batch(self, obs: NDArray) -> NDArray:
        """(B, N, obs_dim) raw observations -> (B, N, 3) actions in [-1, 1]."""
        B, N, d = obs.shape
        if B != self.n_envs or N != self.n_agents or d != self.obs_dim:
            raise ValueError(f"obs must have shape ({self.n_envs}, {self.n_agents}, {self.obs_dim}), got {obs.shape}")
        x = obs.astype(np.float32)
        if self.frame_diff:
            prev = np.where(self._starts[:, None, None], x, self._prev)
            self._prev = x
            x = features.with_frame_delta(x, prev, self.config.dt)
        self._starts[:] = False
        mean = self.actor(x.reshape(B * N, -1))
        return np.clip(mean, -1.0, 1.0).reshape(B, N, 3).astype(np.float64)


def evaluate(run_dir: str | os.PathLike, episodes: int, seed: int, which: str = "final") -> list[dict[str, Any]]:
    """The run's policy and the analytic rivals of :mod:`train.compare` (the paper's law, both differentiated
    laws, the slew law, zero torque, and the plant-limit row first) on the same ``episodes`` full-length
    episodes (the run's ``max_steps`` override and precision term are dropped), ranked by
    :mod:`train.evaluate`. Prints its table; writes ``eval_<which>_<episodes>x_seed<seed>.md`` and ``.json``
    into the run folder, or, when an evaluation of that name is there already, ``..._2``, ``..._3``, ... (never
    overwritten; the names are chosen, and the folder checked writable, before any rollout)."""
    from . import compare
    from . import evaluate as ev

    stem = evaluation_stem(run_dir, which, episodes, seed)

    pol = RLlibPolicy(run_dir, which=which, n_envs=episodes)
    config = pol.config.replace(max_steps=None, w_precision=0.0)
    cargs = compare.Args(episodes=episodes, seed=seed, include_rate_reference=False, reps=1000, plots=False)
    rows, _ = compare.evaluate_scenario(config, {}, {}, cargs)
    by = {r["policy"]: r for r in rows}
    r_base, r_zero = by[compare.BASELINE]["mean_return"], by[compare.ZERO]["mean_return"]
    row = {
        "policy": f"{pol.run_dir.name} [{pol.model_path.name}]",
        **ev.aggregate(ev.pool([ev.rollout(pol, config, episodes, seed)]), reps=1000),
    }
    row["score"] = (row["mean_return"] - r_zero) / (r_base - r_zero) if r_base != r_zero else float("nan")
    row.update(seeds=1, note=f"RLlib PPO, {pol.model_path}")
    bounds = [r for r in rows if r.get("kind") == "bound"]  # the plant limit: first, unranked
    rows = [*bounds, *ev.rank([*(r for r in rows if r.get("kind") != "bound"), row])]
    table = compare.markdown_table(rows)
    head = f"{episodes} episodes of {config.horizon * config.dt:g} s, seed {seed}, {pol.model_path}"
    data = {"checkpoint": str(pol.model_path), "episodes": episodes, "seed": seed, "rows": rows}
    write_atomic(stem.with_name(stem.name + ".json"), lambda fh: json.dump(data, fh, indent=2), overwrite=False)
    write_atomic(stem.with_name(stem.name + ".md"), lambda fh: fh.write(f"{head}\n\n{table}\n"), overwrite=False)
    print(table)
    print(f"[rllib] evaluation written to {stem}.md and .json")
    return rows


def evaluation_stem(run_dir: str | os.PathLike, which: str, episodes: int, seed: int) -> Path:
    """The path (without suffix) of a new evaluation of ``run_dir``: ``eval_<which>_<episodes>x_seed<seed>``, or
    with ``_2``, ``_3``, ... when that one exists (said on stdout). ``PermissionError`` if the folder is not
    writable, ``FileNotFoundError`` if it does not exist: both before any rollout."""
    folder = Path(run_dir)
    if not folder.is_dir():
        raise FileNotFoundError(f"run folder {str(folder)!r} does not exist")
    if not os.access(folder, os.W_OK | os.X_OK):
        raise PermissionError(f"run folder {str(folder)!r} is not writable: the evaluation could not be saved")
    base = f"eval_{which}_{episodes}x_seed{seed}"
    stem, k = folder / base, 1
    while any((folder / f"{stem.name}{ext}").exists() for ext in (".md", ".json")):
        k += 1
        stem = folder / f"{base}_{k}"
    if k > 1:
        print(f"[rllib] {base}.md exists: this evaluation goes to {stem.name}.md (nothing is overwritten)")
    return stem

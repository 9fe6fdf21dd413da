"""A trained :mod:`train.rllib` policy, loaded without a Ray cluster, and its evaluation against the analytic laws.

:class:`RLlibPolicy` has ``reset()`` / ``act_batch(obs (B, N, obs_dim)) -> (B, N, 3)``, the interface of
:func:`train.evaluate.rollout`; :func:`evaluate` is ``python -m train.rllib --evaluate RUN``. Needs the
``rllib`` extra (its own virtual environment, see :mod:`train.rllib`).
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from quatsync_env.config import SyncConfig
from quatsync_env.core import Simulator

from . import common, features
from .atomic import write_atomic
from .rllib import ALGO, POLICY_ID, latest_rllib_checkpoint


class RLlibPolicy:
    """A trained :mod:`train.rllib` policy from a run folder, acting on raw simulator observations.

    ``act_batch(obs (B, N, obs_dim)) -> (B, N, 3)``: the Gaussian mean of the shared RLModule, clipped
    to [-1, 1], with the run's frame difference applied per copy (zero delta after ``reset``).
    ``which="final"`` (the end of training) or ``"latest"`` (the newest checkpoint); ``"final"`` falls
    back to the newest checkpoint when the run was interrupted. ``"best"`` (``train.compare``'s default)
    means ``"final"``: RLlib runs have no periodic evaluation to pick a best model from. The attributes
    ``frame_stack``, ``recurrent`` and ``action_scale`` mirror :class:`train.policy.LoadedPolicy`'s.
    Loads only the RLModule (torch), no Ray cluster.
    """

    def __init__(self, run_dir: str | os.PathLike, which: str = "final", n_envs: int = 1, n_agents: int | None = None):
        if which not in ("final", "latest", "best"):
            raise ValueError(f"which must be 'final', 'latest' or 'best', got {which!r}")
        self.run_dir = Path(run_dir)
        self.meta = common.read_config_json(self.run_dir)
        if self.meta["algo"] != ALGO:
            raise ValueError(f"{str(run_dir)!r} is a {self.meta['algo']} run, not {ALGO}")
        self.algo = ALGO
        self.config = SyncConfig.from_dict(self.meta["sync_config"])
        self.frame_diff = bool(self.meta["args"].get("frame_diff", True))
        self.frame_stack, self.recurrent, self.action_scale = 1, False, 1.0
        self.n_agents = self.config.n_agents if n_agents is None else int(n_agents)
        self.n_envs = int(n_envs)
        final = self.run_dir / "final"
        ckpt = final if which != "latest" and final.is_dir() else latest_rllib_checkpoint(self.run_dir)[0]
        self.model_path = ckpt
        from ray.rllib.core import COMPONENT_LEARNER, COMPONENT_LEARNER_GROUP, COMPONENT_RL_MODULE
        from ray.rllib.core.rl_module.rl_module import RLModule

        module_dir = ckpt / COMPONENT_LEARNER_GROUP / COMPONENT_LEARNER / COMPONENT_RL_MODULE / POLICY_ID
        if not module_dir.is_dir():
            raise ValueError(f"{str(ckpt)!r} holds no RLModule {POLICY_ID!r} ({module_dir} is missing)")
        self.module = RLModule.from_checkpoint(str(module_dir))
        self.obs_dim = Simulator(self.config, 1).obs_dim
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
        import torch
        from ray.rllib.core.columns import Columns

        B, N, d = obs.shape
        if B != self.n_envs or N != self.n_agents or d != self.obs_dim:
            raise ValueError(f"obs must have shape ({self.n_envs}, {self.n_agents}, {self.obs_dim}), got {obs.shape}")
        x = obs.astype(np.float32)
        if self.frame_diff:
            prev = np.where(self._starts[:, None, None], x, self._prev)
            self._prev = x
            x = features.with_frame_delta(x, prev, self.config.dt)
        self._starts[:] = False
        with torch.no_grad():
            out = self.module.forward_inference({Columns.OBS: torch.from_numpy(x.reshape(B * N, -1))})
        mean = out[Columns.ACTION_DIST_INPUTS][:, :3].numpy()  # diagonal Gaussian: [mean, log_std]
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

    common.set_torch_threads(1)  # one thread is several times faster at these batch sizes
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

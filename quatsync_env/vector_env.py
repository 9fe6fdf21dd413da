"""``QuatSyncVectorEnv``: the native Gymnasium vector env of ``QuatSync-v0``, ``num_envs`` copies of the
centralised env stepped together by one batched :class:`~quatsync_env.core.Simulator`.

``gymnasium.make_vec("QuatSync-v0", num_envs=64)`` builds it (``vectorization_mode="vector_entry_point"``
is the default when a vector entry point exists; ``"sync"`` builds Gymnasium's ``SyncVectorEnv`` of
single envs instead, which returns the same data, more slowly: ``tests/test_vector_env.py`` checks them
equal step by step).

- Observations (num_envs, N * obs_dim) float32, actions (num_envs, 3N), rewards (num_envs,) float64,
  terminations where a body's rate exceeded ``max_rate`` (``infos["termination_reason"] == "max_rate"``
  for those copies), truncations at the episode end, as the single env ``QuatSyncEnv``.
- Seeding as Gymnasium's vector envs: ``reset(seed=s)`` seeds copy ``b`` with ``s + b`` (copy ``b`` is
  then bit-identical to ``gymnasium.make("QuatSync-v0").reset(seed=s + b)``), a list gives one seed per copy.
- ``infos``: the single env's info keys, each a (num_envs,) array with its ``_key`` mask, as
  ``SyncVectorEnv`` builds them.
- Autoreset (``metadata["autoreset_mode"]``, argument ``autoreset_mode``): ``NEXT_STEP`` (default, as
  Gymnasium's own vector envs): the step after a copy terminates or truncates resets it, returning its
  first observation with reward 0 and ignoring its action; ``SAME_STEP``: the ending step already returns
  the next episode's first observation, the last one in ``infos["final_obs"]`` and its info in
  ``infos["final_info"]``; ``DISABLED``: call ``reset(options={"reset_mask": ...})`` yourself.
- Episode length: ``max_steps`` (the env's horizon, default 40 s), and ``max_episode_steps`` which
  ``make_vec`` passes from the registered spec (4000, the default horizon), as the ``TimeLimit`` wrapper
  of ``gymnasium.make`` does: a copy truncates at whichever comes first.
"""

from __future__ import annotations

import functools
from typing import TYPE_CHECKING, Any

import gymnasium
import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space
from numpy.typing import NDArray

from . import pipeline
from .checks import check_action
from .config import SyncConfig
from .core import TERMINATION_REASON, ResetNeededError
from .front_end import check_state_dtype, global_states, json_spec
from .gym_env import QuatSyncEnv

if TYPE_CHECKING:  # matplotlib (render.py's) is imported only when rendering
    from .render import Renderer

AUTORESET_MODES = tuple(m.value for m in AutoresetMode)


# rows of the step's (K, B, N) per-agent output (``reward`` is a view of its first row)
_KERNEL_TERMS = {k: row for row, k in enumerate(pipeline.Rewards._fields) if k != "reward"}


class InfoBatcher:
    """Turns the simulator's info arrays into the vector env's infos: (B, N) arrays summed over agents,
    (B,) arrays as they are (fresh each step), each key with its ``_key`` mask.

    The reward is summed exactly as the single env sums it (same bits). A reduction over the short agent
    axis costs about 30 ns per row and these sums were most of what the vector env adds to the
    simulator's step, so the four reward terms, which the step kernel returns as rows of one (K, B, N)
    array with the reward, are summed by one matrix product instead: equal to rounding (1 ulp), not bit
    for bit. The plan (which key comes from where) is made once, for the info keys of the first step.
    """

    def __init__(self) -> None:
        self._keys: tuple[str, ...] = ()
        self._plan: list[tuple[str, str, int]] = []  # (key, mask key, kernel row or -1 direct or -2 reduce)

    def _make_plan(self, info: dict[str, NDArray], fused: bool) -> None:
        self._keys = tuple(info)
        self._fused = fused
        self._plan = [
            (k, "_" + k, _KERNEL_TERMS[k] if fused and k in _KERNEL_TERMS else (-2 if v.ndim == 2 else -1))
            for k, v in info.items()
        ]

    def __call__(self, reward: NDArray, info: dict[str, NDArray]) -> tuple[NDArray, dict[str, NDArray]]:
        base = reward.base
        # the kernel's outputs are views of one array (checked on one term: the kernel writes all four)
        term = info.get("reward_attitude")
        fused = base is not None and term is not None and term.base is base and base.ndim == 3
        if len(info) != len(self._keys) or fused != self._fused or tuple(info) != self._keys:
            self._make_plan(info, fused)
        if fused:
            assert base is not None  # fused says so
            k_, b_, n_ = base.shape
            total = (base.reshape(k_ * b_, n_) @ _ones(n_)).reshape(k_, b_)
        masks = np.ones((len(info), reward.shape[0]), dtype=bool)  # one allocation, a row per key
        out: dict[str, NDArray] = {}
        add = np.add.reduce
        for j, (k, mk, src) in enumerate(self._plan):
            out[k] = total[src] if src >= 0 else (info[k] if src == -1 else add(info[k], axis=1))
            out[mk] = masks[j]
        return add(reward, axis=1), out


@functools.cache
def _ones(n: int) -> NDArray:
    a = np.ones(n)
    a.setflags(write=False)
    return a


def _drop(infos: dict[str, NDArray], where: NDArray) -> None:
    """Blank the info entries of the copies ``where`` (value 0, mask False) and remove keys no copy has
    left, as ``SyncVectorEnv`` builds infos only from the keys the copies returned."""
    for k in [k for k in infos if not k.startswith("_")]:
        infos[k][where] = None if infos[k].dtype == object else 0  # as SyncVectorEnv fills them
        mask = infos["_" + k]
        mask[where] = False
        if not mask.any():
            del infos[k], infos["_" + k]


class QuatSyncVectorEnv(VectorEnv):
    """``num_envs`` copies of ``QuatSync-v0`` over one batched Simulator (see the module docstring).

    Args:
        num_envs: number of copies.
        config, scenario, **overrides: the scenario, as for ``QuatSyncEnv``.
        render_mode: None or ``"rgb_array"`` (``render()`` returns one frame per copy).
        autoreset_mode: an ``AutoresetMode`` or its value (``"NextStep"``, ``"SameStep"``, ``"Disabled"``).
        max_episode_steps: truncate a copy after this many steps if that comes before ``max_steps``
            (None or -1: no extra limit).
        state_dtype: dtype of :meth:`state`.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 100, "autoreset_mode": AutoresetMode.NEXT_STEP}
    _spec = None

    def __init__(
        self,
        num_envs: int = 1,
        config: SyncConfig | dict[str, Any] | None = None,
        render_mode: str | None = None,
        autoreset_mode: str | AutoresetMode = AutoresetMode.NEXT_STEP,
        max_episode_steps: int | None = None,
        state_dtype: str = "float32",
        scenario: str | None = None,
        **overrides: Any,
    ):
        from .core import Simulator

        if isinstance(num_envs, bool) or not isinstance(num_envs, (int, np.integer)) or num_envs < 1:
            raise ValueError(f"num_envs must be a positive integer, got {num_envs!r}")
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array' for the vector env, got {render_mode!r}")
        try:
            self.autoreset_mode = AutoresetMode(autoreset_mode)
        except ValueError:
            raise ValueError(f"autoreset_mode must be one of {AUTORESET_MODES}, got {autoreset_mode!r}") from None
        if max_episode_steps is not None and (
            isinstance(max_episode_steps, bool)
            or not isinstance(max_episode_steps, (int, np.integer))
            or (max_episode_steps < 1 and max_episode_steps != -1)
        ):
            raise ValueError(f"max_episode_steps must be a positive integer, -1 or None, got {max_episode_steps!r}")
        # the single env validates the config and builds the spaces; its simulator is not used
        single = QuatSyncEnv(config=config, state_dtype=state_dtype, scenario=scenario, **overrides)
        self.config = single.config
        self._state_dtype = check_state_dtype(state_dtype)
        self.num_envs = int(num_envs)
        self.render_mode = render_mode
        self.sim = Simulator(self.config, n_envs=self.num_envs)
        self.n_agents = self.config.n_agents
        self.single_observation_space = single.observation_space
        self.single_action_space = single.action_space
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.metadata = {**type(self).metadata, "render_fps": single.metadata["render_fps"]}
        self.metadata["autoreset_mode"] = self.autoreset_mode
        horizon = self.sim.horizon
        self._time_limit = None if max_episode_steps in (None, -1) else int(max_episode_steps)
        self.episode_steps = horizon if self._time_limit is None else min(horizon, self._time_limit)
        """Steps after which a copy truncates: ``min(max_steps, max_episode_steps)``."""
        self._needs_reset = np.zeros(self.num_envs, dtype=bool)
        self._any_pending = False
        self._batch_infos = InfoBatcher()
        self._renderer: Renderer | None = None
        self._has_reset = False

    @property
    def spec(self):
        """The ``EnvSpec`` ``gymnasium.make_vec`` set, a ``config`` in its kwargs as its JSON-able ``to_dict()``."""
        return self._spec

    @spec.setter
    def spec(self, value) -> None:
        self._spec = json_spec(value)

    # ------------------------------------------------------------------------------------
    def reset(self, *, seed: int | list[int | None] | None = None, options: dict[str, Any] | None = None):
        """Reset every copy, or those of ``options["reset_mask"]`` (bool (num_envs,)); other options as the
        single env's (``quat``, ``omega``, ``quat_d``) apply to every reset copy."""
        options = dict(options) if options else {}
        mask = options.pop("reset_mask", None)
        if mask is None:
            idx = np.arange(self.num_envs)
        else:
            mask = np.asarray(mask)
            if mask.shape != (self.num_envs,) or mask.dtype != np.bool_ or not mask.any():
                raise ValueError(
                    f"options['reset_mask'] must be a bool array of shape ({self.num_envs},) with a True entry, "
                    f"got {mask!r}"
                )
            idx = np.flatnonzero(mask)
        seeds: list[int | None]
        if seed is None or isinstance(seed, (int, np.integer)) and not isinstance(seed, bool):
            seeds = [None] * len(idx) if seed is None else [int(seed) + int(b) for b in idx]
        elif isinstance(seed, (list, tuple, np.ndarray)):
            seeds = list(seed)
            if len(seeds) != self.num_envs:
                raise ValueError(f"a list of seeds must have num_envs={self.num_envs} entries, got {len(seeds)}")
            seeds = [seeds[b] for b in idx]
        else:
            raise ValueError(
                f"seed must be None, a non-negative integer or a list of num_envs={self.num_envs} of them, got {seed!r}"
            )
        opts = options or None
        if mask is None and (seed is None or isinstance(seed, (int, np.integer))):
            obs = self.sim.reset(seed=seed, options=opts)  # copy b seeded seed + b, as Gymnasium does
        else:
            for b, s in zip(idx, seeds, strict=True):
                obs = self.sim.reset(seed=s, env_indices=[int(b)], options=opts)
        self._needs_reset[idx] = False
        self._any_pending = bool(self._needs_reset.any())
        self._has_reset = True
        return self._flat(obs), {}

    def step(self, actions: Any):
        if not self._has_reset:
            raise ResetNeededError("step() called before reset()")
        n = self.n_agents
        # validated before anything changes, on every step (also one that only resets copies), so a
        # refused action leaves the pending resets as they were
        a = check_action("actions", actions, (self.num_envs, 3 * n), finite=False)
        a = self.sim.check_action(a.reshape(self.num_envs, n, 3))  # finite, naming the agent and copy
        if self._any_pending:
            return self._step_with_resets(a)
        obs, reward, truncated, info = self.sim.step(a)
        rewards, infos = self._infos(info, reward)
        terminated, truncated = self._ends(truncated, infos)
        ended = terminated | truncated
        if ended.any():
            obs = self._episode_end(obs, ended, infos)
        return self._flat(obs), rewards, terminated, truncated, infos

    def _ends(self, truncated: NDArray, infos: dict[str, Any]) -> tuple[NDArray, NDArray]:
        """``terminated`` (a body above ``max_rate``, with ``infos["termination_reason"]``) and ``truncated``
        (the simulator's horizon unless terminated, as the single env; ``max_episode_steps`` always, as
        Gymnasium's ``TimeLimit``) of this step."""
        terminated = self.sim.terminated.copy()  # the simulator clears it when a copy is reset
        if terminated.any():
            truncated = truncated & ~terminated
            reason = np.full(self.num_envs, None, dtype=object)
            reason[terminated] = TERMINATION_REASON
            infos["termination_reason"], infos["_termination_reason"] = reason, terminated.copy()
        if self._time_limit is not None and self._time_limit <= self.sim.horizon:
            truncated = truncated | (self.sim.steps >= self._time_limit)
        return terminated, truncated

    def _step_with_resets(self, a: NDArray):
        """A step after some copies ended (``NEXT_STEP``): those copies reset instead of stepping and report
        their first observation, reward 0, no truncation and no info; the others step."""
        pending = self._needs_reset
        if self.autoreset_mode == AutoresetMode.DISABLED:
            raise ResetNeededError(
                f"copies {np.flatnonzero(pending).tolist()} ended; with autoreset_mode DISABLED call "
                "reset(options={'reset_mask': ...}) first"
            )
        if pending.all():  # the usual case: all copies share the horizon, so they end together
            obs = self.sim.reset()
            self._needs_reset = np.zeros(self.num_envs, dtype=bool)
            self._any_pending = False
            zeros = np.zeros(self.num_envs, dtype=bool)
            return self._flat(obs), np.zeros(self.num_envs), zeros, zeros.copy(), {}
        idx = np.flatnonzero(pending)
        rng_states = [self.sim.rngs[b].bit_generator.state for b in idx]  # step draws measurement noise
        obs, reward, truncated, info = self.sim.step(a)
        # the pending resets are dropped only once the step went through (a refused action keeps them)
        self._needs_reset = np.zeros(self.num_envs, dtype=bool)
        self._any_pending = False
        rewards, infos = self._infos(info, reward)
        terminated, truncated = self._ends(truncated, infos)
        for b, st in zip(idx, rng_states, strict=True):  # so the reset draws as if never stepped
            self.sim.rngs[b].bit_generator.state = st
        obs = self.sim.reset(env_indices=idx)
        rewards[idx] = 0.0
        terminated[idx] = False
        truncated[idx] = False
        _drop(infos, pending)
        ended = terminated | truncated
        if ended.any():
            obs = self._episode_end(obs, ended, infos)
        return self._flat(obs), rewards, terminated, truncated, infos

    def _episode_end(self, obs: NDArray, ended: NDArray, infos: dict[str, Any]) -> NDArray:
        """Copies ``ended`` (terminated or truncated): ``SAME_STEP`` resets them now (``final_obs``/
        ``final_info``), the other modes mark them for the next step. Returns the observations to hand out."""
        if self.autoreset_mode != AutoresetMode.SAME_STEP:
            self._needs_reset = ended.copy()
            self._any_pending = True
            return obs
        idx = np.flatnonzero(ended)
        final_obs = np.full(self.num_envs, None, dtype=object)
        last = self._flat(obs[idx])
        for j, b in enumerate(idx):
            final_obs[b] = last[j]
        final_info = {k: v.copy() for k, v in infos.items()}
        _drop(final_info, ~ended)
        _drop(infos, ended)
        infos["final_obs"], infos["_final_obs"] = final_obs, ended.copy()
        infos["final_info"], infos["_final_info"] = final_info, ended.copy()
        return self.sim.reset(env_indices=idx)

    def _infos(self, info: dict[str, NDArray], reward: NDArray) -> tuple[NDArray, dict[str, NDArray]]:
        """The single env's info keys batched, per-agent terms summed over agents, each with its mask."""
        return self._batch_infos(reward, info)

    def _flat(self, obs: NDArray) -> NDArray:
        return obs.reshape(obs.shape[0], -1).astype(np.float32)

    def state(self) -> NDArray:
        """The global state of every copy, (num_envs, state_dim) ((num_envs, 7N) by default), as
        ``QuatSyncEnv.state`` row by row."""
        return global_states(self.sim, self._state_dtype)

    def render(self) -> tuple[NDArray, ...] | None:
        if self.render_mode is None:
            gymnasium.logger.warn("render() called without render_mode; pass render_mode='rgb_array'")
            return None
        from .render import Renderer

        if self._renderer is None:
            self._renderer = Renderer(self.config)
        cfg = self.config
        return tuple(
            self._renderer.draw(
                self.sim.quat[b], self.sim.quat_d[b] if cfg.leader_follower else None, t=self.sim.steps[b] * cfg.dt
            )
            for b in range(self.num_envs)
        )

    def close_extras(self, **kwargs: Any) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

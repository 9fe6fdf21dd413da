"""What the PettingZoo and the Gymnasium front ends share: construction from a config, the global
state, rendering (``human`` and ``rgb_array``) and closing."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

import gymnasium
import numpy as np
from numpy.typing import NDArray

from .config import SyncConfig, apply_overrides
from .core import Simulator
from .pipeline import STATE_FIELDS
from .state import StateField

RENDER_MODES = ["human", "rgb_array"]
STATE_DTYPES = ("float32", "float64")


def resolve_config(config: SyncConfig | Mapping[str, Any] | None, scenario: str | None) -> SyncConfig | None:
    """The base config of a Gymnasium env: ``config`` (a :class:`SyncConfig` or its :meth:`~SyncConfig.to_dict`,
    as a JSON env spec stores it), or the named ``scenario`` (:data:`quatsync_env.scenarios.SCENARIOS`), or None
    (the defaults)."""
    if isinstance(config, Mapping):
        config = SyncConfig.from_dict(config)
    if scenario is not None:
        from .scenarios import make_scenario

        if config is not None:
            raise ValueError(f"pass either config or scenario (got scenario={scenario!r} and a config), not both")
        config = make_scenario(scenario)
    return config


def refuse_frameskip(cls: type, overrides: Mapping[str, Any]) -> None:
    """A ``frameskip`` keyword (TorchRL's ``GymEnv`` passes one to every env it makes) is refused with Python's
    own "unexpected keyword argument" message, which TorchRL reads as: skip frames in the wrapper instead."""
    if "frameskip" in overrides:
        raise TypeError(
            f"{cls.__name__}.__init__() got an unexpected keyword argument 'frameskip' (a quatsync env has one "
            "control period per step; repeat actions in a wrapper, e.g. TorchRL's frame_skip)"
        )


def json_spec(spec: Any) -> Any:
    """``spec`` with a :class:`SyncConfig` in its kwargs replaced by its :meth:`~SyncConfig.to_dict`, so that
    ``env.spec.to_json()`` works for an env made with ``config=`` and ``gymnasium.make(env.spec)`` rebuilds it."""
    config = None if spec is None else spec.kwargs.get("config")
    if isinstance(config, SyncConfig):
        spec = dataclasses.replace(spec, kwargs={**spec.kwargs, "config": config.to_dict()})
    return spec


def check_state_dtype(state_dtype: Any) -> np.dtype:
    """``state_dtype`` as a numpy dtype; ``"float32"`` (the default) or ``"float64"``."""
    if str(state_dtype) not in STATE_DTYPES:  # np.float32, np.dtype("float32") and "float32" all pass
        raise ValueError(f"state_dtype must be one of {STATE_DTYPES}, got {state_dtype!r}")
    return np.dtype(str(state_dtype))


def _global_fields(config: SyncConfig) -> list[StateField]:
    """The state fields in the global state of ``config``, in order."""
    return [f for f in STATE_FIELDS.values() if f.in_global_state and f.active(config)]


def state_space_for(config: SyncConfig, dtype: np.dtype) -> gymnasium.spaces.Box:
    """Bounded global state Box: each field of the global state (:data:`~quatsync_env.pipeline.STATE_FIELDS`)
    flattened in order, within its bound: ``(7N,)`` by default, quaternion components in [-1, 1], rates in
    +-omega_obs_bound."""
    n = config.n_agents
    high = np.concatenate([np.full(n * f.width, f.bound(config)) for f in _global_fields(config)]).astype(dtype)
    return gymnasium.spaces.Box(-high, high, dtype=dtype)


def global_state(sim: Simulator, dtype: np.dtype, b: int = 0) -> NDArray:
    """Copy ``b``'s global state (``[quat (N*4), omega (N*3)]`` by default, as :meth:`Simulator.state`) as a
    fresh ``dtype`` array, clipped to :func:`state_space_for` (rates to ``+-omega_obs_bound``; a unit norm can
    round to 1 + eps); ``sim.state()`` is the unclipped float64 state."""
    return global_states(sim, dtype, slice(b, b + 1))[0]


def global_states(sim: Simulator, dtype: np.dtype, copies: slice | NDArray = slice(None)) -> NDArray:
    """:func:`global_state` of the selected copies (all by default) at once: shape (B', state_dim)."""
    fields = list(zip(_global_fields(sim.config), sim.global_fields(), strict=True))
    rows = np.arange(sim.n_envs)[copies]
    widths = [a[0].size for _, a in fields]
    out = np.empty((rows.shape[0], sum(widths)), dtype=dtype)
    start = 0
    for (f, a), w in zip(fields, widths, strict=True):
        bound = f.bound(sim.config)
        np.clip(a[copies].reshape(-1, w), -bound, bound, out=out[:, start : start + w])
        start += w
    return out


class SimFrontEnd:
    """Mixin of both front ends around a single-copy :class:`Simulator` (``self.sim``)."""

    metadata: dict[str, Any]
    _renderer: Any = None

    def _setup(
        self, config: SyncConfig | None, render_mode: str | None, state_dtype: Any, overrides: dict[str, Any]
    ) -> None:
        self._state_dtype = check_state_dtype(state_dtype)
        self.config = apply_overrides(config, overrides)
        if render_mode is not None and render_mode not in RENDER_MODES:
            raise ValueError(f"render_mode must be None or one of {RENDER_MODES}, got {render_mode!r}")
        self.render_mode = render_mode
        self.sim = Simulator(self.config, n_envs=1)
        self.layout = self.sim.layout
        # one rendered frame per control period plays at real time at 1 / dt frames per second
        self.metadata = {**type(self).metadata, "render_fps": 1.0 / self.config.dt}
        from .render import frame_interval  # render.py imports matplotlib only inside Renderer

        self.render_frame_interval = frame_interval(self.config.dt)
        """Control periods between two frames in ``human`` mode (25 frames per second of simulated time)."""
        self._renderer = None
        self._has_reset = False

    def state(self) -> NDArray:
        """The global state ``[quat (N x 4, scalar last), omega (N x 3)]`` as a new ``state_dtype`` array
        (float32 by default, as torch-based MARL libraries expect), rates clipped to ``+-omega_obs_bound``;
        ``state_dtype="float64"`` keeps full precision. ``self.sim.state()`` is the unclipped float64 state."""
        return global_state(self.sim, self._state_dtype)

    def render(self) -> NDArray | None:
        """``rgb_array``: the current frame, (480, 480, 3) uint8. ``human``: draw it in the window, return None."""
        if self.render_mode is None:
            gymnasium.logger.warn("render() called without render_mode; pass render_mode='rgb_array' or 'human'")
            return None
        return self._draw(pace=False)

    def _draw(self, pace: bool) -> NDArray | None:
        from .render import Renderer

        if self._renderer is None:
            self._renderer = Renderer(self.config, window=self.render_mode == "human")
        cfg = self.config
        return self._renderer.draw(
            self.sim.quat[0],
            self.sim.quat_d[0] if cfg.leader_follower else None,
            t=self.sim.steps[0] * cfg.dt,
            pace=cfg.dt * self.render_frame_interval if pace else None,
        )

    def _human_frame(self) -> None:
        """After reset and step in ``human`` mode: show every ``render_frame_interval``-th state at real time."""
        if self.render_mode == "human" and self.sim.steps[0] % self.render_frame_interval == 0:
            self._draw(pace=True)

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

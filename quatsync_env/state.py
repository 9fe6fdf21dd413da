"""The simulator's state, field by field: what each field holds, how an episode starts it, how a
reset option overrides it and whether it belongs to the global ``state()``.

:data:`~quatsync_env.pipeline.STATE_FIELDS` lists the fields in the order of
:class:`~quatsync_env.pipeline.State`; the simulator allocates, resets and reports every field from
its :class:`StateField` alone, so a stage that adds a state variable declares it here (or in its own
module) and registers it there: the field then shows in ``Simulator.state()``, the front ends'
``state()`` and state space, and ``reset(options={name: ...})`` without other edits.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from . import so3
from .checks import check_omega, check_quaternions

if TYPE_CHECKING:
    from .config import SyncConfig


def _always(config: SyncConfig) -> bool:
    return True


@dataclass(frozen=True)
class StateField:
    """One field of :class:`~quatsync_env.pipeline.State`.

    Attributes:
        name: the field's name (the reset option's key and the simulator's attribute).
        width: entries per agent (``per_agent``: the array is (B, N, width)) or per copy ((B, width)).
        rest: the value of each entry row before the first reset (``width`` numbers).
        initial: ``initial(config, rng)`` the episode's first value of one copy, (N, width) or (width,),
            drawn from the copy's generator; the fields are drawn in their order, so a field's draws
            come after those of the fields before it.
        check: ``check(label, value, config)``: a reset option's value validated (``ValueError`` naming
            ``label``), in the shape of :attr:`initial`'s.
        bound: ``bound(config)``: the global state space's bound on each entry (values are clipped to it).
        active: ``active(config)``: whether the field exists in this scenario; an inactive one is kept at
            :attr:`rest`, is not in the global state, and a reset option for it is refused.
        needs: when the field is active, completing "options[name] is only meaningful ..." (its error).
        stepped: the step writes the field (into a fresh array each step); else the simulator sets it.
        in_global_state: part of ``state()`` (in field order) when active.
    """

    name: str
    width: int
    rest: tuple[float, ...]
    initial: Callable[[SyncConfig, np.random.Generator], NDArray]
    check: Callable[[str, Any, SyncConfig], NDArray]
    bound: Callable[[SyncConfig], float]
    per_agent: bool = True
    active: Callable[[SyncConfig], bool] = _always
    needs: str = ""
    stepped: bool = True
    in_global_state: bool = True

    def shape(self, n_envs: int, config: SyncConfig) -> tuple[int, ...]:
        """The array's shape for ``n_envs`` copies."""
        return (n_envs, config.n_agents, self.width) if self.per_agent else (n_envs, self.width)

    def at_rest(self, n_envs: int, config: SyncConfig) -> NDArray:
        """A new (writable, C-contiguous float64) array of the field's :attr:`rest` value."""
        out = np.empty(self.shape(n_envs, config))
        out[...] = self.rest
        return out


def _initial_quat(config: SyncConfig, rng: np.random.Generator) -> NDArray:
    N = config.n_agents
    if config.init_quat is not None:
        return np.array(config.init_quat)
    if config.init_attitude == "uniform":
        return so3.random_quat(rng, N)
    common = so3.random_quat(rng)
    offsets = so3.random_quat_within(rng, np.deg2rad(config.init_max_angle_deg), N)
    return so3.quat_mul(offsets, common)


def _initial_omega(config: SyncConfig, rng: np.random.Generator) -> NDArray:
    if config.init_omega is not None:
        return np.array(config.init_omega)
    direction = rng.standard_normal((config.n_agents, 3))
    direction /= np.linalg.norm(direction, axis=-1, keepdims=True)
    return direction * (config.init_max_rate * rng.random((config.n_agents, 1)) ** (1.0 / 3.0))


def _initial_quat_d(config: SyncConfig, rng: np.random.Generator) -> NDArray:
    if not config.leader_follower:
        return so3.IDENTITY
    if config.quat_d is not None:
        return config.quat_d
    return so3.random_quat(rng)


QUAT = StateField(
    "quat",
    4,
    rest=tuple(so3.IDENTITY),
    initial=_initial_quat,
    check=lambda label, v, cfg: check_quaternions(label, v, (cfg.n_agents, 4)),
    bound=lambda cfg: 1.0,
)
"""``Q_i`` (B, N, 4), scalar last: each body's attitude (``eq:followersa``)."""

OMEGA = StateField(
    "omega",
    3,
    rest=(0.0, 0.0, 0.0),
    initial=_initial_omega,
    check=lambda label, v, cfg: check_omega(label, v, cfg.n_agents, cfg.max_rate),
    bound=lambda cfg: cfg.omega_obs_bound,
)
"""``omega_i`` (B, N, 3) [rad/s]: each body's rate in body axes (``eq:followersb``)."""

QUAT_D = StateField(
    "quat_d",
    4,
    rest=tuple(so3.IDENTITY),
    initial=_initial_quat_d,
    check=lambda label, v, cfg: check_quaternions(label, v, (4,)),
    bound=lambda cfg: 1.0,
    per_agent=False,
    active=lambda cfg: cfg.leader_follower,
    needs="in mode='leader_follower'",
    stepped=False,
    in_global_state=False,
)
"""``Q_d`` (B, 4): the leader's reference (identity and unused in leaderless mode); moved by
:class:`~quatsync_env.plant.Plant` when ``quat_d_rate`` turns it."""

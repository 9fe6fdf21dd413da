r"""First-order actuator lag (``SyncConfig.actuator_lag`` = ``T`` [s]; 0, the default, is the paper's
instantaneous torque).

Each torque axis follows its command ``u`` (held over the control period) through

    T d tau / dt = u - tau,

whose exact solution over one period of length ``dt`` from ``tau_k`` is
``tau(t_k + s) = u + (tau_k - u) e^{-s / T}``: the zero-order-hold update of the actuator's state is

    tau_{k+1} = u + (tau_k - u) e^{-dt / T},

and the body feels the period's mean torque, held over the period like the command it replaces,

    tau_bar = u + (tau_k - u) (T / dt) (1 - e^{-dt / T}),

so the angular impulse over the period is exact. Both are convex combinations of ``u`` and ``tau_k``,
so the actuator's torque stays within ``+-max_torque`` per axis (the adaptive substeps' bound holds).
A copy that coasts (terminated) feels no torque and its actuator state is zero. The actuator's
torque is a state field, :data:`ACTUATOR_TORQUE`: in the global ``state()`` and the reset option
``actuator_torque`` (N, 3) [N m] (zero at the start of an episode otherwise). The reward's effort
term stays the commanded torque's.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from ._jit import njit
from .checks import check_action
from .state import StateField

if TYPE_CHECKING:
    from .config import SyncConfig


@njit
def actuator_lag(b, p, inp, s, nxt, out):
    """The lag stage for copy ``b`` (module docstring), after the instantaneous actuator: with
    ``p.actuator_lag = T > 0`` [s], replaces ``out.torque`` (B, N, 3) [N m] by the lagged actuator's
    mean torque over the period and writes its state ``nxt.actuator_torque`` from ``s.actuator_torque``
    and the command ``out.command``. Does nothing when ``T = 0``."""
    T = p.actuator_lag
    if T <= 0.0:
        return
    x = -p.dt / T
    decay = math.exp(x)
    mean = math.expm1(x) / x  # (T / dt) (1 - e^{-dt/T}), accurate for T >> dt too
    coast, cmd, torque, state, state_out = inp.coast[b], out.command, out.torque, s.actuator_torque, nxt.actuator_torque
    for i in range(cmd.shape[1]):
        for c in range(3):
            if coast:
                torque[b, i, c] = 0.0
                state_out[b, i, c] = 0.0
            else:
                u = cmd[b, i, c]
                d = state[b, i, c] - u
                torque[b, i, c] = u + d * mean
                state_out[b, i, c] = u + d * decay


def _check_torque(label: str, value: Any, config: SyncConfig) -> NDArray:
    a = check_action(label, value, (config.n_agents, 3))
    worst = float(np.abs(a).max(initial=0.0))
    if worst > config.max_torque:
        raise ValueError(f"{label} must lie within +-max_torque = {config.max_torque:g} N m per axis, got {worst:.6g}")
    return a


ACTUATOR_TORQUE = StateField(
    "actuator_torque",
    3,
    rest=(0.0, 0.0, 0.0),
    initial=lambda cfg, rng: np.zeros((cfg.n_agents, 3)),
    check=_check_torque,
    bound=lambda cfg: cfg.max_torque,
    active=lambda cfg: cfg.actuator_lag > 0.0,
    needs="with actuator_lag > 0",
)
"""``tau_i`` (B, N, 3) [N m]: the lagged actuator's torque at the end of the period (body axes)."""

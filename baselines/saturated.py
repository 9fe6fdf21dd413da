"""A velocity-free slew law for saturated actuators: rate commands shaped by the remaining angle.

The paper's law and the rate-feedback laws are linear in small errors: their gains must stay small enough
that the torque rarely saturates, so they use a few percent of the authority the actuators give. A
time-optimal slew of a double integrator with acceleration bound ``A`` instead turns at the braking curve
``|omega| = sqrt(2 A theta)`` of the remaining angle ``theta``. This law does the same on the graph,
decentralised and from measurements only:

1. **Relative attitudes from vectors.** Agent ``i`` sees its own body vectors ``b_i^l = R_i^T a_l`` and a
   neighbour's ``b_j^l = R_j^T a_l``, so ``b_i^l = C_ij b_j^l`` with ``C_ij = R_i^T R_j``: the rotation that
   takes body ``i`` to body ``j``, solved exactly from ``m >= 2`` non-collinear vector pairs (Wahba's problem,
   by SVD; the paper's Assumption 1 makes it unique). Its rotation vector ``phi_ij = log(C_ij)`` [rad] is
   in body ``i``'s frame. The leader does the same with ``b_d^l = R_d^T a_l`` (``phi_id``).
2. **Rate estimate from vectors.** The own vectors of two successive periods give
   ``C = R_i(t)^T R_i(t - dt) = exp(-dt omega^x)`` for a rate held over the period, so
   ``omega_hat_i = -log(C) / dt`` [rad/s] (exact for a constant rate; optionally low-passed with time
   constant ``filter_time``; 0 on an episode's first period).
3. **Shaped rate command**, edge by edge: ``omega_cmd_i = sum_j s(phi_ij) (+ k_d s(phi_id), leader)`` with
   ``s(phi) = phi / |phi| min(k_e |phi|, sqrt(2 a_c |phi|))`` [rad/s]: linear consensus with gain ``k_e``
   [1/s] near synchronisation, the braking curve of an acceleration ``a_c`` [rad/s^2] far from it.
4. **Rate loop.** ``tau_i = J_i (k_w (omega_cmd_i - omega_hat_i)) + omega_hat_i x J_i omega_hat_i``
   [N m] (``k_w`` [1/s], the gyroscopic term of eq. (2) cancelled), scaled as a vector so that no
   component exceeds ``max_torque`` (the direction is kept, unlike a per-axis clip).

It uses the agent's own inertia ``J_i`` (from the config, as a spacecraft's designer knows it), the
reference vectors ``a_l`` only through the observation, and no angular-velocity measurement. Near the
desired set it is a linear consensus law ``omega_i = k_e sum_j phi_ij`` closed through a rate loop.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import NDArray

from quatsync_env._jit import njit
from quatsync_env.config import SyncConfig

from .controllers import ObservationPolicy

__all__ = ["SLEW_DEFAULTS", "SaturatedSlewController", "relative_rotvec"]

SLEW_DEFAULTS = {"k_e": 2.0, "a_c": 10.0, "k_w": 15.0, "k_d": 1.0, "filter_time": 0.0}
"""Default parameters (untuned starting values; the tuned ones are in :mod:`baselines.tuned`)."""


@njit
def _unit_cross(x0, x1, x2, y0, y1, y2):
    c0, c1, c2 = x1 * y2 - x2 * y1, x2 * y0 - x0 * y2, x0 * y1 - x1 * y0
    n = math.sqrt(c0 * c0 + c1 * c1 + c2 * c2)
    return c0 / n, c1 / n, c2 / n


@njit
def _triad(x, k):
    """TRIAD frame (3, 3) of the first two vectors of ``x[k]`` (m, 3): columns ``t1 = x_1 / |x_1|``,
    ``t2 = t1 x x_2 / |.|``, ``t3 = t1 x t2``."""
    t = np.empty((3, 3))
    n = math.sqrt(x[k, 0, 0] ** 2 + x[k, 0, 1] ** 2 + x[k, 0, 2] ** 2)
    a0, a1, a2 = x[k, 0, 0] / n, x[k, 0, 1] / n, x[k, 0, 2] / n
    b0, b1, b2 = _unit_cross(a0, a1, a2, x[k, 1, 0], x[k, 1, 1], x[k, 1, 2])
    c0, c1, c2 = a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0
    t[0, 0], t[1, 0], t[2, 0] = a0, a1, a2
    t[0, 1], t[1, 1], t[2, 1] = b0, b1, b2
    t[0, 2], t[1, 2], t[2, 2] = c0, c1, c2
    return t


@njit
def _rotvec_of(c, out, k):
    """Rotation vector [rad] (angle in [0, pi]) of the rotation matrix ``c`` (3, 3) into ``out[k]``, via its
    unit quaternion (Shepperd's method: the largest of the four squared components first)."""
    tr = c[0, 0] + c[1, 1] + c[2, 2]
    if tr >= c[0, 0] and tr >= c[1, 1] and tr >= c[2, 2]:
        s = math.sqrt(1.0 + tr) * 2.0
        w, x, y, z = 0.25 * s, (c[2, 1] - c[1, 2]) / s, (c[0, 2] - c[2, 0]) / s, (c[1, 0] - c[0, 1]) / s
    elif c[0, 0] >= c[1, 1] and c[0, 0] >= c[2, 2]:
        s = math.sqrt(1.0 + c[0, 0] - c[1, 1] - c[2, 2]) * 2.0
        w, x, y, z = (c[2, 1] - c[1, 2]) / s, 0.25 * s, (c[0, 1] + c[1, 0]) / s, (c[0, 2] + c[2, 0]) / s
    elif c[1, 1] >= c[2, 2]:
        s = math.sqrt(1.0 + c[1, 1] - c[0, 0] - c[2, 2]) * 2.0
        w, x, y, z = (c[0, 2] - c[2, 0]) / s, (c[0, 1] + c[1, 0]) / s, 0.25 * s, (c[1, 2] + c[2, 1]) / s
    else:
        s = math.sqrt(1.0 + c[2, 2] - c[0, 0] - c[1, 1]) * 2.0
        w, x, y, z = (c[1, 0] - c[0, 1]) / s, (c[0, 2] + c[2, 0]) / s, (c[1, 2] + c[2, 1]) / s, 0.25 * s
    if w < 0.0:
        w, x, y, z = -w, -x, -y, -z
    nv = math.sqrt(x * x + y * y + z * z)
    f = 2.0 * math.atan2(nv, w) / nv if nv > 1e-300 else 2.0
    out[k, 0], out[k, 1], out[k, 2] = f * x, f * y, f * z


@njit
def relative_rotvec_kernel(x, y, out):
    """:func:`relative_rotvec` of K pairs: x, y (K, m, 3) -> out (K, 3)."""
    for k in range(x.shape[0]):
        _rotvec_of(_triad(x, k) @ _triad(y, k).T, out, k)


def relative_rotvec(x: NDArray, y: NDArray) -> NDArray:
    """``log(C)`` [rad] of the rotation ``C`` with ``x_l = C y_l`` (the TRIAD solution from the first two
    vectors, exact for noise-free measurements; Assumption 1 asks them non-collinear).

    Args:
        x, y: unit vectors (..., m, 3), the same ``m >= 2`` inertial directions seen in two frames.
    Returns:
        rotation vectors (..., 3), angle in [0, pi], in the frame of ``x``.
    """
    x, y = np.broadcast_arrays(np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64))
    lead, m = x.shape[:-2], x.shape[-2]
    out = np.empty((math.prod(lead), 3))
    relative_rotvec_kernel(np.ascontiguousarray(x).reshape(-1, m, 3), np.ascontiguousarray(y).reshape(-1, m, 3), out)
    return out.reshape(lead + (3,))


class SaturatedSlewController(ObservationPolicy):
    """The velocity-free slew law for saturated actuators (module docstring), decentralised.

    Args:
        config: the scenario (graph, ``a_l``, ``dt``, ``max_torque``, inertia, mode).
        k_e: consensus gain [1/s] of the rate command near synchronisation.
        a_c: braking acceleration [rad/s^2] of the rate command far from it.
        k_w: rate-loop gain [1/s].
        k_d: the leader's weight of its reference error (leader-follower mode).
        filter_time: low-pass time constant [s] of the rate estimate (0: none).
        n_envs: number of environment copies B.
    """

    label = "velocity-free slew law for saturated actuators"

    def __init__(
        self,
        config: SyncConfig,
        k_e: float = SLEW_DEFAULTS["k_e"],
        a_c: float = SLEW_DEFAULTS["a_c"],
        k_w: float = SLEW_DEFAULTS["k_w"],
        k_d: float = SLEW_DEFAULTS["k_d"],
        filter_time: float = SLEW_DEFAULTS["filter_time"],
        n_envs: int = 1,
    ) -> None:
        super().__init__(config, n_envs)
        for name, v, lo in (("k_e", k_e, 0.0), ("a_c", a_c, 0.0), ("k_w", k_w, 0.0), ("k_d", k_d, 0.0)):
            if (
                isinstance(v, bool)
                or not isinstance(v, (int, float, np.integer, np.floating))
                or not (np.isfinite(v) and v > lo)
            ):
                raise ValueError(f"{name} must be a positive finite number, got {v!r}")
        if (
            isinstance(filter_time, bool)
            or not isinstance(filter_time, (int, float, np.integer, np.floating))
            or not (np.isfinite(filter_time) and filter_time >= 0)
        ):
            raise ValueError(f"filter_time must be a finite number >= 0 [s], got {filter_time!r}")
        self.k_e, self.a_c, self.k_w, self.k_d = float(k_e), float(a_c), float(k_w), float(k_d)
        self.filter_time = float(filter_time)
        self._alpha = config.dt / (self.filter_time + config.dt)
        inertia = np.asarray(config.inertia, dtype=float)
        self.inertia = np.broadcast_to(inertia, (self.n_agents, 3, 3)).copy()
        m = config.n_vectors
        self._prev = np.zeros((self.n_envs, self.n_agents, m, 3))
        self._has_prev = np.zeros((self.n_envs, self.n_agents), dtype=bool)
        self.omega_hat = np.zeros((self.n_envs, self.n_agents, 3))
        """The (filtered) rate estimate [rad/s] of the last call, (B, N, 3)."""

    @property
    def params(self) -> dict[str, float]:
        return {"k_e": self.k_e, "a_c": self.a_c, "k_w": self.k_w, "k_d": self.k_d, "filter_time": self.filter_time}

    def _shape(self, phi: NDArray) -> NDArray:
        """The shaped rate command of rotation vectors ``phi`` (..., 3) [rad]: ``phi / |phi| min(k_e |phi|,
        sqrt(2 a_c |phi|))`` [rad/s]."""
        mag = np.sqrt((phi * phi).sum(axis=-1, keepdims=True))
        speed = np.minimum(self.k_e * mag, np.sqrt(2.0 * self.a_c * mag))
        return phi * (speed / np.where(mag > 0, mag, 1.0))

    def _reset_state(self, idx: NDArray) -> None:
        self._prev[idx] = 0.0
        self._has_prev[idx] = False
        self.omega_hat[idx] = 0.0

    def _torque(self, parts: dict[str, NDArray], agents: NDArray | slice) -> NDArray:
        own = parts["own"]  # (B, K, m, 3)
        dt = self.config.dt
        # rate estimate from the rotation between this period's and the last period's own vectors
        had = self._has_prev[:, agents]
        raw = np.where(
            had[..., None], -relative_rotvec(own, np.where(had[..., None, None], self._prev[:, agents], own)) / dt, 0.0
        )
        est = self.omega_hat[:, agents]
        est = est + self._alpha * (raw - est) if self.filter_time > 0 else raw
        self.omega_hat[:, agents] = est
        self._prev[:, agents] = own
        self._has_prev[:, agents] = True
        # relative rotation vectors to the neighbours (and the reference), summed
        nbrs = parts["neighbors"]  # (B, K, D, m, 3)
        mask = parts["mask"] > 0.5
        own_b = np.broadcast_to(own[:, :, None], nbrs.shape)
        phi = np.where(mask[..., None], relative_rotvec(own_b, np.where(mask[..., None, None], nbrs, own_b)), 0.0)
        w_cmd = self._shape(phi).sum(axis=2)
        lead = parts["leader_flag"] > 0.5
        if lead.any():
            ref = np.where(lead[..., None, None], parts["reference"], own)
            w_cmd = w_cmd + np.where(lead[..., None], self.k_d * self._shape(relative_rotvec(own, ref)), 0.0)
        j = self.inertia[agents] if not isinstance(agents, slice) else self.inertia  # (K, 3, 3)
        jw = np.einsum("kij,bkj->bki", j, est)
        torque = self.k_w * np.einsum("kij,bkj->bki", j, w_cmd - est) + np.cross(est, jw)
        peak = np.abs(torque).max(axis=-1, keepdims=True)
        scale = np.minimum(1.0, self.config.max_torque / np.where(peak > 0, peak, 1.0))
        return torque * scale


def slew_from_params(config: SyncConfig, params: dict[str, Any], n_envs: int = 1) -> SaturatedSlewController:
    """A :class:`SaturatedSlewController` from a parameter dict (the keys of :data:`SLEW_DEFAULTS`)."""
    unknown = sorted(set(params) - set(SLEW_DEFAULTS))
    if unknown:
        raise ValueError(f"unknown slew-law parameter(s) {unknown}; valid: {sorted(SLEW_DEFAULTS)}")
    return SaturatedSlewController(config, **{**SLEW_DEFAULTS, **params}, n_envs=n_envs)

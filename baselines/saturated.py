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

Two options use what the agent can know beyond the paper's setting, both from measurements only:

5. **Disturbance observer** (``observer=True``, law ``slew_dob``) against a constant disturbance torque
   ``d_i`` (``eq:followersb`` (3) with ``J_i dw_i/dt = -w_i x J_i w_i + tau_i + d_i``), an integral action on the
   model's residual. A common torque turns a formation held only by relative attitudes as a whole, and the
   desired set asks relative attitudes *and* absolute rates small: each agent must cancel its own ``d_i``.
   Agent ``i`` knows its inertia and the torque ``tau_i`` it applied over the last period (never above the
   box, so applied exactly); its measurement is step 2's ``omega_bar_i(t)``, the *mean* rate over
   ``[t - dt, t]`` (exact for a torque held over the period, to first order in the rotation). Its observer
   of the rate at the sample time, ``w_i``, and of ``d_i``, ``d_hat_i``, per period:

       a = J_i^-1 (tau_i(t - dt) + d_hat_i - w_i x J_i w_i)             (the model's acceleration)
       r = omega_bar_i(t) - (w_i + a dt / 2)                             (measured minus predicted mean rate)
       w_i <- w_i + a dt + l_w r,      d_hat_i <- d_hat_i + (2 / t_d) J_i r

   The rate error obeys ``e <- (1 - l_w) e + (1 - l_w / 2) dt (d~ / J + nu)`` (``nu`` the unknown
   acceleration of the period): ``l_w = 1`` leaves the half period ``nu dt / 2`` of a mean-rate estimate,
   ``l_w -> 2`` recovers the rate at the sample time exactly (``w(t) = 2 omega_bar(t) - w(t - dt)``) with an
   undamped error; ``1 < l_w < 2`` lies between (default 1.9: the error halves in about 7 periods). ``d_hat``
   integrates the residual with time constant about ``t_d`` [s]; at rest ``r = 0`` on average, so
   ``d_hat_i = d_i``. The rate loop uses ``w_i`` for ``omega_hat_i`` and subtracts ``d_hat_i``:
   ``tau_i = J_i k_w (omega_cmd_i - w_i) + w_i x J_i w_i - d_hat_i`` (``k_w = 1 / dt``: dead-beat). The
   observer starts on the second period at ``w_i = omega_bar_i + a dt / 2``, ``d_hat_i = 0``.
6. **Rate feed-forward** (``ff_max > 0``, law ``slew_ff``, leader-follower mode) for a reference
   that turns, ``dQ_d/dt = 1/2 Q_d (x) [omega_d, 0]`` (``eq:followersa`` (2) for ``Q_d``). At ``Q_i = Q_d``
   every body turns with the reference, so a rate loop commanding only attitude errors lags it. The leader
   estimates ``omega_d`` (in the reference frame) from its successive ``b_d^l = R_d^T a_l`` exactly as its
   own rate in step 2 (``omega_hat_d = -log(C_d) / dt``, ``C_d = R_d(t)^T R_d(t - dt)``) and expresses it in
   its body frame with the relative attitude of step 1, ``omega_ff_1 = C_1d omega_hat_d``
   (``C_1d = R_1^T R_d = exp(phi_1d^x)``). A follower sees no reference, but it sees each neighbour's
   measurements ``b_j^l = R_j^T a_l``: their successive values give the neighbour's rate ``omega_hat_j``
   (in body ``j``) the same way, and ``omega_ff_i = (1/|N_i|) sum_j C_ij omega_hat_j`` is the rate body
   ``i`` would have if it were rigidly attached to its neighbours (``omega_i = C_ij omega_j`` when ``C_ij``
   is constant). The command is ``omega_cmd_i = omega_ff_i + sum_j s(phi_ij) (+ k_d s(phi_id), leader)``,
   with ``omega_ff_i`` scaled down to the norm ``ff_max`` [rad/s] where it is longer: a bound on the
   reference's rate that the designer knows. Far from synchronisation the neighbours' rates are the
   transient's, not the reference's; fed forward unbounded they kept the random initial spins going (a probe
   on 8 ``rotating_reference`` episodes: rates of 10 rad/s after 1 s, 1 deg reached in a median 11.3 s,
   against 4.9 s with ``ff_max = 0.1``).
   In steady rotation the followers' feed-forwards are a harmonic average on the graph anchored at the
   leader's ``omega_d``, whose only fixed point is every body at ``omega_d`` (any connected graph with the
   leader in it): the attitude errors then go to zero instead of carrying the lag ``omega_d / k_e``. In
   leaderless mode the same averaging keeps any common rotation going (rates must go to zero there), so
   the option is refused. The feed-forward is low-passed with ``filter_time`` like the rate estimate;
   a neighbour slot (or the reference) without a previous value counts 0.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import NDArray

from quatsync_env._jit import njit
from quatsync_env.config import SyncConfig

from .controllers import ObservationPolicy, check_filter_time, check_gain

__all__ = ["OBSERVER_DEFAULTS", "SLEW_DEFAULTS", "SaturatedSlewController", "relative_rotvec", "rotate_by_rotvec"]

SLEW_DEFAULTS = {"k_e": 2.0, "a_c": 10.0, "k_w": 15.0, "k_d": 1.0, "filter_time": 0.0}
"""Default parameters (untuned starting values; the tuned ones are in :mod:`baselines.tuned`)."""

OBSERVER_DEFAULTS = {"l_w": 1.9, "t_d": 0.5}
"""Default observer gains of the disturbance observer (item 5): ``l_w`` (no unit) and ``t_d`` [s]; its rate loop
defaults to ``k_w = 1 / dt`` (dead-beat), :func:`baselines.tuned.default_params`."""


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


def rotate_by_rotvec(phi: NDArray, v: NDArray) -> NDArray:
    """``exp(phi^x) v`` (Rodrigues' formula): the vectors ``v`` (..., 3) rotated by the rotation vectors ``phi``
    (..., 3) [rad]; with ``phi = log(C_ij)`` of :func:`relative_rotvec` it maps a vector from frame ``j`` to
    frame ``i``."""
    phi, v = np.broadcast_arrays(np.asarray(phi, dtype=np.float64), np.asarray(v, dtype=np.float64))
    th = np.sqrt((phi * phi).sum(axis=-1, keepdims=True))
    small = th < 1e-8
    safe = np.where(small, 1.0, th)
    sin_c = np.where(small, 1.0 - th * th / 6.0, np.sin(safe) / safe)  # sin(th) / th
    cos_c = np.where(small, 0.5 - th * th / 24.0, (1.0 - np.cos(safe)) / (safe * safe))  # (1 - cos th) / th^2
    return v + sin_c * np.cross(phi, v) + cos_c * np.cross(phi, np.cross(phi, v))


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
        observer: estimate the rate and a constant disturbance with the observer of item 5 of the module
            docstring, and cancel the disturbance.
        l_w: the observer's rate gain, in (0, 2) (used with ``observer``).
        t_d: the observer's disturbance time constant [s] (used with ``observer``).
        ff_max: bound [rad/s] on the rate feed-forward of item 6 (0: none; > 0 needs leader-follower mode).
        n_envs: number of environment copies B.
    """

    def __init__(
        self,
        config: SyncConfig,
        k_e: float = SLEW_DEFAULTS["k_e"],
        a_c: float = SLEW_DEFAULTS["a_c"],
        k_w: float = SLEW_DEFAULTS["k_w"],
        k_d: float = SLEW_DEFAULTS["k_d"],
        filter_time: float = SLEW_DEFAULTS["filter_time"],
        n_envs: int = 1,
        observer: bool = False,
        l_w: float = OBSERVER_DEFAULTS["l_w"],
        t_d: float = OBSERVER_DEFAULTS["t_d"],
        ff_max: float = 0.0,
    ) -> None:
        super().__init__(config, n_envs)
        for name, v in (("k_e", k_e), ("a_c", a_c), ("k_w", k_w), ("k_d", k_d)):
            check_gain(name, v)
        check_filter_time(filter_time)
        for name, v, lo, hi in (("l_w", l_w, 0.0, 2.0), ("t_d", t_d, 0.0, math.inf)):
            if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)) or not (lo < v < hi):
                raise ValueError(f"{name} must be a number in ({lo:g}, {hi:g}), got {v!r}")
        if not isinstance(observer, (bool, np.bool_)):
            raise ValueError(f"observer must be True or False, got {observer!r}")
        if (
            isinstance(ff_max, bool)
            or not isinstance(ff_max, (int, float, np.integer, np.floating))
            or not (np.isfinite(ff_max) and ff_max >= 0)
        ):
            raise ValueError(f"ff_max must be a finite number >= 0 [rad/s], got {ff_max!r}")
        if ff_max > 0 and not config.leader_follower:
            raise ValueError(
                f"ff_max = {ff_max!r} > 0 (rate feed-forward) needs mode='leader_follower' (a reference whose rate "
                "the leader can estimate); "
                f"got mode={config.mode!r}, where averaging the neighbours' rates would keep a common rotation going"
            )
        self.k_e, self.a_c, self.k_w, self.k_d = float(k_e), float(a_c), float(k_w), float(k_d)
        self.filter_time = float(filter_time)
        if observer and filter_time > 0:
            raise ValueError(f"filter_time must be 0 with observer=True (the observer filters), got {filter_time!r}")
        self.observer, self.l_w, self.t_d = bool(observer), float(l_w), float(t_d)
        self.ff_max = float(ff_max)
        self.feedforward = self.ff_max > 0
        self._alpha = config.dt / (self.filter_time + config.dt)
        inertia = np.asarray(config.inertia, dtype=float)
        self.inertia = np.broadcast_to(inertia, (self.n_agents, 3, 3)).copy()
        self._inertia_inv = np.linalg.inv(self.inertia)
        m = config.n_vectors
        B, N, D = self.n_envs, self.n_agents, self.layout.max_degree
        self._prev = np.zeros((B, N, m, 3))
        self._has_prev = np.zeros((B, N), dtype=bool)
        self.omega_hat = np.zeros((B, N, 3))
        """The rate estimate [rad/s] the rate loop used in the last call (step 2, filtered, or the observer's
        ``w_i``), (B, N, 3)."""
        self.disturbance_hat = np.zeros((B, N, 3))
        """The observer's ``d_hat_i`` [N m] (zeros without ``observer``), (B, N, 3)."""
        self._observing = np.zeros((B, N), dtype=bool)
        self._tau_prev = np.zeros((B, N, 3))
        self._prev_nbrs = np.zeros((B, N, D, m, 3) if self.feedforward else (0,))
        self._has_prev_nbrs = np.zeros((B, N, D) if self.feedforward else (0,), dtype=bool)
        self._prev_ref = np.zeros((B, N, m, 3) if self.feedforward else (0,))
        self._has_prev_ref = np.zeros((B, N) if self.feedforward else (0,), dtype=bool)
        self.omega_ff = np.zeros((B, N, 3))
        """The (filtered) rate feed-forward ``omega_ff_i`` [rad/s] in body ``i``'s frame, (B, N, 3)."""

    @property
    def label(self) -> str:  # type: ignore[override]
        extra = [
            s for s, on in (("disturbance observer", self.observer), ("rate feed-forward", self.feedforward)) if on
        ]
        return "velocity-free slew law for saturated actuators" + (f" ({', '.join(extra)})" if extra else "")

    @property
    def params(self) -> dict[str, float]:
        out = {"k_e": self.k_e, "a_c": self.a_c, "k_w": self.k_w, "k_d": self.k_d, "filter_time": self.filter_time}
        if self.observer:
            out.update(l_w=self.l_w, t_d=self.t_d)
        if self.feedforward:
            out["ff_max"] = self.ff_max
        return out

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
        self.disturbance_hat[idx] = 0.0
        self._observing[idx] = False
        self._tau_prev[idx] = 0.0
        self.omega_ff[idx] = 0.0
        if self.feedforward:
            self._prev_nbrs[idx] = 0.0
            self._has_prev_nbrs[idx] = False
            self._prev_ref[idx] = 0.0
            self._has_prev_ref[idx] = False

    def _rate_of(self, now: NDArray, prev: NDArray, had: NDArray) -> NDArray:
        """Step 2's rate estimate ``-log(R(t)^T R(t - dt)) / dt`` [rad/s] (..., 3) of a frame seen through the
        vectors ``now`` and ``prev`` (..., m, 3); 0 where ``had`` (...) is False (no previous value)."""
        rel = relative_rotvec(now, np.where(had[..., None, None], prev, now))
        return np.where(had[..., None], -rel / self.config.dt, 0.0)

    def _torque(self, parts: dict[str, NDArray], agents: NDArray | slice) -> NDArray:
        own = parts["own"]  # (B, K, m, 3)
        # rate estimate from the rotation between this period's and the last period's own vectors
        had = self._has_prev[:, agents].copy()  # a copy: the flag is set below, before the observer reads it
        raw = self._rate_of(own, self._prev[:, agents], had)
        est = self.omega_hat[:, agents]
        est = est + self._alpha * (raw - est) if self.filter_time > 0 else raw
        self._prev[:, agents] = own
        self._has_prev[:, agents] = True
        j = self.inertia[agents] if not isinstance(agents, slice) else self.inertia  # (K, 3, 3)
        d_hat = self.disturbance_hat[:, agents]
        if self.observer:
            est, d_hat = self._observe(est, had, j, agents)
        self.omega_hat[:, agents] = est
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
        if self.feedforward:
            w_cmd = w_cmd + self._feedforward(parts, agents, phi, mask, lead)
        jw = np.einsum("kij,bkj->bki", j, est)
        torque = self.k_w * np.einsum("kij,bkj->bki", j, w_cmd - est) + np.cross(est, jw) - d_hat
        peak = np.abs(torque).max(axis=-1, keepdims=True)
        scale = np.minimum(1.0, self.config.max_torque / np.where(peak > 0, peak, 1.0))
        torque = torque * scale
        self._tau_prev[:, agents] = torque
        return torque

    def _observe(
        self, mean_rate: NDArray, had: NDArray, j: NDArray, agents: NDArray | slice
    ) -> tuple[NDArray, NDArray]:
        """Item 5's observer: ``(w_i, d_hat_i)`` (B, K, 3) at this sample from the mean rate of the last period
        ``mean_rate`` (B, K, 3), the torque applied over it and the previous ``(w_i, d_hat_i)``."""
        dt = self.config.dt
        j_inv = self._inertia_inv[agents] if not isinstance(agents, slice) else self._inertia_inv
        w, d = self.omega_hat[:, agents], self.disturbance_hat[:, agents]
        on = self._observing[:, agents].copy()
        w = np.where(on[..., None], w, mean_rate)  # the start: the mean rate stands for the previous sample's
        jw = np.einsum("kij,bkj->bki", j, w)
        acc = np.einsum("kij,bkj->bki", j_inv, self._tau_prev[:, agents] + d - np.cross(w, jw))
        r = mean_rate - (w + 0.5 * dt * acc)
        start = had & ~on
        w_next = np.where(
            on[..., None], w + dt * acc + self.l_w * r, np.where(start[..., None], mean_rate + 0.5 * dt * acc, 0.0)
        )
        d_next = np.where(on[..., None], d + (2.0 / self.t_d) * np.einsum("kij,bkj->bki", j, r), d)
        self._observing[:, agents] = had
        self.disturbance_hat[:, agents] = d_next
        return w_next, d_next

    def _feedforward(
        self, parts: dict[str, NDArray], agents: NDArray | slice, phi: NDArray, mask: NDArray, lead: NDArray
    ) -> NDArray:
        """``omega_ff_i`` (B, K, 3) [rad/s] of item 6: the leader's ``C_1d omega_hat_d``, a follower's mean of
        ``C_ij omega_hat_j`` over its used neighbour slots (``phi`` (B, K, D, 3) the ``log(C_ij)``)."""
        nbrs = parts["neighbors"]
        nbrs = np.where(mask[..., None, None], nbrs, np.broadcast_to(parts["own"][:, :, None], nbrs.shape))
        had = self._has_prev_nbrs[:, agents] & mask
        w_j = self._rate_of(nbrs, self._prev_nbrs[:, agents], had)  # (B, K, D, 3), each in its body j
        n_used = np.maximum(mask.sum(axis=-1, keepdims=True), 1)
        ff = (mask[..., None] * rotate_by_rotvec(phi, w_j)).sum(axis=2) / n_used
        self._prev_nbrs[:, agents] = nbrs
        self._has_prev_nbrs[:, agents] = mask
        if lead.any():
            ref = np.where(lead[..., None, None], parts["reference"], parts["own"])
            w_d = self._rate_of(ref, self._prev_ref[:, agents], lead & self._has_prev_ref[:, agents])
            ff_lead = rotate_by_rotvec(relative_rotvec(parts["own"], ref), w_d)  # C_1d omega_hat_d
            ff = np.where(lead[..., None], ff_lead, ff)
            self._prev_ref[:, agents] = ref
            self._has_prev_ref[:, agents] = lead
        norm = np.sqrt((ff * ff).sum(axis=-1, keepdims=True))
        ff = ff * np.minimum(1.0, self.ff_max / np.where(norm > 0, norm, 1.0))
        est = self.omega_ff[:, agents]
        est = est + self._alpha * (ff - est) if self.filter_time > 0 else ff
        self.omega_ff[:, agents] = est
        return est


def slew_from_params(config: SyncConfig, params: dict[str, Any], n_envs: int = 1) -> SaturatedSlewController:
    """A :class:`SaturatedSlewController` from a parameter dict (the keys of :data:`SLEW_DEFAULTS`)."""
    unknown = sorted(set(params) - set(SLEW_DEFAULTS))
    if unknown:
        raise ValueError(f"unknown slew-law parameter(s) {unknown}; valid: {sorted(SLEW_DEFAULTS)}")
    return SaturatedSlewController(config, **{**SLEW_DEFAULTS, **params}, n_envs=n_envs)

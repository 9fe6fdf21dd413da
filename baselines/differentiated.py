"""Velocity from differentiated measurements: the alternative the paper's auxiliary system avoids.

An agent that sees its own body vectors ``b_l`` at every control period can estimate its own body
rate from their change: in the body frame ``db_l/dt = -omega x b_l = b_l x omega``, so
``d_l x b_l = (I - b_l b_l^T) omega`` and, by least squares over the ``m >= 2`` non-collinear vectors,

    omega_hat = (sum_l (I - b_l b_l^T))^-1 sum_l (d_l x b_l),     d_l = (b_l(t) - b_l(t - dt)) / dt.

The controller then applies the rate-feedback law with ``omega_hat`` in place of a gyro:

    tau_i = k_Q sum_j sum_l c_l (b_j^l x b_i^l) - k_w omega_hat_i  (+ k_1 sum_l c_d_l (b_d^l x b_1^l), leader)

(the edge and leader terms are those of the paper's laws ``eq:distributed_torque2`` (16) and ``lt`` (40),
without their auxiliary term). It uses exactly the observations the paper's law
uses, is decentralised (agent i's action depends only on its own observation row and its own previous
row), and needs no inertia. Without noise it is first order in dt; with measurement noise of std
``sigma`` the difference amplifies it by about ``sqrt(2) sigma / dt``: that is the paper's case for its
auxiliary system, and what ``train.crossover`` measures.

Two forms:

- ``filter_time=0``: the raw finite difference;
- ``filter_time=T > 0``: a first-order low-pass on the estimate,
  ``w_f <- w_f + a (omega_hat - w_f)`` with ``a = dt / (T + dt)`` (cut-off ``1 / (2 pi T)`` Hz).

On the first period of an episode there is no previous measurement: ``omega_hat = 0`` (the filter
state starts at 0 too), as the frame difference of :class:`train.vec_env.VecFrameDelta` does.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from quatsync_env.config import SyncConfig

from .controllers import ObservationPolicy, check_filter_time, rate_feedback_gains
from .laws import omega_from_vector_rates, rate_feedback_law

__all__ = ["DEFAULT_FILTER_TIME", "DifferentiatedRateController", "omega_from_vector_rates"]

DEFAULT_FILTER_TIME = 0.05
"""Default low-pass time constant [s] of the filtered form (cut-off about 3.2 Hz at dt = 0.01 s);
chosen from the noise scan of ``train.crossover`` (see docs/baselines.md)."""


class DifferentiatedRate(ObservationPolicy):
    """The rate estimate of this module for a law's own measurements: ``omega_hat`` from the frame difference
    (0 on an episode's first period), low-passed with ``filter_time`` > 0; a base of the laws that use it."""

    def _init_rate(self, filter_time: float) -> None:
        self.filter_time = check_filter_time(filter_time)
        self._alpha = self.config.dt / (self.filter_time + self.config.dt)
        self._prev = np.zeros((self.n_envs, self.n_agents, self.config.n_vectors, 3))
        self._has_prev = np.zeros((self.n_envs, self.n_agents), dtype=bool)
        self.omega_hat = np.zeros((self.n_envs, self.n_agents, 3))
        """The (filtered) rate estimate [rad/s] used by the last call, (B, N, 3)."""

    def _reset_state(self, idx: NDArray) -> None:
        self._prev[idx] = 0.0
        self._has_prev[idx] = False
        self.omega_hat[idx] = 0.0

    def _rate(self, own: NDArray, agents: NDArray | slice) -> NDArray:
        """The rate estimate (B, K, 3) [rad/s] of agents ``agents`` from their own vectors ``own`` (B, K, m, 3),
        remembered for the next period."""
        had = self._has_prev[:, agents]
        d = np.where(had[..., None, None], own - self._prev[:, agents], 0.0) / self.config.dt
        raw = omega_from_vector_rates(own, d)
        est = self.omega_hat[:, agents]
        est = est + self._alpha * (raw - est) if self.filter_time > 0 else raw
        self.omega_hat[:, agents] = est
        self._prev[:, agents] = own
        self._has_prev[:, agents] = True
        return est


class DifferentiatedRateController(DifferentiatedRate):
    """Rate feedback with the body rate estimated by differentiating the agent's own measurements.

    "Velocity-free by differentiation": it reads the same observation rows as the paper's law and keeps
    its previous own measurements (and, filtered, the low-pass state) as internal state.

    Args:
        config: the scenario (``include_angular_velocity`` is ignored: the observed rate is never read).
        k_q, c, k_1, c_d: edge and leader gains; None takes the paper's velocity-free gains
            for the mode, as :class:`~baselines.RateFeedbackController` does (k_Q 0.04, c (2, 2) on the default
            leaderless scenario).
        k_w: rate-damping gain [N m s/rad] (0.03, as the rate-feedback reference).
        filter_time: low-pass time constant T [s]; 0 for the raw finite difference.
        n_envs: number of environment copies B.
    """

    def __init__(
        self,
        config: SyncConfig,
        k_q: float | None = None,
        k_w: float = 0.03,
        c: Any = None,
        k_1: float | None = None,
        c_d: Any = None,
        filter_time: float = 0.0,
        n_envs: int = 1,
    ) -> None:
        super().__init__(config, n_envs)
        self.gains, self.k_w = rate_feedback_gains(config, k_q=k_q, k_w=k_w, c=c, k_1=k_1, c_d=c_d)
        self._init_rate(filter_time)

    @property
    def label(self) -> str:  # type: ignore[override]
        form = "raw difference" if self.filter_time == 0 else f"low-pass T = {self.filter_time:g} s"
        return f"velocity-free by differentiation ({form})"

    def _torque(self, parts: dict[str, NDArray], agents: NDArray | slice) -> NDArray:
        est = self._rate(parts["own"], agents)
        return rate_feedback_law(parts, self.gains, self.k_w, est)

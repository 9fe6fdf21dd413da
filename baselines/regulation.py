"""Synchronisation without the graph: every body turns to one attitude it can find alone.

The leaderless task asks for a common attitude, any one. Every agent measures the same known inertial
directions in its own frame, ``b_i^l = R_i^T a_l`` (eq. (3), ``\\label{vector}``), so it can find one
attitude by itself: the inertial frame, ``R_i = I``, where ``b_i^l = a_l`` for every ``l``. A body that
turns there turns to the attitude every other body turns to, with no message from any neighbour: the
formation synchronises whatever the graph, its delays and losses. This law is that regulator, velocity-free:

- **attitude error** from the own measurements, ``e_i = sum_l c_l (b_i^l x a_l)`` (``a_l`` as constant
  coordinates). For ``R_i = exp(theta^x)`` it is ``(sum_l c_l (I - a_l a_l^T)) theta`` to first order, and it
  vanishes at ``R_i = I`` (and at the unstable antipodal attitudes of a vector-measurement error);
- **rate** by differentiating the own measurements, as :mod:`baselines.differentiated` does:
  ``omega_hat_i = (sum_l (I - b_l b_l^T))^-1 sum_l (d_l x b_l)``, ``d_l = (b_l(t) - b_l(t - dt)) / dt``
  (0 on an episode's first period), optionally low-passed with time constant ``filter_time`` [s]
  (``w_f <- w_f + a (omega_hat - w_f)``, ``a = dt / (filter_time + dt)``, the differentiated law's filter);
- **torque** ``tau_i = -k_q e_i - k_w J_i omega_hat_i`` [N m] (``k_q`` [N m], ``k_w`` [1/s], ``J_i`` the
  agent's own inertia), scaled as a vector so that no component exceeds ``max_torque``.

It reads no neighbour slot: it is the floor a networked law must beat on a leaderless scenario, the
comparison the consensus laws and the learned policies are not given by the paper's setting. It has no
meaning in leader-follower mode, where the common attitude ``Q_d`` is known to the leader alone (``ValueError``).
The comparisons run it as law ``regulation`` (:mod:`baselines.tuned`; gains tuned by ``train.tune_gains``);
``scripts/independent_regulation.py`` tunes its two gains by a plain grid and compares it with the tuned slew
law on held-out episodes (docs/baselines.md).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from quatsync_env.config import SyncConfig

from .controllers import check_gain
from .differentiated import DifferentiatedRate

__all__ = ["IndependentRegulationController"]


class IndependentRegulationController(DifferentiatedRate):
    """Each body regulates to ``R_i = I`` from its own measurements (see the module docstring).

    Args:
        config: a leaderless scenario (``a_l``, ``dt``, ``max_torque``, inertia).
        k_q: attitude gain [N m] (> 0).
        k_w: rate gain [1/s] (> 0): ``tau = -k_q e - k_w J omega_hat``.
        c: per-vector weights (m,), None for ones.
        filter_time: low-pass time constant of the rate estimate [s]; 0 for the raw difference.
        n_envs: number of environment copies B.
    """

    label = "independent regulation to R = I (no graph)"

    def __init__(
        self,
        config: SyncConfig,
        k_q: float = 10.0,
        k_w: float = 40.0,
        c: NDArray | None = None,
        filter_time: float = 0.0,
        n_envs: int = 1,
    ) -> None:
        super().__init__(config, n_envs)
        if config.leader_follower:
            raise ValueError(
                "independent regulation is for leaderless scenarios: in leader-follower mode only the leader knows "
                "the common attitude Q_d"
            )
        self._init_rate(filter_time)
        m = config.n_vectors
        weights = np.ones(m) if c is None else np.asarray(c, dtype=float)
        if weights.shape != (m,) or not np.all(np.isfinite(weights)) or np.any(weights <= 0):
            raise ValueError(f"c must be {m} positive finite weights (one per reference vector), got {c!r}")
        self.k_q, self.k_w, self.c = check_gain("k_q", k_q), check_gain("k_w", k_w), weights
        self._a = np.asarray(config.ref_vectors, dtype=float)  # (m, 3)
        inertia = np.asarray(config.inertia, dtype=float)
        self._inertia = np.broadcast_to(inertia, (self.n_agents, 3, 3)) if inertia.ndim == 2 else inertia

    def _torque(self, parts: dict[str, NDArray], agents: NDArray | slice) -> NDArray:
        own = parts["own"]  # (B, K, m, 3)
        omega = self._rate(own, agents)
        e = np.einsum("l,...li->...i", self.c, np.cross(own, self._a))
        torque = -self.k_q * e - self.k_w * np.einsum("kij,bkj->bki", self._inertia[agents], omega)
        peak = np.max(np.abs(torque), axis=-1, keepdims=True) / self.config.max_torque
        return torque / np.maximum(peak, 1.0)

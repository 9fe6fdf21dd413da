"""Plant-side effects beside ``eq:followersa``-``eq:followersb``: external disturbance torques and a moving reference.

Both are :class:`~quatsync_env.config.SyncConfig` options that are off by default (the paper's
setting):

- ``disturbance_torque`` (3,) [N m], a constant torque in every body's frame, plus
  ``disturbance_std`` [N m], white Gaussian torque per axis (clipped at +-6 std), drawn each control
  period from the copy's generator and held over it (like the control torque); the adaptive RK4
  substeps count this torque too;
- ``quat_d_rate`` (3,) [rad/s]: the leader's reference turns at this constant body-frame rate,
  ``Q_d(t) = Q_d(0) (x) exp([w_d t / 2, 0])``, the exact flow of ``dQ_d/dt = 1/2 Q_d (x) [w_d, 0]``
  (``eq:followersa`` for the reference).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from .config import DISTURBANCE_SIGMAS
from .so3 import exp_map, quat_mul


class Plant:
    """External torques and the reference's motion for ``n_envs`` copies of ``config``."""

    def __init__(self, config, n_envs: int) -> None:
        self.config = config
        self.disturbed = config.disturbed
        self.moving_reference = config.leader_follower and bool(np.any(config.quat_d_rate != 0.0))
        self.torque = np.zeros((n_envs, config.n_agents, 3))
        """(B, N, 3) [N m] this control period's disturbance torque (zeros when undisturbed)."""

    def draw(self, rngs: list[np.random.Generator]) -> NDArray:
        """This control period's disturbance torque (B, N, 3) [N m]: the constant part plus the draws.

        Every copy draws, also one that coasts torque-free (terminated, see
        :attr:`~quatsync_env.core.Simulator.terminated`; the disturbance stage leaves its torque out), so
        each copy's generator advances the same way whatever happens to the others."""
        cfg = self.config
        if cfg.disturbance_std > 0.0:
            N = cfg.n_agents
            for b, rng in enumerate(rngs):
                z = np.clip(rng.standard_normal((N, 3)), -DISTURBANCE_SIGMAS, DISTURBANCE_SIGMAS)
                self.torque[b] = cfg.disturbance_torque + cfg.disturbance_std * z
        else:
            self.torque[:] = cfg.disturbance_torque
        return self.torque

    def reference(self, quat_d0: NDArray, steps: NDArray) -> NDArray:
        """``Q_d`` (B, 4) at the steps ``steps`` (B,) from the episodes' initial references ``quat_d0``."""
        t = steps * self.config.dt
        return quat_mul(quat_d0, exp_map(0.5 * t[:, None] * self.config.quat_d_rate))

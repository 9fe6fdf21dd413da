"""Analytic reference policies for quatsync, with the same interface as a learned policy.

- :class:`VelocityFreeController`: the paper's velocity-free laws, ``eq:distributed_torque2`` (16) with the
  auxiliary system ``eq:auxiliary_system_agent`` (12) and ``eq:auxiliary`` (17) (leaderless) and ``lt`` (40)
  (leader-follower), decentralised, from measurements only.
- :class:`RateFeedbackController`: a reference **with rate gyros** (needs ``include_angular_velocity``).
- :class:`DifferentiatedRateController`: "velocity-free by differentiation": rate feedback with the body
  rate estimated from the frame difference of the agent's own measurements (raw or low-pass filtered).
- :class:`ZeroTorquePolicy`: the floor.
- :class:`Gains`: the controller gains with the paper's Section VII values and their validation
  (``Gains.paper(mode)``, ``Gains.for_scenario(name)``: the numbers are plain data in
  :mod:`quatsync_env.scenarios`).
- :mod:`baselines.laws`: the edge, leader and auxiliary terms, each written once, compiled (numba).
- :mod:`baselines.theory`: the continuous-time closed loop, the Lyapunov functions ``Lyap2`` (23) / ``elf_lyapunov``,
  undesired equilibria and their numerical linearisation (used by ``train.verify_theory``).
"""

from .controllers import ObservationPolicy, RateFeedbackController, VelocityFreeController, ZeroTorquePolicy
from .differentiated import DifferentiatedRateController
from .gains import Gains, RepeatedEigenvalueWarning
from .laws import omega_from_vector_rates, velocity_free_law

__all__ = [
    "DifferentiatedRateController",
    "Gains",
    "ObservationPolicy",
    "RateFeedbackController",
    "RepeatedEigenvalueWarning",
    "VelocityFreeController",
    "ZeroTorquePolicy",
    "omega_from_vector_rates",
    "velocity_free_law",
]

"""Named hard scenarios: the paper's network outside the paper's assumptions.

Each starts from :func:`~quatsync_env.scenarios.default_training` (the paper's ten-agent tree, J and
reference vectors, random initial conditions each episode, 40 s episodes) and changes one thing the
paper's theorems assume away. ``python -m train.hard_scenarios`` measures the analytic laws on
each (the table in the README).
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from typing import Any

from .config import SyncConfig, apply_overrides
from .graph import NotATreeWarning, ring_edges
from .scenarios import default_training


def _hard(changes: dict[str, Any], overrides: dict[str, Any]) -> SyncConfig:
    return apply_overrides(default_training(**changes), overrides)


def coarse_sampling(**overrides: Any) -> SyncConfig:
    """Control period dt = 0.05 s (RK4 substeps of 0.01 s): past the paper law's sampled-data margin (~0.04 s)."""
    return _hard({"dt": 0.05, "substeps": 5}, overrides)


def delayed_links(**overrides: Any) -> SyncConfig:
    """Every neighbour measurement arrives 0.1 s (10 control periods) late; own measurements are immediate."""
    return _hard({"link_delay": 10}, overrides)


def lossy_links(**overrides: Any) -> SyncConfig:
    """Half of all messages are lost (the receiver holds the last value received) and one period of
    jitter; each agent observes the age of each neighbour value."""
    return _hard({"link_loss": 0.5, "link_jitter": 1, "observe_link_age": True}, overrides)


def ring(**overrides: Any) -> SyncConfig:
    """A 10-ring instead of the tree: outside Assumption 2, with stable 'twisted' equilibria (every edge
    at 36 deg)."""
    with warnings.catch_warnings():  # the NotATreeWarning is the point of this scenario
        warnings.simplefilter("ignore", NotATreeWarning)
        return _hard({"edges": ring_edges(10)}, overrides)


def rotating_reference(**overrides: Any) -> SyncConfig:
    """Leader-follower with a reference ``Q_d`` (drawn per episode) turning at 0.05 rad/s about its z axis."""
    return _hard({"mode": "leader_follower", "quat_d_rate": (0.0, 0.0, 0.05)}, overrides)


def disturbed_weak_actuators(**overrides: Any) -> SyncConfig:
    """Torque limit 0.02 N m (2% of the default) against a constant disturbance of about 2.7e-3 N m plus
    white noise of 1e-3 N m per axis."""
    changes = {"max_torque": 0.02, "disturbance_torque": (0.002, -0.001, 0.0015), "disturbance_std": 0.001}
    return _hard(changes, overrides)


def noisy_biased_sensors(**overrides: Any) -> SyncConfig:
    """Measured vectors with Gaussian noise of std 0.01 each period and a per-episode bias of std 0.003."""
    return _hard({"measurement_noise_std": 0.01, "measurement_bias_std": 0.003}, overrides)


HARD_SCENARIOS: dict[str, Callable[..., SyncConfig]] = {
    "coarse_sampling": coarse_sampling,
    "delayed_links": delayed_links,
    "lossy_links": lossy_links,
    "ring": ring,
    "rotating_reference": rotating_reference,
    "disturbed_weak_actuators": disturbed_weak_actuators,
    "noisy_biased_sensors": noisy_biased_sensors,
}

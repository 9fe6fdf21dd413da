"""Section VII of the paper as configs: the ten-agent leaderless and leader-follower simulations.

What the paper gives and we copy: ``J_i = diag(0.021, 0.018, 0.032)`` kg m^2 for every agent,
``a_1 = [0, 1, 0]``, ``a_2 = [1, 0, 1] / sqrt(2)``, the initial attitudes
``Q_i(0) = [u_i sin(theta_i / 2), cos(theta_i / 2)]``, the initial rates, ``P_i(0) = identity`` and the
controller gains. What the paper leaves out and we chose (docs/environment.md): the graph, the tree
``1-2, 1-3, 2-4, 2-5, 3-6, 3-7, 4-8, 5-9, 6-10`` (1-based; agent 1 = our ``agent_0`` is the
leader), and the reference attitude ``Q_d = identity``.

A scenario is the plant (a :class:`~quatsync_env.config.SyncConfig`: graph, bodies, sensors, reward); the
analytic controller it comes with is handed over beside it as plain data, :func:`reference_controller`
(the gains and ``P_i(0)``), which ``baselines`` reads (``baselines.Gains.for_scenario``,
``baselines.VelocityFreeController.for_scenario``). ``quatsync_env`` does not import ``baselines``.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from . import so3
from .config import SyncConfig, apply_overrides
from .graph import PAPER_TREE_EDGES

PAPER_THETA_DEG = (35.0, 25.0, 45.0, 30.0, 20.0, 50.0, 28.0, 42.0, 22.0, 38.0)
PAPER_AXES = (
    (1, 0, 1),
    (0, 1, 1),
    (1, -1, 0),
    (1, 1, 1),
    (0, 1, -1),
    (1, 0, -1),
    (1, 2, 1),
    (2, 0, 1),
    (0, 2, 1),
    (2, -1, 1),
)
PAPER_OMEGA0 = (
    (0.1, -0.06, 0.08),
    (-0.08, 0.05, 0.06),
    (0.06, 0.12, -0.07),
    (-0.05, -0.08, 0.1),
    (0.12, -0.04, 0.05),
    (-0.1, 0.09, -0.04),
    (0.04, -0.11, 0.08),
    (0.09, 0.05, -0.06),
    (-0.07, 0.08, 0.07),
    (0.05, -0.07, -0.09),
)
PAPER_INERTIA = np.diag([0.021, 0.018, 0.032])

# Section VII gains (the keys of baselines.Gains). c_rho, c_gamma, c_d are per reference vector.
PAPER_GAINS_LEADERLESS: dict[str, Any] = {
    "k_q": 0.04,
    "k_p": 0.1,
    "c_rho": (2.0, 2.0),
    "c_gamma": (2.0, 2.0),
}
PAPER_GAINS_LEADER_FOLLOWER: dict[str, Any] = {
    "k_q": 0.08,
    "k_p": 0.1,
    "k_1": 0.16,
    "c_rho": (1.0, 1.0),
    "c_gamma": (2.0, 2.0),
    "c_d": (1.0, 1.0),
}
PAPER_GAINS: dict[str, dict[str, Any]] = {
    "leaderless": PAPER_GAINS_LEADERLESS,
    "leader_follower": PAPER_GAINS_LEADER_FOLLOWER,
}
"""Section VII gains by mode (plain data; ``baselines.Gains.paper(mode)`` validates them)."""


def paper_initial_quat() -> np.ndarray:
    """The paper's ``Q_i(0)``, shape (10, 4)."""
    return so3.axis_angle(np.array(PAPER_AXES, dtype=float), np.deg2rad(PAPER_THETA_DEG))


def _paper(mode: str, /, **overrides: Any) -> SyncConfig:
    # positional-only, so that an override named ``mode`` reaches apply_overrides
    n = overrides.get("n_agents", len(PAPER_THETA_DEG))
    missing = [k for k in ("init_quat", "init_omega") if k not in overrides]
    if not isinstance(n, bool) and isinstance(n, (int, np.integer)) and n != len(PAPER_THETA_DEG) and missing:
        # apply_overrides would drop the paper's ten initial attitudes and rates (and its tree) without a word
        raise ValueError(
            f"n_agents={n}: Section VII has {len(PAPER_THETA_DEG)} agents, and its initial attitudes and rates "
            f"do not carry over to {n}. Pass {' and '.join(f'{k}=...' for k in missing)} explicitly (None draws "
            f"them at random; the tree is then derived from `graph`), or use default_training(n_agents={n})"
        )
    base = SyncConfig(
        n_agents=10,
        mode=mode,
        edges=PAPER_TREE_EDGES,
        inertia=PAPER_INERTIA,
        ref_vectors=((0.0, 1.0, 0.0), (1.0 / np.sqrt(2.0), 0.0, 1.0 / np.sqrt(2.0))),
        dt=0.01,
        init_quat=paper_initial_quat(),
        init_omega=PAPER_OMEGA0,
        quat_d=so3.IDENTITY if mode == "leader_follower" else None,
    )
    return apply_overrides(base, overrides)


def paper_leaderless(**overrides: Any) -> SyncConfig:
    """Section VII, leaderless: the plant of the paper's simulation of ``eq:distributed_torque2`` (its gains k_Q = 0.04,
    k_P = 0.1, c_rho = c_gamma = 2 in :func:`reference_controller`).

    The paper's initial state is for its ten agents: an ``n_agents`` other than 10 raises ``ValueError``
    unless ``init_quat`` and ``init_omega`` are given too (``None`` draws them at random each episode)."""
    return _paper("leaderless", **overrides)


def paper_leader_follower(**overrides: Any) -> SyncConfig:
    """Section VII, leader-follower: the plant of the paper's simulation of ``lt``, with our choice
    ``Q_d = identity`` (its gains k_Q = 0.08, k_P = 0.1, k_1 = 0.16, c_rho = c_d = 1, c_gamma = 2 in
    :func:`reference_controller`). Another ``n_agents`` needs ``init_quat`` and ``init_omega``, as in
    :func:`paper_leaderless`."""
    return _paper("leader_follower", **overrides)


def default_training(**overrides: Any) -> SyncConfig:
    """The default training scenario: the paper's leaderless network with random initial
    conditions (attitudes uniform on SO(3), rates up to 0.15 rad/s) drawn each episode."""
    base = SyncConfig(n_agents=10, mode="leaderless", edges=PAPER_TREE_EDGES, inertia=PAPER_INERTIA)
    return apply_overrides(base, overrides)


def default_leader_follower(**overrides: Any) -> SyncConfig:
    """The default scenario in leader-follower mode: the paper's network, random initial conditions and a
    reference ``Q_d`` drawn uniformly each episode (only ``agent_0`` sees it)."""
    return default_training(**{"mode": "leader_follower", **overrides})


SCENARIOS = {
    "paper_leaderless": paper_leaderless,
    "paper_leader_follower": paper_leader_follower,
    "default": default_training,
    "default_leader_follower": default_leader_follower,
}
"""Named scenarios: ``make_scenario(name, **overrides)``; each function's docstring is its description."""

from .hard_scenarios import HARD_SCENARIOS  # noqa: E402 - it builds on default_training above

SCENARIOS.update(HARD_SCENARIOS)


def make_scenario(name: str, **overrides: Any) -> SyncConfig:
    """A named scenario (one of :data:`SCENARIOS`) with overrides."""
    if name not in SCENARIOS:
        raise ValueError(f"unknown scenario {name!r}; expected one of {sorted(SCENARIOS)}")
    return SCENARIOS[name](**overrides)


def reference_controller(name: str, **overrides: Any) -> dict[str, Any]:
    """The analytic controller named scenario ``name`` (with ``overrides``) comes with, as plain data.

    Returns ``{"gains": {k_q, k_p, c_rho, c_gamma[, k_1, c_d]}, "aux_quat0": P_i(0) (N, 4)}``, the keyword
    arguments of ``baselines.VelocityFreeController(config, gains=..., aux_quat0=...)``. Every named
    scenario takes the paper's Section VII values (:data:`PAPER_GAINS`) for its mode and
    ``P_i(0) = identity``; a scenario with other reference gains would return them here.
    """
    config = make_scenario(name, **overrides)
    return {
        "gains": dict(PAPER_GAINS[config.mode]),
        "aux_quat0": np.tile(so3.IDENTITY, (config.n_agents, 1)),
    }

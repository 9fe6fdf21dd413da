"""What every study of :mod:`train.theory` shares: the modes, the gains, building a controller and a
configuration, the substep rule, and the success rule (taken from :mod:`train.evaluate`)."""

from __future__ import annotations

import math
import warnings
from typing import Any

import numpy as np
from numpy.typing import NDArray

from baselines import Gains, RepeatedEigenvalueWarning, VelocityFreeController
from quatsync_env import SyncConfig, so3
from quatsync_env.graph import NotATreeWarning
from quatsync_env.scenarios import make_scenario
from train import evaluate

MODES = ("leaderless", "leader_follower")

DISTINCT_GAINS = {
    "leaderless": Gains(k_q=0.04, k_p=0.1, c_rho=(1.0, 2.0), c_gamma=(1.0, 2.0)),
    "leader_follower": Gains(k_q=0.08, k_p=0.1, k_1=0.16, c_rho=(1.0, 2.0), c_gamma=(1.0, 2.0), c_d=(2.0, 1.0)),
}
"""Section VII's k gains with c = (1, 2) (``c_d = (2, 1)``): W eigenvalues (1, 2, 3), all distinct, as the
hypothesis below ``eq:auxiliary`` asks (the paper's own c = 2, 2 give (2, 2, 4))."""

OMEGA_TOL = 0.01
"""|omega| [rad/s] below which a run counts as at rest (``omega -> 0`` of the desired sets ``Gamma_Q``,
``Gamma_d``)."""


def controller(config: SyncConfig, gains: Gains | None = None, n_envs: int = 1) -> VelocityFreeController:
    """The paper's law (the repeated-eigenvalue warning of the paper's own gains silenced: it is reported)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RepeatedEigenvalueWarning)
        return VelocityFreeController(config, gains=gains, n_envs=n_envs)


def paper_on_graph(mode: str, n_agents: int, edges, **overrides: Any) -> SyncConfig:
    """The paper's scenario of ``mode`` (inertia, ``a_l``, dt) on another graph: its explicit initial
    attitudes and rates (sized for its ten agents) are dropped, so initial states are drawn (``overrides``
    may set the draw). Non-tree graphs are accepted without the NotATreeWarning. The controller's gains
    and ``P_i(0)`` live in ``baselines`` (:func:`controller`)."""
    kw: dict[str, Any] = dict(n_agents=n_agents, edges=tuple(tuple(e) for e in edges), init_quat=None, init_omega=None)
    kw.update(overrides)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", NotATreeWarning)
        return make_scenario(f"paper_{mode}", **kw)


def substeps(dt: float) -> int:
    """RK4 substeps of at most 0.01 s (as the independent sampled-data measurement of docs/baselines.md)."""
    return max(1, int(np.ceil(dt / 0.01 - 1e-9)))


def aux_error_deg(quat: NDArray, aux: NDArray) -> NDArray:
    """The largest angle of ``P~_i = P_i (x) Q_i^-1`` over the agents [deg], shape (...,)."""
    return np.rad2deg(so3.relative_angle(aux, quat).max(axis=-1))


def desired_set_times(
    sync_deg: NDArray, aux_deg: NDArray, omega_max: NDArray, t: NDArray, threshold_deg: float = 1.0
) -> dict[str, NDArray]:
    """Times from which a run stays in a neighbourhood of the desired set ``Gamma_Q`` / ``Gamma_d``, each by
    :func:`train.evaluate.settle_time` (strictly below from that sample to the end; ``inf`` otherwise):
    the synchronisation error below ``threshold_deg``, the auxiliary errors ``P~_i`` below ``threshold_deg``
    and ``max |omega_i|`` below :data:`OMEGA_TOL`. ``desired`` is the latest of the three.

    Args: series (B, T) and their sample times t (T,)."""
    out = {
        "sync": evaluate.settle_time(sync_deg, t, threshold_deg),
        "aux": evaluate.settle_time(aux_deg, t, threshold_deg),
        "omega": evaluate.settle_time(omega_max, t, OMEGA_TOL),
    }
    out["desired"] = np.maximum(np.maximum(out["sync"], out["aux"]), out["omega"])
    return out


def wilson_interval(k: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """95% Wilson score interval of a binomial proportion ``k / n``."""
    if n <= 0:
        raise ValueError(f"n must be positive, got {n}")
    p = k / n
    den = 1.0 + z * z / n
    mid = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return max(0.0, mid - half), min(1.0, mid + half)


def fmt(x: Any, spec: str = ".3g") -> str:
    return "-" if x is None else format(x, spec)


def public(d: dict[str, Any]) -> dict[str, Any]:
    """``d`` without its private (``_``-prefixed) entries, for results.json."""
    return {k: v for k, v in d.items() if not k.startswith("_")}

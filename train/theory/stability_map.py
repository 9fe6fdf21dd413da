"""(f) A stability map over the control period dt and a neighbour delay of k control periods.

The paper's analysis (Theorems 1 and 2) is in continuous time with instantaneous exchange. Here the loop is
the one the env runs: torque (``eq:distributed_torque2`` / ``lt``) and ``beta`` (``eq:auxiliary``) computed
from the measurements at ``t_n = n dt`` and held over ``[t_n, t_n + dt)``, ``P_i <- P_i (x) exp(beta_i dt / 2)``
(``eq:auxiliary_system_agent``), and every neighbour measurement ``b_j`` arriving k periods late (own
measurements, ``P_i`` and the leader's reference immediate): the env's ``SyncConfig.link_delay``.

**Prediction.** Linearised at synchronisation in the chart of :mod:`baselines.theory` (body-frame rotation
vectors ``theta_Q``, ``theta_P`` and ``omega``), with the torque held, the plant (``eq:followersa``-
``eq:followersb``, whose gyroscopic term is second order) is a double integrator and one period is exactly::

    u_n = (tau_n, beta_n) = K_own (theta_Q(n), theta_P(n)) + K_nbr theta_Q(n - k)
    theta_Q(n+1) = theta_Q + dt omega + dt^2/2 J^-1 tau_n,  omega(n+1) = omega + dt J^-1 tau_n,
    theta_P(n+1) = theta_P + dt beta_n

with a buffer of the last k values of ``theta_Q`` in the state. ``K_own`` and ``K_nbr`` are central
differences of :func:`baselines.theory.closed_loop_inputs` (its ``neighbour_quat`` feeds the neighbour slots).
Leaderless, the common rotation (every ``theta_Q`` and ``theta_P`` equal, ``omega = 0``) is invariant with
eigenvalue 1; the spectral radius is taken on the quotient by that subspace. Spectral radius below 1:
locally asymptotically stable.

**Simulation.** The same grid through the env (``link_delay = k``) and ``VelocityFreeController`` (paper
scenarios and gains,
RK4 substeps of at most 0.01 s), from a small perturbation of synchronisation (every ``theta_Q``,
``theta_P`` of up to 5 deg, ``omega = 0``); a cell **converges** by the rule of :func:`simulate_cell`.
"""

from __future__ import annotations

from collections import deque
from typing import Any

import numpy as np
from numpy.typing import NDArray

from baselines import Gains
from baselines import theory as th
from quatsync_env import ObsLayout, Simulator, SyncConfig, graph, so3
from quatsync_env.scenarios import make_scenario
from train import evaluate

from .common import MODES, aux_error_deg, controller, paper_on_graph, substeps


def input_gains(
    config: SyncConfig, gains: Gains, eps: float = 1e-6, base_quat: NDArray | None = None
) -> tuple[NDArray, NDArray, NDArray]:
    """``(K_q, K_p, K_nbr)``, each (6N, 3N): the derivatives of ``(tau, beta)`` (stacked per agent) at
    synchronisation with respect to the own ``theta_Q``, to ``theta_P``, and to the ``theta_Q`` seen in the
    neighbour slots (central differences of step ``eps``). Synchronisation is at ``config.quat_d``
    (leader-follower; identity when None) or at the common attitude ``base_quat`` (leaderless; default
    identity): with an anisotropic inertia the loop depends on where it synchronises."""
    eq = th.undesired_equilibrium(config, gains, "desired", base_quat=base_quat)
    n = config.n_agents
    probes = eps * np.concatenate((np.eye(3 * n), -np.eye(3 * n))).reshape(-1, n, 3)  # (6N, N, 3)
    moved = so3.quat_mul(eq.quat, so3.exp_map(0.5 * probes))
    base_q = np.broadcast_to(eq.quat, moved.shape)
    base_p = np.broadcast_to(eq.aux, moved.shape)
    qd = None if eq.quat_d is None else np.broadcast_to(eq.quat_d, (moved.shape[0], 4))
    aux_moved = so3.quat_mul(eq.aux, so3.exp_map(0.5 * probes))

    def derivative(quat, aux, nbr) -> NDArray:
        tau, beta = th.closed_loop_inputs(config, gains, quat, aux, qd, neighbour_quat=nbr)
        u = np.concatenate((tau, beta), axis=-2).reshape(2 * 3 * n, -1)  # rows: probes, cols: (tau, beta)
        return ((u[: 3 * n] - u[3 * n :]) / (2.0 * eps)).T

    return (
        derivative(moved, base_p, base_q),
        derivative(base_q, aux_moved, base_q),
        derivative(base_q, base_p, moved),
    )


def sampled_delay_matrix(
    config: SyncConfig, gains: Gains, dt: float, delay: int, k_gains=None
) -> tuple[NDArray, NDArray | None]:
    """The one-period map ``A`` of the linearised sampled, delayed loop (see the module docstring) on
    ``z = (theta_Q, theta_P, omega, theta_Q(n-1), ..., theta_Q(n-delay))``, and (leaderless) an orthonormal
    basis (dim, 3) of the invariant common-rotation subspace (None leader-follower)."""
    if isinstance(delay, bool) or not isinstance(delay, (int, np.integer)) or delay < 0:
        raise ValueError(f"delay must be a non-negative integer number of periods, got {delay!r}")
    if not dt > 0:
        raise ValueError(f"dt must be positive, got {dt!r}")
    n = config.n_agents
    m = 3 * n
    k_q, k_p, k_n = input_gains(config, gains) if k_gains is None else k_gains
    inertia = np.broadcast_to(np.asarray(config.inertia, dtype=float), (n, 3, 3))
    jinv = np.zeros((m, m))
    for i in range(n):
        jinv[3 * i : 3 * i + 3, 3 * i : 3 * i + 3] = np.linalg.inv(inertia[i])
    dim = 3 * m + m * delay
    a = np.zeros((dim, dim))
    tq, tp, tw = slice(0, m), slice(m, 2 * m), slice(2 * m, 3 * m)
    nbr_col = tq if delay == 0 else slice(3 * m + (delay - 1) * m, 3 * m + delay * m)
    # u = (tau, beta) as a linear function of z
    u = np.zeros((2 * m, dim))
    u[:, tq] += k_q
    u[:, tp] += k_p
    u[:, nbr_col] += k_n
    tau, beta = u[:m], u[m:]
    a[tq, tq] = np.eye(m)
    a[tq, tw] = dt * np.eye(m)
    a[tq] += 0.5 * dt * dt * jinv @ tau
    a[tw, tw] = np.eye(m)
    a[tw] += dt * jinv @ tau
    a[tp, tp] = np.eye(m)
    a[tp] += dt * beta
    for j in range(delay):  # buffer: slot 0 <- theta_Q(n), slot j <- slot j - 1
        row = slice(3 * m + j * m, 3 * m + (j + 1) * m)
        src = tq if j == 0 else slice(3 * m + (j - 1) * m, 3 * m + j * m)
        a[row, src] = np.eye(m)
    if config.leader_follower:
        return a, None
    sym = np.zeros((dim, 3))
    for blk in [tq, tp] + [slice(3 * m + j * m, 3 * m + (j + 1) * m) for j in range(delay)]:
        sym[blk] = np.tile(np.eye(3), (n, 1))
    return a, np.linalg.qr(sym)[0]


def spectral_radius(a: NDArray, sym: NDArray | None) -> float:
    """Largest |eigenvalue| of ``a``, on the quotient by the invariant subspace spanned by ``sym``."""
    if sym is None:
        return float(np.abs(np.linalg.eigvals(a)).max())
    if np.abs(a @ sym - sym).max() > 1e-9:
        raise AssertionError("the common-rotation subspace is not invariant with eigenvalue 1")
    full = np.linalg.qr(np.concatenate((sym, np.eye(a.shape[0])), axis=1))[0]
    comp = full[:, sym.shape[1] : a.shape[0]]
    return float(np.abs(np.linalg.eigvals(comp.T @ a @ comp)).max())


DEGREE_TREES: dict[str, tuple[tuple[int, int], ...]] = {
    "path": graph.path_edges(10),
    "paper tree": graph.PAPER_TREE_EDGES,
    "hub": ((0, 1), (0, 2), (0, 3), (0, 4), (0, 5), (1, 6), (2, 7), (3, 8), (4, 9)),
    "star": graph.star_edges(10),
}
"""Ten-agent trees of maximum degree 2, 3, 5 and 9 for the map over the maximum degree."""


def scenario(mode: str, dt: float = 0.01, edges=None) -> SyncConfig:
    """The paper's scenario of ``mode`` at period ``dt`` (RK4 substeps of at most 0.01 s), on ``edges``
    (default the paper's tree)."""
    if edges is None:
        return make_scenario(f"paper_{mode}", dt=dt, substeps=substeps(dt))
    n_agents = 1 + max(max(e) for e in edges)
    return paper_on_graph(mode, n_agents, edges, dt=dt, substeps=substeps(dt))


def sampled_loop_radius(config: SyncConfig, gains: Gains, dt: float, at_quat: NDArray | None = None) -> float:
    """Spectral radius of the linearised sampled loop without delay (:func:`sampled_delay_matrix`) at period
    ``dt``, synchronised at ``at_quat`` (4,): ``Q_d`` in leader-follower mode (default ``config.quat_d``), the
    common attitude leaderless (default identity). Below 1: locally asymptotically stable."""
    if config.leader_follower:
        cfg = config if at_quat is None else config.replace(quat_d=np.asarray(at_quat, dtype=float))
        kg = input_gains(cfg, gains)
    else:
        cfg, kg = config, input_gains(config, gains, base_quat=at_quat)
    return spectral_radius(*sampled_delay_matrix(cfg, gains, dt, 0, kg))


def predicted_map(mode: str, dts: list[float], delays: list[int], edges=None) -> NDArray:
    """Spectral radius (len(dts), len(delays)) on the paper scenario of ``mode`` with its gains."""
    cfg = scenario(mode, edges=edges)
    gains = Gains.paper(cfg.mode)
    kg = input_gains(cfg, gains)
    return np.array([[spectral_radius(*sampled_delay_matrix(cfg, gains, dt, k, kg)) for k in delays] for dt in dts])


class DelayedNeighbours:
    """Feeds a policy observations whose neighbour slots (:class:`quatsync_env.ObsLayout`'s ``neighbors``
    part) are those of ``delay`` control periods earlier (the first observation until then); own parts
    untouched. An independent queue-based delay for the env without a delayed channel."""

    def __init__(self, policy: Any, config: SyncConfig, delay: int) -> None:
        self.policy, self.delay = policy, int(delay)
        self.nbr = ObsLayout.from_config(config).neighbors
        self.queue: deque[NDArray] = deque(maxlen=self.delay + 1)

    def act_batch(self, obs: NDArray) -> NDArray:
        obs = np.asarray(obs)
        if not self.queue:
            self.queue.extend([obs.copy()] * self.delay)
        self.queue.append(obs.copy())
        seen = obs.copy()
        seen[..., self.nbr] = self.queue[0][..., self.nbr]
        return self.policy.act_batch(seen)


def delayed_loop(config: SyncConfig, delay: int) -> tuple[SyncConfig, Any]:
    """The env configuration and the policy of the loop with every neighbour measurement ``delay`` periods
    late: the env's own channel (``SyncConfig.link_delay``) and the plain controller. (:class:`DelayedNeighbours`
    over ``config`` is the same loop, bit for bit, written independently.)"""
    cfg = config.replace(link_delay=int(delay))
    return cfg, controller(cfg)


def simulate_cell(mode: str, dt: float, delay: int, seconds: float, seed: int = 0, edges=None) -> dict[str, Any]:
    """Run the paper scenario of ``mode`` at period ``dt`` with neighbour delay ``delay`` from a small
    perturbation of synchronisation. The error is the larger of the synchronisation error of
    :mod:`train.evaluate` and the largest ``P~_i`` angle [deg] (a common mode of ``P`` against ``Q`` moves no
    edge). **Converged**: the error settles below half its initial value (the rule of
    :func:`train.evaluate.settle_time`) and its fitted exponential rate over the second half is negative
    (a slowly growing mode can still be below half at the end). A run stops early above 90 deg. (No early
    stop when small: the fast modes decay long before a slowly growing one shows.)"""
    cfg, policy = delayed_loop(scenario(mode, dt, edges), delay)
    ctrl = policy.policy if isinstance(policy, DelayedNeighbours) else policy
    n = cfg.n_agents
    rng = np.random.default_rng(seed)
    base = np.array(so3.IDENTITY if cfg.quat_d is None else cfg.quat_d, dtype=float)

    def small() -> NDArray:
        v = rng.normal(size=(n, 3))
        ang = np.deg2rad(5.0) * rng.uniform(size=(n, 1))
        return so3.quat_mul(base, so3.exp_map(0.5 * ang * v / np.linalg.norm(v, axis=-1, keepdims=True)))

    sim = Simulator(cfg)
    sim.reset()
    obs = sim.set_state(quat=small()[None], omega=np.zeros((1, n, 3)))
    ctrl.set_aux_quat(small())
    steps = int(round(seconds / dt))
    err = np.empty(steps + 1)
    err[0] = max(evaluate.sync_error_deg(sim)[0], aux_error_deg(sim.quat, ctrl.aux_quat)[0])
    for k in range(steps):
        obs, _, _, info = sim.step(policy.act_batch(obs))
        err[k + 1] = max(
            evaluate.step_error_deg(info, cfg.leader_follower)[0], aux_error_deg(sim.quat, ctrl.aux_quat)[0]
        )
        if not np.isfinite(err[k + 1]) or err[k + 1] > 90.0:
            err[k + 1 :] = err[k + 1]  # far from synchronisation: the cell has diverged
            break
    t = dt * np.arange(err.size)
    t_half = float(evaluate.settle_time(err[None], t, 0.5 * err[0])[0])
    second = t >= t[-1] / 2
    rate = float(np.polyfit(t[second], np.log(np.maximum(err[second], 1e-12)), 1)[0])
    return {
        "mode": mode,
        "dt": dt,
        "delay_periods": delay,
        "delay_s": delay * dt,
        "initial_error_deg": float(err[0]),
        "final_error_deg": float(err[-1]),
        "simulated_s": float(t[-1]),
        "max_error_second_half_deg": float(err[second].max()),
        "time_to_half_s": t_half if np.isfinite(t_half) else None,
        "fitted_rate_second_half": rate,
        "converged": bool(np.isfinite(t_half) and rate < 0.0),
    }


def boundary_agreement(stable: NDArray, converged: NDArray) -> dict[str, Any]:
    """Compare the predicted (``stable``) and simulated (``converged``) maps, both (n_dt, n_delay) bool:
    per delay the largest stable / converging dt index, per dt the largest stable / converging delay index
    (-1 when none), and whether each pair is within one grid step."""

    def last_true(v: NDArray) -> int:
        idx = np.flatnonzero(v)
        return int(idx.max()) if idx.size else -1

    per_delay = [(last_true(stable[:, j]), last_true(converged[:, j])) for j in range(stable.shape[1])]
    per_dt = [(last_true(stable[i]), last_true(converged[i])) for i in range(stable.shape[0])]
    return {
        "cells_agree": int((stable == converged).sum()),
        "cells": int(stable.size),
        "dt_boundary_index_per_delay": per_delay,
        "delay_boundary_index_per_dt": per_dt,
        "max_boundary_gap_steps": int(max(abs(p - s) for p, s in per_delay + per_dt)),
        "within_one_step": bool(all(abs(p - s) <= 1 for p, s in per_delay + per_dt)),
    }


def degree_map(dts: list[float], delays: list[int], seconds: float, seed: int = 0) -> list[dict[str, Any]]:
    """Leaderless: the map over dt x delay on trees of different maximum degree (:data:`DEGREE_TREES`)."""
    out = []
    for name, edges in DEGREE_TREES.items():
        rho = predicted_map("leaderless", dts, delays, edges)
        conv = np.array(
            [[simulate_cell("leaderless", dt, k, seconds, seed, edges)["converged"] for k in delays] for dt in dts]
        )
        agree = boundary_agreement(rho < 1.0, conv)
        out.append(
            {
                "graph": name,
                "max_degree": scenario("leaderless", edges=edges).graph_obj.max_degree,
                "delays": delays,
                "spectral_radius": rho.tolist(),
                "converged": conv.tolist(),
                "largest_stable_dt_per_delay": [
                    dts[i] if i >= 0 else None for i, _ in agree["dt_boundary_index_per_delay"]
                ],
                "largest_converging_dt_per_delay": [
                    dts[j] if j >= 0 else None for _, j in agree["dt_boundary_index_per_delay"]
                ],
                "agreement": agree,
            }
        )
    return out


def paper_start(delays=(5, 6, 10), seconds: float = 120.0, dt: float = 0.01) -> list[dict[str, Any]]:
    """The paper's leaderless scenario from its own initial conditions (large angles, so beyond the
    linearisation) at period ``dt`` with each neighbour delay: the max edge angle at 30, 60, 90 and 120 s
    and its largest value over the last 10 s [deg]."""
    out = []
    for k in delays:
        cfg, ctrl = delayed_loop(scenario("leaderless", dt), k)
        sim = Simulator(cfg)
        obs = sim.reset()
        steps = int(round(seconds / dt))
        err = np.empty(steps + 1)
        err[0] = evaluate.sync_error_deg(sim)[0]
        for n in range(steps):
            obs, _, _, info = sim.step(ctrl.act_batch(obs))
            err[n + 1] = info["max_edge_angle_deg"][0]
        marks = [s_ for s_ in (30.0, 60.0, 90.0, 120.0) if s_ <= seconds]
        out.append(
            {
                "delay_periods": int(k),
                "dt": dt,
                "error_at_deg": {f"{s_:g}s": float(err[int(round(s_ / dt))]) for s_ in marks},
                "max_last_10s_deg": float(err[-int(round(10.0 / dt)) :].max()),
            }
        )
    return out


def run(quick: bool, log=print, seed: int = 0) -> dict[str, Any]:
    """Study (f): predicted spectral radius and simulated outcome on the grid, both modes."""
    if quick:
        dts, delays, secs, modes = [0.01, 0.03, 0.05], [0, 2, 5], 40.0, ("leaderless",)
    else:
        dts = [0.005, 0.01, 0.015, 0.02, 0.025, 0.03, 0.035, 0.04, 0.045, 0.05, 0.06, 0.08, 0.1]
        delays, secs, modes = list(range(11)), 60.0, MODES
    out: dict[str, Any] = {"dts": dts, "delays": delays, "seconds": secs, "modes": {}}
    for mode in modes:
        rho = predicted_map(mode, dts, delays)
        cells = [[simulate_cell(mode, dt, k, secs, seed) for k in delays] for dt in dts]
        conv = np.array([[c["converged"] for c in row] for row in cells])
        agree = boundary_agreement(rho < 1.0, conv)
        log(
            f"  (f) {mode}: {agree['cells_agree']}/{agree['cells']} cells agree, "
            f"largest boundary gap {agree['max_boundary_gap_steps']} grid step(s)"
        )
        out["modes"][mode] = {
            "spectral_radius": rho.tolist(),
            "predicted_rate_per_s": (np.log(rho) / np.asarray(dts)[:, None]).tolist(),
            "converged": conv.tolist(),
            "cells": [c for row in cells for c in row],
            "agreement": agree,
        }
    if not quick:
        out["paper_start"] = paper_start()
        out["max_degree"] = degree_map(dts, [0, 2], secs, seed)
        for r in out["max_degree"]:
            log(
                f"  (f) max degree {r['max_degree']} ({r['graph']}): "
                f"within one step: {r['agreement']['within_one_step']}"
            )
    return out

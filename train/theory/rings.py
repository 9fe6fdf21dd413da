"""(e) The tree assumption (``as2``) is necessary: graphs with a cycle have stable "twisted" equilibria.

On a graph with one cycle of length L (a ring, or a tree plus one chord), a **twisted** state puts every
cycle edge at ``360 w / L`` deg about one common axis ``u`` (winding number ``w``), every other edge at the
identity, ``P_i = Q_i`` and ``omega = 0``. It is an equilibrium of the closed loop (``eq:followersb`` with
``eq:distributed_torque2``, ``eq:auxiliary_system_agent`` with ``eq:auxiliary``) exactly when ``u`` is an
eigenvector of ``W_rho``: the two edge terms ``sigma_k`` (the ``chi`` of ``general_lem``) at an agent are
``+-2 sin(a/2) cos(a/2) W_rho u - 2 sin^2(a/2) u^x W_rho u`` and their sum ``-4 sin^2(a/2) u^x W_rho u``
vanishes only then. The study builds these states, shows that the residual is ~0 and that the
linearisation (the chart Jacobian of :mod:`baselines.theory`) has no eigenvalue with positive real part,
only the zero modes of the family of equilibria (the free common attitude, 3, and with the paper's
repeated eigenvalues a free axis in the 2-eigenspace, 1 more), and measures the basin: the fraction of
random starts that end twisted rather than synchronised, with a 95% Wilson interval.
"""

from __future__ import annotations

from collections import deque
from typing import Any

import numpy as np

from baselines import Gains
from baselines import theory as th
from quatsync_env import Simulator, SyncConfig, graph, so3
from train import evaluate

from .common import DISTINCT_GAINS, OMEGA_TOL, controller, paper_on_graph, wilson_interval
from .equilibria import linearise

TREE_CHORD = (3, 5)
"""The chord added to the paper's tree: it closes the 5-cycle 3-1-0-2-5 (0-based; the paper's 4-2-1-3-6)."""


def ring_edges(n: int) -> tuple[tuple[int, int], ...]:
    """The n-ring ``0-1-...-(n-1)-0``."""
    if n < 3:
        raise ValueError(f"a ring needs at least 3 agents, got {n}")
    return tuple((i, (i + 1) % n) for i in range(n))


GRAPHS: dict[str, tuple[int, tuple[tuple[int, int], ...]]] = {
    "ring6": (6, ring_edges(6)),
    "ring10": (10, ring_edges(10)),
    "tree+chord": (10, graph.PAPER_TREE_EDGES + (TREE_CHORD,)),
}
"""The graphs of study (e): name -> (agents, edges)."""


def ring_config(n_agents: int, edges, **overrides: Any) -> SyncConfig:
    """The paper's leaderless scenario (inertia, ``a_l``, gains) on another graph, random initial state
    (attitudes uniform on SO(3), rates uniform in the ball of 0.5 rad/s)."""
    return paper_on_graph("leaderless", n_agents, edges, init_attitude="uniform", init_max_rate=0.5, **overrides)


def the_cycle(config: SyncConfig) -> list[int]:
    """The agents of the graph's only cycle, in order along it. ``ValueError`` unless the connected graph
    has exactly one cycle (as many edges as agents)."""
    g = config.graph_obj
    n = config.n_agents
    if g.n_edges != n:
        raise ValueError(
            f"need a connected graph with exactly one cycle (as many edges as agents), got {g.n_edges} edges for {n}"
        )
    parent = {0: -1}
    queue = deque([0])
    chord = None
    while queue:
        x = queue.popleft()
        for y in g.neighbors(x):
            if y not in parent:
                parent[y] = x
                queue.append(y)
            elif parent[x] != y and chord is None:
                chord = (x, y)
    assert chord is not None  # n edges on n connected agents: one edge closes a cycle

    def to_root(x: int) -> list[int]:
        path = [x]
        while parent[path[-1]] != -1:
            path.append(parent[path[-1]])
        return path

    a, b = to_root(chord[0]), to_root(chord[1])
    common = set(a) & set(b)
    a_part = [x for x in a if x not in common]
    b_part = [x for x in b if x not in common]
    top = next(x for x in a if x in common)
    return a_part + [top] + b_part[::-1]


def twisted_equilibrium(config: SyncConfig, gains: Gains, eig: int, winding: int = 1) -> th.Equilibrium:
    """The twisted state about the ``eig``-th eigenvector ``u`` of ``W_rho``: the cycle's agents at
    rotations ``2 pi w j / L`` about ``u`` (left-multiplied, so every cycle edge's ``Q~_k`` is a rotation
    by ``2 pi w / L`` about ``u``), the other agents at the rotation of the cycle agent they hang from,
    ``P_i = Q_i``, ``omega = 0``. ``index`` holds L, ``eig`` the eigenvector."""
    cyc = the_cycle(config)
    n, length = config.n_agents, len(cyc)
    mu, vec = np.linalg.eigh(gains.weight_matrices(config.ref_vectors)["rho"])
    u = vec[:, eig]
    phase = {c: 2.0 * np.pi * winding * j / length for j, c in enumerate(cyc)}
    queue = deque(cyc)
    g = config.graph_obj
    while queue:
        x = queue.popleft()
        for y in g.neighbors(x):
            if y not in phase:
                phase[y] = phase[x]
                queue.append(y)
    quat = np.stack([so3.axis_angle(u, phase[i]) for i in range(n)])
    detail = (
        f"cycle {cyc} twisted {360.0 * winding / length:.4g} deg per edge about the W_rho eigenvector "
        f"{u.round(4).tolist()} (mu = {mu[eig]:.4g})"
    )
    return th.Equilibrium(quat, quat.copy(), None, "twisted", detail, index=length, eig=int(eig))


def twisted_linearisation(name: str, gains_name: str, gains: Gains) -> list[dict[str, Any]]:
    """Residual and spectrum at the twisted states about each eigenvector of ``W_rho``."""
    n, edges = GRAPHS[name]
    cfg = ring_config(n, edges)
    out = []
    for e in range(3):
        eq = twisted_equilibrium(cfg, gains, e)
        lin = linearise(cfg, gains, eq)
        ev = lin.pop("_eigvals")
        lin.pop("_jac")
        nonzero = ev[np.abs(ev) >= 1e-7]
        out.append(
            {
                "graph": name,
                "gains": gains_name,
                "eig": e,
                "edge_angle_deg": 360.0 / eq.index,
                "detail": eq.detail,
                **lin,
                "max_real_nonzero_eig": float(nonzero.real.max()),
                "V_star": float(th.lyapunov(cfg, gains, eq.quat, eq.aux, eq.omega)),
            }
        )
    return out


def classify(config: SyncConfig, quat: np.ndarray, sync_deg: np.ndarray, omega_max: float, tol_deg: float = 2.0):
    """``("synchronised", 0)``, ``("twisted", w)`` or ``("other", 0)`` for a final state: synchronised by
    the settle rule of :mod:`train.evaluate` (``sync_deg`` is the run's error series); twisted when at rest
    (max |omega| below ``OMEGA_TOL``) with every cycle edge within ``tol_deg`` of ``360 w / L`` deg, w >= 1,
    every other edge within ``tol_deg`` of 0 and the cycle edges' axes parallel."""
    if np.isfinite(evaluate.settle_time(sync_deg[None], np.arange(sync_deg.size, dtype=float), 1.0)[0]):
        return "synchronised", 0
    g = config.graph_obj
    cyc = the_cycle(config)
    on_cycle = np.array([int(s) in cyc and int(d) in cyc for s, d in g.edges])
    rel = so3.quat_mul(quat[g.src], so3.quat_inv(quat[g.dst]))
    ang = np.rad2deg(so3.angle(rel))
    w = int(round(ang[on_cycle].mean() * len(cyc) / 360.0))
    if omega_max >= OMEGA_TOL or w < 1 or np.abs(ang[on_cycle] - 360.0 * w / len(cyc)).max() > tol_deg:
        return "other", 0
    if (~on_cycle).any() and ang[~on_cycle].max() > tol_deg:
        return "other", 0
    axes = rel[on_cycle, :3] / np.linalg.norm(rel[on_cycle, :3], axis=-1, keepdims=True)
    if np.abs(axes @ axes[0]).min() < np.cos(np.deg2rad(tol_deg)):
        return "other", 0
    return "twisted", w


def basin(name: str, n_starts: int, horizon: float, seed: int, gains: Gains | None = None) -> dict[str, Any]:
    """``n_starts`` random starts (attitudes and ``P_i(0)`` uniform on SO(3), rates uniform in the ball of
    0.5 rad/s, seeded) on graph ``name`` with the paper's gains (or ``gains``), batched in one Simulator
    at dt = 0.01 s for ``horizon`` seconds; each final state classified by :func:`classify`."""
    n, edges = GRAPHS[name]
    cfg = ring_config(n, edges, max_steps=int(round(horizon / 0.01)))
    gains = Gains.paper(cfg.mode) if gains is None else gains
    sim = Simulator(cfg, n_envs=n_starts)
    obs = sim.reset(seed=seed)
    ctrl = controller(cfg, gains, n_envs=n_starts)
    ctrl.set_aux_quat(so3.random_quat(np.random.default_rng(seed + 7919), (n_starts, n)))
    steps = cfg.max_steps
    err = np.empty((n_starts, steps + 1))
    err[:, 0] = evaluate.sync_error_deg(sim)
    for k in range(steps):
        obs, _, _, info = sim.step(ctrl.act_batch(obs))
        err[:, k + 1] = evaluate.step_error_deg(info, False)
    wmax = np.linalg.norm(sim.omega, axis=-1).max(axis=-1)
    labels = [classify(cfg, sim.quat[b], err[b], float(wmax[b])) for b in range(n_starts)]
    n_tw = sum(lab == "twisted" for lab, _ in labels)
    n_sync = sum(lab == "synchronised" for lab, _ in labels)
    cyc_len = len(the_cycle(cfg))
    return {
        "graph": name,
        "n_agents": n,
        "cycle_length": cyc_len,
        "twisted_edge_angle_deg": 360.0 / cyc_len,
        "n_starts": n_starts,
        "horizon_s": horizon,
        "seed": seed,
        "n_twisted": int(n_tw),
        "n_synchronised": int(n_sync),
        "n_other": int(n_starts - n_tw - n_sync),
        "twisted_fraction": n_tw / n_starts,
        "twisted_fraction_ci95_wilson": wilson_interval(n_tw, n_starts),
        "windings": sorted({w for lab, w in labels if lab == "twisted"}),
        "final_sync_error_deg": err[:, -1].round(4).tolist(),
    }


def run(quick: bool, seed: int = 0) -> dict[str, Any]:
    """Study (e): the twisted states' linearisation on every graph (paper and distinct gains) and the basin
    (40 starts per graph, 200 s; quick: 20 starts, 120 s)."""
    lin = [
        r
        for name in GRAPHS
        for gname, g in (("paper", Gains.paper("leaderless")), ("distinct", DISTINCT_GAINS["leaderless"]))
        for r in twisted_linearisation(name, gname, g)
    ]
    n_starts, horizon = (20, 120.0) if quick else (40, 200.0)
    basins = [basin(name, n_starts, horizon, seed + 101 * k) for k, name in enumerate(GRAPHS)]
    return {"linearisation": lin, "basin": basins}

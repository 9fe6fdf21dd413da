"""The paper's analysis made computable: Lyapunov functions, the continuous-time closed loop, its
undesired equilibria and their numerical linearisation. Used by ``train.verify_theory`` and the tests.

State of a closed loop, batched over any leading shape ``(...)``: ``quat`` (..., N, 4) the bodies'
attitudes ``Q_i``, ``aux`` (..., N, 4) the auxiliary quaternions ``P_i``, ``omega`` (..., N, 3) [rad/s],
and in leader-follower mode ``quat_d`` (..., 4). Edge ``k = (src, dst)`` of the config's graph carries
``Q~_k = Q_src (x) Q_dst^-1`` (the paper's ``Q_j (x) Q_i^-1``, tail ``j = src``, head ``i = dst``).
Agent 0 is the leader (the paper's agent 1).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from quatsync_env import so3
from quatsync_env.config import SyncConfig
from quatsync_env.dynamics import euler_rates, kinetic_energy
from quatsync_env.measurements import body_vectors

from .controllers import velocity_free_law
from .gains import Gains


def _leader_gain(gains: Gains) -> float:
    """``k_1`` of ``lt`` (40), which leader-follower mode needs (as :meth:`Gains.validate` checks)."""
    if gains.k_1 is None:
        raise ValueError("leader_follower mode needs the gains k_1 and c_d (eq. 40), got None")
    return gains.k_1


def _quad(v: NDArray, w: NDArray) -> NDArray:
    """``v^T W v`` over the last axis; v (..., 3), W (3, 3)."""
    return np.einsum("...i,ij,...j->...", v, w, v)


def aux_error(quat: NDArray, aux: NDArray) -> NDArray:
    """``P~_i = P_i (x) Q_i^-1`` (Section V), shape (..., N, 4)."""
    return so3.quat_mul(aux, so3.quat_inv(quat))


def psi(quat: NDArray, aux: NDArray, w_gamma: NDArray) -> NDArray:
    """``psi_i = 2 (eps~_i I - p~_i^x) W_gamma p~_i``, ``eq:psi`` (25), shape (..., N, 3)."""
    return so3.chi(aux_error(quat, aux), w_gamma)


def lyapunov_terms(
    config: SyncConfig,
    gains: Gains,
    quat: NDArray,
    aux: NDArray,
    omega: NDArray,
    quat_d: NDArray | None = None,
) -> dict[str, NDArray]:
    """The terms of the Lyapunov function ``Lyap2`` (23) (leaderless) or
    ``elf_lyapunov`` (leader-follower) [J].

    ``V = 2 k_Q sum_k q~_k^T W_rho q~_k + 2 k_P sum_i p~_i^T W_gamma p~_i [+ 2 k_1 qbar_1^T W_d qbar_1]
    + 1/2 omega^T J omega``, with ``Qbar_1 = Q_d (x) Q_1^-1``. Every term is sign-invariant.

    Returns:
        dict of arrays of shape (...): ``edges``, ``aux``, ``leader`` (0 in leaderless mode),
        ``kinetic`` and their sum ``V``.
    """
    w = gains.weight_matrices(config.ref_vectors)
    g = config.graph_obj
    rel = so3.quat_mul(quat[..., g.src, :], so3.quat_inv(quat[..., g.dst, :]))
    out = {
        "edges": 2.0 * gains.k_q * _quad(rel[..., :3], w["rho"]).sum(axis=-1),
        "aux": 2.0 * gains.k_p * _quad(aux_error(quat, aux)[..., :3], w["gamma"]).sum(axis=-1),
        "kinetic": kinetic_energy(omega, np.asarray(config.inertia)).sum(axis=-1),
    }
    if config.leader_follower:
        if quat_d is None:
            raise ValueError("leader_follower mode needs quat_d for the Lyapunov function elf_lyapunov")
        qbar = so3.quat_mul(quat_d, so3.quat_inv(quat[..., 0, :]))
        out["leader"] = 2.0 * _leader_gain(gains) * _quad(qbar[..., :3], w["d"])
    else:
        out["leader"] = np.zeros_like(out["edges"])
    out["V"] = out["edges"] + out["aux"] + out["leader"] + out["kinetic"]
    return out


def lyapunov(config, gains, quat, aux, omega, quat_d=None) -> NDArray:
    """``V`` of ``Lyap2`` (23) / ``elf_lyapunov``, shape (...); see :func:`lyapunov_terms`."""
    return lyapunov_terms(config, gains, quat, aux, omega, quat_d)["V"]


def lyapunov_rate(config: SyncConfig, gains: Gains, quat: NDArray, aux: NDArray) -> NDArray:
    """The paper's ``dV/dt = -k_P |psi|^2``, ``v3`` (29) and ``v4l`` (47), shape (...)."""
    w = gains.weight_matrices(config.ref_vectors)["gamma"]
    p = psi(quat, aux, w)
    return -gains.k_p * np.sum(p * p, axis=(-1, -2))


# ----------------------------------------------------------------------------------------------
# the continuous-time closed loop
def neighbour_slots(config: SyncConfig, b: NDArray) -> tuple[NDArray, NDArray]:
    """The neighbour slots of every agent's observation from per-agent measurements ``b`` (..., N, m, 3):
    slot ``s`` of agent ``i`` holds ``b`` of ``graph.neighbor_index[i, s]`` (zeros for an unused slot), as
    in :class:`quatsync_env.core.ObsLayout`'s ``neighbors`` part. Returns ``(slots (..., N, D, m, 3),
    mask (..., N, D))``. Works for any graph (trees, rings, graphs with chords)."""
    g = config.graph_obj
    idx = np.where(g.neighbor_index >= 0, g.neighbor_index, 0)
    mask = np.broadcast_to(g.neighbor_mask, b.shape[:-2] + (g.max_degree,))
    return b[..., idx, :, :] * g.neighbor_mask[..., None, None], mask


def closed_loop_inputs(
    config: SyncConfig,
    gains: Gains,
    quat: NDArray,
    aux: NDArray,
    quat_d: NDArray | None = None,
    neighbour_quat: NDArray | None = None,
) -> tuple[NDArray, NDArray]:
    """Torque ``eq:distributed_torque2`` / ``lt`` and ``beta`` ``eq:auxiliary`` of every agent from the
    exact measurements of the state (no clipping, no sampling), through the same
    :func:`velocity_free_law` as the controller.

    ``neighbour_quat`` (default ``quat``): the attitudes whose measurements fill the neighbour slots (a
    delayed copy of the state, for the delayed sampled-data loop); own measurements, ``P_i`` and the
    leader's reference always come from ``quat``, ``aux`` and ``quat_d``.

    Returns ``(torque (..., N, 3) [N m], beta (..., N, 3) [rad/s])``.
    """
    a = np.asarray(config.ref_vectors)
    b = body_vectors(quat, a)  # (..., N, m, 3)
    nbrs, mask = neighbour_slots(config, b if neighbour_quat is None else body_vectors(neighbour_quat, a))
    flag = np.zeros(quat.shape[:-1])
    ref = np.zeros_like(b)
    if config.leader_follower:
        if quat_d is None:
            raise ValueError("leader_follower mode needs quat_d")
        flag[..., 0] = 1.0
        ref[..., 0, :, :] = body_vectors(quat_d, a)
    return velocity_free_law(b, nbrs, mask, flag, ref, body_vectors(aux, a), gains)


def closed_loop_rhs(
    config: SyncConfig,
    gains: Gains,
    quat: NDArray,
    aux: NDArray,
    omega: NDArray,
    quat_d: NDArray | None = None,
) -> tuple[NDArray, NDArray, NDArray]:
    """Continuous-time closed loop: ``eq:followersa``-``eq:followersb`` with the torque
    ``eq:distributed_torque2`` / ``lt``, and ``eq:auxiliary_system_agent`` with ``beta`` ``eq:auxiliary``.
    Returns ``(dQ/dt, dP/dt, domega/dt)`` with the shapes of the inputs."""
    inertia = np.asarray(config.inertia)
    torque, beta = closed_loop_inputs(config, gains, quat, aux, quat_d)
    zero = np.zeros(omega.shape[:-1] + (1,))
    dq = 0.5 * so3.quat_mul(quat, np.concatenate((omega, zero), axis=-1))
    dp = 0.5 * so3.quat_mul(aux, np.concatenate((beta, zero), axis=-1))
    dw = euler_rates(omega, torque, inertia, np.linalg.inv(inertia))
    return dq, dp, dw


def numerical_lyapunov_rate(
    config: SyncConfig, gains: Gains, quat: NDArray, aux: NDArray, omega: NDArray, quat_d=None, h: float = 1e-5
) -> NDArray:
    """``dV/dt`` of the continuous closed loop by a central difference along its vector field.

    Uses the curve ``(Q (x) exp(s omega / 2), P (x) exp(s beta / 2), omega + s domega/dt)``, whose velocity
    at ``s = 0`` is the vector field, so ``(V(s = h) - V(s = -h)) / 2h = dV/dt + O(h^2)``.
    """
    torque, beta = closed_loop_inputs(config, gains, quat, aux, quat_d)
    inertia = np.asarray(config.inertia)
    dw = euler_rates(omega, torque, inertia, np.linalg.inv(inertia))

    def v_at(s: float) -> NDArray:
        q = so3.quat_mul(quat, so3.exp_map(0.5 * s * omega))
        p = so3.quat_mul(aux, so3.exp_map(0.5 * s * beta))
        return lyapunov(config, gains, q, p, omega + s * dw, quat_d)

    return (v_at(h) - v_at(-h)) / (2.0 * h)


# ----------------------------------------------------------------------------------------------
# equilibria and linearisation
@dataclass
class Equilibrium:
    """A closed-loop equilibrium (``omega = 0``), with a description of how it was built.

    ``case`` and the integers ``index`` (the edge or agent at pi, -1 when none) and ``eig`` (which
    eigenvector, -1 when none) identify it as data; ``detail`` is for people only."""

    quat: NDArray  # (N, 4)
    aux: NDArray  # (N, 4)
    quat_d: NDArray | None
    case: str
    detail: str
    index: int = -1
    eig: int = -1

    @property
    def omega(self) -> NDArray:
        return np.zeros((self.quat.shape[0], 3))


def eigenvectors(w: NDArray) -> tuple[NDArray, NDArray]:
    """Eigenvalues (ascending) and unit eigenvectors (columns) of a symmetric (3, 3) matrix."""
    return np.linalg.eigh(w)


def _pi_rotation(u: NDArray) -> NDArray:
    """``[u, 0]``: the rotation by pi about the unit vector u."""
    u = np.asarray(u, dtype=float)
    return np.concatenate((u / np.linalg.norm(u), [0.0]))


def _component(config: SyncConfig, edge: int, start: str) -> set[int]:
    """Agents on the ``start`` (``"src"`` or ``"dst"``) side of the tree with edge ``edge`` removed."""
    g = config.graph_obj
    removed = frozenset(int(x) for x in g.edges[edge])
    seed = int(g.edges[edge][0 if start == "src" else 1])
    seen, stack = {seed}, [seed]
    while stack:
        x = stack.pop()
        for y in g.neighbors(x):
            if frozenset((x, y)) == removed or y in seen:
                continue
            seen.add(y)
            stack.append(y)
    return seen


def undesired_equilibrium(
    config: SyncConfig,
    gains: Gains,
    case: str,
    index: int = 0,
    eig: int = 0,
    base_quat: NDArray | None = None,
) -> Equilibrium:
    """Build an equilibrium of Theorem 1 / Theorem 2's undesired sets (or the desired one).

    Args:
        case: ``"edge"``: edge ``index`` at ``Q~ = [u, 0]``, ``u`` an eigenvector of ``W_rho`` (the set
            ``Q_pi^rho``, ``qpho``); ``"aux"``: agent ``index``'s ``P~ = [u, 0]``, ``u`` an eigenvector of
            ``W_gamma`` (``Q_pi^gamma``, ``qgama``); ``"leader"``: ``Qbar_1 = Q_d (x) Q_1^-1 = [u, 0]`` with ``u``
            an eigenvector of ``W_d`` (``Q_pi^d``, ``qd``, leader-follower only); ``"desired"``: all agents at the
            common attitude with ``P_i = Q_i``.
        index: the edge (``"edge"``) or agent (``"aux"``).
        eig: which eigenvector (0 = smallest eigenvalue).
        base_quat: the common attitude (leaderless; default identity). In leader-follower mode the
            agents sit at ``Q_d = config.quat_d`` (identity when None).
    """
    n = config.n_agents
    lf = config.leader_follower
    if lf:
        qd = np.array(so3.IDENTITY if config.quat_d is None else config.quat_d)
        q0 = qd
    else:
        qd = None
        q0 = np.array(so3.IDENTITY if base_quat is None else base_quat, dtype=float)
    quat = np.tile(q0, (n, 1))
    w = gains.weight_matrices(config.ref_vectors)
    detail = "all agents at the common attitude, P_i = Q_i"
    if case == "edge":
        if not 0 <= index < config.graph_obj.n_edges:
            raise ValueError(f"edge index {index} out of range for {config.graph_obj.n_edges} edges")
        mu, vec = eigenvectors(w["rho"])
        s = _pi_rotation(vec[:, eig])
        src_side = _component(config, index, "src")
        # the side holding agent 0 (the leader) stays at q0 so the leader term remains at rest
        if 0 in src_side:
            other = set(range(n)) - src_side
            for x in other:
                quat[x] = so3.quat_mul(so3.quat_inv(s), q0)
        else:
            for x in src_side:
                quat[x] = so3.quat_mul(s, q0)
        src, dst = (int(x) for x in config.graph_obj.edges[index])
        detail = (
            f"edge {index} ({src}-{dst}) at a pi rotation about the W_rho eigenvector "
            f"{vec[:, eig].round(4).tolist()} (mu = {mu[eig]:.4g})"
        )
        aux = quat.copy()
    elif case == "aux":
        if not 0 <= index < n:
            raise ValueError(f"agent index {index} out of range for {n} agents")
        mu, vec = eigenvectors(w["gamma"])
        aux = quat.copy()
        aux[index] = so3.quat_mul(_pi_rotation(vec[:, eig]), quat[index])
        detail = (
            f"P~ of agent {index} at a pi rotation about the W_gamma eigenvector "
            f"{vec[:, eig].round(4).tolist()} (mu = {mu[eig]:.4g})"
        )
    elif case == "leader":
        if not lf or qd is None:  # qd is set exactly in leader-follower mode
            raise ValueError("case 'leader' needs mode='leader_follower'")
        mu, vec = eigenvectors(w["d"])
        s = _pi_rotation(vec[:, eig])
        quat = np.tile(so3.quat_mul(so3.quat_inv(s), qd), (n, 1))  # Q_d (x) Q_1^-1 = s
        aux = quat.copy()
        detail = (
            f"all agents at a pi rotation from Q_d about the W_d eigenvector "
            f"{vec[:, eig].round(4).tolist()} (mu = {mu[eig]:.4g})"
        )
    elif case == "desired":
        aux = quat.copy()
    else:
        raise ValueError(f"case must be 'edge', 'aux', 'leader' or 'desired', got {case!r}")
    if case == "desired":
        index, eig = -1, -1
    elif case == "leader":
        index = 0
    return Equilibrium(quat, aux, qd, case, detail, index=int(index), eig=int(eig))


def chart_to_state(eq: Equilibrium, x: NDArray) -> tuple[NDArray, NDArray, NDArray]:
    """Minimal chart around an equilibrium: ``x = (theta_Q (N, 3), theta_P (N, 3), omega (N, 3))`` flat
    (9N,) -> ``(Q_i* (x) exp(theta_Q,i / 2), P_i* (x) exp(theta_P,i / 2), omega)`` (body-frame rotation
    vectors [rad])."""
    n = eq.quat.shape[0]
    x = np.asarray(x, dtype=float).reshape(x.shape[:-1] + (3, n, 3))
    quat = so3.quat_mul(eq.quat, so3.exp_map(0.5 * x[..., 0, :, :]))
    aux = so3.quat_mul(eq.aux, so3.exp_map(0.5 * x[..., 1, :, :]))
    return quat, aux, x[..., 2, :, :]


def state_to_chart(eq: Equilibrium, quat: NDArray, aux: NDArray, omega: NDArray) -> NDArray:
    """Inverse of :func:`chart_to_state` (shortest rotation vectors), shape (..., 9N)."""

    def log(qa: NDArray, qb: NDArray) -> NDArray:
        d = so3.quat_mul(so3.quat_inv(qa), qb)
        d = np.where(d[..., 3:] < 0, -d, d)
        s = np.linalg.norm(d[..., :3], axis=-1, keepdims=True)
        ang = 2.0 * np.arctan2(s, d[..., 3:])
        with np.errstate(invalid="ignore", divide="ignore"):
            scale = np.where(s > 1e-12, ang / np.where(s > 1e-12, s, 1.0), 2.0)
        return scale * d[..., :3]

    th_q, th_p = log(eq.quat, quat), log(eq.aux, aux)
    lead = omega.shape[:-2]
    return np.concatenate((th_q, th_p, omega), axis=-2).reshape(lead + (-1,))


def chart_jacobian(config: SyncConfig, gains: Gains, eq: Equilibrium, eps: float = 1e-6) -> NDArray:
    """Jacobian (9N, 9N) of the continuous closed loop at ``eq`` in the chart of :func:`chart_to_state`.

    In the chart, ``d theta_Q,i/dt = Jr^-1(theta_Q,i) omega_i`` and ``d theta_P,i/dt = Jr^-1(theta_P,i) beta_i``
    (``Jr`` the right Jacobian of SO(3), ``Jr(0) = I``). At an equilibrium ``omega = beta = 0``, so the
    derivative of ``Jr^-1`` drops out and the Jacobian is exactly that of
    ``x -> (omega, beta(x), domega/dt(x))``; ``beta`` and ``domega/dt`` are differentiated by central
    differences of step ``eps`` (error O(eps^2)).
    """
    n = config.n_agents
    dim = 9 * n
    inertia = np.asarray(config.inertia)
    inertia_inv = np.linalg.inv(inertia)
    steps = eps * np.concatenate((np.eye(dim), -np.eye(dim)))  # (2 dim, dim): all probes in one batch
    quat, aux, omega = chart_to_state(eq, steps)
    qd = None if eq.quat_d is None else np.broadcast_to(eq.quat_d, (2 * dim, 4))
    torque, beta = closed_loop_inputs(config, gains, quat, aux, qd)
    dw = euler_rates(omega, torque, inertia, inertia_inv)
    g = np.concatenate((omega, beta, dw), axis=-2).reshape(2 * dim, dim)
    return ((g[:dim] - g[dim:]) / (2.0 * eps)).T


def equilibrium_residual(config: SyncConfig, gains: Gains, eq: Equilibrium) -> float:
    """``max |f(x*)|`` of the closed loop at ``eq`` (should be ~1e-16)."""
    dq, dp, dw = closed_loop_rhs(config, gains, eq.quat, eq.aux, eq.omega, eq.quat_d)
    return float(max(np.abs(dq).max(), np.abs(dp).max(), np.abs(dw).max()))


def paper_jacobian(config: SyncConfig, gains: Gains, eq: Equilibrium) -> NDArray:
    """The paper's analytic Jacobian ``eq:jacobian_undesired2`` (leaderless, state ``(delta rho, delta p~, omega)``) or
    ``jacobian_d`` (leader-follower, ``(delta rho, delta p~, delta qbar_1, omega)``), built from its formulas:
    ``B_k* = 2 W_rho`` or ``-2 (mu I + u^x W_rho u^x)``, ``D_i*`` likewise with ``W_gamma``, ``F_d*`` with
    ``W_d``, ``C = R*^T Hbar*``, ``Cbar = R*^T D*``, ``C_d = R*^T A^T F_d*``. An independent check of
    :func:`chart_jacobian`: the two spectra must agree (up to the 3 zero eigenvalues of the common
    attitude, which the paper's relative coordinates leave out in leaderless mode).
    """
    g = config.graph_obj
    n, m_e = config.n_agents, g.n_edges
    w = gains.weight_matrices(config.ref_vectors)

    def block(qtilde: NDArray, wk: NDArray) -> NDArray:
        # linearisation of chi(Q* (x) dQ, W) in d q: 2 W at identity, -2 (mu I + u^x W u^x) at [u, 0]
        if abs(qtilde[3]) > 0.5:
            return 2.0 * wk
        u = qtilde[:3] / np.linalg.norm(qtilde[:3])
        mu = float(u @ wk @ u)
        ux = so3.skew(u)
        return -2.0 * (mu * np.eye(3) + ux @ wk @ ux)

    r_star = so3.rotation_matrix(eq.quat)  # (N, 3, 3)
    rel = so3.quat_mul(eq.quat[g.src], so3.quat_inv(eq.quat[g.dst]))
    r_tilde = so3.rotation_matrix(rel)
    hbar = np.zeros((3 * n, 3 * m_e))
    for k in range(m_e):
        i, j = int(g.dst[k]), int(g.src[k])  # head i, tail j
        hbar[3 * i : 3 * i + 3, 3 * k : 3 * k + 3] = np.eye(3)
        hbar[3 * j : 3 * j + 3, 3 * k : 3 * k + 3] = -r_tilde[k]
    rbig = np.zeros((3 * n, 3 * n))
    for i in range(n):
        rbig[3 * i : 3 * i + 3, 3 * i : 3 * i + 3] = r_star[i]
    bstar = np.zeros((3 * m_e, 3 * m_e))
    for k in range(m_e):
        bstar[3 * k : 3 * k + 3, 3 * k : 3 * k + 3] = block(rel[k], w["rho"])
    ptil = aux_error(eq.quat, eq.aux)
    dstar = np.zeros((3 * n, 3 * n))
    for i in range(n):
        dstar[3 * i : 3 * i + 3, 3 * i : 3 * i + 3] = block(ptil[i], w["gamma"])
    jbig = np.zeros((3 * n, 3 * n))
    for i in range(n):
        jbig[3 * i : 3 * i + 3, 3 * i : 3 * i + 3] = np.asarray(config.inertia)[i]
    jinv = np.linalg.inv(jbig)
    c = rbig.T @ hbar
    cbar = rbig.T @ dstar
    rows_w = [gains.k_q * jinv @ c @ bstar, gains.k_p * jinv @ cbar]
    z = np.zeros
    if not config.leader_follower:
        return np.block(
            [
                [z((3 * m_e, 3 * m_e)), z((3 * m_e, 3 * n)), -0.5 * c.T],
                [z((3 * n, 3 * m_e)), -0.5 * dstar, -0.5 * rbig],
                [rows_w[0], rows_w[1], z((3 * n, 3 * n))],
            ]
        )
    if eq.quat_d is None:
        raise ValueError(f"a leader-follower equilibrium needs quat_d, got None ({eq.case!r} equilibrium)")
    qbar = so3.quat_mul(eq.quat_d, so3.quat_inv(eq.quat[0]))
    fd = block(qbar, w["d"])
    a_sel = np.zeros((3, 3 * n))
    a_sel[:, :3] = np.eye(3)
    cd = rbig.T @ a_sel.T @ fd
    return np.block(
        [
            [z((3 * m_e, 3 * m_e)), z((3 * m_e, 3 * n)), z((3 * m_e, 3)), -0.5 * c.T],
            [z((3 * n, 3 * m_e)), -0.5 * dstar, z((3 * n, 3)), -0.5 * rbig],
            [z((3, 3 * m_e)), z((3, 3 * n)), z((3, 3)), -0.5 * a_sel @ rbig],
            [rows_w[0], rows_w[1], _leader_gain(gains) * jinv @ cd, z((3 * n, 3 * n))],
        ]
    )

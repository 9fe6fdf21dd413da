"""quatsync_env.so3 against scipy.spatial.transform.Rotation, and the paper's Lemmas 1-2 and reward identity."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import rot, rotmat
from scipy import stats
from scipy.spatial.transform import Rotation

from quatsync_env import so3
from quatsync_env.rewards import edge_terms
from quatsync_env.scenarios import PAPER_GAINS_LEADERLESS

A_PAPER = np.array([[0.0, 1.0, 0.0], [1.0 / np.sqrt(2.0), 0.0, 1.0 / np.sqrt(2.0)]])


# --------------------------------------------------------------------------------------------
# basic operations against SciPy


def test_quat_mul_matches_scipy_composition(rng):
    qa, qb = so3.random_quat(rng, 200), so3.random_quat(rng, 200)
    prod = so3.quat_mul(qa, qb)
    # R(Qa (x) Qb) = R(Qa) R(Qb), and the quaternion is SciPy's composition (no sign flip: both Hamilton)
    np.testing.assert_allclose(rotmat(prod), rotmat(qa) @ rotmat(qb), atol=1e-14)
    np.testing.assert_allclose(prod, (rot(qa) * rot(qb)).as_quat(canonical=False), atol=1e-15)
    # the paper's formula on basis quaternions: i (x) j = k
    i, j = np.array([1.0, 0, 0, 0]), np.array([0, 1.0, 0, 0])
    np.testing.assert_array_equal(so3.quat_mul(i, j), [0, 0, 1.0, 0])
    np.testing.assert_array_equal(so3.quat_mul(j, i), [0, 0, -1.0, 0])


def test_quat_mul_broadcasts(rng):
    qa, qb = so3.random_quat(rng, (5, 1)), so3.random_quat(rng, (1, 7))
    out = so3.quat_mul(qa, qb)
    assert out.shape == (5, 7, 4)
    np.testing.assert_allclose(out[3, 4], so3.quat_mul(qa[3, 0], qb[0, 4]), atol=1e-16)


def test_quat_inv(rng):
    q = so3.random_quat(rng, 100)
    qi = so3.quat_inv(q)
    np.testing.assert_allclose(so3.quat_mul(q, qi), np.tile(so3.IDENTITY, (100, 1)), atol=1e-15)
    np.testing.assert_allclose(so3.quat_mul(qi, q), np.tile(so3.IDENTITY, (100, 1)), atol=1e-15)
    np.testing.assert_allclose(rotmat(qi), np.swapaxes(rotmat(q), -1, -2), atol=1e-15)
    np.testing.assert_allclose(qi, rot(q).inv().as_quat(canonical=False), atol=1e-16)
    q0 = q.copy()
    so3.quat_inv(q)
    np.testing.assert_array_equal(q, q0)  # input not modified


def test_rotation_matrix_matches_scipy(rng):
    q = so3.random_quat(rng, (4, 50))
    r = so3.rotation_matrix(q)
    assert r.shape == (4, 50, 3, 3)
    np.testing.assert_allclose(r, rotmat(q), atol=1e-15)
    np.testing.assert_allclose(r @ np.swapaxes(r, -1, -2), np.broadcast_to(np.eye(3), r.shape), atol=1e-14)
    np.testing.assert_allclose(np.linalg.det(r), 1.0, atol=1e-14)
    # R(Q) = R(-Q)
    np.testing.assert_allclose(so3.rotation_matrix(-q), r, atol=1e-16)


def test_rotate_and_rotate_inv_match_scipy(rng):
    q = so3.random_quat(rng, 300)
    x = rng.standard_normal((300, 3))
    np.testing.assert_allclose(so3.rotate(q, x), rot(q).apply(x), atol=1e-14)
    np.testing.assert_allclose(so3.rotate_inv(q, x), rot(q).apply(x, inverse=True), atol=1e-14)
    np.testing.assert_allclose(so3.rotate_inv(q, so3.rotate(q, x)), x, atol=1e-14)
    # broadcasting one inertial vector against many attitudes, as b_i = R_i^T a does
    a = np.array([0.3, -0.4, 0.5])
    np.testing.assert_allclose(so3.rotate_inv(q, a), np.einsum("nji,j->ni", rotmat(q), a), atol=1e-14)


def test_cross_and_skew(rng):
    a, b = rng.standard_normal((2, 40, 3))
    np.testing.assert_allclose(so3.cross(a, b), np.cross(a, b), atol=1e-15)
    np.testing.assert_allclose(np.einsum("nij,nj->ni", so3.skew(a), b), np.cross(a, b), atol=1e-15)
    s = so3.skew(a)
    np.testing.assert_array_equal(s, -np.swapaxes(s, -1, -2))
    np.testing.assert_allclose(so3.dot(a, b), np.einsum("ni,ni->n", a, b), atol=1e-15)


@pytest.mark.parametrize("scale", [0.0, 1e-12, 1e-6, 0.99e-4, 1.01e-4, 1e-2, 0.5, 1.5, 3.0, 10.0])
def test_exp_map_matches_from_rotvec(rng, scale):
    """exp_map(v) = [sin|v| v/|v|, cos|v|] is the rotation by 2|v| about v: Rotation.from_rotvec(2 v)."""
    u = rng.standard_normal((20, 3))
    u /= np.linalg.norm(u, axis=-1, keepdims=True)
    v = scale * u
    e = so3.exp_map(v)
    np.testing.assert_allclose(np.linalg.norm(e, axis=-1), 1.0, atol=1e-15)
    ref = Rotation.from_rotvec(2.0 * v).as_quat(canonical=False)
    # SciPy returns eta >= 0; |v| > pi/2 gives eta = cos|v| < 0, the other sign of the same rotation
    sign = np.where(np.sum(ref * e, axis=-1, keepdims=True) < 0, -1.0, 1.0)
    np.testing.assert_allclose(e, sign * ref, atol=2e-16 if scale < 1e-3 else 1e-15)
    np.testing.assert_allclose(e[:, 3], np.cos(np.linalg.norm(v, axis=-1)), atol=1e-16)


def test_exp_map_small_angle_series_is_exact():
    """Below the switch at |v| = 1e-4 the series for sin(x)/x is accurate to rounding."""
    v = np.array([[3e-5, -7e-5, 5e-5]])
    n = np.linalg.norm(v)
    exact = np.concatenate((np.sin(n) / n * v[0], [np.cos(n)]))
    np.testing.assert_allclose(so3.exp_map(v)[0], exact, rtol=1e-15, atol=0)


def test_axis_angle_matches_scipy(rng):
    axis = rng.standard_normal((30, 3))
    theta = rng.uniform(0, np.pi, 30)
    q = so3.axis_angle(axis, theta)
    u = axis / np.linalg.norm(axis, axis=-1, keepdims=True)
    np.testing.assert_allclose(q, Rotation.from_rotvec(u * theta[:, None]).as_quat(canonical=False), atol=1e-15)


def test_angle_and_relative_angle_match_scipy(rng):
    qa, qb = so3.random_quat(rng, 500), so3.random_quat(rng, 500)
    np.testing.assert_allclose(so3.angle(qa), rot(qa).magnitude(), atol=1e-13)
    np.testing.assert_allclose(so3.relative_angle(qa, qb), (rot(qa) * rot(qb).inv()).magnitude(), atol=1e-13)
    # sign invariance: Q and -Q are the same attitude
    np.testing.assert_array_equal(so3.angle(-qa), so3.angle(qa))
    np.testing.assert_allclose(so3.relative_angle(-qa, qb), so3.relative_angle(qa, qb), atol=1e-15)
    np.testing.assert_allclose(so3.relative_angle(qa, -qb), so3.relative_angle(qa, qb), atol=1e-15)
    assert np.all((so3.angle(qa) >= 0) & (so3.angle(qa) <= np.pi))
    assert so3.angle(so3.IDENTITY) == 0.0 and so3.angle(-so3.IDENTITY) == 0.0
    np.testing.assert_allclose(so3.angle(np.array([1.0, 0, 0, 0])), np.pi, atol=1e-15)


# --------------------------------------------------------------------------------------------
# random attitudes


def test_random_quat_is_unit_seeded_and_eta_nonnegative():
    q1 = so3.random_quat(np.random.default_rng(5), (3, 4))
    q2 = so3.random_quat(np.random.default_rng(5), (3, 4))
    q3 = so3.random_quat(np.random.default_rng(6), (3, 4))
    assert q1.shape == (3, 4, 4)
    np.testing.assert_array_equal(q1, q2)
    assert not np.array_equal(q1, q3)
    np.testing.assert_allclose(np.linalg.norm(q1, axis=-1), 1.0, atol=1e-15)
    assert np.all(q1[..., 3] >= 0.0)
    assert so3.random_quat(np.random.default_rng(0)).shape == (4,)
    assert so3.random_quat(np.random.default_rng(0), 7).shape == (7, 4)


def test_random_quat_is_uniform_on_so3():
    """Haar measure: E[R] = 0, E[R_ij^2] = 1/3, and the angle has CDF (x - sin x) / pi."""
    n = 40_000
    q = so3.random_quat(np.random.default_rng(2024), n)
    r = so3.rotation_matrix(q)
    # each entry has variance 1/3, so the mean of n samples has std sqrt(1/(3n)) ~ 0.0029
    assert np.abs(r.mean(axis=0)).max() < 5.0 * np.sqrt(1.0 / (3 * n))
    np.testing.assert_allclose((r**2).mean(axis=0), 1.0 / 3.0, atol=0.015)
    p = stats.kstest(so3.angle(q), lambda x: (x - np.sin(x)) / np.pi).pvalue
    assert p > 1e-3
    # the rotation axis is isotropic: the mean unit axis is ~0
    axis = q[:, :3] / np.linalg.norm(q[:, :3], axis=-1, keepdims=True)
    assert np.abs(axis.mean(axis=0)).max() < 5.0 * np.sqrt(1.0 / (3 * n))


@pytest.mark.parametrize("max_deg", [5.0, 30.0, 120.0])
def test_random_quat_within_angle_and_distribution(max_deg):
    a = np.deg2rad(max_deg)
    q = so3.random_quat_within(np.random.default_rng(9), a, 5000)
    ang = so3.angle(q)
    assert q.shape == (5000, 4)
    assert ang.max() <= a + 1e-12
    np.testing.assert_allclose(np.linalg.norm(q, axis=-1), 1.0, atol=1e-15)
    # Haar measure restricted to the ball of radius a: CDF (x - sin x) / (a - sin a)
    p = stats.kstest(ang, lambda x: (x - np.sin(x)) / (a - np.sin(a))).pvalue
    assert p > 1e-3


def test_random_quat_within_edge_cases():
    rng = np.random.default_rng(0)
    np.testing.assert_array_equal(so3.random_quat_within(rng, 0.0, 3), np.tile(so3.IDENTITY, (3, 1)))
    q = so3.random_quat_within(rng, 10.0, (2, 3))  # beyond pi: uniform
    assert q.shape == (2, 3, 4)
    assert so3.random_quat_within(rng, 0.1).shape == (4,)


# --------------------------------------------------------------------------------------------
# W, Lemma 1 (s0 (10)), Lemma 2 (general_lem (11)), the reward identity


def _random_weights_and_vectors(rng, m):
    a = rng.standard_normal((m, 3))
    a /= np.linalg.norm(a, axis=-1, keepdims=True)
    c = rng.uniform(0.5, 3.0, m)
    return a, c


def test_weight_matrix_definition_and_paper_eigenvalues(rng):
    a, c = _random_weights_and_vectors(rng, 3)
    m = sum(ci * np.outer(ai, ai) for ai, ci in zip(a, c, strict=True))
    w = so3.weight_matrix(a, c)
    np.testing.assert_allclose(w, np.trace(m) * np.eye(3) - m, atol=1e-15)
    np.testing.assert_allclose(w, w.T, atol=0)
    assert np.linalg.eigvalsh(w).min() > 0  # W > 0 under Assumption 1
    # the Section VII leaderless gains c = (2, 2) on a_1 ⟂ a_2 give eigenvalues (2, 2, 4)
    w_paper = so3.weight_matrix(A_PAPER, PAPER_GAINS_LEADERLESS["c_rho"])
    np.testing.assert_allclose(np.linalg.eigvalsh(w_paper), [2.0, 2.0, 4.0], atol=1e-14)


@pytest.mark.parametrize("m", [2, 3, 5])
def test_lemma1_eq11(rng, m):
    """sum_l c_l (b_x^l x b_y^l) = R_y^T sigma_xy,  sigma_xy = chi(Q_x (x) Q_y^-1, W)."""
    a, c = _random_weights_and_vectors(rng, m)
    w = so3.weight_matrix(a, c)
    qx, qy = so3.random_quat(rng, 100), so3.random_quat(rng, 100)
    bx = np.einsum("nji,lj->nli", rotmat(qx), a)  # R_x^T a_l
    by = np.einsum("nji,lj->nli", rotmat(qy), a)
    lhs = np.einsum("l,nli->ni", c, np.cross(bx, by))
    sigma = so3.chi(so3.quat_mul(qx, so3.quat_inv(qy)), w)
    rhs = np.einsum("nji,nj->ni", rotmat(qy), sigma)
    np.testing.assert_allclose(lhs, rhs, atol=1e-13)
    assert np.abs(lhs).max() > 0.1  # not a vacuous identity


def test_lemma2_zeros_of_chi(rng):
    """chi(Q, W) = 0 iff Q = [0, +-1] or Q = [u, 0] with u a unit eigenvector of W (general_lem)."""
    a, c = _random_weights_and_vectors(rng, 3)
    w = so3.weight_matrix(a, c)
    evals, evecs = np.linalg.eigh(w)
    assert np.min(np.diff(evals)) > 1e-3  # distinct eigenvalues, as the lemma's setting
    for q in (so3.IDENTITY, -so3.IDENTITY):
        np.testing.assert_array_equal(so3.chi(q, w), 0.0)
    for k in range(3):
        for s in (1.0, -1.0):
            q = np.concatenate((s * evecs[:, k], [0.0]))
            np.testing.assert_allclose(so3.chi(q, w), 0.0, atol=1e-14)
    # everywhere else it is non-zero: random attitudes, and [u, 0] with u not an eigenvector
    q = so3.random_quat(rng, 2000)
    assert np.linalg.norm(so3.chi(q, w), axis=-1).min() > 1e-4
    u = (evecs[:, 0] + evecs[:, 1]) / np.sqrt(2.0)
    assert np.linalg.norm(so3.chi(np.concatenate((u, [0.0])), w)) > 1e-3
    # chi is even in Q: Q and -Q give the same torque direction
    np.testing.assert_allclose(so3.chi(-q, w), so3.chi(q, w), atol=1e-15)
    # batched W
    wb = np.broadcast_to(w, (2000, 3, 3))
    np.testing.assert_allclose(so3.chi(q, wb), so3.chi(q, w), atol=1e-15)


@pytest.mark.parametrize("m", [2, 3])
def test_reward_identity_and_sign_invariance(rng, m):
    """sum_l c_l |b_i^l - b_j^l|^2 = 4 q~^T W q~ for Q~ = Q_j (x) Q_i^-1 (the Lyap2 terms)."""
    a, c = _random_weights_and_vectors(rng, m)
    w = so3.weight_matrix(a, c)
    qi, qj = so3.random_quat(rng, 300), so3.random_quat(rng, 300)
    bi = np.einsum("nji,lj->nli", rotmat(qi), a)
    bj = np.einsum("nji,lj->nli", rotmat(qj), a)
    lhs = np.einsum("l,nl->n", c, np.sum((bi - bj) ** 2, axis=-1))
    qt = so3.quat_mul(qj, so3.quat_inv(qi))[:, :3]
    rhs = 4.0 * np.einsum("ni,ij,nj->n", qt, w, qt)
    np.testing.assert_allclose(lhs, rhs, atol=1e-13)
    # the env's edge term computes the same from measurements, for both sign choices of each Q
    b = np.stack((bi, bj), axis=1)  # (n, 2 agents, m, 3)
    src, dst = np.array([1]), np.array([0])
    np.testing.assert_allclose(edge_terms(b, src, dst, c)[:, 0], rhs, atol=1e-13)
    for si, sj in ((-1, 1), (1, -1), (-1, -1)):
        qt_s = so3.quat_mul(sj * qj, so3.quat_inv(si * qi))[:, :3]
        np.testing.assert_allclose(4.0 * np.einsum("ni,ij,nj->n", qt_s, w, qt_s), rhs, atol=1e-13)
        bs = np.stack((so3.rotate_inv(si * qi[:, None], a), so3.rotate_inv(sj * qj[:, None], a)), axis=1)
        np.testing.assert_allclose(edge_terms(bs, src, dst, c)[:, 0], rhs, atol=1e-13)
    # zero exactly when the two attitudes agree
    np.testing.assert_allclose(edge_terms(np.stack((bi, bi), axis=1), src, dst, c), 0.0, atol=0)

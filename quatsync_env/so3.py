"""Batched unit-quaternion and SO(3) math, scalar-last as in the paper: ``Q = [q, eta]``.

Every function takes arrays with any leading batch shape ``(...)``; the last axis holds the
quaternion (4) or vector (3). The conventions are those of Section II of the paper, which are
also SciPy's (``scipy.spatial.transform.Rotation.from_quat`` is scalar-last and
``Rotation.as_matrix`` equals ``R(Q)`` below), so SciPy serves as the oracle in the tests.

Cross products are written out by hand: ``np.cross`` is several times slower on small last axes.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from ._jit import njit

IDENTITY = np.array([0.0, 0.0, 0.0, 1.0])


def cross(a: NDArray, b: NDArray) -> NDArray:
    """Cross product ``a x b`` over the last axis (3), broadcasting the leading axes."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return np.stack((a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0), axis=-1)


def dot(a: NDArray, b: NDArray) -> NDArray:
    """Inner product over the last axis."""
    return np.sum(a * b, axis=-1)


def skew(a: NDArray) -> NDArray:
    """Skew-symmetric matrix ``a^x`` with ``a^x b = a x b``; shape (..., 3) -> (..., 3, 3)."""
    a = np.asarray(a, dtype=float)
    out = np.zeros(a.shape[:-1] + (3, 3))
    out[..., 0, 1], out[..., 0, 2] = -a[..., 2], a[..., 1]
    out[..., 1, 0], out[..., 1, 2] = a[..., 2], -a[..., 0]
    out[..., 2, 0], out[..., 2, 1] = -a[..., 1], a[..., 0]
    return out


def quat_mul(qa: NDArray, qb: NDArray) -> NDArray:
    """Quaternion product ``Q_a (x) Q_b = (eta_a q_b + eta_b q_a + q_a x q_b, eta_a eta_b - q_a.q_b)``.

    Section II of the paper. ``R(Q_a (x) Q_b) = R(Q_a) R(Q_b)``. Shapes (..., 4), broadcast.
    """
    va, ea = qa[..., :3], qa[..., 3:]
    vb, eb = qb[..., :3], qb[..., 3:]
    vec = ea * vb + eb * va + cross(va, vb)
    sca = ea * eb - np.sum(va * vb, axis=-1, keepdims=True)
    return np.concatenate((vec, sca), axis=-1)


def quat_inv(q: NDArray) -> NDArray:
    """Inverse of a unit quaternion, ``Q^-1 = [-q, eta]``; shape (..., 4)."""
    out = np.array(q, dtype=float, copy=True)
    out[..., :3] *= -1.0
    return out


def quat_normalize(q: NDArray) -> NDArray:
    """Project onto the unit sphere S^3; shape (..., 4)."""
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def rotation_matrix(q: NDArray) -> NDArray:
    """Rodrigues formula ``R(Q) = (eta^2 - q.q) I + 2 q q^T + 2 eta q^x``, body to inertial.

    Args:
        q: unit quaternions, scalar-last, shape (..., 4).
    Returns:
        rotation matrices, shape (..., 3, 3).
    """
    v, e = q[..., :3], q[..., 3]
    out = 2.0 * v[..., :, None] * v[..., None, :]
    diag = e * e - np.sum(v * v, axis=-1)
    out[..., 0, 0] += diag
    out[..., 1, 1] += diag
    out[..., 2, 2] += diag
    out += 2.0 * e[..., None, None] * skew(v)
    return out


def rotate(q: NDArray, x: NDArray) -> NDArray:
    """``R(Q) x`` without forming R: body vector to inertial frame. q (..., 4), x (..., 3)."""
    v, e = q[..., :3], q[..., 3:]
    return (e * e - np.sum(v * v, axis=-1, keepdims=True)) * x + 2.0 * (
        np.sum(v * x, axis=-1, keepdims=True) * v + e * cross(v, x)
    )


def rotate_inv(q: NDArray, a: NDArray) -> NDArray:
    """``R(Q)^T a``, an inertial vector seen in the body frame (``vector``, ``b = R^T a``).

    Args:
        q: unit quaternions, shape (..., 4).
        a: inertial vectors, shape (..., 3), broadcast against ``q[..., :3]``.
    """
    v, e = q[..., :3], q[..., 3:]
    return (e * e - np.sum(v * v, axis=-1, keepdims=True)) * a + 2.0 * (
        np.sum(v * a, axis=-1, keepdims=True) * v - e * cross(v, a)
    )


@njit(inline="always")
def rotate_inv_scalar(q0, q1, q2, q3, x0, x1, x2):
    """:func:`rotate_inv` for one quaternion and one vector (the compiled stages' form, ``vector``)."""
    d = q3 * q3 - (q0 * q0 + q1 * q1 + q2 * q2)
    vx = q0 * x0 + q1 * x1 + q2 * x2
    y0 = d * x0 + 2.0 * (vx * q0 - q3 * (q1 * x2 - q2 * x1))
    y1 = d * x1 + 2.0 * (vx * q1 - q3 * (q2 * x0 - q0 * x2))
    y2 = d * x2 + 2.0 * (vx * q2 - q3 * (q0 * x1 - q1 * x0))
    return y0, y1, y2


@njit(inline="always")
def mul_scalar(a0, a1, a2, a3, b0, b1, b2, b3):
    """:func:`quat_mul` ``Q_a (x) Q_b`` for one pair (the compiled stages' form)."""
    v0 = a3 * b0 + b3 * a0 + (a1 * b2 - a2 * b1)
    v1 = a3 * b1 + b3 * a1 + (a2 * b0 - a0 * b2)
    v2 = a3 * b2 + b3 * a2 + (a0 * b1 - a1 * b0)
    return v0, v1, v2, a3 * b3 - (a0 * b0 + a1 * b1 + a2 * b2)


@njit(inline="always")
def relative_parts(a0, a1, a2, a3, b0, b1, b2, b3):
    """``(|v|, |eta|)`` of ``Q_a (x) Q_b^-1``: :func:`relative_angle` is ``2 atan2(|v|, |eta|)``,
    increasing in ``|v| / |eta|``, so a maximum over pairs needs a single ``atan2``."""
    v0, v1, v2, s = mul_scalar(a0, a1, a2, a3, -b0, -b1, -b2, b3)
    return math.sqrt(v0 * v0 + v1 * v1 + v2 * v2), abs(s)


def exp_map(v: NDArray) -> NDArray:
    """Quaternion exponential of a pure quaternion ``[v, 0]``: ``[sin|v| v/|v|, cos|v|]``.

    The flow of ``dQ/dt = 1/2 Q (x) [w, 0]`` with constant ``w`` over time ``h`` is
    ``Q(h) = Q(0) (x) exp_map(w h / 2)``. Shape (..., 3) -> (..., 4); exact near ``v = 0``
    (series for sin(x)/x below 1e-4).
    """
    v = np.asarray(v, dtype=float)
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    small = n < 1e-4
    n2 = n * n
    with np.errstate(invalid="ignore", divide="ignore"):
        sinc = np.where(small, 1.0 - n2 / 6.0 + n2 * n2 / 120.0, np.sin(n) / np.where(small, 1.0, n))
    return np.concatenate((sinc * v, np.cos(n)), axis=-1)


def random_quat(rng: np.random.Generator, size: tuple[int, ...] | int = ()) -> NDArray:
    """Uniformly distributed attitudes on SO(3) (Haar measure): a normalised Gaussian in R^4.

    The sign is fixed so that ``eta >= 0``. Returns shape ``size + (4,)``.
    """
    size = (size,) if isinstance(size, int) else tuple(size)
    q = rng.standard_normal(size + (4,))
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[..., 3:] < 0.0, -q, q)


def axis_angle(axis: NDArray, angle: NDArray | float) -> NDArray:
    """Quaternion ``[u sin(theta/2), cos(theta/2)]`` of a rotation by ``angle`` [rad] about ``axis``."""
    axis = np.asarray(axis, dtype=float)
    u = axis / np.linalg.norm(axis, axis=-1, keepdims=True)
    half = 0.5 * np.asarray(angle, dtype=float)[..., None]
    return np.concatenate((u * np.sin(half), np.cos(half) * np.ones(u.shape[:-1] + (1,))), axis=-1)


def random_quat_within(rng: np.random.Generator, max_angle: float, size: tuple[int, ...] | int = ()) -> NDArray:
    """Attitudes at most ``max_angle`` [rad] from identity: the Haar measure restricted to that ball.

    Uniform axis; the angle has density proportional to ``sin^2(theta/2)`` on ``[0, max_angle]``.
    It is drawn by rejection from the proposal density ``~ theta^2`` (``theta = max_angle U^(1/3)``),
    accepted with probability ``(sin(theta/2) / (theta/2))^2 >= 0.4``, so the cost does not grow as
    ``max_angle`` shrinks (rejecting uniform attitudes outside the ball would need ~1/3e-5 draws
    per sample at 5 deg). Returns shape ``size + (4,)``, ``eta >= 0``.
    """
    size = (size,) if isinstance(size, int) else tuple(size)
    n = int(np.prod(size)) if size else 1
    if max_angle <= 0.0:
        return np.broadcast_to(IDENTITY, size + (4,)).copy()
    max_angle = min(float(max_angle), np.pi)
    theta = np.empty(n)
    filled = 0
    while filled < n:
        k = 2 * (n - filled) + 8
        cand = max_angle * rng.random(k) ** (1.0 / 3.0)
        half = 0.5 * cand
        accept = rng.random(k) * half * half <= np.sin(half) ** 2
        keep = cand[accept][: n - filled]
        theta[filled : filled + len(keep)] = keep
        filled += len(keep)
    axis = rng.standard_normal((n, 3))
    axis /= np.linalg.norm(axis, axis=-1, keepdims=True)
    return axis_angle(axis, theta).reshape(size + (4,))


def angle(q: NDArray) -> NDArray:
    """Sign-invariant rotation angle [rad] in [0, pi] of quaternions (..., 4): ``Q`` and ``-Q`` agree."""
    return 2.0 * np.arctan2(np.linalg.norm(q[..., :3], axis=-1), np.abs(q[..., 3]))


def relative_angle(qa: NDArray, qb: NDArray) -> NDArray:
    """Sign-invariant angle [rad] of ``Q_a (x) Q_b^-1``: the rotation taking frame b to frame a."""
    return angle(quat_mul(qa, quat_inv(qb)))


def chi(q: NDArray, w: NDArray) -> NDArray:
    """``chi(Q, W) = 2 (eta I - q^x) W q`` of Lemma 2 (``general_lem`` (11)); zero iff ``Q = [0, +-1]`` or
    ``Q = [u, 0]`` with ``u`` a unit eigenvector of ``W``.

    Args:
        q: quaternions (..., 4).
        w: symmetric matrix (3, 3) or (..., 3, 3).
    """
    v, e = q[..., :3], q[..., 3:]
    wv = np.einsum("...ij,...j->...i", w, v)
    return 2.0 * (e * wv - cross(v, wv))


def weight_matrix(ref_vectors: NDArray, weights: NDArray) -> NDArray:
    """``W = tr(M) I - M`` with ``M = sum_l c_l a_l a_l^T`` (Section IV)."""
    a = np.asarray(ref_vectors, dtype=float)
    c = np.asarray(weights, dtype=float)
    m = np.einsum("l,li,lj->ij", c, a, a)
    return np.trace(m) * np.eye(3) - m

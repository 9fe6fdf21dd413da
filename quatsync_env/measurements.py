r"""Vector measurements, ``vector`` (4): ``b_i^l = R_i^T a_l``, and the leader's reference, ``l2`` (6):
``b_d^l = R_d^T a_l``.

:func:`measure` is the measurement stage of the step (:mod:`quatsync_env.pipeline`): the exact
vectors (used by the reward) and what the sensor reports, ``(b + bias + noise) / |b + bias + noise|``
with a per-episode bias and fresh Gaussian noise each control period.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from ._jit import njit
from .so3 import rotate_inv, rotate_inv_scalar


def body_vectors(quat: NDArray, ref_vectors: NDArray) -> NDArray:
    """``b^l = R(Q)^T a_l`` for every quaternion and reference vector.

    Args:
        quat: unit quaternions, shape (..., 4).
        ref_vectors: inertial unit vectors ``a_l``, shape (m, 3).
    Returns:
        body-frame vectors, shape (..., m, 3).
    """
    return rotate_inv(quat[..., None, :], ref_vectors)


def add_noise(b: NDArray, std: float, rng: np.random.Generator) -> NDArray:
    """Gaussian noise of std ``std`` on each component, then renormalised to unit length (the
    :func:`measure` stage's sensor model, for arrays outside the step; draws as the simulator does)."""
    if std <= 0.0:
        return b
    noisy = b + std * rng.standard_normal(b.shape)
    return noisy / np.linalg.norm(noisy, axis=-1, keepdims=True)


@njit
def measure(b, p, quat, inp, work):
    """The measurement stage for copy ``b``: ``vector`` for every agent and reference vector.

    Args:
        p: :class:`~quatsync_env.pipeline.Params`: ``ref_vectors`` (m, 3) the ``a_l``, ``noise_std`` (0 for exact
            sensors); quat (B, N, 4); inp: :class:`~quatsync_env.pipeline.Inputs`: ``noise`` (B, N, m, 3) standard
            normal draws, ``bias`` (B, N, m, 3) this episode's sensor bias (a (1, 1, 1, 3) zero array when there
            is none).
    Outputs:
        ``work.exact`` (B, N, m, 3): ``R_i^T a_l``; ``work.measured`` (B, N, m, 3): what agent i's sensor reports
        (the same array as ``exact`` when sensors are exact and unbiased).
    """
    ref_vectors, noise_std, noise, bias = p.ref_vectors, p.noise_std, inp.noise, inp.bias
    exact, measured = work.exact, work.measured
    with_bias = bias.shape[0] > 1 or bias.shape[1] > 1 or bias.shape[2] > 1
    perturbed = noise_std > 0.0 or with_bias
    for i in range(quat.shape[1]):
        q0, q1, q2, q3 = quat[b, i, 0], quat[b, i, 1], quat[b, i, 2], quat[b, i, 3]
        for l_ in range(ref_vectors.shape[0]):
            y = rotate_inv_scalar(q0, q1, q2, q3, ref_vectors[l_, 0], ref_vectors[l_, 1], ref_vectors[l_, 2])
            exact[b, i, l_, 0], exact[b, i, l_, 1], exact[b, i, l_, 2] = y[0], y[1], y[2]
            if perturbed:
                y0, y1, y2 = y[0], y[1], y[2]
                if with_bias:
                    y0, y1, y2 = y0 + bias[b, i, l_, 0], y1 + bias[b, i, l_, 1], y2 + bias[b, i, l_, 2]
                if noise_std > 0.0:
                    y0 = y0 + noise_std * noise[b, i, l_, 0]
                    y1 = y1 + noise_std * noise[b, i, l_, 1]
                    y2 = y2 + noise_std * noise[b, i, l_, 2]
                n = math.sqrt(y0 * y0 + y1 * y1 + y2 * y2)
                measured[b, i, l_, 0], measured[b, i, l_, 1], measured[b, i, l_, 2] = y0 / n, y1 / n, y2 / n


@njit
def reference_stage(b, p, quat_d, work):
    """The leader's reference vectors for copy ``b``, ``l2``: ``work.ref_b[b, 0, l] = R(Q_d)^T a_l``
    (``quat_d`` (B, 4), ``p.ref_vectors`` (m, 3))."""
    ref_vectors, ref_b = p.ref_vectors, work.ref_b
    q0, q1, q2, q3 = quat_d[b, 0], quat_d[b, 1], quat_d[b, 2], quat_d[b, 3]
    for l_ in range(ref_vectors.shape[0]):
        y = rotate_inv_scalar(q0, q1, q2, q3, ref_vectors[l_, 0], ref_vectors[l_, 1], ref_vectors[l_, 2])
        ref_b[b, 0, l_, 0], ref_b[b, 0, l_, 1], ref_b[b, 0, l_, 2] = y[0], y[1], y[2]

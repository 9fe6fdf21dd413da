"""Vector measurements, eq. (3) ``b_i^l = R_i^T a_l``, and the leader's reference, eq. (4)."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from .so3 import rotate_inv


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
    """Gaussian noise of std ``std`` on each component, then renormalised to unit length.

    The noise is drawn from ``rng`` (the env's seeded generator), never from global state.
    """
    if std <= 0.0:
        return b
    noisy = b + std * rng.standard_normal(b.shape)
    return noisy / np.linalg.norm(noisy, axis=-1, keepdims=True)

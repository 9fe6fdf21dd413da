"""Shared fixtures and oracles for the quatsync test suite.

SciPy's ``Rotation`` is the oracle for SO(3): it is scalar-last like the paper, and
``Rotation.from_quat(Q).as_matrix()`` is ``R(Q)`` (body to inertial).
"""

from __future__ import annotations

import warnings
from collections.abc import Iterator
from contextlib import contextmanager

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import quatsync_env as qs

PAPER_J = np.diag([0.021, 0.018, 0.032])

# (name, SyncConfig overrides) pairs covering graphs, agent counts and modes; small horizons keep
# episode-level tests fast while still reaching truncation.
ENV_CASES = {
    "paper_tree_leaderless": dict(),
    "paper_tree_leader_follower": dict(mode="leader_follower"),
    "single_agent": dict(n_agents=1),
    "two_agents_lf": dict(n_agents=2, mode="leader_follower"),
    "star5_omega": dict(n_agents=5, graph="star", include_angular_velocity=True),
    "path4_noise": dict(n_agents=4, graph="path", measurement_noise_std=0.05),
    "random_tree7_lf_three_vectors": dict(
        n_agents=7,
        graph="random_tree",
        graph_seed=3,
        mode="leader_follower",
        ref_vectors=((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.6, 0.8)),
        reward_vector_weights=(1.0, 2.0, 0.5),
    ),
}


def rot(q: np.ndarray) -> Rotation:
    """SciPy rotation of scalar-last quaternions (..., 4)."""
    return Rotation.from_quat(np.reshape(q, (-1, 4)))


def rotmat(q: np.ndarray) -> np.ndarray:
    """``R(Q)`` from SciPy, shape (..., 3, 3)."""
    q = np.asarray(q)
    return rot(q).as_matrix().reshape(q.shape[:-1] + (3, 3))


def random_spd(rng: np.random.Generator, scale: float = 0.02) -> np.ndarray:
    """A random symmetric positive definite, non-diagonal inertia [kg m^2]."""
    a = rng.standard_normal((3, 3))
    return scale * (a @ a.T / 3.0 + np.eye(3))


@contextmanager
def no_warnings(allow: tuple[str, ...] = ()) -> Iterator[list[warnings.WarningMessage]]:
    """Record every warning in the block and fail if one does not contain an ``allow`` substring."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        yield caught
    bad = [w for w in caught if not any(s in str(w.message) for s in allow)]
    assert not bad, "unexpected warnings: " + "; ".join(f"{w.category.__name__}: {w.message}" for w in bad)


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(12345)


@pytest.fixture(params=sorted(ENV_CASES), ids=sorted(ENV_CASES))
def env_case(request) -> tuple[str, dict]:
    return request.param, dict(ENV_CASES[request.param])


def make_parallel(max_steps: int = 30, **overrides):
    return qs.parallel_env(max_steps=max_steps, **overrides)


@pytest.fixture
def window_backend() -> Iterator[list[tuple[str, int]]]:
    """pyplot on ``tests/recording_backend.py`` (an interactive backend without a display) for the block;
    yields its event list (``show``/``blit``/``flush``); the previous backend is restored afterwards."""
    import matplotlib.pyplot as plt
    import recording_backend

    previous = plt.get_backend()
    plt.switch_backend("module://recording_backend")
    recording_backend.EVENTS.clear()
    try:
        yield recording_backend.EVENTS
    finally:
        plt.close("all")
        plt.switch_backend(previous)

"""The one switch between compiled and plain-Python execution of the step's stages.

Every stage of the step (:mod:`quatsync_env.pipeline`) is a plain Python function over
``(B, N, ...)`` float64 arrays, written once with scalar loops, and decorated with :func:`njit`.
With numba importable (a declared dependency) the stages are compiled (``cache=True``: only the
first run after installation compiles); without it, or with ``NUMBA_DISABLE_JIT=1`` in the
environment, the very same functions run as ordinary Python, about three orders of magnitude slower
and with the same results (``tests/test_pipeline.py`` runs them both ways).
"""

from __future__ import annotations

import os

try:  # numba is a declared dependency, but the plain-Python execution must keep working without it
    from numba import njit as _numba_njit

    AVAILABLE = True
except ImportError:  # pragma: no cover - exercised only in environments without numba
    AVAILABLE = False

COMPILED = AVAILABLE and os.environ.get("NUMBA_DISABLE_JIT", "0") in ("", "0")
"""True when the stages run compiled (numba importable and not disabled)."""


def njit(*args, **kwargs):
    """``numba.njit(cache=True, ...)`` when numba is importable, else the identity decorator."""
    if AVAILABLE:
        kwargs.setdefault("cache", True)
        return _numba_njit(*args, **kwargs)
    if args and callable(args[0]):
        return args[0]
    return lambda f: f

"""Value checks shared by the configuration, the simulator and the front ends: each returns the
value in its canonical type or raises ``ValueError`` naming the bad value (never coerces bools,
strings, complex numbers or out-of-range numbers)."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import NDArray


def _readonly(a: NDArray) -> NDArray:
    a = np.array(a, dtype=np.float64, copy=True)
    a.setflags(write=False)
    return a


def _is_real(v: Any) -> bool:
    """A real scalar, but not a bool (``dt=True`` would otherwise pass as 1.0)."""
    return isinstance(v, (int, float, np.floating, np.integer)) and not isinstance(v, (bool, np.bool_))


def _int_field(name: str, v: Any, lo: int, hi: int, what: str | None = None) -> int:
    """``v`` as a Python int in [lo, hi]; ints and numpy integers only (no bool, no 3.0)."""
    if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, np.integer)):
        raise ValueError(f"{name} must be {what or 'an integer'}, got {v!r}")
    if v < lo:
        raise ValueError(f"{name} must be {what or f'>= {lo}'}, got {v!r}")
    if v > hi:
        raise ValueError(f"{name} must be <= {hi}, got {v!r}")
    return int(v)


def _float_field(name: str, v: Any, lo: float, hi: float, positive: bool = False) -> float:
    """``v`` as a finite Python float with ``lo <= v <= hi`` (``lo < v`` if ``positive``)."""
    if positive or lo > 0:
        what = "a positive finite number"
    else:
        what = "a non-negative finite number"
    if math.isfinite(hi):
        what += f" <= {hi:g}"
    if not _is_real(v):
        raise ValueError(f"{name} must be {what}, got {v!r}")
    try:
        x = float(v)
    except OverflowError:
        raise ValueError(f"{name} must be {what}, got {v!r}") from None
    if not math.isfinite(x) or x < lo or (positive and x <= lo) or x > hi:
        raise ValueError(f"{name} must be {what}, got {v!r}" + (f" (at least {lo:g})" if lo > 0 else ""))
    return x


def _holds_non_real(value: Any) -> bool:
    if isinstance(value, (list, tuple)):
        return any(_holds_non_real(v) for v in value)
    return isinstance(value, (bool, np.bool_, complex, np.complexfloating, str, bytes))


def as_real_array(name: str, value: Any) -> NDArray:
    """``value`` as a float64 array; bool, complex, string and object values (such as Python ints
    beyond float range) raise ``ValueError`` naming ``name`` instead of being coerced."""
    try:
        raw = np.asarray(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be numeric (real numbers), got {value!r}") from None
    # numpy turns [0.5, True] into floats: look at the Python elements of a list themselves
    if raw.dtype.kind not in "iuf" or (isinstance(value, (list, tuple)) and _holds_non_real(value)):
        raise ValueError(f"{name} must be numeric (real numbers), got {value!r} (dtype {raw.dtype})")
    return raw if raw.dtype == np.float64 else raw.astype(np.float64)


def _as_float_array(name: str, value: Any) -> NDArray:
    """:func:`as_real_array`, a copy, finite."""
    arr = np.array(as_real_array(name, value), dtype=np.float64)
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite, got {value!r}")
    return arr


def check_quaternions(name: str, value: Any, shape: tuple[int, ...], tol: float = 1e-6) -> NDArray:
    """Validate quaternions of a given shape (last axis 4) and return them renormalised.

    Entries must have norm 1 within ``tol``; those off by more than rounding are divided by their norm.
    """
    arr = _as_float_array(name, value)
    if arr.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {arr.shape}")
    norms = np.linalg.norm(arr, axis=-1)
    bad = np.abs(norms - 1.0) > tol
    if np.any(bad):
        idx = np.argwhere(np.atleast_1d(bad))[0]
        raise ValueError(
            f"{name} must hold unit quaternions [q, eta] (scalar last); entry {tuple(int(i) for i in idx)} "
            f"has norm {np.atleast_1d(norms)[tuple(idx)]:.6g}"
        )
    # entries already unit to rounding are kept bit for bit, so explicit initial conditions are exact
    keep = np.abs(norms - 1.0) <= 4.0 * np.finfo(np.float64).eps
    return np.where(keep[..., None], arr, arr / norms[..., None])


def check_omega(name: str, value: Any, n_agents: int, max_rate: float) -> NDArray:
    """Validate body rates (n_agents, 3) [rad/s]: finite, each ``|omega_i| <= max_rate``."""
    arr = _as_float_array(name, value)
    if arr.shape != (n_agents, 3):
        raise ValueError(f"{name} must have shape ({n_agents}, 3), got {arr.shape}")
    rates = np.linalg.norm(arr, axis=-1)
    if rates.size and rates.max() > max_rate:
        i = int(np.argmax(rates))
        raise ValueError(f"{name}: |omega| of agent {i} is {rates[i]:.6g} rad/s, above max_rate = {max_rate:g}")
    return arr


def check_action(
    name: str,
    value: Any,
    shape: tuple[int, ...],
    where: Any = None,
    finite: bool = True,
) -> NDArray:
    """An action ``value`` as a float64 array of exactly ``shape`` (the one check of every front end).

    Real numbers only (:func:`as_real_array`: bool, string, complex, datetime and object values are
    refused, never coerced); the shape must match exactly (a transposed array of the same size is
    refused, not reshaped); with ``finite`` every entry must be finite. ``where(index)`` gives the words
    after ``name`` that locate the first non-finite entry from its index without the last axis (such as
    ``" for agent_2"``); by default its index. Raises ``ValueError`` naming ``name``.
    """
    a = as_real_array(name, value)
    shape = tuple(shape)
    if a.shape != shape:
        hint = " (transposed?)" if a.ndim == 2 and a.shape == shape[::-1] else ""
        raise ValueError(f"{name} must have shape {shape}, got {a.shape}{hint}")
    # a finite sum means every entry is finite (one reduction instead of two); else look closer
    if finite and not math.isfinite(a.sum()):
        ok = np.isfinite(a)
        if not ok.all():
            row = tuple(int(i) for i in np.argwhere(~ok)[0][:-1])
            loc = where(row) if where is not None else (f" at index {row}" if row else "")
            raise ValueError(f"{name}{loc} is not finite: {a[row].tolist()}")
    return a

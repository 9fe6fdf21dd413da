"""Gains of the velocity-free controllers (``eq:distributed_torque2``, ``eq:auxiliary``, ``lt``: eqs. 16, 17, 40).

The Section VII values. The numbers themselves are plain data in :mod:`quatsync_env.scenarios` (``PAPER_GAINS``, and
``reference_controller(name)`` for the gains and ``P_i(0)`` a named scenario comes with), beside the
rest of Section VII; this module turns them into validated :class:`Gains` (:meth:`Gains.paper`,
:meth:`Gains.for_scenario`). ``quatsync_env`` never imports ``baselines``.

``k_q`` (the paper's ``k_Q``), ``k_p`` (``k_P``) and ``k_1`` multiply the edge, auxiliary and leader
terms; ``c_rho``, ``c_gamma``, ``c_d`` hold one positive weight per reference vector ``a_l`` and define
the weighting matrices of Section IV: ``M_kappa = sum_l c_kappa_l a_l a_l^T``,
``W_kappa = tr(M_kappa) I - M_kappa`` for ``kappa in {rho, gamma, d}``.

The paper asks that each ``W_kappa`` have distinct eigenvalues (that is what makes the undesired
equilibria isolated, Lemma 3). Its own Section VII gains do not: with ``a_1 . a_2 = 0`` and
``c_1 = c_2`` the eigenvalues are ``(c, c, 2c)``. Such gains still drive the loop to synchronisation, so
:meth:`Gains.validate` warns (:class:`RepeatedEigenvalueWarning`) instead of refusing.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from quatsync_env.config import MODES
from quatsync_env.scenarios import PAPER_GAINS, reference_controller
from quatsync_env.so3 import weight_matrix


class RepeatedEigenvalueWarning(UserWarning):
    """A weighting matrix ``W_kappa`` has a repeated eigenvalue, against the paper's design condition.

    Issued once per process for each matrix and spectrum. Not issued for the paper's own weights
    (``c_rho``, ``c_gamma``, ``c_d`` of Section VII, whatever ``k_Q``, ``k_P``, ``k_1``): their repeated
    eigenvalues are a known property of the paper's simulation (docs/baselines.md), not a user's choice."""


_WARNED: set[tuple[str, tuple[float, ...]]] = set()


@dataclass(frozen=True)
class Gains:
    """Controller gains (dimensionless weights; ``k_q``, ``k_p``, ``k_1`` in N m per unit of the
    dimensionless cross-product sums).

    Attributes:
        k_q: ``k_Q > 0``, weight of the neighbour terms ``sum_j sum_l c_rho_l (b_j^l x b_i^l)``.
        k_p: ``k_P > 0``, weight of the auxiliary term ``sum_l c_gamma_l (b~_i^l x b_i^l)``.
        c_rho: per-vector weights ``c_rho_l > 0`` of the edge terms, length m.
        c_gamma: per-vector weights ``c_gamma_l > 0`` of the auxiliary term and of ``beta_i`` (eq. 17).
        k_1: ``k_1 > 0``, the leader's reference-term gain (``lt``, eq. 40); ``None`` in leaderless mode.
        c_d: per-vector weights ``c_d_l > 0`` of the leader's reference term; ``None`` in leaderless mode.
    """

    k_q: float
    k_p: float
    c_rho: tuple[float, ...]
    c_gamma: tuple[float, ...]
    k_1: float | None = None
    c_d: tuple[float, ...] | None = None

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        for name in ("k_q", "k_p", "k_1"):
            v = getattr(self, name)
            if v is None and name == "k_1":
                continue
            if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)):
                raise ValueError(f"gain {name} must be a number, got {v!r}")
            if not math.isfinite(v) or v <= 0:
                raise ValueError(f"gain {name} must be positive and finite, got {v!r}")
            set_(self, name, float(v))
        for name in ("c_rho", "c_gamma", "c_d"):
            v = getattr(self, name)
            if v is None and name == "c_d":
                continue
            try:
                arr = np.asarray(v, dtype=float)
            except (TypeError, ValueError):
                raise ValueError(f"gain {name} must be a sequence of numbers, got {v!r}") from None
            if arr.ndim != 1 or arr.size < 1:
                raise ValueError(f"gain {name} must be a 1-D sequence (one weight per reference vector), got {v!r}")
            if not np.all(np.isfinite(arr)) or np.any(arr <= 0):
                raise ValueError(f"gain {name} must hold positive finite weights, got {arr.tolist()}")
            set_(self, name, tuple(float(x) for x in arr))
        if (self.k_1 is None) != (self.c_d is None):
            raise ValueError(f"gains k_1 and c_d go together (leader-follower): got k_1={self.k_1}, c_d={self.c_d}")

    # ------------------------------------------------------------------------------------------
    @classmethod
    def paper(cls, mode: str) -> Gains:
        """Section VII gains (:data:`quatsync_env.scenarios.PAPER_GAINS`): leaderless ``k_Q = 0.04, k_P = 0.1,
        c_rho = c_gamma = (2, 2)``; leader-follower ``k_Q = 0.08, k_P = 0.1, k_1 = 0.16, c_rho = c_d = (1, 1),
        c_gamma = (2, 2)``."""
        if mode not in PAPER_GAINS:
            raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
        return cls.from_dict(PAPER_GAINS[mode])

    @classmethod
    def for_scenario(cls, name: str, **overrides: Any) -> Gains:
        """The reference gains named scenario ``name`` (with ``overrides``) comes with
        (:func:`quatsync_env.scenarios.reference_controller`)."""
        return cls.from_dict(reference_controller(name, **overrides)["gains"])

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Gains:
        """From a dict with the keys ``k_q, k_p, c_rho, c_gamma[, k_1, c_d]`` (as :meth:`to_dict` writes)."""
        if not isinstance(d, Mapping):
            raise ValueError(f"gains must be a mapping, got {d!r}")
        known = {"k_q", "k_p", "k_1", "c_rho", "c_gamma", "c_d"}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"unknown gain key(s) {unknown}; valid keys are {sorted(known)}")
        missing = sorted({"k_q", "k_p", "c_rho", "c_gamma"} - set(d))
        if missing:
            raise ValueError(f"gains are missing key(s) {missing}")
        return cls(**{k: d[k] for k in d})

    @classmethod
    def for_config(cls, config: Any) -> Gains:
        """Gone with ``SyncConfig.controller_gains`` (a config holds no gains): raises ``TypeError`` naming
        what replaces it."""
        raise TypeError(
            "Gains.for_config is gone: SyncConfig holds no controller gains. Use Gains.paper(config.mode) (what "
            "VelocityFreeController(config) uses), Gains.for_scenario(name), or pass your own Gains to "
            "VelocityFreeController(config, gains=...)"
        )

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "k_q": self.k_q,
            "k_p": self.k_p,
            "c_rho": list(self.c_rho),
            "c_gamma": list(self.c_gamma),
        }
        if self.k_1 is not None:
            out["k_1"] = self.k_1
            out["c_d"] = list(self.c_d or ())
        return out

    def has_paper_weights(self, mode: str) -> bool:
        """True when ``c_rho``, ``c_gamma`` (and ``c_d`` in leader-follower mode) are Section VII's for
        ``mode`` (:data:`quatsync_env.scenarios.PAPER_GAINS`); the scalar gains may differ (tuned)."""
        paper = PAPER_GAINS.get(mode)
        if paper is None:
            return False
        names = ("c_rho", "c_gamma", "c_d") if mode == "leader_follower" else ("c_rho", "c_gamma")
        return all(
            getattr(self, n) is not None and tuple(getattr(self, n)) == tuple(float(x) for x in paper[n])
            for n in names
        )

    # ------------------------------------------------------------------------------------------
    def weight_matrices(self, ref_vectors: NDArray) -> dict[str, NDArray]:
        """``{"rho": W_rho, "gamma": W_gamma[, "d": W_d]}``, each (3, 3) (Section IV)."""
        a = np.asarray(ref_vectors, dtype=float)
        out = {"rho": weight_matrix(a, np.array(self.c_rho)), "gamma": weight_matrix(a, np.array(self.c_gamma))}
        if self.c_d is not None:
            out["d"] = weight_matrix(a, np.array(self.c_d))
        return out

    def validate(self, ref_vectors: NDArray, mode: str, rtol: float = 1e-9) -> Gains:
        """Check the gains against the reference vectors (m, 3) and the mode; returns ``self``.

        Raises ``ValueError`` when a weight vector's length is not m, when Assumption 1 fails (no two
        non-collinear ``a_l``), when a leader-follower gain is missing in ``leader_follower`` mode, or
        when some ``W_kappa`` is not positive definite. Warns :class:`RepeatedEigenvalueWarning` when
        some ``W_kappa`` has a repeated eigenvalue (gap below ``rtol`` times the largest), except for the
        paper's own weights (:meth:`has_paper_weights`).
        """
        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
        a = np.asarray(ref_vectors, dtype=float)
        if a.ndim != 2 or a.shape[1] != 3 or a.shape[0] < 2:
            raise ValueError(f"ref_vectors must have shape (m, 3) with m >= 2 (Assumption 1), got {a.shape}")
        m = a.shape[0]
        if mode == "leader_follower" and self.k_1 is None:
            raise ValueError("leader_follower mode needs the gains k_1 and c_d (eq. 40), got None")
        for name in ("c_rho", "c_gamma", "c_d"):
            v = getattr(self, name)
            if v is not None and len(v) != m:
                raise ValueError(f"gain {name} has {len(v)} weights but there are m = {m} reference vectors")
        unit = a / np.linalg.norm(a, axis=1, keepdims=True)
        if np.linalg.norm(np.cross(unit[:, None, :], unit[None, :, :]), axis=-1).max() < 1e-6:
            raise ValueError(f"ref_vectors {a.tolist()} are collinear: Assumption 1 needs two non-collinear vectors")
        for key, w in self.weight_matrices(a).items():
            ev = np.linalg.eigvalsh(w)
            if ev[0] <= 0:
                raise ValueError(f"W_{key} is not positive definite (eigenvalues {ev.tolist()})")
            gaps = np.diff(ev)
            key_ev = (key, tuple(np.round(ev, 12).tolist()))
            if gaps.min() <= rtol * ev[-1] and key_ev not in _WARNED and not self.has_paper_weights(mode):
                _WARNED.add(key_ev)  # once per process: the user cannot act on it beyond choosing other gains
                warnings.warn(
                    f"W_{key} has repeated eigenvalues {np.round(ev, 12).tolist()}: the paper asks for distinct "
                    "ones (its undesired equilibria are then not isolated); the controller still runs",
                    RepeatedEigenvalueWarning,
                    stacklevel=2,
                )
        return self

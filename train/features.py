"""Error-scaled features and actions: a policy parameterisation that is precise at every scale.

Synchronisation spans six decades of error (180 deg at reset, 1e-4 deg at the end), and near the
synchronised set the closed loop is linear: the torque that matters at 0.1 deg is a hundredth of the one
at 10 deg. A plain MLP on raw measurements must resolve actions of 1e-4 among actions of 1, and PPO's
exploration noise (a fixed std in action units) swamps every torque below it (at log_std -1.5 the
precise expert ends at 44 deg). This module removes the scale from the learning problem, using only
the velocity-free observation and its frame difference (the same inputs the paper's law has):

- **error scale** of agent i, from its own row (the measurement parts, see
  :class:`quatsync_env.core.ObsLayout`) and the frame difference ``delta = (o_t - o_{t-1}) / dt``::

      s_i = sqrt( sum_j mask_j |b_j - b_i|^2 + flag |b_d - b_i|^2
                  + T^2 (|delta b_i|^2 + sum_j mask_j |delta b_j|^2) ),   floored at ``floor``

  (all vectors over l = 1..m; T = ``rate_time`` [s] converts rates to angles);
- **features**: ``[b_i, (b_j - b_i) / s, mask, flag, (b_d - b_i) / s, T delta b_i / s,
  T delta b_j / s, level]`` with ``level = clip(log10 s, level_low, level_high)`` rescaled to [0, 1]: the
  relative parts are O(1) at every scale, and below ``10**level_low`` the features are exactly
  scale-free, so what is learnt at 1 deg holds at 0.001 deg;
- **action**: the network's ``a`` in [-1, 1] is applied as ``clip(gain * min(s, scale_cap) * a, -1, 1)``,
  so the torque (and the exploration noise of a Gaussian policy) shrinks with the error.

A policy of this form is still a function of the agent's own observation row and the previous one
(decentralised, velocity-free); it is an inductive bias (a gain-scheduled, homogeneous policy), not
extra information. ``train.ppo --error-scaling`` uses it; :class:`train.policy.LoadedPolicy` applies
the same two functions at evaluation.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from quatsync_env.core import ObsLayout


@dataclass(frozen=True)
class ErrorScaling:
    """Parameters of the error-scaled parameterisation (see the module docstring).

    Attributes:
        rate_time: T [s], weight of the frame-difference (rate) parts in the scale.
        gain: action per unit scale: the applied action is ``clip(gain * s * a, -1, 1)``.
        floor: smallest scale (float32 observations resolve vector differences of about 1e-7).
        level_low, level_high: ``log10 s`` range of the ``level`` feature (scale-free below ``level_low``).
        scale_cap: largest scale the action uses: ``clip(gain * min(s, scale_cap) * a, -1, 1)`` (bounds the
            torque authority at large errors and high rates, where an unbounded gain can feed a spin-up).
    """

    rate_time: float = 1.0
    gain: float = 0.2
    floor: float = 1e-6
    level_low: float = -2.0
    level_high: float = 0.5
    scale_cap: float = math.inf

    def __post_init__(self) -> None:
        if isinstance(self.scale_cap, bool) or not (
            isinstance(self.scale_cap, (int, float, np.integer, np.floating)) and self.scale_cap > 0
        ):
            raise ValueError(
                f"error scaling scale_cap must be a positive number (inf for none), got {self.scale_cap!r}"
            )
        for name in ("rate_time", "gain", "floor"):
            v = getattr(self, name)
            if (
                isinstance(v, bool)
                or not isinstance(v, (int, float, np.integer, np.floating))
                or not (np.isfinite(v) and v > 0)
            ):
                raise ValueError(f"error scaling {name} must be a positive finite number, got {v!r}")
        if not (np.isfinite(self.level_low) and np.isfinite(self.level_high) and self.level_low < self.level_high):
            raise ValueError(
                f"error scaling needs finite level_low < level_high, got {self.level_low!r}, {self.level_high!r}"
            )

    def to_dict(self) -> dict[str, float]:
        return {k: float(v) for k, v in asdict(self).items()}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ErrorScaling:
        return cls(**d)


def feature_dim(layout: ObsLayout) -> int:
    """Length of the feature vector for a velocity-free ``layout``."""
    m3, D = 3 * layout.n_vectors, layout.max_degree
    return m3 + m3 * D + D + 1 + m3 + m3 + m3 * D + 1


def _check_layout(layout: ObsLayout) -> None:
    if layout.include_angular_velocity:
        raise ValueError(
            "error scaling is for velocity-free observations: the layout has include_angular_velocity=True"
        )


def error_scaled(aug: NDArray, layout: ObsLayout, p: ErrorScaling, xp: Any = np) -> tuple[NDArray, NDArray]:
    """Features and scales from frame-difference-augmented observations.

    Args:
        aug: ``[o, delta]`` rows as :class:`train.vec_env.VecFrameDelta` builds them, shape (..., 2 * dim).
        layout: the observation layout of ``o`` (velocity-free).
        p: the parameters.
        xp: the array namespace, ``numpy`` (the default) or ``jax.numpy`` (:mod:`train.apg` trains through the
            same formula; it keeps the input's dtype and returns the features unconverted).
    Returns:
        ``(features (..., feature_dim) float32, scale (...,) float64)`` with numpy.
    """
    _check_layout(layout)
    dim = layout.dim
    if aug.shape[-1] != 2 * dim:
        raise ValueError(f"error scaling expects [obs, frame difference] rows of size {2 * dim}, got {aug.shape[-1]}")
    x = np.asarray(aug, dtype=np.float64) if xp is np else aug
    o, dl = x[..., :dim], x[..., dim:]
    m, D = layout.n_vectors, layout.max_degree
    lead = x.shape[:-1]
    own = o[..., layout.own]
    nbr = o[..., layout.neighbors].reshape(*lead, D, 3 * m)
    mask = o[..., layout.mask]
    flag = o[..., layout.leader_flag]
    ref = o[..., layout.reference]
    d_own = dl[..., layout.own] * p.rate_time
    d_nbr = dl[..., layout.neighbors].reshape(*lead, D, 3 * m) * p.rate_time * mask[..., None]
    rel = (nbr - own[..., None, :]) * mask[..., None]
    rel_d = (ref - own) * flag
    sq = (
        xp.sum(rel * rel, axis=(-1, -2))
        + xp.sum(rel_d * rel_d, axis=-1)
        + xp.sum(d_own * d_own, axis=-1)
        + xp.sum(d_nbr * d_nbr, axis=(-1, -2))
    )
    scale = xp.sqrt(xp.maximum(sq, p.floor * p.floor))  # = max(|.|, floor), with a finite gradient at 0
    inv = (1.0 / scale)[..., None]
    level = (xp.clip(xp.log10(scale), p.level_low, p.level_high) - p.level_low) / (p.level_high - p.level_low)
    feats = xp.concatenate(
        (
            own,
            (rel * inv[..., None]).reshape(*lead, -1),
            mask,
            flag,
            rel_d * inv,
            d_own * inv,
            (d_nbr * inv[..., None]).reshape(*lead, -1),
            level[..., None],
        ),
        axis=-1,
    )
    return (feats.astype(np.float32) if xp is np else feats), scale


def scaled_action(a: NDArray, scale: NDArray, p: ErrorScaling) -> NDArray:
    """The applied action ``clip(gain * min(s, scale_cap) * clip(a, -1, 1), -1, 1)``; a (..., 3), scale (...,)."""
    a = np.clip(np.asarray(a, dtype=np.float64), -1.0, 1.0)
    return np.clip(p.gain * np.minimum(scale, p.scale_cap)[..., None] * a, -1.0, 1.0)


# ----------------------------------------------------------------------------------------------
# frame difference (shared by VecFrameDelta and the RLlib env)


def frame_delta_space(space: Any, dt: float) -> Any:
    """The Box of ``[o_t, (o_t - o_{t-1}) / dt]`` for observations in ``space`` (a Box)."""
    import gymnasium

    if not dt > 0:
        raise ValueError(f"dt must be positive, got {dt!r}")
    span = (space.high - space.low) / dt
    low = np.concatenate((space.low, -span)).astype(np.float32)
    high = np.concatenate((space.high, span)).astype(np.float32)
    return gymnasium.spaces.Box(low, high, dtype=np.float32)


def with_frame_delta(obs: NDArray, prev: NDArray, dt: float) -> NDArray:
    """``[o_t, (o_t - o_{t-1}) / dt]`` along the last axis, float32 (``prev = obs`` gives a zero delta)."""
    return np.concatenate((obs, (obs - prev) / np.float32(dt)), axis=-1).astype(np.float32)

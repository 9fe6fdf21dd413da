"""The evaluation every comparison uses: task metrics, one settling convention, a ranking, intervals.

**Synchronisation error** of an environment copy at a sample time: the largest relative attitude
angle over the graph's edges [deg]; in leader-follower mode the larger of that and the largest
angle between an agent and ``Q_d`` [deg]. It is sampled at ``t_k = k dt`` for ``k = 0 .. T`` (``t_0``
is the initial state, ``T`` the horizon).

**Rate error** of a copy at a sample time: the largest body rate of an agent [deg/s], ``max_i |omega_i|``; in
leader-follower mode ``max_i |omega_i - omega_d|`` with ``omega_d`` the reference's body rate
(``quat_d_rate``), since at ``Q_i = Q_d`` the bodies turn with the reference.

**The desired set at a threshold** ``theta`` (1 deg and 0.1 deg) is the paper's (Problem 1: ``Q_i = Q_j``, or
``Q_i = Q_d``, and ``omega_i -> 0``) within a tolerance: synchronisation error below ``theta`` [deg] *and* rate
error below ``theta`` per second [deg/s], both strictly. A formation that is synchronised but keeps spinning at
1 deg/s is in neither set.

**Success at theta**: the copy is in the desired set over the final window (the last
:data:`FINAL_WINDOW_S` = 5 s of the episode, or its last quarter when that is shorter), except for at most
:data:`OUTSIDE_FRACTION` = 5% of that window's samples (0.25 s at dt = 0.01 s). The **time to theta** is the
first sample time ``t_k`` in the set from which the samples outside the set up to the end number at most that
same allowance (``inf`` exactly when there is no success). Without noise this is the first time from which the
copy stays in the set, up to a quarter of a second of excursions in all; with measurement noise, success is
decided by 5 s of samples rather than by the last one. The **steady error** is the 95th percentile of the
synchronisation error over the final window (``steady_error_deg``; ``final_error_deg`` is the last sample).

Per episode: ``final_error_deg`` (last sample), ``steady_error_deg``, ``steady_rate_deg_s`` (95th percentile
of the rate error over the final window), ``time_to_1deg_s``, ``time_to_0.1deg_s``, the paper's
quadratic ``return`` (sum over the episode of the agents' mean reward ``-dt * cost``, always without
the optional precision term), ``effort`` ``(1/N) sum_i int |tau_i|^2 dt`` [N^2 m^2 s] and
``saturation`` (fraction of torque components at the policy's torque bound: ``|action| = 1``, or
``|action| = action_scale`` for a learned policy trained with a reduced torque authority).

**Ranking** (:func:`rank`): success rate at 1 deg first, then success rate at 0.1 deg, then the median
time to 1 deg, then the median time to 0.1 deg, then the mean return; a policy that never synchronises
cannot outrank one that does, whatever their returns.

**Intervals** (:func:`aggregate`): point estimates with 95% stratified-bootstrap confidence intervals
from ``rliable`` (Agarwal et al., 2021) over the pooled episodes of a policy (its training seeds x
the held-out initial conditions): mean success rates, the median times to 1 and 0.1 deg, the
interquartile mean (IQM) and median of the steady error, the mean return.

**Held-out initial conditions**: comparisons draw copy ``b`` from a generator seeded
``EVAL_SEED + b`` (``EVAL_SEED = 10**9``); training scripts refuse seeds at or above
``TRAIN_SEED_LIMIT = 10**8`` and seed their copies ``seed + b``, their periodic evaluation
``seed + 1_000_003 + b`` and their expert data (``--pretrain``) ``seed + 2_000_003 + b``
(:func:`training_seed_range`), so no training episode comes from a
comparison's generator stream.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from quatsync_env.config import SyncConfig
from quatsync_env.core import Simulator
from quatsync_env.rewards import angles_to_reference, edge_angles

THRESHOLDS_DEG = (1.0, 0.1)
FINAL_WINDOW_S = 5.0
"""Length [s] of the final window that decides success and the steady error."""
OUTSIDE_FRACTION = 0.05
"""Samples outside the desired set allowed after the time to a threshold, as a fraction of the final window."""
STEADY_QUANTILE = 95.0
"""Percentile of the error over the final window reported as the steady error."""
EVAL_SEED = 10**9
TRAIN_SEED_LIMIT = 10**8
EVAL_CALLBACK_OFFSET = 1_000_003
PRETRAIN_OFFSET = 2_000_003


def threshold_key(threshold: float) -> str:
    """``1.0 -> "1deg"``, ``0.1 -> "0.1deg"``."""
    return f"{threshold:g}deg"


def training_seed_range(seed: int, n_copies: int, eval_copies: int = 0) -> range:
    """Generator seeds a training run uses (its copies, its periodic evaluation and pretraining copies)."""
    return range(int(seed), int(seed) + PRETRAIN_OFFSET + max(int(n_copies), int(eval_copies)))


def training_seed_problem(seed: Any) -> str | None:
    """Why ``seed`` is no training seed (``"must be ..."``), or None for an integer in ``[0, TRAIN_SEED_LIMIT)``."""
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or not 0 <= seed < TRAIN_SEED_LIMIT:
        return f"must be an integer in [0, {TRAIN_SEED_LIMIT}) (higher seeds are reserved for held-out evaluation)"
    return None


def check_training_seed(seed: Any, flag: str = "--seed") -> int:
    """A training seed must be an integer in ``[0, TRAIN_SEED_LIMIT)`` (held-out evaluation streams)."""
    why = training_seed_problem(seed)
    if why is not None:
        raise ValueError(f"{flag} {why}, got {seed!r}")
    return int(seed)


# ----------------------------------------------------------------------------------------------
# per-episode metrics


def max_edge_angle_deg(sim: Simulator) -> NDArray:
    """The largest relative attitude angle over the graph's edges [deg] of every copy of ``sim`` in its
    current state, shape (B,) (0 without edges)."""
    g = sim.graph
    return np.rad2deg(edge_angles(sim.quat, g.src, g.dst).max(axis=-1)) if g.n_edges else np.zeros(sim.n_envs)


def sync_error_deg(sim: Simulator) -> NDArray:
    """The synchronisation error [deg] of every copy of ``sim`` in its current state, shape (B,)."""
    cfg = sim.config
    err = max_edge_angle_deg(sim)
    if cfg.leader_follower:
        err = np.maximum(err, np.rad2deg(angles_to_reference(sim.quat, sim.quat_d).max(axis=-1)))
    return err


def rate_error_deg_s(sim: Simulator) -> NDArray:
    """The rate error [deg/s] of every copy of ``sim`` in its current state, shape (B,): the largest
    ``|omega_i|`` (leader-follower: ``|omega_i - omega_d|``, ``omega_d`` the reference's body rate)."""
    omega = sim.omega
    if sim.config.leader_follower:
        omega = omega - np.asarray(sim.config.quat_d_rate, dtype=float)
    return np.rad2deg(np.sqrt((omega * omega).sum(axis=-1)).max(axis=-1))


def step_error_deg(info: dict[str, NDArray], leader_follower: bool) -> NDArray:
    """The synchronisation error [deg] (B,) from a ``Simulator.step`` info dict."""
    err = info["max_edge_angle_deg"]
    return np.maximum(err, info["max_angle_to_ref_deg"]) if leader_follower else err


SATURATED = 1.0 - 1e-9
"""An action component with ``|a| >= SATURATED * bound`` counts as at the torque bound (the saturation metric)."""


def not_below(error: NDArray, threshold: float) -> NDArray:
    """Samples that are not strictly below ``threshold`` (NaN counts as not below): they break settling."""
    return ~(np.asarray(error) < threshold)


def settle_from_last(last_not_below: NDArray | int, n_samples: NDArray | int, t: NDArray | float) -> NDArray:
    """The settling rule: the time to a threshold from the index of the last sample not below it.

    Args:
        last_not_below: index of the last sample not below the threshold (-1: none), any shape.
        n_samples: the number of samples of the series (broadcast with ``last_not_below``).
        t: the sample times (T,) [s], or a uniform spacing dt [s] (sample k at ``k dt``).
    Returns:
        the time of the sample after the last one not below, ``inf`` where the last sample is not below.
    """
    last = np.asarray(last_not_below)
    ok = last < np.asarray(n_samples) - 1
    k = np.where(ok, last + 1, 0)
    at = np.asarray(t, dtype=float)[k] if np.ndim(t) else float(t) * k
    return np.where(ok, at, np.inf)


def settle_time(series: NDArray, t: NDArray, threshold: float) -> NDArray:
    """First sample time from which ``series`` stays strictly below ``threshold`` to the end.

    Args:
        series: (B, T) samples; t: (T,) their times [s].
    Returns:
        (B,) times [s]; ``inf`` where the last sample is not below the threshold.
    """
    series = np.asarray(series, dtype=float)
    t = np.asarray(t, dtype=float)
    if series.ndim != 2 or series.shape[1] != t.shape[0] or t.shape[0] == 0:
        raise ValueError(f"series must be (B, T) with T = len(t) > 0, got {series.shape} and {t.shape}")
    nb = not_below(series, threshold)
    T = series.shape[1]
    last_nb = np.where(nb.any(axis=1), T - 1 - np.argmax(nb[:, ::-1], axis=1), -1)
    return settle_from_last(last_nb, T, t)


def window_samples(t: NDArray) -> int:
    """Number of samples of the final window of the sample times ``t`` (T,) [s]: the last
    :data:`FINAL_WINDOW_S`, or the last quarter of a shorter series (at least one sample)."""
    t = np.asarray(t, dtype=float)
    length = min(FINAL_WINDOW_S, 0.25 * (t[-1] - t[0]))
    return max(1, int(np.count_nonzero(t >= t[-1] - length * (1.0 + 1e-12))))


def desired_set_time(error: NDArray, rate: NDArray, t: NDArray, threshold: float) -> NDArray:
    """Time to the desired set at ``threshold`` (see the module docstring), ``inf`` where no success.

    Args:
        error: synchronisation error [deg] (B, T); rate: rate error [deg/s] (B, T); t: sample times (T,) [s].
        threshold: ``theta`` [deg]; the rate bound is ``theta`` [deg/s].
    Returns:
        (B,) times [s].
    """
    error = np.asarray(error, dtype=float)
    rate = np.asarray(rate, dtype=float)
    t = np.asarray(t, dtype=float)
    if error.ndim != 2 or error.shape != rate.shape or error.shape[1] != t.shape[0] or t.shape[0] == 0:
        raise ValueError(
            f"error and rate must be (B, T) with T = len(t) > 0, got {error.shape}, {rate.shape}, {t.shape}"
        )
    inside = (error < threshold) & (rate < threshold)  # NaN is outside
    outside_after = np.cumsum((~inside)[:, ::-1], axis=1)[:, ::-1]  # samples outside from k to the end
    w = window_samples(t)
    allowed = int(math.floor(OUTSIDE_FRACTION * w))
    success = outside_after[:, -w] <= allowed  # the final window's samples outside the set
    ok = inside & (outside_after <= allowed)  # implied for some k in the window when success holds
    k = np.argmax(ok, axis=1)
    return np.where(success & ok.any(axis=1), t[k], np.inf)


def episode_metrics(
    error: NDArray, t: NDArray, returns: NDArray, effort: NDArray, saturation: NDArray, rate: NDArray
) -> dict[str, NDArray]:
    """Per-episode metrics from the error and rate-error series (B, T) at times t (T,) and the accumulated
    terms (B,)."""
    error = np.asarray(error, dtype=float)
    rate = np.asarray(rate, dtype=float)
    w = window_samples(t)
    out: dict[str, NDArray] = {
        "final_error_deg": error[:, -1].copy(),
        "steady_error_deg": np.percentile(error[:, -w:], STEADY_QUANTILE, axis=1),
        "steady_rate_deg_s": np.percentile(rate[:, -w:], STEADY_QUANTILE, axis=1),
        "return": np.asarray(returns, dtype=float),
        "effort": np.asarray(effort, dtype=float),
        "saturation": np.asarray(saturation, dtype=float),
    }
    for thr in THRESHOLDS_DEG:
        k = threshold_key(thr)
        t_thr = desired_set_time(error, rate, t, thr)
        out[f"time_to_{k}_s"] = t_thr
        out[f"success_{k}"] = np.isfinite(t_thr).astype(float)
    return out


def action_bound(policy: Any) -> float:
    """The largest ``|action|`` ``policy`` can output: its ``action_bound`` attribute (a learned policy
    trained with ``action_scale < 1`` has that scale) or 1. Saturation counts components at this bound."""
    bound = float(getattr(policy, "action_bound", 1.0))
    if not 0.0 < bound <= 1.0:
        raise ValueError(f"the policy's action_bound must be in (0, 1], got {bound!r}")
    return bound


def rollout(policy: Any, config: SyncConfig, episodes: int, seed: int = EVAL_SEED) -> dict[str, NDArray]:
    """Run ``episodes`` copies for the full horizon under ``policy.act_batch`` (B, N, d) -> (B, N, 3).

    The evaluation uses the paper's quadratic reward (``w_precision`` is set to 0). Returns the
    :func:`episode_metrics` arrays plus the series ``error_deg`` (B, T + 1) and ``t`` (T + 1,) [s].
    """
    if isinstance(episodes, bool) or not isinstance(episodes, (int, np.integer)) or episodes < 1:
        raise ValueError(f"episodes must be a positive integer, got {episodes!r}")
    if config.w_precision != 0.0:
        config = config.replace(w_precision=0.0)
    sim = Simulator(config, n_envs=int(episodes))
    obs = sim.reset(seed=seed)
    policy.reset()
    T, N, dt = config.horizon, config.n_agents, config.dt
    lf = config.leader_follower
    ret = np.zeros(episodes)
    effort = np.zeros(episodes)
    sat = np.zeros(episodes)
    error = np.empty((episodes, T + 1))
    rate = np.empty((episodes, T + 1))
    error[:, 0] = sync_error_deg(sim)
    rate[:, 0] = rate_error_deg_s(sim)
    bound = action_bound(policy)
    for k in range(T):
        act = np.clip(np.asarray(policy.act_batch(obs), dtype=np.float64), -1.0, 1.0)
        sat += (np.abs(act) >= SATURATED * bound).sum(axis=(1, 2))
        tau = config.max_torque * act
        effort += dt * (tau * tau).sum(axis=(1, 2)) / N
        obs, r, _trunc, info = sim.step(act)
        ret += r.mean(axis=-1)
        error[:, k + 1] = step_error_deg(info, lf)
        rate[:, k + 1] = rate_error_deg_s(sim)
    t = dt * np.arange(T + 1)
    out = episode_metrics(error, t, ret, effort, sat / (T * N * 3), rate)
    out["error_deg"] = error
    out["rate_deg_s"] = rate
    out["t"] = t
    return out


# ----------------------------------------------------------------------------------------------
# aggregation over episodes (and training seeds)

PER_EPISODE = (
    "success_1deg",
    "success_0.1deg",
    "time_to_1deg_s",
    "time_to_0.1deg_s",
    "final_error_deg",
    "steady_error_deg",
    "steady_rate_deg_s",
    "return",
    "effort",
    "saturation",
)


def pool(results: Sequence[dict[str, NDArray]]) -> dict[str, NDArray]:
    """Concatenate per-episode metrics of several runs (training seeds) of one policy."""
    return {k: np.concatenate([np.asarray(r[k], dtype=float) for r in results]) for k in PER_EPISODE}


def _iqm(x: NDArray) -> float:
    from scipy.stats import trim_mean

    return float(trim_mean(np.sort(x), 0.25))


AGGREGATES: dict[str, tuple[str, Any]] = {
    # name: (per-episode metric, aggregate function of a 1-D array)
    "success_1deg": ("success_1deg", np.mean),
    "success_0.1deg": ("success_0.1deg", np.mean),
    "median_time_to_1deg_s": ("time_to_1deg_s", np.median),
    "median_time_to_0.1deg_s": ("time_to_0.1deg_s", np.median),
    "iqm_steady_error_deg": ("steady_error_deg", _iqm),
    "median_steady_error_deg": ("steady_error_deg", np.median),
    "mean_return": ("return", np.mean),
}


def aggregate(pooled: dict[str, NDArray], reps: int = 2000, seed: int = 0) -> dict[str, Any]:
    """Point estimates and 95% stratified-bootstrap intervals (rliable) of :data:`AGGREGATES`.

    Returns ``{name: value, name + "_ci": (low, high)}`` plus ``episodes``, ``mean_effort`` and
    ``mean_saturation``. The median time is ``inf`` when half the episodes or more never settle.
    """
    from rliable import library as rly

    n = int(pooled["return"].size)
    out: dict[str, Any] = {"episodes": n}
    for name, (metric, fn) in AGGREGATES.items():
        x = np.asarray(pooled[metric], dtype=float)
        point = float(fn(x))
        out[name] = point
        if n < 2:
            out[name + "_ci"] = (point, point)
            continue
        # rliable's score matrix: (runs, tasks); one task, every pooled episode a run
        finite_cap = np.where(np.isfinite(x), x, 1e300)  # the bootstrap cannot carry inf; mapped back below
        # rliable 1.2 draws its resamples from numpy's global generator (its random_state argument does not
        # reach them): seed it for reproducible intervals and give the caller's state back afterwards
        saved = np.random.get_state()  # noqa: NPY002 (rliable uses the legacy global generator)
        try:
            np.random.seed(seed)  # noqa: NPY002
            with np.errstate(all="ignore"):
                _, ci = rly.get_interval_estimates(
                    {"p": finite_cap[:, None]}, lambda s, fn=fn: np.array([fn(s[:, 0])]), reps=reps
                )
        finally:
            np.random.set_state(saved)  # noqa: NPY002
        lo, hi = (float(v) for v in ci["p"][:, 0])
        out[name + "_ci"] = tuple(math.inf if v >= 1e299 else v for v in (lo, hi))
    out["median_steady_rate_deg_s"] = float(np.median(pooled["steady_rate_deg_s"]))
    out["mean_effort"] = float(np.mean(pooled["effort"]))
    out["mean_saturation"] = float(np.mean(pooled["saturation"]))
    return out


def point_estimates(res: dict[str, NDArray]) -> dict[str, float]:
    """The fields :func:`rank_key` orders by, as point estimates over the episodes of :func:`rollout`'s ``res``:
    success rates at 1 and 0.1 deg, median times to them [s], mean return."""
    return {
        "success_1deg": float(np.mean(res["success_1deg"])),
        "success_0.1deg": float(np.mean(res["success_0.1deg"])),
        "median_time_to_1deg_s": float(np.median(res["time_to_1deg_s"])),
        "median_time_to_0.1deg_s": float(np.median(res["time_to_0.1deg_s"])),
        "mean_return": float(np.mean(res["return"])),
    }


def rank_key(row: dict[str, Any]) -> tuple[float, float, float, float, float]:
    """Sort key of :func:`rank` (smaller is better)."""
    return (
        -row["success_1deg"],
        -row["success_0.1deg"],
        row["median_time_to_1deg_s"],
        row.get("median_time_to_0.1deg_s", math.inf),
        -row["mean_return"],
    )


def rank(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Rows sorted best first, each given its 1-based ``rank``; see the module docstring."""
    out = sorted(rows, key=rank_key)
    for k, r in enumerate(out, 1):
        r["rank"] = k
    return out

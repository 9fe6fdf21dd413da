"""Analytic policy gradients through the JAX twin: back-propagation of the episode cost through the step.

A policy of the SB3 recipe's error-scaled form (:mod:`train.features`: the agent's own observation row and its
frame difference, velocity-free, decentralised, one network shared by every agent) is trained by gradient
ascent on the return of episodes simulated by the twin (:mod:`quatsync_env.jax`), the gradient taken through
the dynamics (RK4), the measurements, the observation and the reward, exactly (``jax.grad``), as in APG and
SHAC (Xu et al., 2022):

- **Policy.** ``x = error_scaled([o_t, (o_t - o_{t-1}) / dt])`` (scale ``s``, :func:`train.features.error_scaled`),
  ``a = MLP(x)`` (tanh hidden layers, linear output) and the action ``u = tanh(gain * min(s, scale_cap) * a)``
  per component: smooth (a per-component clip would pass no gradient where it saturates), in (-1, 1), and
  linear in the error near synchronisation, so that what is learnt at 1 deg holds at 0.01 deg. With
  ``action_offset`` a learned constant (3,) is added inside the tanh (the torque a constant disturbance needs).
  With ``filter_time > 0`` the policy has a memory: it acts on low-passed rows ``f_t`` and their frame
  difference ``(f_t - f_{t-1}) / dt`` (:class:`ObsFilter`, :func:`policy_step`), for noisy measurements.
- **Objective.** The environment's reward (:mod:`quatsync_env.rewards`: the attitude terms of the Lyapunov
  function ``Lyap2`` (23), kinetic energy and effort, per agent) plus the precision term
  ``-dt w_precision log10(1 + e_i / eps)``, which pays for every decade of error and so for the last tenth
  of a degree; summed over each window of the ``n_envs`` copies (from the scenario's random initial
  conditions), averaged over copies and agents. In leader-follower mode ``w_follow > 0`` charges every agent
  the leader's reward term, ``-dt w_follow sum_l w_l |b_i - b_d|^2`` (:func:`quatsync_env.jax.reference_error`):
  a cost of training only (centralised training, decentralised execution: the followers still observe no
  ``Q_d``), which aligns the objective with success (every agent at ``Q_d``). ``w_rest > 0`` adds the
  rate-precision term ``-dt w_rest log10(1 + |omega_i - omega_d|^2 / REST_RATE^2)``: the success criterion asks
  rates below ``theta`` per second as it asks angles below ``theta``, but the reward's kinetic energy makes a
  rate of 1 deg/s some 400 times cheaper than an angle of 1 deg; like the precision term it pays per decade
  (gently at large rates, so it does not freeze the transient as a large ``w_kinetic`` does).
- **Windows and critic (SHAC).** With ``window < episode_steps`` the episode is cut into windows of
  ``window`` steps: the gradient of each window's return plus a learned value of the state it ends in,
  ``gamma**window V(x_T)`` (per agent, on the agent's features, fitted to the windows' discounted returns by
  TD(lambda)), flows back through that window only, and the state is carried on to the next window without
  gradient. ``window = episode_steps`` is back-propagation through the whole episode (no critic).

The twin runs with ``substep_bound`` fixed RK4 substeps (differentiable; exact below about 7.4 rad/s per
substep in the default scenario). The trained policy is a :class:`APGPolicy`: numpy inference, called like the
controllers of :mod:`baselines` (``act_batch``, a dict form), evaluated in the numba environment by
:mod:`train.evaluate` and loadable by ``train.compare --models RUN``. Its training copies are drawn from JAX keys
(``jax.random.PRNGKey(seed)``), a different generator from the held-out numpy streams of the comparisons.

``python -m train.apg --iterations 300`` trains on the default scenario and evaluates on 100 held-out episodes.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from quatsync_env.config import SyncConfig
from quatsync_env.layout import ObsLayout

from . import cli
from .atomic import write_atomic
from .features import ErrorScaling, error_scaled, feature_dim

REST_RATE = math.radians(0.1)
"""[rad/s] The rate scale of the rate-precision term (``w_rest``): the rate bound of the 0.1 deg desired set."""
ALGO = "apg"
"""The ``algo`` of an APG run's ``config.json``."""
POLICY_FILE = "policy.npz"
"""The run's policy: the best by the periodic selection on training seeds (model ``best``, the default)."""
FINAL_POLICY_FILE = "final_policy.npz"
"""The weights after the last update (model ``final``)."""
POLICY_FILES = {"best": POLICY_FILE, "final": FINAL_POLICY_FILE}

Params = tuple[list[tuple[Any, Any]], Any]
"""A policy's parameters ``(weights, offset)``: the MLP's layers [(W (in, out), b (out,))] and the action offset
(3,) or None (zero); see :func:`act`."""


@dataclasses.dataclass(frozen=True)
class APGConfig:
    """Settings of :func:`train` (defaults for the default scenario on 2 CPU cores)."""

    n_envs: int = 32  # copies per gradient step
    episode_steps: int = 300  # steps per training episode (3 s at dt = 0.01 s)
    window: int = 300  # steps per back-propagation window (= episode_steps: the whole episode, no critic)
    iterations: int = 300  # updates: one window of every copy and one gradient step each
    lr: float = 1e-3
    lr_end: float = 1e-4  # cosine decay to this rate
    max_grad_norm: float = 1.0
    hidden: tuple[int, ...] = (64, 64)
    gain: float = 5.0  # u = tanh(gain * min(s, scale_cap) * a)
    w_precision: float = 0.1
    gamma: float = 0.99  # discount of the windows' returns and the critic (window < episode_steps)
    critic: bool = True  # the value bootstrap at a window's end (window < episode_steps)
    td_lambda: float = 0.95
    critic_lr: float = 1e-3
    critic_iters: int = 8
    substep_bound: int = 1
    action_offset: bool = False  # learn a constant action offset beside the error-scaled term (see act)
    filter_time: float = 0.0  # [s] time constant of the policy's observation filter (ObsFilter; 0: none)
    filter_order: int = 1  # first-order stages of the filter in cascade
    w_follow: float = 0.0  # leader-follower: weight of every agent's error to Q_d in the objective (0: the reward's)
    w_rest: float = 0.0  # weight of the rate-precision term -dt w_rest log10(1 + |w_i - w_d|^2 / REST_RATE^2)
    x64: bool = False
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("n_envs", "episode_steps", "window", "iterations", "critic_iters", "substep_bound"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
                raise ValueError(f"{name} must be a positive integer, got {v!r}")
        if self.episode_steps % self.window:
            raise ValueError(f"episode_steps ({self.episode_steps}) must be a multiple of window ({self.window})")
        for name in ("lr", "lr_end", "max_grad_norm", "gain", "critic_lr"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a positive finite number, got {v!r}")
        if not (
            isinstance(self.w_precision, (int, float)) and math.isfinite(self.w_precision) and self.w_precision >= 0
        ):
            raise ValueError(f"w_precision must be a finite number >= 0, got {self.w_precision!r}")
        self.obs_filter  # noqa: B018 (validates filter_time and filter_order)
        for name in ("w_follow", "w_rest"):
            v = getattr(self, name)
            if isinstance(v, bool) or not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be a finite number >= 0, got {v!r}")
        for name in ("gamma", "td_lambda"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and 0 < v <= 1):
                raise ValueError(f"{name} must be in (0, 1], got {v!r}")
        if not self.hidden or any(isinstance(h, bool) or not isinstance(h, int) or h < 1 for h in self.hidden):
            raise ValueError(f"hidden must be a non-empty tuple of positive integers, got {self.hidden!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, (int, np.integer)) or not 0 <= self.seed < 2**31:
            raise ValueError(f"seed must be an integer in [0, 2**31), got {self.seed!r}")

    @property
    def obs_filter(self) -> ObsFilter:
        """The policy's observation filter (``filter_time``, ``filter_order``)."""
        return ObsFilter(self.filter_time, self.filter_order)

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["hidden"] = list(self.hidden)
        return d


# ----------------------------------------------------------------------------------------------
# the policy (one formula, numpy or jax.numpy)


def mlp(weights: list[tuple[Any, Any]], x: Any, xp: Any = np) -> Any:
    """The network: tanh hidden layers, linear output; ``weights`` [(W (in, out), b (out,))] per layer."""
    for W, b in weights[:-1]:
        x = xp.tanh(x @ W + b)
    W, b = weights[-1]
    return x @ W + b


def features(obs: Any, prev: Any, layout: ObsLayout, scaling: ErrorScaling, dt: float, xp: Any = np) -> tuple[Any, Any]:
    """``error_scaled([obs, (obs - prev) / dt])``: the features (..., feature_dim) and scales (...,) of observation
    rows ``obs`` and the previous ones ``prev`` (..., dim)."""
    return error_scaled(xp.concatenate((obs, (obs - prev) / dt), axis=-1), layout, scaling, xp=xp)


@dataclasses.dataclass(frozen=True)
class ObsFilter:
    """The policy's memory: ``order`` first-order low-passes of its observation rows in cascade, time constant
    ``time`` [s] each (``time = 0``: none, the policy of the plain frame difference).

    Sampled every ``dt``: ``f^k_t = f^k_{t-1} + beta (f^{k-1}_t - f^k_{t-1})``, ``f^0_t = o_t``,
    ``beta = 1 - exp(-dt / time)`` (the exact discretisation). The policy acts on the last stage's rows and
    their frame difference ``(f_t - f_{t-1}) / dt``, a rate estimate (:func:`policy_step`). With one stage its
    noise is about ``sigma / time`` for measurement noise ``sigma`` (the newest sample enters undamped); each
    further stage divides it by about ``sqrt(2 / beta)``, for a lag of one more ``time``. With noisy
    measurements (``noisy_biased_sensors``: noise 0.01 per sample; the plain frame difference's noise is near
    1 rad/s) it keeps the torque from chattering. Velocity-free: a function of the measurements only."""

    time: float = 0.0
    order: int = 1

    def __post_init__(self) -> None:
        t = self.time
        if isinstance(t, bool) or not (isinstance(t, (int, float)) and math.isfinite(t) and t >= 0):
            raise ValueError(f"filter time must be a finite number >= 0 [s], got {t!r}")
        if isinstance(self.order, bool) or not isinstance(self.order, (int, np.integer)) or self.order < 1:
            raise ValueError(f"filter order must be a positive integer, got {self.order!r}")
        if self.order > 1 and t == 0:
            raise ValueError(f"a filter of order {self.order} needs a filter time > 0")

    def beta(self, dt: float) -> float:
        """The stages' coefficient, 1 without a filter."""
        return 1.0 if self.time == 0 else -math.expm1(-dt / self.time)

    def init(self, obs: Any, xp: Any = np) -> Any:
        """The memory at an episode's start: every stage at the first observation, (..., order * dim)."""
        return obs if self.order == 1 else xp.concatenate([obs] * self.order, axis=-1)

    def step(self, obs: Any, mem: Any, dt: float, xp: Any = np) -> Any:
        """The stages' new outputs (..., order * dim) from the observation rows ``obs`` (..., dim) and their
        previous ones ``mem``; ``obs`` itself without a filter."""
        if self.time == 0:
            return obs
        beta = self.beta(dt)
        dim = obs.shape[-1]
        out, x = [], obs
        for k in range(self.order):
            f = mem[..., k * dim : (k + 1) * dim]
            x = f + beta * (x - f)
            out.append(x)
        return out[0] if self.order == 1 else xp.concatenate(out, axis=-1)


def act(
    weights: list[tuple[Any, Any]],
    obs: Any,
    prev: Any,
    layout: ObsLayout,
    scaling: ErrorScaling,
    dt: float,
    xp: Any = np,
    offset: Any = None,
) -> Any:
    """The policy's action (..., 3) in (-1, 1) from observation rows ``obs`` and the previous ones ``prev``
    (..., dim): ``tanh(gain * min(s, scale_cap) * MLP(x) + offset)`` with ``x, s`` from :func:`features`.

    ``offset`` (3,) (None: zero) is a learned constant in the body frame (``--action-offset``): the torque a
    constant body-frame disturbance needs at synchronisation, which the error-scaled term (zero at zero error
    and zero rate) cannot hold."""
    feats, scale = features(obs, prev, layout, scaling, dt, xp)
    a = mlp(weights, feats, xp)
    z = scaling.gain * xp.minimum(scale, scaling.scale_cap)[..., None] * a
    return xp.tanh(z if offset is None else z + offset)


def policy_step(
    params: Params,
    obs: Any,
    mem: Any,
    layout: ObsLayout,
    scaling: ErrorScaling,
    dt: float,
    obs_filter: ObsFilter,
    xp: Any = np,
) -> tuple[Any, Any]:
    """One step of the policy with its memory, as trained and as evaluated: ``(u, new)``, the action (..., 3) of
    :func:`act` on the last filter stage's new rows and their difference from its previous ones (the previous
    observation without a filter), and ``new = obs_filter.step(obs, mem)``, the next step's ``mem``
    (:class:`ObsFilter`; ``mem`` starts at ``obs_filter.init(o_0)``)."""
    weights, offset = params
    new = obs_filter.step(obs, mem, dt, xp)
    dim = obs.shape[-1]
    return act(weights, new[..., -dim:], mem[..., -dim:], layout, scaling, dt, xp, offset), new


def init_weights(key: Any, sizes: list[int]) -> list[tuple[Any, Any]]:
    """Glorot-uniform layers, the last one scaled by 0.01 (small initial actions), zero biases."""
    import jax

    weights = []
    keys = jax.random.split(key, len(sizes) - 1)
    for i, (n_in, n_out) in enumerate(zip(sizes[:-1], sizes[1:], strict=True)):
        lim = math.sqrt(6.0 / (n_in + n_out)) * (0.01 if i == len(sizes) - 2 else 1.0)
        W = jax.random.uniform(keys[i], (n_in, n_out), minval=-lim, maxval=lim)
        weights.append((W, jax.numpy.zeros((n_out,))))
    return weights


class APGPolicy:
    """A trained APG policy (numpy inference), called like :mod:`baselines`'s controllers.

    ``act_batch(obs (B, N, dim)) -> (B, N, 3)`` keeps each copy's previous observation (the frame difference),
    or with an observation filter (:class:`ObsFilter`, :attr:`obs_filter`) the filter's previous outputs;
    ``reset(env_indices=None)`` forgets it (the first step of an episode has a zero difference);
    ``policy(obs_dict) -> {agent: action}`` for one copy.
    """

    action_bound = 1.0

    def __init__(
        self, run_dir: str | Path, which: str | None = None, n_envs: int | None = None, n_agents: int | None = None
    ) -> None:
        which = "best" if which is None else which
        if which not in POLICY_FILES:
            raise ValueError(f"an APG run's models are {sorted(POLICY_FILES)}, got {which!r}")
        self.run_dir = Path(run_dir)
        cfg = json.loads((self.run_dir / "config.json").read_text())
        if cfg.get("algo") != ALGO:
            raise ValueError(f"{str(self.run_dir)!r} is not an APG run (config.json algo {cfg.get('algo')!r})")
        with np.load(self.run_dir / POLICY_FILES[which]) as z:
            weights = [(z[f"W{i}"], z[f"b{i}"]) for i in range(sum(f.startswith("W") for f in z.files))]
            offset = z["offset"] if "offset" in z.files else None
        self._setup(
            SyncConfig.from_dict(cfg["sync_config"]),
            ErrorScaling.from_dict(cfg["scaling"]),
            (weights, offset),
            cfg,
            which,
            ObsFilter(
                float(cfg.get("apg", {}).get("filter_time", 0.0)), int(cfg.get("apg", {}).get("filter_order", 1))
            ),
        )
        if n_agents is not None and n_agents != self.config.n_agents:
            raise ValueError(
                f"the policy of {str(self.run_dir)!r} was trained for {self.config.n_agents} agents, got {n_agents}"
            )
        if self.weights[0][0].shape[0] != feature_dim(self.layout):
            raise ValueError(
                f"{self.run_dir / POLICY_FILES[which]}: first layer takes {self.weights[0][0].shape[0]} features, "
                f"the layout gives {feature_dim(self.layout)}"
            )

    def _setup(
        self,
        config: SyncConfig,
        scaling: ErrorScaling,
        params: Params,
        meta: dict[str, Any],
        which: str,
        obs_filter: ObsFilter,
    ) -> None:
        weights, offset = params
        self.obs_filter = obs_filter
        self.meta = meta
        self.which = which
        self.config = config
        self.layout = ObsLayout.from_config(config)
        self.scaling = scaling
        self.weights = [(np.asarray(W, np.float64), np.asarray(b, np.float64)) for W, b in weights]
        self.offset = None if offset is None else np.asarray(offset, np.float64).reshape(3)
        self.dt = config.dt
        self._prev: NDArray | None = None
        self.agents = [f"agent_{i}" for i in range(config.n_agents)]

    @property
    def params(self) -> Params:
        """``(weights, offset)``, what :func:`train` takes as ``start``."""
        return self.weights, self.offset

    @classmethod
    def from_params(
        cls, params: Params, config: SyncConfig, scaling: ErrorScaling, obs_filter: ObsFilter | None = None
    ) -> APGPolicy:
        """A policy from parameters ``(weights, offset)`` in memory (no run folder), for scoring during training."""
        self = cls.__new__(cls)
        self.run_dir = Path("<memory>")
        meta = {"algo": ALGO, "sync_config": config.to_dict()}
        self._setup(config, scaling, params, meta, "final", ObsFilter() if obs_filter is None else obs_filter)
        return self

    def __repr__(self) -> str:
        return f"APGPolicy({str(self.run_dir)!r})"

    def reset(self, env_indices: NDArray | None = None) -> None:
        if env_indices is None or self._prev is None:
            self._prev = None
        else:
            self._prev[np.asarray(env_indices)] = np.nan  # marks: use the next observation as its own previous

    def act_batch(self, obs: NDArray) -> NDArray:
        obs = np.asarray(obs, dtype=np.float64)
        if obs.ndim != 3 or obs.shape[1:] != (self.config.n_agents, self.layout.dim):
            raise ValueError(
                f"observations must be (B, {self.config.n_agents}, {self.layout.dim}), got shape {obs.shape}"
            )
        if not np.all(np.isfinite(obs)):
            raise ValueError("observations must be finite")
        start = self.obs_filter.init(obs)
        mem = start if self._prev is None or self._prev.shape != start.shape else self._prev
        fresh = np.isnan(mem[..., 0])
        mem = np.where(fresh[..., None], start, mem)
        out, new = policy_step(self.params, obs, mem, self.layout, self.scaling, self.dt, self.obs_filter)
        self._prev = new.copy()
        return out

    def __call__(self, observations: dict[str, Any]) -> dict[str, NDArray]:
        """Dict form, as a baseline's: ``{agent_name: obs (obs_dim,)}`` -> ``{agent_name: action (3,)}`` for one
        environment copy; every agent's observation is needed (the frame difference is per agent)."""
        from baselines.controllers import observation_rows

        act = self.act_batch(observation_rows(observations, self.agents, self.layout.dim)[None])
        return {a: act[0, k] for k, a in enumerate(self.agents)}


# ----------------------------------------------------------------------------------------------
# training


def make_train(config: SyncConfig, cfg: APGConfig, scaling: ErrorScaling):
    """``(init, update, sizes)``: ``init(key) -> carry`` and ``update(carry) -> (carry, metrics)``, pure.

    SHAC's loop: ``n_envs`` copies run on across updates; each update simulates one window of ``window`` steps
    from where the copies stand (a copy whose episode has lasted ``episode_steps`` steps starts a new one at the
    window's start; the episodes are staggered), takes one gradient step of the policy on the window's
    discounted return plus ``gamma**window V`` at its end, and fits the critic to TD(lambda) targets of every
    step of the window. With ``window = episode_steps`` every update is one whole episode from a reset and the
    critic is not used (back-propagation through the episode)."""
    import jax
    import jax.numpy as jnp
    import optax

    from quatsync_env.jax import TwinParams, reference_error, reset_batch, step_batch

    if cfg.w_follow and not config.leader_follower:
        raise ValueError(f"w_follow ({cfg.w_follow}) is for leader-follower scenarios; this one is leaderless")

    dtype = jnp.float64 if cfg.x64 else jnp.float32
    tp = TwinParams.from_config(
        config.replace(w_precision=cfg.w_precision), dtype=dtype, substep_bound=cfg.substep_bound
    )
    layout = tp.layout
    dt = config.dt
    filt = cfg.obs_filter
    B, H, W = cfg.n_envs, cfg.episode_steps, cfg.window
    n_windows = H // W
    sizes = [feature_dim(layout), *cfg.hidden, 3]
    sched = optax.cosine_decay_schedule(cfg.lr, cfg.iterations, alpha=cfg.lr_end / cfg.lr)
    tx = optax.chain(optax.clip_by_global_norm(cfg.max_grad_norm), optax.adam(sched))
    ctx = optax.chain(optax.clip_by_global_norm(cfg.max_grad_norm), optax.adam(cfg.critic_lr))
    use_critic = n_windows > 1 and cfg.critic
    gamma = cfg.gamma
    disc = gamma ** jnp.arange(W, dtype=dtype)

    def feats_of(obs, prev):
        return features(obs, prev, layout, scaling, dt, jnp)[0]

    def value(cw, feats):
        return mlp(cw, feats, jnp)[..., 0]

    dim = layout.dim
    rate_d = jnp.asarray(config.quat_d_rate, dtype)  # the rate error of train.evaluate is w_i - w_d

    def window_loss(params, cw, state, obs, mem, key):
        def body(c, k):
            state, obs, mem = c  # mem: the filter's previous outputs (the previous observation without a filter)
            u, new = policy_step(params, obs, mem, layout, scaling, dt, filt, jnp)
            state, nobs, r, _done, info = step_batch(k, state, u, tp)
            if cfg.w_follow:  # every agent charged its error to Q_d, as the reward charges the leader's
                r = r - dt * cfg.w_follow * reference_error(state.quat, state.quat_d, tp)
            if cfg.w_rest:  # a decade of rate error pays as much at 1e-3 rad/s as at 1 rad/s
                w_err = state.omega - rate_d if config.leader_follower else state.omega
                r = r - dt * cfg.w_rest * jnp.log10(1.0 + jnp.sum(w_err * w_err, axis=-1) / REST_RATE**2)
            f = jax.lax.stop_gradient(feats_of(new[..., -dim:], mem[..., -dim:]))
            err = info["max_edge_angle_deg"]  # the synchronisation error, as train.evaluate.step_error_deg
            if config.leader_follower:
                err = jnp.maximum(err, info["max_angle_to_ref_deg"])
            return (state, nobs, new), (r, f, err, jnp.abs(u).mean())

        (state, obs, mem), (r, f, err, mean_u) = jax.lax.scan(body, (state, obs, mem), jax.random.split(key, W))
        ret = jnp.tensordot(disc, r, axes=1)  # (B, N)
        f_end = feats_of(filt.step(obs, mem, dt, jnp)[..., -dim:], mem[..., -dim:])
        tail = gamma**W * value(cw, f_end) if use_critic else 0.0
        loss = -jnp.mean(ret + tail)
        return loss, (state, obs, mem, r, f, jax.lax.stop_gradient(f_end), err, mean_u)

    grad_fn = jax.value_and_grad(window_loss, has_aux=True)

    def init(key, start=None):
        """The first carry; ``start``: initial policy parameters ``(weights, offset)``, else random weights and
        a zero offset."""
        k_w, k_c, k_r, key = jax.random.split(key, 4)
        if start is None:
            params = (init_weights(k_w, sizes), jnp.zeros((3,), dtype))
        else:
            weights, offset = start
            params = (
                [(jnp.asarray(W, dtype), jnp.asarray(b, dtype)) for W, b in weights],
                jnp.zeros((3,), dtype) if offset is None else jnp.asarray(offset, dtype),
            )
        cw = init_weights(k_c, [feature_dim(layout), *cfg.hidden, 1])
        state, obs = reset_batch(k_r, tp, B)
        age = (jnp.arange(B) % n_windows) * W  # staggered episodes
        return (params, tx.init(params), cw, ctx.init(cw), state, obs, filt.init(obs, jnp), age, key)

    def update(carry):
        params, opt, cw, copt, state, obs, prev, age, key = carry
        key, k_reset, k_win = jax.random.split(key, 3)
        # copies whose episode is over start a new one
        fresh_state, fresh_obs = reset_batch(k_reset, tp, B)
        new = age >= H

        def pick(a, b):
            return jnp.where(new.reshape((B,) + (1,) * (a.ndim - 1)), a, b)

        state = jax.tree_util.tree_map(pick, fresh_state, state)
        obs = pick(fresh_obs, obs)
        prev = pick(filt.init(fresh_obs, jnp), prev)
        age = jnp.where(new, 0, age)
        (loss, (state, obs, prev, r, f, f_end, err, mean_u)), g = grad_fn(params, cw, state, obs, prev, k_win)
        if not cfg.action_offset:  # the offset stays where it starts (zero, or an --init run's)
            g = (g[0], jnp.zeros_like(g[1]))
        upd, opt = tx.update(g, opt, params)
        params = optax.apply_updates(params, upd)
        state, obs, prev = jax.lax.stop_gradient((state, obs, prev))
        age = age + W
        if use_critic:
            v = value(cw, f)  # (W, B, N)
            v_next = jnp.concatenate((v[1:], value(cw, f_end)[None]), axis=0)
            # a copy whose episode ends with this window has no value beyond it
            last = (age >= H)[None, :, None] & (jnp.arange(W) == W - 1)[:, None, None]
            v_next = jnp.where(last, 0.0, v_next)

            def lam(nxt, t):
                r_t, vn_t = t
                g_t = r_t + gamma * ((1 - cfg.td_lambda) * vn_t + cfg.td_lambda * nxt)
                return g_t, g_t

            _, targets = jax.lax.scan(lam, v_next[-1], (r, v_next), reverse=True)
            targets = jax.lax.stop_gradient(targets)

            def closs(cw):
                return jnp.mean((value(cw, f) - targets) ** 2)

            def cstep(c, _):
                cw, copt = c
                cl, cg = jax.value_and_grad(closs)(cw)
                cu, copt = ctx.update(cg, copt, cw)
                return (optax.apply_updates(cw, cu), copt), cl

            (cw, copt), cls = jax.lax.scan(cstep, (cw, copt), None, cfg.critic_iters)
            cl = cls[-1]
        else:
            cl = jnp.zeros((), dtype)
        metrics = {
            "loss": loss,
            "critic_loss": cl,
            "final_error_deg": jnp.median(err[-1]),
            "frac_below_1deg": jnp.mean(err[-1] < 1.0),
            "frac_below_0.1deg": jnp.mean(err[-1] < 0.1),
            "mean_abs_action": jnp.mean(mean_u),
            "mean_age_s": jnp.mean(age) * dt,
        }
        return (params, opt, cw, copt, state, obs, prev, age, key), metrics

    return init, update, sizes


def save_run(
    run_dir: Path,
    params: Params,
    config: SyncConfig,
    cfg: APGConfig,
    scaling: ErrorScaling,
    extra: dict,
    best: Params | None = None,
) -> None:
    """Write ``final_policy.npz`` (``params``), ``policy.npz`` (``best``, default ``params``) and ``config.json``,
    each atomically (a run folder :class:`APGPolicy` loads). The offset is written where it is not zero."""
    run_dir.mkdir(parents=True, exist_ok=True)
    for name, (w, offset) in ((FINAL_POLICY_FILE, params), (POLICY_FILE, params if best is None else best)):
        arrays = {f"W{i}": np.asarray(W) for i, (W, _) in enumerate(w)}
        arrays.update({f"b{i}": np.asarray(b) for i, (_, b) in enumerate(w)})
        if offset is not None and (cfg.action_offset or np.any(np.asarray(offset) != 0)):
            arrays["offset"] = np.asarray(offset)
        write_atomic(run_dir / name, lambda fh, a=arrays: np.savez(fh, **a), mode="wb")
    meta = {"algo": ALGO, "sync_config": config.to_dict(), "apg": cfg.to_dict(), "scaling": scaling.to_dict(), **extra}
    write_atomic(run_dir / "config.json", lambda fh: json.dump(meta, fh, indent=1))


def selection_score(
    params: Params,
    config: SyncConfig,
    scaling: ErrorScaling,
    episodes: int,
    seed: int,
    obs_filter: ObsFilter | None = None,
) -> dict[str, float]:
    """The policy of ``params`` on ``episodes`` numba episodes seeded ``seed + b`` (training seeds, never the
    comparisons' held-out ones): success rates, median times to 1 and 0.1 deg, mean return (point estimates,
    the fields :func:`train.evaluate.rank_key` orders by)."""
    from . import evaluate as ev

    return ev.point_estimates(
        ev.rollout(APGPolicy.from_params(params, config, scaling, obs_filter), config, episodes, seed)
    )


def train(
    config: SyncConfig,
    cfg: APGConfig,
    scaling: ErrorScaling,
    log_every: int = 10,
    start: Params | None = None,
    select_every: int = 0,
    select_episodes: int = 32,
    select_seed: int | None = None,
) -> tuple[Params, list[dict], Params, list[dict]]:
    """Train; returns ``(final params, metrics per update, best params, selection evaluations)`` (numpy
    :data:`Params`). ``start``: the initial parameters (an earlier run's :attr:`APGPolicy.params`), else random
    weights and a zero offset.

    ``select_every > 0``: every ``select_every`` updates, and at the start when ``start`` is given, the policy is
    scored by :func:`selection_score` on ``select_episodes`` training-seed episodes (``select_seed + b``; default
    ``seed + EVAL_CALLBACK_OFFSET``, the SB3 runs' evaluation stream), and the best by
    :func:`train.evaluate.rank_key` is kept, as SB3's ``EvalCallback`` keeps its best model: a phase that
    starts from a policy never ends with a worse one on those episodes. Without it the best is the final.
    :func:`main` saves the run."""
    import jax

    from .evaluate import EVAL_CALLBACK_OFFSET, rank_key

    if cfg.x64:
        jax.config.update("jax_enable_x64", True)
    init, update, _ = make_train(config, cfg, scaling)
    update = jax.jit(update)
    carry = init(jax.random.PRNGKey(cfg.seed), start)
    seed = cfg.seed + EVAL_CALLBACK_OFFSET if select_seed is None else select_seed
    history: list[dict] = []
    selections: list[dict] = []
    best: Params | None = None
    best_key: tuple | None = None

    def consider(params: Params, it: int) -> None:
        nonlocal best, best_key
        score = selection_score(params, config, scaling, select_episodes, seed, cfg.obs_filter)
        key = rank_key(score)
        kept = best_key is None or key < best_key
        if kept:
            best, best_key = params, key
        selections.append({"iteration": it, **score, "kept": kept})
        print(
            f"[apg] selection at update {it}: {score['success_1deg']:.0%} / {score['success_0.1deg']:.0%}, "
            f"{score['median_time_to_1deg_s']:.2f} s to 1 deg" + (" (best so far)" if kept else ""),
            flush=True,
        )

    def numpy_params(p: Params) -> Params:
        weights, offset = p
        return [(np.asarray(W), np.asarray(b)) for W, b in weights], None if offset is None else np.asarray(offset)

    if select_every and start is not None:
        consider(numpy_params(start), 0)
    t0 = time.perf_counter()
    for it in range(cfg.iterations):
        carry, m = update(carry)
        m = {k: float(v) for k, v in m.items()}
        m["iteration"] = it + 1
        m["wall_s"] = time.perf_counter() - t0
        history.append(m)
        if not all(math.isfinite(v) for v in m.values()):
            raise FloatingPointError(f"iteration {it + 1}: non-finite metrics {m}")
        if log_every and ((it + 1) % log_every == 0 or it == 0):
            print(
                f"[apg] it {it + 1:4d} loss {m['loss']:.4f} median final error {m['final_error_deg']:.3g} deg "
                f"<1deg {m['frac_below_1deg']:.2f} <0.1deg {m['frac_below_0.1deg']:.2f} |u| {m['mean_abs_action']:.3f} "
                f"critic {m['critic_loss']:.3g} ({m['wall_s']:.0f} s)",
                flush=True,
            )
        if select_every and ((it + 1) % select_every == 0 or it + 1 == cfg.iterations):
            consider(numpy_params(carry[0]), it + 1)
    params = numpy_params(carry[0])
    history[-1]["wall_s"] = time.perf_counter() - t0  # the selections' rollouts included
    if best is None:
        best = params
    return params, history, best, selections


# ----------------------------------------------------------------------------------------------
# the command line


@dataclasses.dataclass
class Args:
    """``python -m train.apg``: two phases of :func:`train`, then an evaluation on held-out episodes."""

    scenario: str = dataclasses.field(default="default", metadata={"help": "scenario to train on (--list-scenarios)"})
    override: list[str] = dataclasses.field(default_factory=list, metadata={"help": "SyncConfig key=value overrides"})
    seed: int = dataclasses.field(default=0, metadata={"help": "training seed (JAX key); below 10**8"})
    n_envs: int = dataclasses.field(default=32, metadata={"help": "copies per gradient step"})
    episode_steps: int = dataclasses.field(default=1000, metadata={"help": "steps per training episode"})
    window: int = dataclasses.field(default=100, metadata={"help": "steps per back-propagation window"})
    iterations: int = dataclasses.field(default=1500, metadata={"help": "updates of phase 1 (one window each)"})
    lr: float = dataclasses.field(default=1e-3, metadata={"help": "phase 1 learning rate (cosine decay to 1/10)"})
    w_precision: float = dataclasses.field(default=0.1, metadata={"help": "phase 1 weight of the precision term"})
    fine_tune_iterations: int = dataclasses.field(default=1000, metadata={"help": "updates of phase 2 (0: none)"})
    fine_tune_lr: float = dataclasses.field(default=3e-4, metadata={"help": "phase 2 learning rate"})
    fine_tune_window: int | None = dataclasses.field(
        default=None, metadata={"help": "phase 2 back-propagation window (default: --window)"}
    )
    fine_tune_w_precision: float = dataclasses.field(
        default=0.3, metadata={"help": "phase 2 weight of the precision term (pays per decade of error)"}
    )
    gain: float = dataclasses.field(default=5.0, metadata={"help": "action gain: u = tanh(gain * s * MLP(x))"})
    rate_time: float = dataclasses.field(
        default=1.0,
        metadata={"help": "weight T [s] of the frame differences in the error scale (ErrorScaling.rate_time)"},
    )
    scale_cap: float = dataclasses.field(
        default=math.inf, metadata={"help": "largest error scale the action uses: tanh(gain * min(s, cap) * MLP(x))"}
    )
    hidden: str = dataclasses.field(default="64,64", metadata={"help": "hidden layer sizes, comma-separated"})
    critic: bool = dataclasses.field(default=False, metadata={"help": "SHAC's value bootstrap at each window's end"})
    substep_bound: int = dataclasses.field(default=1, metadata={"help": "RK4 substeps of the twin per step"})
    action_offset: bool = dataclasses.field(
        default=False,
        metadata={"help": "learn a constant body-frame action offset (for a constant disturbance torque)"},
    )
    w_follow: float = dataclasses.field(
        default=0.0,
        metadata={
            "help": "leader-follower: weight of every agent's error to Q_d in the training objective (the "
            "reward charges the leader alone; 0: the reward's)"
        },
    )
    w_rest: float = dataclasses.field(
        default=0.0,
        metadata={"help": "weight of the rate-precision term -dt w log10(1 + |omega_i|^2 / (0.1 deg/s)^2) (0: none)"},
    )
    filter_time: float | None = dataclasses.field(
        default=None,
        metadata={
            "help": "time constant [s] of the policy's observation filter, first-order low-passes whose frame "
            "difference is the rate estimate (for noisy sensors); default 0 (none), or --init's"
        },
    )
    filter_order: int | None = dataclasses.field(
        default=None,
        metadata={"help": "first-order stages of the observation filter in cascade; default 1, or --init's"},
    )
    x64: bool = dataclasses.field(default=False, metadata={"help": "train in float64"})
    select_every: int = dataclasses.field(
        default=250,
        metadata={
            "help": "score the policy on training-seed episodes every this many updates; keep the best (0: the last)"
        },
    )
    select_episodes: int = dataclasses.field(default=32, metadata={"help": "episodes of each selection score"})
    init: str | None = dataclasses.field(default=None, metadata={"help": "start from this APG run's policy (its best)"})
    eval_episodes: int = dataclasses.field(default=100, metadata={"help": "held-out episodes evaluated at the end"})
    runs_root: str = dataclasses.field(default="runs", metadata={"help": "folder of the run folders"})
    run_dir: str | None = dataclasses.field(default=None, metadata={"help": "explicit run folder (must not exist)"})


def phase_configs(args: Args, obs_filter: ObsFilter | None = None) -> list[APGConfig]:
    """The phases' settings (``ValueError`` naming the bad one); ``obs_filter``: the policy's observation filter
    (default :func:`run_obs_filter` without an ``--init`` run)."""
    if obs_filter is None:
        obs_filter = run_obs_filter(args, None)
    try:
        hidden = tuple(int(h) for h in str(args.hidden).split(",") if h.strip())
    except ValueError:
        raise ValueError(f"--hidden must be comma-separated integers, got {args.hidden!r}") from None
    common_kw = dict(
        n_envs=args.n_envs,
        episode_steps=args.episode_steps,
        window=args.window,
        gain=args.gain,
        hidden=hidden,
        critic=args.critic,
        substep_bound=args.substep_bound,
        action_offset=args.action_offset,
        filter_time=obs_filter.time,
        filter_order=obs_filter.order,
        w_follow=args.w_follow,
        w_rest=args.w_rest,
        x64=args.x64,
        seed=args.seed,
    )
    out = [
        APGConfig(
            iterations=args.iterations, lr=args.lr, lr_end=args.lr / 10, w_precision=args.w_precision, **common_kw
        )
    ]
    if args.fine_tune_iterations:
        out.append(
            APGConfig(
                iterations=args.fine_tune_iterations,
                lr=args.fine_tune_lr,
                lr_end=args.fine_tune_lr / 10,
                w_precision=args.fine_tune_w_precision,
                **{
                    **common_kw,
                    "seed": args.seed + 1,
                    "window": args.window if args.fine_tune_window is None else args.fine_tune_window,
                },
            )
        )
    return out


def check_args(args: Args) -> None:
    """``ValueError`` naming the flag for a bad argument."""
    from .evaluate import check_training_seed

    check_training_seed(args.seed)
    try:
        args_scaling(args)
    except ValueError as e:
        raise ValueError(
            f"--gain {args.gain!r} / --scale-cap {args.scale_cap!r} / --rate-time {args.rate_time!r}: {e}"
        ) from None
    if args.iterations < 1:
        raise ValueError(f"--iterations must be >= 1, got {args.iterations}")
    if args.fine_tune_iterations < 0:
        raise ValueError(f"--fine-tune-iterations must be >= 0, got {args.fine_tune_iterations}")
    if args.select_every < 0 or args.select_episodes < 1:
        raise ValueError(
            f"--select-every must be >= 0 and --select-episodes >= 1, got {args.select_every}, {args.select_episodes}"
        )
    if args.eval_episodes < 0:
        raise ValueError(f"--eval-episodes must be >= 0, got {args.eval_episodes}")
    config = common_config(args)
    if args.w_follow and not config.leader_follower:
        raise ValueError(
            f"--w-follow {args.w_follow} is for leader-follower scenarios; {args.scenario!r} is leaderless"
        )
    if config.include_angular_velocity:
        raise ValueError("train.apg trains velocity-free policies: the scenario has include_angular_velocity=True")
    start = None if args.init is None else APGPolicy(args.init, n_agents=config.n_agents)
    phase_configs(args, run_obs_filter(args, start))


def run_obs_filter(args: Args, start: APGPolicy | None) -> ObsFilter:
    """The new run's observation filter: ``--filter-time`` and ``--filter-order``, each else the ``--init``
    run's, else none (``ValueError`` naming the flag where one is bad or contradicts the ``--init`` run's: its
    weights were trained on the filter they have)."""
    if start is None:
        time, order = args.filter_time or 0.0, 1 if args.filter_order is None else args.filter_order
        try:
            return ObsFilter(time, order)
        except ValueError as e:
            raise ValueError(f"--filter-time {time} / --filter-order {order}: {e}") from None
    have = start.obs_filter
    for flag, given, kept in (
        ("--filter-time", args.filter_time, have.time),
        ("--filter-order", args.filter_order, have.order),
    ):
        if given is not None and given != kept:
            raise ValueError(
                f"{flag} {given} differs from the --init run's ({kept}, {str(start.run_dir)!r}); leave it out to "
                "keep that run's filter"
            )
    return have


def args_scaling(args: Args) -> ErrorScaling:
    """The error scaling of a new run (``--gain``, ``--scale-cap``, ``--rate-time``)."""
    return ErrorScaling(gain=args.gain, scale_cap=args.scale_cap, rate_time=args.rate_time)


def common_config(args: Args) -> SyncConfig:
    from .common import make_config

    return make_config(args.scenario, args.override)


def evaluate_run(run_dir: Path, config: SyncConfig, episodes: int) -> dict[str, Any]:
    """The run's (best) policy on ``episodes`` held-out episodes (:mod:`train.evaluate`'s seeds and metrics),
    printed."""
    from . import evaluate as ev

    res = ev.rollout(APGPolicy(run_dir), config, episodes)
    agg = ev.aggregate(ev.pool([res]))
    keep = ("success_1deg", "success_0.1deg", "median_time_to_1deg_s", "median_time_to_0.1deg_s")
    summary: dict[str, Any] = {k: agg[k] for k in keep} | {k + "_ci": list(agg[k + "_ci"]) for k in keep}
    summary |= {"episodes": episodes, "seed": ev.EVAL_SEED, "mean_return": agg["mean_return"]}
    print(
        f"[apg] {episodes} held-out episodes (seeds {ev.EVAL_SEED}+b): success at 1 deg {agg['success_1deg']:.0%}, "
        f"at 0.1 deg {agg['success_0.1deg']:.0%}; median time to 1 deg {agg['median_time_to_1deg_s']:.2f} s, "
        f"to 0.1 deg {agg['median_time_to_0.1deg_s']:.2f} s",
        flush=True,
    )
    return summary


def main(argv: list[str] | None = None) -> Path:
    from . import common
    from .evaluate import EVAL_CALLBACK_OFFSET

    args = cli.parse_args(Args, argv, __doc__.splitlines()[0], validate=check_args)
    config = common_config(args)
    start = APGPolicy(args.init, n_agents=config.n_agents) if args.init else None
    phases = phase_configs(args, run_obs_filter(args, start))
    scaling = start.scaling if start is not None else args_scaling(args)
    params = start.params if start is not None else None
    run_dir = common.new_run_dir(args.runs_root, ALGO, args.scenario, args.seed, args.run_dir, args.override)
    print(f"[apg] run folder {run_dir}", flush=True)
    import jax

    history: list[dict] = []
    selections: list[dict] = []
    evals: list[dict] = []
    wall = 0.0
    steps = 0
    for k, cfg in enumerate(phases, 1):
        print(f"[apg] phase {k}: {cfg.iterations} updates, w_precision {cfg.w_precision}, lr {cfg.lr}", flush=True)
        try:
            final, h, params, sel = train(
                config,
                cfg,
                scaling,
                start=params,
                select_every=args.select_every,
                select_episodes=args.select_episodes,
                select_seed=args.seed + EVAL_CALLBACK_OFFSET,
            )
        except KeyboardInterrupt:
            raise cli.Interrupted(
                f"interrupted in phase {k}; "
                + (
                    f"{run_dir} keeps the policy of phase {k - 1} (python -m train.apg --init {run_dir} ...)"
                    if k > 1
                    else "nothing saved"
                )
            ) from None
        selections += [{"phase": k, **x} for x in sel]
        for m in h:
            m["phase"] = k
        history += h
        wall += h[-1]["wall_s"]
        steps += cfg.iterations * cfg.n_envs * cfg.window * config.n_agents
        extra = {
            "args": dataclasses.asdict(args),
            "phases": [p.to_dict() for p in phases[:k]],
            "agent_steps": steps,
            "wall_s": wall,
            "versions": {"jax": jax.__version__},
        }
        save_run(run_dir, final, config, cfg, scaling, extra, best=params)
        log = {"updates": history, "selections": selections}
        write_atomic(run_dir / "history.json", lambda fh, h=log: json.dump(h, fh))
        print(
            f"[apg] phase {k}: {steps:,} agent-steps in {wall:.0f} s ({steps / max(wall, 1e-9):,.0f} agent-steps/s)",
            flush=True,
        )
        if args.eval_episodes:
            evals.append(
                evaluate_run(run_dir, config, args.eval_episodes) | {"phase": k, "agent_steps": steps, "wall_s": wall}
            )
            write_atomic(
                run_dir / "eval.json", lambda fh: json.dump({**evals[-1], "phases": evals}, fh, indent=1, default=float)
            )
    return run_dir


if __name__ == "__main__":
    cli.run(main)

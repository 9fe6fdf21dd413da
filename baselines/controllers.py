"""Analytic reference policies: the paper's velocity-free laws, a rate-feedback law, zero torque.

Every policy reads **only observations** (the env's per-agent vectors, see
:class:`quatsync_env.layout.ObsLayout`) and the known inertial directions ``a_l`` (the paper assumes
every agent knows them); agent ``i``'s action depends only on agent ``i``'s observation row and on
agent ``i``'s own internal state. They share one interface with a learned policy:

- ``policy(observations)``: dict ``{agent_name: obs (obs_dim,)}`` -> dict ``{agent_name: action (3,)}``
  (needs ``n_envs == 1``; a subset of the agents may be given, only their internal states advance);
- ``policy.act_batch(obs)``: ``obs`` (B, N, obs_dim) -> actions (B, N, 3), float64, in [-1, 1];
- ``policy.reset(env_indices=None)``: restart the internal state of the given environment copies.

**Timing contract.** A call to ``policy(...)`` or ``act_batch`` is one control period: it returns the
action to hold over ``[t, t + dt)`` and advances any internal state (the auxiliary quaternions
``P_i``) from ``t`` to ``t + dt``, with ``dt = config.dt``. Call it exactly once per ``env.step``.

Actions are torques divided by ``config.max_torque``; a component beyond +-1 is clipped to the
action box and counted in ``saturation_count``.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from quatsync_env import so3
from quatsync_env.checks import check_quaternions
from quatsync_env.config import SyncConfig
from quatsync_env.core import agent_name
from quatsync_env.layout import ObsLayout
from quatsync_env.scenarios import make_scenario, reference_controller

from .gains import Gains
from .laws import flat_parts, gain_arrays, rate_feedback_law, velocity_free_law, velocity_free_step_kernel

__all__ = [
    "ObservationPolicy",
    "RateFeedbackController",
    "VelocityFreeController",
    "ZeroTorquePolicy",
    "rate_feedback_gains",
    "rate_feedback_law",
    "velocity_free_law",
]


def check_gain(name: str, v: Any) -> float:
    """A law's gain: a positive finite real (no bool) as a float, else ``ValueError`` naming it."""
    if (
        isinstance(v, bool)
        or not isinstance(v, (int, float, np.integer, np.floating))
        or not (np.isfinite(v) and v > 0)
    ):
        raise ValueError(f"{name} must be a positive finite number, got {v!r}")
    return float(v)


def check_filter_time(filter_time: Any) -> float:
    """A rate estimate's low-pass time constant [s]: a finite real >= 0 (0: no filter), else ``ValueError``."""
    if (
        isinstance(filter_time, bool)
        or not isinstance(filter_time, (int, float, np.integer, np.floating))
        or not (np.isfinite(filter_time) and filter_time >= 0)
    ):
        raise ValueError(f"filter_time must be a finite number >= 0 [s], got {filter_time!r}")
    return float(filter_time)


def check_observation_dict(observations: Any, n_envs: int, agent_names: list[str]) -> None:
    """The checks of a policy's dict form (``{agent_name: obs}`` for one environment copy), shared by the
    analytic controllers and ``train.policy.LoadedPolicy``: one copy, a dict, no unknown agent."""
    if n_envs != 1:
        raise ValueError(f"the dict form drives one environment; this policy has n_envs={n_envs}")
    if not isinstance(observations, dict):
        raise ValueError(f"observations must be a dict {{agent: obs}}, got {type(observations).__name__}")
    unknown = sorted(set(observations) - set(agent_names), key=str)
    if unknown:
        raise ValueError(f"observations for unknown agent(s) {unknown}; agents are {agent_names}")


def observation_rows(observations: Any, agent_names: list[str], obs_dim: int) -> NDArray:
    """The (N, obs_dim) float64 rows of a learned policy's dict form, in ``agent_names`` order, after
    :func:`check_observation_dict` (one copy): every agent's observation is needed (a learned policy steps them
    all, its frame difference per agent), each of shape ``(obs_dim,)``."""
    check_observation_dict(observations, 1, agent_names)
    missing = [a for a in agent_names if a not in observations]
    if missing:
        raise ValueError(f"observations of every agent are needed (a learned policy steps them all); missing {missing}")
    rows = []
    for a in agent_names:
        o = np.asarray(observations[a], dtype=np.float64)
        if o.shape != (obs_dim,):
            raise ValueError(f"observation of {a} must have shape ({obs_dim},), got {o.shape}")
        rows.append(o)
    return np.stack(rows)


class ObservationPolicy:
    """Base class: observation checks, the dict and batched forms, torque-to-action scaling.

    Args:
        config: the scenario (for the observation layout, ``a_l``, ``dt`` and ``max_torque``).
        n_envs: number B of environment copies driven by :meth:`act_batch`.
    """

    label = "policy"

    def __init__(self, config: SyncConfig, n_envs: int = 1) -> None:
        if not isinstance(config, SyncConfig):
            raise TypeError(f"config must be a SyncConfig, got {type(config).__name__}")
        if isinstance(n_envs, bool) or not isinstance(n_envs, (int, np.integer)) or n_envs < 1:
            raise ValueError(f"n_envs must be a positive integer, got {n_envs!r}")
        self.config = config
        self.n_envs = int(n_envs)
        self.n_agents = config.n_agents
        self.layout = ObsLayout.from_config(config)
        self.obs_dim = self.layout.dim
        self.agent_names = [agent_name(i) for i in range(self.n_agents)]
        self._index = {a: i for i, a in enumerate(self.agent_names)}
        self.saturation_counts = np.zeros(self.n_envs, dtype=np.int64)
        self.last_torque = np.zeros((self.n_envs, self.n_agents, 3))
        """Unclipped torque [N m] of the last call, (B, N, 3) (for analysis: peak torque)."""

    @property
    def saturation_count(self) -> int:
        """Torque components clipped to the action box so far (each copy's count restarts on its reset)."""
        return int(self.saturation_counts.sum())

    def _env_index(self, env_indices: Any) -> NDArray:
        idx = np.arange(self.n_envs) if env_indices is None else np.atleast_1d(np.asarray(env_indices))
        if idx.dtype.kind not in "iu" or (idx.size and (idx.min() < 0 or idx.max() >= self.n_envs)):
            raise ValueError(f"env_indices must be integers in [0, {self.n_envs - 1}], got {env_indices!r}")
        return idx.astype(np.int64)

    def reset(self, env_indices: Any = None) -> None:
        """Restart the internal state and saturation count of the given copies (all by default)."""
        idx = self._env_index(env_indices)
        self.saturation_counts[idx] = 0
        self.last_torque[idx] = 0.0
        self._reset_state(idx)

    def _reset_state(self, idx: NDArray) -> None:  # subclasses with internal state override
        pass

    # ------------------------------------------------------------------------------------------
    def __call__(self, observations: dict[str, Any]) -> dict[str, NDArray]:
        """Dict form: ``{agent_name: obs (obs_dim,)}`` -> ``{agent_name: action (3,)}`` (one control period)."""
        check_observation_dict(observations, self.n_envs, self.agent_names)
        names = sorted(observations, key=self._index.__getitem__)
        if not names:
            return {}
        rows = []
        for a in names:
            o = np.asarray(observations[a], dtype=np.float64)
            if o.shape != (self.obs_dim,):
                raise ValueError(f"observation of {a} must have shape ({self.obs_dim},), got {o.shape}")
            rows.append(o)
        agents = np.array([self._index[a] for a in names])
        act = self._act(np.stack(rows)[None], agents)
        return {a: act[0, k] for k, a in enumerate(names)}

    def act_batch(self, obs: Any) -> NDArray:
        """Batched form: obs (B, N, obs_dim) -> actions (B, N, 3) in [-1, 1], float64 (one control period)."""
        o = np.asarray(obs, dtype=np.float64)
        expected = (self.n_envs, self.n_agents, self.obs_dim)
        if o.shape != expected:
            raise ValueError(f"observations must have shape {expected}, got {o.shape}")
        return self._act(o, slice(None))

    def _act(self, obs: NDArray, agents: NDArray | slice) -> NDArray:
        if not np.all(np.isfinite(obs)):
            raise ValueError("observations must be finite")
        torque = self._torque(self.layout.decode(obs), agents)
        self.last_torque[:, agents] = torque
        action = torque / self.config.max_torque
        clipped = np.abs(action) > 1.0
        if clipped.any():
            self.saturation_counts += clipped.reshape(self.n_envs, -1).sum(axis=-1)
            action = np.clip(action, -1.0, 1.0)
        return action

    def _torque(self, parts: dict[str, NDArray], agents: NDArray | slice) -> NDArray:
        """Torque [N m] (B, K, 3) for the agents ``agents`` (K indices, or ``slice(None)`` for all) from
        their decoded observations."""
        raise NotImplementedError


class ZeroTorquePolicy(ObservationPolicy):
    """Reference floor: zero torque for every agent (the bodies keep tumbling at their initial rates)."""

    label = "zero torque (floor)"

    def _torque(self, parts: dict[str, NDArray], agents: NDArray | slice) -> NDArray:
        return np.zeros(parts["own"].shape[:-2] + (3,))


class VelocityFreeController(ObservationPolicy):
    """The paper's velocity-free law: ``eq:distributed_torque2`` (16) and ``eq:auxiliary`` (17) with the
    auxiliary system ``eq:auxiliary_system_agent`` (12) (leaderless) or ``lt`` (40) (leader-follower), by
    ``config.mode``; decentralised and measurement-only.

    Agent ``i`` keeps its auxiliary quaternion ``P_i`` (``aux_quat``, shape (B, N, 4)), started at
    ``aux_quat0`` (identity by default, as in Section VII). Each control period, at time ``t``:
    ``b~_i^l = R(P_i(t))^T a_l`` (``vecme`` (15)), ``tau_i`` and ``beta_i`` from the observation at ``t``
    and ``b~_i``, then ``P_i(t + dt) = P_i(t) (x) exp([beta_i dt / 2, 0])``: the exact flow of
    ``eq:auxiliary_system_agent`` with ``beta_i`` held over the period (zero-order hold, as the torque). One
    compiled loop over the agents does all three (:func:`baselines.laws.velocity_free_step_kernel`).

    Args:
        config: the scenario (the plant: graph, ``a_l``, ``dt``, ``max_torque``, mode).
        gains: :class:`Gains` (or a dict of its fields), None for ``Gains.paper(config.mode)``, the
            Section VII values every named scenario comes with (:meth:`for_scenario`). Validated
            (:meth:`Gains.validate`): ``ValueError`` for bad gains, a
            :class:`~baselines.gains.RepeatedEigenvalueWarning` for ``W`` with repeated eigenvalues.
        n_envs: number of environment copies B.
        aux_quat0: ``P_i(0)``, unit quaternions (N, 4); None for identity. Every copy starts (and restarts
            on :meth:`reset`) from it.
    """

    label = "velocity-free (paper, eqs. (16)/(40))"

    def __init__(
        self, config: SyncConfig, gains: Gains | None = None, n_envs: int = 1, *, aux_quat0: Any = None
    ) -> None:
        super().__init__(config, n_envs)
        if gains is None:
            gains = Gains.paper(config.mode)
        elif isinstance(gains, dict):
            gains = Gains.from_dict(gains)
        elif not isinstance(gains, Gains):
            raise ValueError(f"gains must be a Gains, a dict or None, got {type(gains).__name__}")
        self.gains = gains.validate(config.ref_vectors, config.mode)
        self.ref_vectors = np.asarray(config.ref_vectors)
        if aux_quat0 is None:
            self.aux_quat0 = np.tile(so3.IDENTITY, (self.n_agents, 1))
        else:
            self.aux_quat0 = check_quaternions("aux_quat0", aux_quat0, (self.n_agents, 4))
        self.aux_quat0.setflags(write=False)
        self.aux_quat = np.tile(self.aux_quat0, (self.n_envs, 1, 1))
        """Auxiliary quaternions ``P_i`` (B, N, 4) at the time of the next observation."""
        self.last_beta = np.zeros((self.n_envs, self.n_agents, 3))
        """``beta_i`` [rad/s] held over the last period, (B, N, 3)."""
        self._k, self._c = gain_arrays(self.gains)

    @classmethod
    def for_scenario(cls, name: str, n_envs: int = 1, **overrides: Any) -> VelocityFreeController:
        """The controller a named scenario comes with: ``make_scenario(name, **overrides)`` driven with the
        scenario's reference gains and ``P_i(0)`` (:func:`quatsync_env.scenarios.reference_controller`);
        the config is ``.config``."""
        ref = reference_controller(name, **overrides)
        return cls(make_scenario(name, **overrides), gains=ref["gains"], n_envs=n_envs, aux_quat0=ref["aux_quat0"])

    def _reset_state(self, idx: NDArray) -> None:
        self.aux_quat[idx] = self.aux_quat0
        self.last_beta[idx] = 0.0

    def set_aux_quat(self, aux_quat: NDArray, env_indices: Any = None) -> None:
        """Overwrite ``P_i`` of the given copies (for analysis and tests), shape (N, 4) or (B', N, 4)."""
        idx = self._env_index(env_indices)
        p = np.broadcast_to(np.asarray(aux_quat, dtype=float), (len(idx), self.n_agents, 4))
        norms = np.linalg.norm(p, axis=-1)
        if np.any(np.abs(norms - 1.0) > 1e-6):
            raise ValueError(f"aux_quat must hold unit quaternions, got norms {norms.tolist()}")
        self.aux_quat[idx] = p / norms[..., None]

    def _torque(self, parts: dict[str, NDArray], agents: NDArray | slice) -> NDArray:
        p = self.aux_quat[:, agents]  # a view for all agents, else a copy written back below
        torque = np.empty(p.shape[:-1] + (3,))
        beta = np.empty_like(torque)
        p_flat = p.reshape(-1, 4)
        velocity_free_step_kernel(
            *flat_parts(parts),
            p_flat,
            self.ref_vectors,
            self._k,
            self._c,
            self.config.dt,
            torque.reshape(-1, 3),
            beta.reshape(-1, 3),
            p_flat,
        )
        if not isinstance(agents, slice):
            self.aux_quat[:, agents] = p
        self.last_beta[:, agents] = beta
        return torque


def rate_feedback_gains(
    config: SyncConfig,
    k_q: float | None = None,
    k_w: float = 0.03,
    c: Any = None,
    k_1: float | None = None,
    c_d: Any = None,
) -> tuple[Gains, float]:
    """Validated gains of the rate-feedback law: ``(Gains, k_w)``; None takes the value of the paper's
    velocity-free gains for ``config.mode`` (:meth:`Gains.paper`)."""
    base = Gains.paper(config.mode)
    lf = config.leader_follower
    gains = Gains(
        k_q=base.k_q if k_q is None else k_q,
        k_p=1.0,  # unused: no auxiliary system
        c_rho=base.c_rho if c is None else c,
        c_gamma=base.c_rho if c is None else c,
        k_1=(base.k_1 if k_1 is None else k_1) if lf else None,
        c_d=(base.c_d if c_d is None else c_d) if lf else None,
    )
    gains.validate(config.ref_vectors, config.mode)
    if isinstance(k_w, bool) or not isinstance(k_w, (int, float, np.integer, np.floating)) or not k_w > 0:
        raise ValueError(f"k_w must be a positive number, got {k_w!r}")
    return gains, float(k_w)


class RateFeedbackController(ObservationPolicy):
    """Reference **with rate gyros** (not velocity-free): what one would do if ``omega_i`` were measured.

    ``tau_i = k_q sum_j sum_l c_l (b_j^l x b_i^l) - k_w omega_i`` (+ ``k_1 sum_l c_d_l (b_d^l x b_i^l)`` for
    the leader in leader-follower mode, the same reference term as ``lt`` (40)), :func:`rate_feedback_law`. Needs
    ``config.include_angular_velocity=True`` (the observed rate), else ``ValueError``.

    Args:
        config: the scenario.
        k_q: edge gain; None takes ``k_q`` of the paper's velocity-free gains for the mode.
        k_w: rate-damping gain [N m s/rad]. The default 0.03 is our choice from a scan of
            0.01 to 0.2 on the Section VII network (dt = 0.01 s): time to 1 deg was 7.7 s leaderless and
            11.8 s leader-follower at 0.03 (0.05 is best leaderless, 6.2 s; 0.02 best leader-follower,
            10.9 s); 0.2 is overdamped (never within 1 deg by 40 s leader-follower).
        c: per-vector edge weights; None takes ``c_rho`` of the paper's gains for the mode.
        k_1, c_d: leader gains (leader-follower mode); None takes the paper's (Section VII).
        n_envs: number of environment copies.
    """

    label = "rate feedback (reference with rate gyros)"

    def __init__(
        self,
        config: SyncConfig,
        k_q: float | None = None,
        k_w: float = 0.03,
        c: Any = None,
        k_1: float | None = None,
        c_d: Any = None,
        n_envs: int = 1,
    ) -> None:
        if not isinstance(config, SyncConfig):
            raise TypeError(f"config must be a SyncConfig, got {type(config).__name__}")
        if not config.include_angular_velocity:
            raise ValueError(
                "RateFeedbackController measures omega_i: it needs include_angular_velocity=True, got False"
            )
        super().__init__(config, n_envs)
        self.gains, self.k_w = rate_feedback_gains(config, k_q=k_q, k_w=k_w, c=c, k_1=k_1, c_d=c_d)

    def _torque(self, parts: dict[str, NDArray], agents: NDArray | slice) -> NDArray:
        return rate_feedback_law(parts, self.gains, self.k_w, parts["omega"])

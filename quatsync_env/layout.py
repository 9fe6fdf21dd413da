"""The observation of one agent: its layout (:class:`ObsLayout`), its space, and the observation
stage of the step that writes it (:func:`observe`). Used by the simulator, every front end, the
baselines and the training code, so that the layout is defined in one place.

Observation of agent i (float64 in the simulator; front ends cast to float32), ``m`` reference
vectors and ``D = graph.max_degree`` neighbour slots (the graph's in-neighbours of i in ascending
index, the same for every step)::

    [ b_i (m*3) | b_{n_1} ... b_{n_D} (D*m*3) | mask (D) | leader flag (1) | b_d (m*3) | omega_i (3)? | age (D)? ]

``b_{n_k}`` is what agent i last received from its k-th neighbour (the current measurement unless
the configuration delays or loses messages); ``mask`` is 1 for a slot whose link exists now (0 for
padding and for links switched off); ``b_d`` is the leader's reference (``l2``), zeros for others;
``omega_i`` only with ``include_angular_velocity``; ``age`` [s], how old each slot's value is, only
with ``observe_link_age``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, NamedTuple

import gymnasium
import numpy as np
from numpy.typing import NDArray

from ._jit import njit

if TYPE_CHECKING:
    from .config import SyncConfig


class ObsOffsets(NamedTuple):
    """The start of each part of the observation vector and its length ``dim`` (from :class:`ObsLayout`)."""

    own: int
    neighbors: int
    mask: int
    leader_flag: int
    reference: int
    omega: int
    link_age: int
    dim: int


@dataclass(frozen=True)
class ObsLayout:
    """Slices of the flat per-agent observation vector; see :meth:`decode`."""

    n_vectors: int
    max_degree: int
    include_angular_velocity: bool
    include_link_age: bool = False

    @classmethod
    def from_config(cls, config: SyncConfig) -> ObsLayout:
        """The layout every agent's observation has under ``config``."""
        return cls(
            config.n_vectors, config.graph_obj.max_degree, config.include_angular_velocity, config.observe_link_age
        )

    @property
    def own(self) -> slice:
        return slice(0, 3 * self.n_vectors)

    @property
    def neighbors(self) -> slice:
        s = self.own.stop
        return slice(s, s + 3 * self.n_vectors * self.max_degree)

    @property
    def mask(self) -> slice:
        s = self.neighbors.stop
        return slice(s, s + self.max_degree)

    @property
    def leader_flag(self) -> slice:
        s = self.mask.stop
        return slice(s, s + 1)

    @property
    def reference(self) -> slice:
        s = self.leader_flag.stop
        return slice(s, s + 3 * self.n_vectors)

    @property
    def omega(self) -> slice:
        s = self.reference.stop
        return slice(s, s + (3 if self.include_angular_velocity else 0))

    @property
    def link_age(self) -> slice:
        s = self.omega.stop
        return slice(s, s + (self.max_degree if self.include_link_age else 0))

    @property
    def dim(self) -> int:
        return self.link_age.stop

    def offsets(self) -> ObsOffsets:
        """Where each part starts in the flat vector (and ``dim``), for the compiled :func:`observe`."""
        return ObsOffsets(**{name: getattr(self, name).start for name in ObsOffsets._fields[:-1]}, dim=self.dim)

    def decode(self, obs: NDArray) -> dict[str, NDArray]:
        """Split flat observations (..., dim) into named parts.

        Returns a dict with ``own`` (..., m, 3), ``neighbors`` (..., D, m, 3), ``mask`` (..., D),
        ``leader_flag`` (...), ``reference`` (..., m, 3) and, when observed, ``omega`` (..., 3) and
        ``link_age`` (..., D) [s].
        """
        obs = np.asarray(obs)
        if obs.shape[-1] != self.dim:
            raise ValueError(f"observation has last dimension {obs.shape[-1]}, expected {self.dim}")
        lead = obs.shape[:-1]
        m, d = self.n_vectors, self.max_degree
        out = {
            "own": obs[..., self.own].reshape(lead + (m, 3)),
            "neighbors": obs[..., self.neighbors].reshape(lead + (d, m, 3)),
            "mask": obs[..., self.mask],
            "leader_flag": obs[..., self.leader_flag][..., 0],
            "reference": obs[..., self.reference].reshape(lead + (m, 3)),
        }
        if self.include_angular_velocity:
            out["omega"] = obs[..., self.omega]
        if self.include_link_age:
            out["link_age"] = obs[..., self.link_age]
        return out

    def space(self, config: SyncConfig) -> gymnasium.spaces.Box:
        """Per-agent observation Box (float32): measurements in [-1, 1], the mask and flag in [0, 1],
        the rate in +-``omega_obs_bound``, link ages in [0, episode duration]."""
        low = -np.ones(self.dim, dtype=np.float32)
        high = np.ones(self.dim, dtype=np.float32)
        low[self.mask], low[self.leader_flag] = 0.0, 0.0
        low[self.omega], high[self.omega] = -config.omega_obs_bound, config.omega_obs_bound
        low[self.link_age], high[self.link_age] = 0.0, config.horizon * config.dt
        return gymnasium.spaces.Box(low, high, dtype=np.float32)


@njit
def observe(b, p, lay, work, links, omega, obs):
    """The observation stage for copy ``b``: writes ``obs[b]`` (N, dim) at the offsets ``lay``
    (:meth:`ObsLayout.offsets`).

    Args:
        p: :class:`~quatsync_env.pipeline.Params` (``nbr_index`` (N, D) int64 -1 padded, ``leader_flag`` (N,),
            ``omega_bound`` [rad/s], ``dt`` [s], ``channel_active``, ``leader_follower``);
        work: ``measured`` (B, N, m, 3) the sensors' vectors, ``ref_b`` (B, 1, m, 3) the leader's ``b_d``;
        links: :class:`~quatsync_env.channel.Links`: ``received`` (B, N, D, m, 3) what each slot holds when
            the channel is active (else neighbour slots read ``measured``), ``slot_mask`` (B, N, D) 1 for a slot
            whose link is up now, ``age`` (B, N, D) int64 control periods since each slot's value was sent
            (times ``dt`` in the obs); omega (B, N, 3) [rad/s], clipped to ``omega_bound``.
    """
    measured, received, slot_mask, age = work.measured, links.received, links.slot_mask, links.age
    nbr_index, leader_flag, ref_b, dt, bound = p.nbr_index, p.leader_flag, work.ref_b, p.dt, p.omega_bound
    channel_active, leader_follower = p.channel_active, p.leader_follower
    own, neighbors, mask, flag, reference, omega_at, link_age = (
        lay.own, lay.neighbors, lay.mask, lay.leader_flag, lay.reference, lay.omega, lay.link_age
    )
    N, m, D = measured.shape[1], measured.shape[2], nbr_index.shape[1]
    m3 = 3 * m
    with_omega = link_age > omega_at
    with_age = lay.dim > link_age
    for i in range(N):
        for l_ in range(m):
            for c in range(3):
                obs[b, i, own + 3 * l_ + c] = measured[b, i, l_, c]
        for k in range(D):
            base = neighbors + k * m3
            mk = slot_mask[b, i, k]
            if channel_active:
                for l_ in range(m):
                    for c in range(3):
                        obs[b, i, base + 3 * l_ + c] = received[b, i, k, l_, c] * mk
            else:
                j = max(nbr_index[i, k], 0)  # a padded slot reads agent 0 times mask 0
                for l_ in range(m):
                    for c in range(3):
                        obs[b, i, base + 3 * l_ + c] = measured[b, j, l_, c] * mk
            obs[b, i, mask + k] = mk
            if with_age:
                obs[b, i, link_age + k] = age[b, i, k] * dt if nbr_index[i, k] >= 0 else 0.0
        obs[b, i, flag] = leader_flag[i]
        for r in range(m3):
            obs[b, i, reference + r] = ref_b[b, 0, r // 3, r % 3] if (leader_follower and i == 0) else 0.0
        if with_omega:
            for c in range(3):
                obs[b, i, omega_at + c] = min(max(omega[b, i, c], -bound), bound)

"""The communication channel: what each agent receives from its neighbours, and when.

The paper assumes every neighbour's measurement arrives instantly over a fixed undirected tree. The
channel stage relaxes that, each as a :class:`~quatsync_env.config.SyncConfig` option whose default
is the paper's behaviour:

- ``link_delay`` (control periods): a message sent at step ``t`` arrives at step ``t + link_delay``
  (``edge_delays``: one delay per edge);
  ``link_jitter`` adds a delay drawn uniformly from ``{0, ..., link_jitter}`` per link and step;
- ``link_loss``: each message is lost with this probability; the receiver keeps the newest value it
  has received (an older message arriving after a newer one is discarded), and with
  ``observe_link_age`` it observes how old each value is;
- switching topologies (``switching_edges``, ``switch_period``, ``switch_mode``): links that are down
  deliver nothing and show mask 0 in the observation;
- directed graphs (``directed``): agent ``v`` receives from ``u`` over an edge ``(u, v)`` only.

Before the first message arrives an agent holds its neighbours' initial measurements (sent at
step 0), as if the network had been running at rest. The random draws (jitter, losses, random
switching) come from each environment copy's own generator, so copy ``b`` of a batch equals a
single environment seeded ``seed + b``.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from ._jit import njit

MAX_TOTAL_BYTES = 2**32
"""Largest channel state of all the copies of one simulator [bytes] (4 GiB, as an observation array may be)."""


@njit(inline="always")
def _record(b, measured, hist, h):
    """``hist[b, h] = measured[b]``: every agent's report into ring slot ``h``."""
    for j in range(measured.shape[1]):
        for l_ in range(measured.shape[2]):
            for c in range(3):
                hist[b, h, j, l_, c] = measured[b, j, l_, c]


class Links(NamedTuple):
    """The channel's arrays as the compiled stages read them (the same arrays as :class:`Channel`'s)."""

    hist: NDArray
    """(B, H, N, m, 3): the last ``H`` steps' reports (a ring, step ``t`` at ``t % H``; ``H`` = largest delay + 1)."""
    delay: NDArray
    """(B, N, D) int64: each link's delay at this step [control periods]."""
    lost: NDArray
    """(B, N, D) uint8: 1 if the message on a link is lost at this step."""
    slot_mask: NDArray
    """(B, N, D): 1.0 for a slot whose link is up now, 0 for a link that is down (or padding)."""
    received: NDArray
    """(B, N, D, m, 3): the newest value each slot holds."""
    sent_time: NDArray
    """(B, N, D) int64: the step the value each slot holds was sent at."""
    age: NDArray
    """(B, N, D) int64: ``t - sent_time``."""


@njit
def channel(b, t, p, work, links):
    """The channel stage for copy ``b`` at step ``t`` (after the measurement of step ``t``): what
    every sensor reports (``work.measured`` (B, N, m, 3)) into the history, then each slot of
    ``p.nbr_index`` (N, D) takes the newest report that has arrived over its link (:class:`Links`,
    updated: ``received``, ``sent_time``, ``age``)."""
    measured, hist, nbr_index, delay, lost = work.measured, links.hist, p.nbr_index, links.delay, links.lost
    slot_mask, received, sent_time, age = links.slot_mask, links.received, links.sent_time, links.age
    H = hist.shape[1]
    N, m = measured.shape[1], measured.shape[2]
    _record(b, measured, hist, t % H)
    for i in range(N):
        for k in range(nbr_index.shape[1]):
            j = nbr_index[i, k]
            if j < 0:
                continue
            if lost[b, i, k] == 0 and slot_mask[b, i, k] != 0.0:
                s = max(t - delay[b, i, k], 0)
                if s > sent_time[b, i, k]:
                    for l_ in range(m):
                        for c in range(3):
                            received[b, i, k, l_, c] = hist[b, s % H, j, l_, c]
                    sent_time[b, i, k] = s
            age[b, i, k] = t - sent_time[b, i, k]


@njit
def channel_reset(b, p, work, links):
    """Start copy ``b``'s channel at step 0: every slot holds its neighbour's current report."""
    measured, hist, nbr_index = work.measured, links.hist, p.nbr_index
    received, sent_time, age = links.received, links.sent_time, links.age
    N, m = measured.shape[1], measured.shape[2]
    for h in range(hist.shape[1]):
        _record(b, measured, hist, h)
    for i in range(N):
        for k in range(nbr_index.shape[1]):
            j = max(nbr_index[i, k], 0)
            for l_ in range(m):
                for c in range(3):
                    received[b, i, k, l_, c] = measured[b, j, l_, c]
            sent_time[b, i, k] = 0
            age[b, i, k] = 0


class Channel:
    """The channel's state and per-step draws for ``n_envs`` copies of ``config`` (used by the simulator).

    Attributes:
        active: False when messages arrive instantly and are never lost (the paper's setting): the
            observation stage then reads the neighbours' reports directly and no state is kept.
        slot_mask: (B, N, D) 1.0 for a slot whose link is up at the current step.
    """

    def __init__(self, config, n_envs: int) -> None:
        g = config.graph_obj
        B, N, D, m = n_envs, config.n_agents, g.max_degree, config.n_vectors
        size = state_bytes(config)
        if B * size > MAX_TOTAL_BYTES:  # one copy is bounded by the config (config.MAX_CHANNEL_BYTES)
            raise ValueError(
                f"n_envs = {B} copies x {size / 2**20:.3g} MiB of channel state = {B * size / 2**30:.3g} GiB, above "
                f"the {MAX_TOTAL_BYTES / 2**30:g} GiB cap: fewer copies, or shorter delays (link_delay, link_jitter)"
            )
        self.config = config
        self.active = config.channel_active
        h = config.max_delay + config.link_jitter + 1 if self.active else 1
        shape = (B, N, D) if self.active else (1, 1, 1)
        self.hist = np.zeros((B, h, N, m, 3) if self.active else (1, 1, 1, 1, 3))
        self.received = np.zeros((B, N, D, m, 3) if self.active else (1, 1, 1, 1, 3))
        self.sent_time = np.zeros(shape, dtype=np.int64)
        self.age = np.zeros((B, N, D), dtype=np.int64)
        self._base_delay = config.slot_delays() if self.active else np.zeros((1, 1), dtype=np.int64)
        self.delay = np.array(np.broadcast_to(self._base_delay, shape), dtype=np.int64)  # a writable copy
        self.lost = np.zeros(shape, dtype=np.uint8)
        self._masks = config.switching_masks  # (G, N, D), or None without switching
        self._period = config.switch_period_steps
        self._current = np.zeros(B, dtype=np.int64)  # index of the active graph of each copy
        base = np.array(np.broadcast_to(g.neighbor_mask, (B, N, D)), dtype=np.float64)  # a writable copy
        self.slot_mask = base if self._masks is None else np.ascontiguousarray(self._masks[self._current])
        self.links = Links(**{name: getattr(self, name) for name in Links._fields})
        """The arrays above as the stages read them (updated in place, so built once)."""

    def schedule(self, steps: NDArray, rngs: list[np.random.Generator], idx: NDArray | None = None) -> None:
        """Set :attr:`slot_mask` for the copies ``idx`` (all by default) at their step counts ``steps``."""
        if self._masks is None:
            return
        idx = np.arange(len(steps)) if idx is None else idx
        G = self._masks.shape[0]
        if self.config.switch_mode == "cyclic":
            self._current[idx] = (steps[idx] // self._period) % G
        else:
            for b in idx:
                if steps[b] % self._period == 0:
                    self._current[b] = rngs[b].integers(G)
        self.slot_mask[idx] = self._masks[self._current[idx]]

    def draw(self, rngs: list[np.random.Generator]) -> None:
        """This step's random delays and losses, from each copy's generator (jitter first, then losses)."""
        cfg = self.config
        if cfg.link_jitter > 0:
            shape = self.delay.shape[1:]
            for b, rng in enumerate(rngs):
                self.delay[b] = self._base_delay + rng.integers(0, cfg.link_jitter + 1, shape)
        if cfg.link_loss > 0.0:
            shape = self.lost.shape[1:]
            for b, rng in enumerate(rngs):
                self.lost[b] = rng.random(shape) < cfg.link_loss


def state_bytes(config) -> int:
    """Bytes of the channel's state for one environment copy of ``config`` (0 when the channel is
    inactive): the report history (largest delay + link_jitter + 1 steps of every agent's m vectors),
    the values the slots hold and their integer bookkeeping, as :class:`Channel` allocates them."""
    if not config.channel_active:
        return 0
    N, D, m = config.n_agents, config.graph_obj.max_degree, config.n_vectors
    h = config.max_delay + config.link_jitter + 1
    return 8 * (h * N * m * 3 + N * D * m * 3 + 3 * N * D) + N * D

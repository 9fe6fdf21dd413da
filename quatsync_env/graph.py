"""Communication graphs: validation, generators, incidence matrix (``incidence1`` (1)) and neighbour slots.

The paper's edges are undirected; each carries a fixed virtual orientation used only for analysis
(Section IV): edge ``k = (src, dst)`` points from its tail ``src`` (the paper's ``j``) to its head
``dst`` (``i``), so ``H[dst, k] = +1``, ``H[src, k] = -1`` and the edge's relative quaternion is
``Q~_k = Q_src (x) Q_dst^-1``.

Directed graphs (``directed=True``, beyond the paper): over an edge ``(src, dst)`` information flows
from ``src`` to ``dst`` only (``dst`` listens to ``src``). Such a graph must have a rooted spanning
tree: some agent (a root) whose information reaches every agent along the edges' directions;
otherwise two groups of agents never hear each other and cannot synchronise, and the graph is
refused by name. (The reversed paper tree, every child sending to its parent only, is refused: each
leaf hears no one.) :meth:`Graph.roots` lists the roots.

Neighbour slots: agent ``i``'s neighbours are listed in ascending agent index, slot 0 first; the
observation's slot ``s`` of agent ``i`` holds the measurements of ``neighbors(i)[s]`` and unused
slots (agents of degree below ``max_degree``) are zero with mask 0.
"""

from __future__ import annotations

import warnings
from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import breadth_first_order, connected_components

# The ten-agent tree fixed by the project (the paper's figure is missing): 1-2, 1-3, 2-4, 2-5, 3-6,
# 3-7, 4-8, 5-9, 6-10 in the paper's 1-based numbering; agent 1 (our agent 0) is the leader.
PAPER_TREE_EDGES: tuple[tuple[int, int], ...] = (
    (0, 1),
    (0, 2),
    (1, 3),
    (1, 4),
    (2, 5),
    (2, 6),
    (3, 7),
    (4, 8),
    (5, 9),
)


class NotATreeWarning(UserWarning):
    """The graph is connected but has a cycle: the paper's guarantees assume a tree (Assumption 2)."""


@dataclass(frozen=True, eq=False)
class Graph:
    """A validated graph on ``n_agents`` vertices, undirected (the paper's) or directed.

    Stored as edge and neighbour tables only (memory linear in N + M; no dense matrix is built
    unless :meth:`incidence_matrix` or :meth:`adjacency_matrix` is called).

    Attributes:
        n_agents: number of vertices N.
        edges: (M, 2) int array of ``(src, dst)`` pairs, in the order given. Directed: ``dst``
            receives from ``src``.
        neighbor_index: (N, D_max) int array, the agents each agent receives from (undirected: its
            neighbours; directed: its in-neighbours) in ascending order, padded with ``-1``.
        neighbor_mask: (N, D_max) float array, 1.0 for a used slot.
        directed: whether links carry information one way only.
    """

    n_agents: int
    edges: NDArray
    neighbor_index: NDArray = field(repr=False)
    neighbor_mask: NDArray = field(repr=False)
    directed: bool = False

    @classmethod
    def from_edges(
        cls,
        n_agents: int,
        edges: Iterable[Iterable[int]],
        *,
        warn_not_tree: bool = True,
        directed: bool = False,
        connected: bool = True,
    ) -> Graph:
        """Validate and build. Raises ``ValueError`` naming the offending edge or vertex.

        With ``connected=True`` (the default) a graph must be connected; a directed one must moreover
        have a rooted spanning tree (some agent reaches every agent along ``src -> dst``; the error
        names the graph and the groups of agents that hear no one outside their group). An undirected
        graph with a cycle (or a directed one whose links, ignoring directions, have one) warns with
        :class:`NotATreeWarning` unless ``warn_not_tree=False``."""
        if isinstance(n_agents, bool) or not isinstance(n_agents, (int, np.integer)) or n_agents < 1:
            raise ValueError(f"n_agents must be a positive integer, got {n_agents!r}")
        n_agents = int(n_agents)
        pairs = []
        for e in edges:
            try:
                e = tuple(e)
            except TypeError:
                raise ValueError(f"graph edge {e!r} must be a pair (src, dst)") from None
            if len(e) != 2:
                raise ValueError(f"graph edge {e!r} must be a pair (src, dst)")
            # ints and numpy integers only: bools, strings and floats (even 1.0) are refused, not coerced
            if any(isinstance(x, (bool, np.bool_)) or not isinstance(x, (int, np.integer)) for x in e):
                raise ValueError(f"graph edge {e!r} must hold two integer agent indices")
            u, v = (int(x) for x in e)
            if not (-(2**62) < u < 2**62 and -(2**62) < v < 2**62):  # beyond int64: the range check below could not run
                x = u if not 0 <= u < n_agents else v
                raise ValueError(f"graph edge ({u}, {v}): agent index {x} out of range [0, {n_agents - 1}]")
            pairs.append((u, v))
        # the checks below are vectorised (10^6 edges validate in about a second); each names the first bad edge
        arr = np.array(pairs, dtype=np.int64).reshape(-1, 2)
        bad = np.flatnonzero(((arr < 0) | (arr >= n_agents)).any(axis=1))
        if bad.size:
            u, v = (int(x) for x in arr[bad[0]])
            x = u if not 0 <= u < n_agents else v
            raise ValueError(f"graph edge ({u}, {v}): agent index {x} out of range [0, {n_agents - 1}]")
        loops = np.flatnonzero(arr[:, 0] == arr[:, 1])
        if loops.size:
            u, v = (int(x) for x in arr[loops[0]])
            raise ValueError(f"graph edge ({u}, {v}) is a self-loop")
        links = np.sort(arr, axis=1)  # each link, ignoring its direction
        keys = arr if directed else links
        order = np.lexsort((np.arange(len(keys)), keys[:, 1], keys[:, 0]))
        ks = keys[order]
        again = np.flatnonzero((ks[1:] == ks[:-1]).all(axis=1)) + 1 if len(ks) > 1 else np.array([], dtype=np.int64)
        if again.size:
            u, v = (int(x) for x in arr[order[again].min()])
            raise ValueError(f"graph edge ({u}, {v}) is a duplicate")
        if connected and n_agents > 1 and not pairs:
            raise ValueError(f"graph with {n_agents} agents has no edges; it must be connected")
        adj = csr_matrix((np.ones(len(arr)), (arr[:, 0], arr[:, 1])), shape=(n_agents, n_agents))
        _, label = connected_components(adj, directed=False)
        if connected and (label != label[0]).any():
            isolated = np.flatnonzero(label != label[0]).tolist()
            raise ValueError(f"graph is not connected: agents {isolated} cannot be reached from agent 0")
        if directed and connected and n_agents > 1:
            comp, sources = _source_components(n_agents, arr)
            if len(sources) > 1:
                raise ValueError(
                    f"directed graph {edges_repr(arr)} has no rooted spanning tree: no agent's information reaches "
                    "every other agent (over an edge (src, dst) information flows from src to dst: dst listens to "
                    f"src); these {len(sources)} groups of agents listen to no agent outside their own group, so no "
                    f"agent reaches them all: {_groups_repr(comp, sources)}"
                )
        n_links = len(np.unique(links, axis=0)) if len(links) else 0
        if warn_not_tree and n_links != n_agents - 1:
            warnings.warn(
                f"graph has {n_links} links for {n_agents} agents, so it has a cycle: the paper's "
                "stability guarantees assume an undirected tree (Assumption 2)",
                NotATreeWarning,
                stacklevel=2,
            )
        # neighbour slots: each agent's senders in ascending order (undirected: both ends of each edge)
        recv, send = arr[:, 1], arr[:, 0]
        if not directed:
            recv, send = np.concatenate((recv, send)), np.concatenate((send, recv))
        order = np.lexsort((send, recv))
        recv, send = recv[order], send[order]
        counts = np.bincount(recv, minlength=n_agents)
        d_max = int(counts.max()) if len(recv) else 0
        starts = np.concatenate(([0], np.cumsum(counts)[:-1]))
        index = np.full((n_agents, d_max), -1, dtype=np.int64)
        index[recv, np.arange(len(recv)) - starts[recv]] = send
        mask = (index >= 0).astype(float)
        for frozen in (arr, index, mask):
            frozen.setflags(write=False)
        return cls(n_agents, arr, index, mask, bool(directed))

    @property
    def n_edges(self) -> int:
        return int(self.edges.shape[0])

    @property
    def src(self) -> NDArray:
        """Tail of each edge, shape (M,)."""
        return self.edges[:, 0]

    @property
    def dst(self) -> NDArray:
        """Head of each edge, shape (M,)."""
        return self.edges[:, 1]

    @property
    def max_degree(self) -> int:
        """``D_max``, the number of neighbour slots in every observation."""
        return int(self.neighbor_index.shape[1])

    @property
    def is_tree(self) -> bool:
        return self.n_edges == self.n_agents - 1

    def roots(self) -> NDArray:
        """The agents whose information reaches every agent along the links, ascending (int64).

        Undirected: every agent of a connected graph. Directed (over an edge ``(src, dst)`` information
        flows from ``src`` to ``dst``): the roots of the graph's rooted spanning trees, empty if it has none
        (a graph built with ``connected=True`` always has one)."""
        if not self.directed:
            _, label = connected_components(self._csr(), directed=False)
            return np.arange(self.n_agents) if (label == label[0]).all() else np.zeros(0, dtype=np.int64)
        comp, sources = _source_components(self.n_agents, self.edges)
        return np.flatnonzero(comp == sources[0]).astype(np.int64) if len(sources) == 1 else np.zeros(0, np.int64)

    def reached_from(self, i: int) -> NDArray:
        """The agents that agent ``i``'s information reaches along the links (``i`` included), ascending."""
        order = breadth_first_order(self._csr(), int(i), directed=self.directed, return_predecessors=False)
        return np.sort(order).astype(np.int64)

    def _csr(self) -> csr_matrix:
        e = self.edges
        return csr_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(self.n_agents, self.n_agents))

    def neighbors(self, i: int) -> list[int]:
        """Neighbours of agent ``i`` in slot order (ascending index)."""
        return [int(j) for j in self.neighbor_index[i] if j >= 0]

    def slot_mask_of(self, edges: Iterable[Iterable[int]]) -> NDArray:
        """(N, D_max) float: 1.0 for the slots whose link is among ``edges`` (a subgraph's edges, in
        this graph's direction convention), 0.0 otherwise."""
        up = set()
        for e in edges:
            u, v = (int(x) for x in e)
            up.add((u, v))
            if not self.directed:
                up.add((v, u))
        out = np.zeros(self.neighbor_index.shape)
        for i, row in enumerate(self.neighbor_index):
            for k, j in enumerate(row):
                if j >= 0 and (int(j), i) in up:
                    out[i, k] = 1.0
        return out

    def incidence_matrix(self) -> NDArray:
        """Incidence matrix ``H`` (N, M) of ``incidence1`` (1): +1 at the head (dst), -1 at the tail (src).
        Dense: for analysis of small graphs (the simulator never builds it)."""
        h = np.zeros((self.n_agents, self.n_edges))
        k = np.arange(self.n_edges)
        h[self.dst, k] = 1.0
        h[self.src, k] = -1.0
        return h

    def adjacency_matrix(self) -> NDArray:
        a = np.zeros((self.n_agents, self.n_agents))
        a[self.src, self.dst] = 1.0
        a[self.dst, self.src] = 1.0
        return a


def _source_components(n_agents: int, arr: NDArray) -> tuple[NDArray, NDArray]:
    """Strongly connected components of the directed graph with edges ``arr`` (M, 2) ``(src, dst)``:
    their labels (N,) and the labels of the components that no edge enters from outside (ascending).
    A weakly connected graph has a rooted spanning tree exactly when there is one such component, and
    then its agents are the roots (every other component is reached from it in the condensation)."""
    adj = csr_matrix((np.ones(len(arr)), (arr[:, 0], arr[:, 1])), shape=(n_agents, n_agents))
    n_comp, comp = connected_components(adj, directed=True, connection="strong")
    fed = np.zeros(n_comp, dtype=bool)
    cross = comp[arr[:, 0]] != comp[arr[:, 1]]
    fed[comp[arr[cross, 1]]] = True
    return comp, np.flatnonzero(~fed)


def _groups_repr(comp: NDArray, labels: NDArray, limit: int = 6) -> str:
    """The agents of the components ``labels`` (the ``limit`` with the lowest agents), ``[0, 3]; [5]; ...``."""
    agents = np.flatnonzero(np.isin(comp, labels))
    uniq, first = np.unique(comp[agents], return_index=True)
    shown = uniq[np.argsort(first)][:limit]
    text = "; ".join(str(agents[comp[agents] == c].tolist()) for c in shown)
    return text + ("; ..." if len(uniq) > limit else "")


def edges_repr(arr: NDArray, limit: int = 12) -> str:
    """``[(0, 1), (1, 2), ...]``, the first ``limit`` edges and the count of the rest."""
    shown = ", ".join(f"({int(u)}, {int(v)})" for u, v in arr[:limit])
    more = f", ... ({len(arr)} edges)" if len(arr) > limit else ""
    return f"[{shown}{more}]"


def path_edges(n_agents: int) -> tuple[tuple[int, int], ...]:
    """Path graph 0-1-2-...-(N-1)."""
    return tuple((i, i + 1) for i in range(n_agents - 1))


def star_edges(n_agents: int) -> tuple[tuple[int, int], ...]:
    """Star graph with agent 0 at the centre."""
    return tuple((0, i) for i in range(1, n_agents))


def random_tree_edges(n_agents: int, seed: int | np.random.Generator | None = 0) -> tuple[tuple[int, int], ...]:
    """A random labelled tree, uniform over all ``N^(N-2)`` trees (decoded from a random Pruefer
    sequence), seeded. Edges are ``(parent, child)`` pairs sorted by child."""
    rng = np.random.default_rng(seed)
    if n_agents <= 2:
        return path_edges(n_agents)
    seq = rng.integers(0, n_agents, size=n_agents - 2)
    degree = np.ones(n_agents, dtype=np.int64)
    np.add.at(degree, seq, 1)
    edges = []
    import heapq

    leaves = [i for i in range(n_agents) if degree[i] == 1]
    heapq.heapify(leaves)
    for x in seq:
        leaf = heapq.heappop(leaves)
        edges.append((int(x), int(leaf)))
        degree[x] -= 1
        if degree[x] == 1:
            heapq.heappush(leaves, int(x))
    u, v = heapq.heappop(leaves), heapq.heappop(leaves)
    edges.append((int(u), int(v)))
    edges = [(min(a, b), max(a, b)) for a, b in edges]
    return tuple(sorted(edges, key=lambda e: (e[1], e[0])))


def ring_edges(n_agents: int) -> tuple[tuple[int, int], ...]:
    """The cycle ``0 - 1 - ... - (N-1) - 0`` (N >= 3): not a tree, so outside Assumption 2."""
    if n_agents < 3:
        raise ValueError(f"graph='ring' needs n_agents >= 3, got {n_agents}")
    return path_edges(n_agents) + ((0, n_agents - 1),)


GRAPH_KINDS = ("default", "paper_tree", "path", "star", "random_tree", "ring")


def make_edges(kind: str, n_agents: int, seed: int = 0) -> tuple[tuple[int, int], ...]:
    """Edges of a named graph. ``default`` is the paper tree for 10 agents and a path otherwise."""
    if kind == "default":
        kind = "paper_tree" if n_agents == 10 else "path"
    if kind == "paper_tree":
        if n_agents != 10:
            raise ValueError(f"graph='paper_tree' has 10 agents, got n_agents={n_agents}")
        return PAPER_TREE_EDGES
    if kind == "path":
        return path_edges(n_agents)
    if kind == "star":
        return star_edges(n_agents)
    if kind == "random_tree":
        return random_tree_edges(n_agents, seed)
    if kind == "ring":
        return ring_edges(n_agents)
    raise ValueError(f"unknown graph {kind!r}; expected one of {GRAPH_KINDS} or explicit edges")

"""Communication graphs: validation, generators, incidence matrix (``incidence1``) and neighbour slots."""

from __future__ import annotations

import warnings
from collections import Counter

import numpy as np
import pytest
from scipy import stats

from quatsync_env import graph as g
from quatsync_env.config import SyncConfig

GRAPHS = {
    "paper_tree": (10, g.PAPER_TREE_EDGES),
    "path6": (6, g.path_edges(6)),
    "star5": (5, g.star_edges(5)),
    "random_tree12": (12, g.random_tree_edges(12, seed=4)),
    "two": (2, ((1, 0),)),
    "cycle4": (4, ((0, 1), (1, 2), (2, 3), (3, 0))),
}


def _build(n, edges):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", g.NotATreeWarning)
        return g.Graph.from_edges(n, edges)


def _is_tree(n, edges):
    """Independent check: N - 1 edges and every vertex reachable from 0 (BFS)."""
    if len(edges) != n - 1:
        return False
    adj = {i: set() for i in range(n)}
    for u, v in edges:
        adj[u].add(v)
        adj[v].add(u)
    seen, todo = {0}, [0]
    while todo:
        for y in adj[todo.pop()] - seen:
            seen.add(y)
            todo.append(y)
    return len(seen) == n


def test_generators():
    assert g.path_edges(4) == ((0, 1), (1, 2), (2, 3))
    assert g.star_edges(4) == ((0, 1), (0, 2), (0, 3))
    assert g.path_edges(1) == () and g.star_edges(1) == ()
    # our choice of the paper's tree, 1-based: 1-2, 1-3, 2-4, 2-5, 3-6, 3-7, 4-8, 5-9, 6-10
    one_based = [(1, 2), (1, 3), (2, 4), (2, 5), (3, 6), (3, 7), (4, 8), (5, 9), (6, 10)]
    assert g.PAPER_TREE_EDGES == tuple((u - 1, v - 1) for u, v in one_based)
    assert _is_tree(10, g.PAPER_TREE_EDGES)
    assert g.make_edges("default", 10) == g.PAPER_TREE_EDGES
    assert g.make_edges("paper_tree", 10) == g.PAPER_TREE_EDGES
    assert g.make_edges("default", 7) == g.path_edges(7)
    assert g.make_edges("star", 3) == g.star_edges(3)
    with pytest.raises(ValueError, match="paper_tree.*10 agents.*n_agents=6"):
        g.make_edges("paper_tree", 6)
    assert g.make_edges("ring", 4) == ((0, 1), (1, 2), (2, 3), (0, 3))
    with pytest.raises(ValueError, match="ring.*n_agents >= 3"):
        g.make_edges("ring", 2)
    with pytest.raises(ValueError, match="unknown graph 'wheel'"):
        g.make_edges("wheel", 4)


@pytest.mark.parametrize("n", [1, 2, 3, 5, 10, 31])
def test_random_tree_is_a_seeded_tree(n):
    edges = g.random_tree_edges(n, seed=11)
    assert _is_tree(n, edges)
    assert g.Graph.from_edges(n, edges).is_tree
    assert edges == g.random_tree_edges(n, seed=11)
    assert all(0 <= u < v < n for u, v in edges)
    if n >= 4:
        assert any(g.random_tree_edges(n, seed=s) != edges for s in range(12, 20))


def test_random_tree_is_uniform_over_labelled_trees():
    """Cayley: 4^2 = 16 labelled trees on 4 vertices, each drawn with probability 1/16."""
    counts = Counter(g.random_tree_edges(4, seed=s) for s in range(3200))
    assert len(counts) == 16
    assert all(_is_tree(4, e) for e in counts)
    assert stats.chisquare(list(counts.values())).pvalue > 1e-3


def test_random_tree_via_config_uses_graph_seed():
    a = SyncConfig(n_agents=8, graph="random_tree", graph_seed=1)
    b = SyncConfig(n_agents=8, graph="random_tree", graph_seed=1)
    c = SyncConfig(n_agents=8, graph="random_tree", graph_seed=2)
    assert a.edges == b.edges == g.random_tree_edges(8, 1)
    assert c.edges == g.random_tree_edges(8, 2) != a.edges


@pytest.mark.parametrize("name", sorted(GRAPHS))
def test_incidence_matrix(name):
    n, edges = GRAPHS[name]
    gr = _build(n, edges)
    h = gr.incidence_matrix()
    assert h.shape == (n, len(edges))
    np.testing.assert_array_equal(h.T @ np.ones(n), 0.0)  # H^T 1 = 0
    assert np.linalg.matrix_rank(h) == n - 1  # connected
    for k, (src, dst) in enumerate(edges):
        assert h[dst, k] == 1.0 and h[src, k] == -1.0  # head dst, tail src
        assert np.count_nonzero(h[:, k]) == 2
    if gr.is_tree:
        assert np.linalg.matrix_rank(h) == len(edges)  # columns independent on a tree
    # H H^T is the graph Laplacian D - A
    a = gr.adjacency_matrix()
    np.testing.assert_array_equal(h @ h.T, np.diag(a.sum(1)) - a)
    np.testing.assert_array_equal(a, a.T)


@pytest.mark.parametrize("name", sorted(GRAPHS))
def test_neighbour_slots_ascending_and_padded(name):
    n, edges = GRAPHS[name]
    gr = _build(n, edges)
    expected = [sorted({v for u, v in edges if u == i} | {u for u, v in edges if v == i}) for i in range(n)]
    d = max(len(x) for x in expected)
    assert gr.max_degree == d
    assert gr.neighbor_index.shape == (n, d) and gr.neighbor_mask.shape == (n, d)
    for i in range(n):
        assert gr.neighbors(i) == expected[i]
        k = len(expected[i])
        np.testing.assert_array_equal(gr.neighbor_index[i, :k], expected[i])
        np.testing.assert_array_equal(gr.neighbor_index[i, k:], -1)
        np.testing.assert_array_equal(gr.neighbor_mask[i], [1.0] * k + [0.0] * (d - k))
    assert not gr.neighbor_index.flags.writeable and not gr.edges.flags.writeable


def test_paper_tree_slots():
    gr = g.Graph.from_edges(10, g.PAPER_TREE_EDGES)
    assert gr.max_degree == 3
    assert gr.neighbors(0) == [1, 2] and gr.neighbors(1) == [0, 3, 4] and gr.neighbors(9) == [5]


def test_single_agent_graph():
    gr = g.Graph.from_edges(1, [])
    assert gr.n_edges == 0 and gr.max_degree == 0 and gr.neighbors(0) == [] and gr.is_tree
    assert gr.incidence_matrix().shape == (1, 0)


@pytest.mark.parametrize(
    "n, edges, match",
    [
        (4, [(0, 1), (2, 3)], r"not connected: agents \[2, 3\]"),
        (3, [(0, 1)], r"not connected: agents \[2\]"),
        (3, [], "has no edges"),
        (3, [(0, 1), (1, 1)], r"edge \(1, 1\) is a self-loop"),
        (3, [(0, 1), (1, 2), (0, 1)], r"edge \(0, 1\) is a duplicate"),
        (3, [(0, 1), (1, 2), (1, 0)], r"edge \(1, 0\) is a duplicate"),
        (3, [(0, 1), (1, 3)], r"agent index 3 out of range \[0, 2\]"),
        (3, [(0, 1), (-1, 2)], r"agent index -1 out of range"),
        (3, [(0, 1), (1, 2, 0)], r"must be a pair"),
        (3, [(0, 1), (1.5, 2)], r"integer agent indices"),
        (3, [(0, 1), ("a", 2)], r"integer agent indices"),
        (0, [], "n_agents must be a positive integer"),
    ],
)
def test_bad_graphs_raise(n, edges, match):
    with pytest.raises(ValueError, match=match):
        g.Graph.from_edges(n, edges)


def test_bad_graph_via_config_names_it():
    with pytest.raises(ValueError, match=r"edge \(1, 1\) is a self-loop"):
        SyncConfig(n_agents=3, edges=((0, 1), (1, 1)))
    with pytest.raises(ValueError, match="not connected"):
        SyncConfig(n_agents=4, edges=((0, 1), (2, 3)))
    with pytest.raises(ValueError, match=r"integer agent indices"):
        SyncConfig(n_agents=2, edges=((0.5, 1),))
    with pytest.raises(ValueError, match=r"out of range"):
        SyncConfig(n_agents=2, edges=((0, 2),))
    with pytest.raises(ValueError, match=r"edges must be a sequence"):
        SyncConfig(n_agents=2, edges=5)
    with pytest.raises(ValueError, match=r"graph edge 1 must be a pair"):
        SyncConfig(n_agents=3, edges=(1, 2))
    # a numpy (M, 2) array is fine and stored as a tuple of int pairs
    cfg = SyncConfig(n_agents=3, edges=np.array([[0, 1], [1, 2]]))
    assert cfg.edges == ((0, 1), (1, 2)) and all(type(x) is int for e in cfg.edges for x in e)


REVERSED_PAPER_TREE = tuple((v, u) for u, v in g.PAPER_TREE_EDGES)  # every child sends to its parent only


def _reach(n, edges, i):
    """Independent check: the agents reached from ``i`` along src -> dst (DFS)."""
    out = {k: [] for k in range(n)}
    for u, v in edges:
        out[u].append(v)
    seen, todo = {i}, [i]
    while todo:
        for y in out[todo.pop()]:
            if y not in seen:
                seen.add(y)
                todo.append(y)
    return seen


@pytest.mark.parametrize(
    "n, edges, roots",
    [
        (10, g.PAPER_TREE_EDGES, [0]),  # the paper's tree, parent -> child
        (6, g.path_edges(6), [0]),
        (6, tuple((i + 1, i) for i in range(5)), [5]),  # the path reversed: the last agent is the root
        (5, g.star_edges(5), [0]),
        (3, ((0, 1), (1, 0), (1, 2)), [0, 1]),  # 0 and 1 hear each other: both are roots
        (4, ((0, 1), (1, 2), (2, 0), (2, 3)), [0, 1, 2]),  # a directed cycle feeding a leaf
        (4, ((0, 1), (1, 0), (2, 3), (3, 2), (1, 2)), [0, 1]),  # two pairs, the first feeding the second
        (1, (), [0]),
    ],
)
def test_directed_graph_with_a_rooted_spanning_tree_is_accepted(n, edges, roots):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", g.NotATreeWarning)
        gr = g.Graph.from_edges(n, edges, directed=True)
    assert gr.roots().tolist() == roots
    assert roots == [i for i in range(n) if len(_reach(n, edges, i)) == n]  # the independent check
    for i in range(n):
        assert gr.reached_from(i).tolist() == sorted(_reach(n, edges, i))


@pytest.mark.parametrize(
    "n, edges, groups",
    [
        (10, REVERSED_PAPER_TREE, r"4 groups .*: \[6\]; \[7\]; \[8\]; \[9\]"),  # the leaves hear no one
        (3, ((0, 1), (2, 1)), r"2 groups .*: \[0\]; \[2\]"),  # 1 hears both, no one hears 0 and 2
        (5, ((0, 1), (1, 0), (2, 3), (3, 2), (1, 4), (3, 4)), r"2 groups .*: \[0, 1\]; \[2, 3\]"),
    ],
)
def test_directed_graph_without_a_rooted_spanning_tree_is_refused_by_name(n, edges, groups):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", g.NotATreeWarning)
        assert not any(len(_reach(n, edges, i)) == n for i in range(n))  # the independent check
        shown = r"\[" + ", ".join(rf"\({u}, {v}\)" for u, v in edges) + r"\]"
        named = rf"directed graph {shown} has no rooted spanning tree.*dst listens to src"
        with pytest.raises(ValueError, match=named):
            g.Graph.from_edges(n, edges, directed=True)
        with pytest.raises(ValueError, match=groups):
            g.Graph.from_edges(n, edges, directed=True)
        # the same links undirected are fine, and so is the directed graph as a switching member
        g.Graph.from_edges(n, sorted({tuple(sorted(e)) for e in edges}))
        g.Graph.from_edges(n, edges, directed=True, connected=False)


def test_directed_graph_checks_via_config():
    with pytest.raises(ValueError, match=r"^edges: directed graph .* has no rooted spanning tree"):
        SyncConfig(n_agents=10, edges=REVERSED_PAPER_TREE, directed=True)
    SyncConfig(n_agents=10, edges=g.PAPER_TREE_EDGES, directed=True, mode="leader_follower")
    # leader-follower: only agent 0 knows Q_d, so it must be a root; the reversed path's root is agent 5
    rev_path = tuple((i + 1, i) for i in range(5))
    SyncConfig(n_agents=6, edges=rev_path, directed=True)  # leaderless: any root will do
    with pytest.raises(ValueError, match=r"leader \(agent 0\) to be a root.*agents \[1, 2, 3, 4, 5\] never hear"):
        SyncConfig(n_agents=6, edges=rev_path, directed=True, mode="leader_follower")
    # switching: the members may drop links, their union must have a root (and the leader be one)
    a, b = ((0, 1), (1, 2)), ((2, 3),)
    SyncConfig(n_agents=4, switching_edges=(a, b), directed=True, mode="leader_follower")
    with pytest.raises(ValueError, match="no rooted spanning tree"):
        SyncConfig(n_agents=4, switching_edges=(a, ((3, 2),)), directed=True)
    with pytest.raises(ValueError, match=r"leader \(agent 0\)"):
        SyncConfig(n_agents=4, switching_edges=(((1, 0), (1, 2)), b), directed=True, mode="leader_follower")


def test_non_tree_warns_but_is_allowed():
    edges = ((0, 1), (1, 2), (2, 0))
    with pytest.warns(g.NotATreeWarning, match="Assumption 2"):
        gr = g.Graph.from_edges(3, edges)
    assert not gr.is_tree and gr.n_edges == 3
    with pytest.warns(g.NotATreeWarning, match="cycle"):
        cfg = SyncConfig(n_agents=3, edges=edges)
    assert cfg.graph_obj.n_edges == 3
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        g.Graph.from_edges(3, edges, warn_not_tree=False)
        g.Graph.from_edges(10, g.PAPER_TREE_EDGES)  # a tree does not warn

"""Rendering of both front ends (rgb_array and human); matplotlib is imported only when rendering."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import gymnasium
import numpy as np
import pytest
from conftest import no_warnings
from gymnasium.utils.env_checker import check_env

import quatsync_env as qs
from quatsync_env import so3
from quatsync_env.render import tree_layout


@pytest.mark.parametrize("mode", ["leaderless", "leader_follower"])
def test_parallel_env_renders_rgb_array(mode):
    env = qs.parallel_env(render_mode="rgb_array", mode=mode, n_agents=4, graph="star", max_steps=5)
    env.reset(seed=0, options={"quat": np.tile(so3.IDENTITY, (4, 1))})
    img = env.render()
    assert isinstance(img, np.ndarray) and img.ndim == 3 and img.shape[2] == 3 and img.dtype == np.uint8
    assert img.shape[:2] == (480, 480)
    assert len(np.unique(img.reshape(-1, 3), axis=0)) > 10  # something is drawn
    env.step({a: np.ones(3) for a in env.agents})
    env.sim.set_state(quat=so3.random_quat(np.random.default_rng(0), (1, 4)))
    img2 = env.render()
    assert img2.shape == img.shape and not np.array_equal(img, img2)  # the picture follows the state
    env.close()
    assert env._renderer is None


def test_leader_follower_draws_the_reference_frame():
    imgs = []
    for mode in ("leaderless", "leader_follower"):
        env = qs.parallel_env(render_mode="rgb_array", mode=mode, n_agents=3, graph="path")
        env.reset(seed=0, options={"quat": np.tile(so3.IDENTITY, (3, 1))})
        imgs.append(env.render())
        env.close()
    assert not np.array_equal(imgs[0], imgs[1])


def test_gym_env_renders_and_passes_check_env_render_check(window_backend):  # check_env also tries human
    env = gymnasium.make("QuatSync-v0", render_mode="rgb_array", n_agents=3, mode="leader_follower")
    env.reset(seed=0)
    img = env.render()
    assert img.shape[2] == 3 and img.dtype == np.uint8
    with no_warnings():
        check_env(env.unwrapped)  # includes the render check for rgb_array
    env.close()


def test_render_without_mode_warns_and_bad_mode_raises():
    env = qs.parallel_env()
    env.reset(seed=0)
    with pytest.warns(UserWarning, match="render_mode"):
        assert env.render() is None
    msg = r"render_mode must be None or one of \['human', 'rgb_array'\], got 'ansi'"
    for make in (qs.parallel_env, qs.QuatSyncEnv):
        with pytest.raises(ValueError, match=msg):
            make(render_mode="ansi")


def _rollout(env, steps: int):
    env.reset(seed=4)
    for _ in range(steps):
        env.step({a: np.full(3, 0.5) for a in env.agents})


@pytest.mark.parametrize("mode", ["leaderless", "leader_follower"])
def test_human_mode_draws_into_a_window_at_real_time(window_backend, mode):
    """Frames reach the window (shown, blitted, events processed) every render_frame_interval steps, and the
    window shows exactly the rgb_array picture of the same state."""
    kw = dict(mode=mode, n_agents=5, graph="star", max_steps=12)
    env = qs.parallel_env(render_mode="human", **kw)
    assert env.render_frame_interval == 4 and env.metadata["render_fps"] == 100.0  # dt = 0.01 s
    with no_warnings():
        _rollout(env, 12)
    win = env._renderer
    assert win.window and win.frames_drawn == 4  # steps 0 (reset), 4, 8, 12
    assert ("show", win.fig.number) in window_backend
    assert sum(e == ("blit", win.fig.number) for e in window_backend) == 4
    ref = qs.parallel_env(render_mode="rgb_array", **kw)
    _rollout(ref, 12)
    np.testing.assert_array_equal(win.image(), ref.render())
    assert env.render() is None and win.frames_drawn == 5
    import matplotlib.pyplot as plt

    assert plt.fignum_exists(win.fig.number)
    env.close()
    assert not plt.fignum_exists(win.fig.number) and env._renderer is None


def test_human_mode_without_a_display_warns_and_draws_off_screen():
    """With pyplot on Agg (no display) human mode says so once and still draws every frame."""
    import matplotlib.pyplot as plt

    assert plt.get_backend().lower() == "agg"
    env = gymnasium.make("QuatSync-v0", render_mode="human", n_agents=3, max_steps=8).unwrapped
    with pytest.warns(UserWarning, match="render_mode='human' needs an interactive matplotlib backend"):
        env.reset(seed=0)
    with no_warnings():
        for _ in range(8):
            env.step(np.zeros(9, dtype=np.float32))
    assert env._renderer.frames_drawn == 3
    ref = qs.QuatSyncEnv(render_mode="rgb_array", n_agents=3, max_steps=8)
    ref.reset(seed=0)
    for _ in range(8):
        ref.step(np.zeros(9, dtype=np.float32))
    np.testing.assert_array_equal(env._renderer.image(), ref.render())
    env.close()


def test_pettingzoo_render_test_passes_without_warnings(window_backend):
    from pettingzoo.test import render_test

    with no_warnings():
        render_test(lambda render_mode=None: qs.env(render_mode=render_mode, n_agents=4, graph="star", max_steps=20))
    assert any(e[0] == "blit" for e in window_backend)  # the human pass drew into a window


def test_gym_check_env_renders_every_mode_without_warnings(window_backend):
    env = gymnasium.make("QuatSync-v0", render_mode="human", n_agents=3, mode="leader_follower")
    with no_warnings():
        check_env(env.unwrapped)
    env.close()
    assert any(e[0] == "show" for e in window_backend)


@pytest.mark.parametrize("graph", ["paper_tree", "path", "star", "random_tree"])
def test_tree_layout_root_on_top_children_below_no_crossings(graph):
    cfg = qs.SyncConfig(n_agents=10, graph=graph, graph_seed=3)
    pos = tree_layout(10, cfg.graph_obj.edges)
    assert pos[0, 1] == pos[:, 1].max() and len(np.unique(pos, axis=0)) == 10
    edges = [(int(u), int(v)) for u, v in cfg.graph_obj.edges]
    for u, v in edges:
        assert abs(pos[u, 1] - pos[v, 1]) == 1.0  # every edge joins consecutive levels

    def cross(p, q, r, s):  # proper intersection of segments pq and rs
        d = lambda a, b, c: np.sign((b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0]))  # noqa: E731
        return d(p, q, r) * d(p, q, s) < 0 and d(r, s, p) * d(r, s, q) < 0

    for k, (a, b) in enumerate(edges):
        for c, d in edges[k + 1 :]:
            if not {a, b} & {c, d}:
                assert not cross(pos[a], pos[b], pos[c], pos[d]), ((a, b), (c, d))


def test_matplotlib_is_imported_lazily():
    code = (
        "import sys, numpy as np, quatsync_env as qs\n"
        "e = qs.parallel_env(render_mode='rgb_array', n_agents=2)\n"
        "e.reset(seed=0); e.step({a: np.zeros(3) for a in e.agents})\n"
        "g = qs.QuatSyncEnv(n_agents=2); g.reset(seed=0)\n"
        "assert 'matplotlib' not in sys.modules, 'imported before render'\n"
        "e.render()\n"
        "assert 'matplotlib' in sys.modules and 'matplotlib.pyplot' not in sys.modules\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True, cwd=Path(qs.__file__).resolve().parents[1], timeout=120)

"""rgb_array rendering of both front ends; matplotlib is imported only when rendering."""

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


def test_gym_env_renders_and_passes_check_env_render_check():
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
    with pytest.raises(ValueError, match=r"render_mode must be None or one of \['rgb_array'\], got 'human'"):
        qs.parallel_env(render_mode="human")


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

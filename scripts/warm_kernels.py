"""Compile the numba kernels once, so that the first run after installation does not pay for it.

``python scripts/warm_kernels.py`` (``scripts/setup.sh`` runs it): one step of the simulator on the default
scenario and one action of each analytic law of :data:`baselines.tuned.LAWS` in both modes. numba caches the
compiled kernels on disk (``quatsync_env/_jit.py``); a later edit to their sources recompiles them.
"""

from __future__ import annotations

import sys
import time
import warnings
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from baselines.tuned import LAWS, applies, config_for, make_law  # noqa: E402
from quatsync_env.core import Simulator  # noqa: E402
from quatsync_env.scenarios import make_scenario  # noqa: E402


def main() -> None:
    t0 = time.perf_counter()
    for scenario in ("default", "default_leader_follower"):
        base = make_scenario(scenario)
        for law in LAWS:
            cfg = config_for(law, base)
            if not applies(law, cfg):  # e.g. the rate feed-forward is a leader-follower law
                continue
            sim = Simulator(cfg, n_envs=1)
            obs = sim.reset(seed=0)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # a law's warnings about its default gains are not the point here
                policy = make_law(law, cfg, n_envs=1)
            policy.reset()
            sim.step(np.clip(np.asarray(policy.act_batch(obs), dtype=np.float64), -1.0, 1.0))
    print(f"[setup] numba kernels compiled and cached in {time.perf_counter() - t0:.0f} s", file=sys.stderr)


if __name__ == "__main__":
    main()

"""The main job (interim): evaluate simple policies on the default scenario and print a summary.

Replaced by the train-and-compare job once training lands.
"""

from __future__ import annotations

import numpy as np

from quatsync_env import Simulator
from quatsync_env.scenarios import default_training


def main() -> None:
    cfg = default_training(max_steps=1000)
    sim = Simulator(cfg, n_envs=8)
    rng = np.random.default_rng(0)
    print(f"{'policy':<12} {'return':>10} {'final max edge angle [deg]':>28}")
    for name in ("zero", "random"):
        sim.reset(seed=0)
        ret = np.zeros(sim.n_envs)
        for _ in range(cfg.horizon):
            act = (
                np.zeros((sim.n_envs, cfg.n_agents, 3))
                if name == "zero"
                else rng.uniform(-1, 1, (sim.n_envs, cfg.n_agents, 3))
            )
            _, r, _, info = sim.step(act)
            ret += r.sum(axis=-1)
        print(f"{name:<12} {ret.mean():>10.3f} {info['max_edge_angle_deg'].mean():>28.2f}")


if __name__ == "__main__":
    main()

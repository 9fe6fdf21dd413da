"""(a) The Lyapunov functions ``Lyap2`` (23) (leaderless) and ``elf_lyapunov``
(leader-follower), from the true state and the controller's ``P_i``.

In continuous time their rate must equal ``-k_P |psi|^2`` (``v3`` (29) and ``v4l`` (47)): checked by a
central difference along the closed-loop vector field at random states. Along sampled-data trajectories
(torque and ``beta`` held over ``dt``) ``V`` must be non-increasing up to a discretisation error that
shrinks with ``dt``: the largest one-step increase and the mismatch of the finite difference
``(V_{n+1} - V_n) / dt`` against the trapezoid of ``-k_P |psi|^2`` are reported for several ``dt``.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from baselines import Gains
from baselines import theory as th
from quatsync_env import Simulator, so3
from quatsync_env.scenarios import make_scenario

from .common import MODES, controller, substeps


def lyapunov_identity(mode: str, n_states: int = 50, seed: int = 0) -> dict[str, Any]:
    """Continuous time: numerical dV/dt along the vector field against ``-k_P |psi|^2`` at random states."""
    cfg = make_scenario(f"paper_{mode}")
    gains = Gains.paper(cfg.mode)
    rng = np.random.default_rng(seed)
    n = cfg.n_agents
    quat = so3.random_quat(rng, (n_states, n))
    aux = so3.random_quat(rng, (n_states, n))
    omega = 0.5 * rng.standard_normal((n_states, n, 3))
    qd = so3.random_quat(rng, n_states) if cfg.leader_follower else None
    num = th.numerical_lyapunov_rate(cfg, gains, quat, aux, omega, qd)
    paper = th.lyapunov_rate(cfg, gains, quat, aux)
    err = np.abs(num - paper)
    return {
        "mode": mode,
        "n_states": n_states,
        "max_abs_error": float(err.max()),
        "max_rel_error": float((err / np.maximum(np.abs(paper), 1e-300)).max()),
        "max_abs_rate": float(np.abs(paper).max()),
    }


def lyapunov_trajectory(mode: str, dt: float, seconds: float) -> dict[str, Any]:
    """Sampled-data loop through the env: V along the trajectory and its finite-difference rate."""
    cfg = make_scenario(f"paper_{mode}", dt=dt, substeps=substeps(dt))
    gains = Gains.paper(cfg.mode)
    sim = Simulator(cfg)
    obs = sim.reset()
    ctrl = controller(cfg)
    steps = int(round(seconds / dt))
    v = np.empty(steps + 1)
    vdot = np.empty(steps + 1)
    for k in range(steps + 1):
        # P_i(t_k) is ctrl.aux_quat before the k-th call; the state is sim's at t_k
        v[k] = th.lyapunov(cfg, gains, sim.quat[0], ctrl.aux_quat[0], sim.omega[0], sim.quat_d[0])
        vdot[k] = th.lyapunov_rate(cfg, gains, sim.quat[0], ctrl.aux_quat[0])
        if k < steps:
            obs, _, _, _ = sim.step(ctrl.act_batch(obs))
    dv = np.diff(v)
    mismatch = np.abs(dv / dt - 0.5 * (vdot[:-1] + vdot[1:]))
    return {
        "mode": mode,
        "dt": dt,
        "seconds": seconds,
        "V0": float(v[0]),
        "V_end": float(v[-1]),
        "max_step_increase": float(dv.max()),
        "max_step_increase_rel_V0": float(dv.max() / v[0]),
        "sum_increases_rel_V0": float(dv[dv > 0].sum() / v[0]),
        "n_increasing_steps": int((dv > 0).sum()),
        "fd_rate_mismatch_max": float(mismatch.max()),
        "fd_rate_mismatch_rel": float(mismatch.max() / np.abs(vdot).max()),
    }


def run(quick: bool, seed: int = 0) -> dict[str, Any]:
    """Study (a): the identity at random states and V along sampled trajectories at several dt."""
    ident = [lyapunov_identity(m, 20 if quick else 100, seed) for m in MODES]
    dts = [0.02, 0.01] if quick else [0.04, 0.02, 0.01, 0.005]
    secs = 10.0 if quick else 30.0
    traj = [lyapunov_trajectory(m, dt, secs) for m in MODES for dt in dts]
    return {"identity": ident, "trajectories": traj, "seconds": secs}

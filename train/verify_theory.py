"""Check the paper's theory numerically with the velocity-free controller in the loop.

One module per study in :mod:`train.theory` (the paper's equations cited by their LaTeX labels):

(a) :mod:`~train.theory.lyapunov`: ``Lyap2`` (23) / ``elf_lyapunov`` and their rate
    ``-k_P |psi|^2`` (``v3`` / ``v4l``), in continuous time and along sampled trajectories.
(b) :mod:`~train.theory.monte_carlo`: almost-global convergence (Theorem 1 ``leaderless_ss``, Theorem 2
    ``ittem3``) on random trees, paper gains; success also by the desired sets (omega -> 0, P~ -> identity).
(c) :mod:`~train.theory.equilibria`: the undesired equilibria (``leaderless_uss``, ``ittem2``) and their
    linearisation against the paper's Jacobian (``eq:jacobian_undesired2`` / ``jacobian_d``).
(d) :mod:`~train.theory.margin`: the sampled-data margin in dt.
(e) :mod:`~train.theory.rings`: the tree assumption ``as2`` is necessary: twisted equilibria of rings and of a
    tree plus a chord, their linearisation, their basin.
(f) :mod:`~train.theory.stability_map`: the linearised sampled, delayed loop's spectral radius over dt x
    neighbour delay, against the simulated outcome.
(g) :mod:`~train.theory.leader_far`: the leader-follower reproduction with ``Q_d`` far from ``P_i(0)``, and the
    Monte Carlo of (b) with gains whose ``W`` have distinct eigenvalues (half as many initial conditions); the
    groups with a run that missed the desired set run again at dt = ``RERUN_DT``. Every Monte Carlo run is
    reported beside its sampled loop's spectral radius at its own dt.

Every settling time and success is the rule of :mod:`train.evaluate` (strictly below a threshold from some
sample to the end).

Usage: ``python -m train.verify_theory [--quick] [--only a,b,c,d,e,f,g] [--out runs]``; writes
``results.json`` (and figures) to a new run folder ``runs/verify_theory__<time>/``.
"""

from __future__ import annotations

import argparse
import json
import time
from typing import Any

from train import cli
from train.atomic import write_atomic
from train.reproduce_paper import make_run_dir
from train.theory import equilibria, leader_far, lyapunov, margin, report, rings, stability_map
from train.theory.common import DISTINCT_GAINS, MODES  # noqa: F401 (re-exported for callers)
from train.theory.equilibria import analyse_equilibrium, perturbation_run  # noqa: F401
from train.theory.lyapunov import lyapunov_identity, lyapunov_trajectory  # noqa: F401
from train.theory.margin import dt_sweep  # noqa: F401
from train.theory.monte_carlo import monte_carlo

STUDIES = ("a", "b", "c", "d", "e", "f", "g")
RERUN_DT = 0.002
"""(g): the period [s] at which the distinct-gains groups with a run that missed the desired set run again."""


def main(argv: list[str] | None = None) -> dict[str, Any]:
    p = cli.parser(__name__, __doc__.split("\n\n")[0], epilog=__doc__)
    p.add_argument(
        "--quick",
        action=argparse.BooleanOptionalAction,
        default=False,
        help="small run (16 Monte Carlo initial conditions per mode, ...)",
    )
    p.add_argument("--only", default=",".join(STUDIES), help="comma-separated subset of the checks a,b,c,d,e,f,g")
    p.add_argument("--mc-per-mode", type=int, default=None, help="Monte Carlo initial conditions per mode (200)")
    p.add_argument("--mc-horizon", type=float, default=300.0, help="Monte Carlo horizon [s] (300)")
    p.add_argument("--mc-rate", type=float, default=0.5, help="initial rates uniform in a ball of this radius [rad/s]")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="runs", help="parent folder of the run folder")
    p.add_argument("--name", default="verify_theory")
    p.add_argument("--plots", action=argparse.BooleanOptionalAction, default=True, help="write the PNG figures")
    args = cli.parse(p, argv)
    only = {s.strip() for s in args.only.split(",") if s.strip()}
    if not only or not only <= set(STUDIES):
        raise ValueError(f"--only takes a subset of {','.join(STUDIES)}, got {args.only!r}")
    mc_n = args.mc_per_mode if args.mc_per_mode is not None else (16 if args.quick else 200)
    if mc_n < 1 or not args.mc_horizon > 0:
        raise ValueError(f"--mc-per-mode and --mc-horizon must be positive, got {mc_n}, {args.mc_horizon}")
    run_dir = make_run_dir(args.out, args.name)
    results: dict[str, Any] = {"quick": args.quick, "seconds_per_study": {}}
    private: dict[str, Any] = {}

    def mc(gains=None, n: int = mc_n, rerun_dt: float | None = None) -> dict[str, Any]:
        return monte_carlo(
            max(n, 1), 8 if args.quick else 10, args.mc_horizon, args.mc_rate, args.seed, gains=gains, rerun_dt=rerun_dt
        )

    for s in STUDIES:
        if s not in only:
            continue
        t0 = time.time()
        if s == "a":
            results["a"] = lyapunov.run(args.quick, args.seed)
            report.print_a(results["a"])
        elif s == "b":
            print(f"(b) Monte Carlo: {mc_n} initial conditions per mode, horizon {args.mc_horizon:g} s, dt = 0.01 s")
            results["b"] = mc()
            report.print_mc(results["b"])
        elif s == "c":
            res = equilibria.run(args.quick)
            private["c"] = res.pop("_perturbations")
            results["c"] = res
            report.print_c(res)
        elif s == "d":
            results["d"] = margin.run(args.quick)
            report.print_d(results["d"])
        elif s == "e":
            results["e"] = rings.run(args.quick, args.seed)
            report.print_e(results["e"])
        elif s == "f":
            results["f"] = stability_map.run(args.quick, seed=args.seed)
            report.print_f(results["f"])
        elif s == "g":
            results["g"] = {
                "far_reference": leader_far.far_reference(seconds=120.0 if args.quick else 300.0),
                "monte_carlo_distinct": mc(DISTINCT_GAINS, mc_n // 2, rerun_dt=RERUN_DT),
            }
            report.print_g(results["g"])
        results["seconds_per_study"][s] = round(time.time() - t0, 1)

    write_atomic(run_dir / "results.json", lambda f: json.dump(results, f, indent=2))
    if args.plots:
        report.plots(run_dir, results, private)
    print(f"results written to {run_dir}")
    return results


if __name__ == "__main__":
    cli.run(main)

"""The analytic laws by name, with their default parameters and the gains tuned for each named scenario.

Every law of :mod:`baselines` that a comparison runs is built here from a flat parameter dict, so a gain
search (``python -m train.tune_gains``) and every comparison make them the same way:

- ``paper``: :class:`~baselines.VelocityFreeController` (``eq:distributed_torque2``, ``lt``): ``k_q``, ``k_p``;
- ``diff_raw``: :class:`~baselines.DifferentiatedRateController`, raw difference: ``k_q``, ``k_w``;
- ``diff_lp``: the same, low-pass filtered: ``k_q``, ``k_w``, ``filter_time``;
- ``rate_ref``: :class:`~baselines.RateFeedbackController` (measures omega: a reference): ``k_q``, ``k_w``;
- ``slew``: :class:`~baselines.saturated.SaturatedSlewController`: ``k_e``, ``a_c``, ``k_w``, ``filter_time``;
- ``slew_dob``: the slew law with its disturbance observer (a constant torque cancelled; item 5 of
  :mod:`baselines.saturated`): ``k_e``, ``a_c``, ``k_w``, ``l_w``, ``t_d``;
- ``slew_ff``: the slew law with the rate feed-forward of a turning reference (leader-follower mode only;
  item 6): ``k_e``, ``a_c``, ``k_w``, ``filter_time``, ``ff_max`` (a bound the designer knows, not tuned);
- ``regulation``: :class:`~baselines.regulation.IndependentRegulationController`, every body to the inertial
  frame from its own measurements, reading no neighbour (leaderless mode only): ``k_q`` [N m], ``k_w`` [1/s],
  ``filter_time`` [s] (the rate estimate's low-pass; searched only where the sensors are noisy).

The leader's gain ``k_1`` (``k_d`` for the slew laws) is added in leader-follower mode; the per-vector
weights stay the paper's. The tuned values are data, in ``tuned_gains.json`` beside this module, with the
command, search budget and initial-condition seeds that produced them (:func:`tuned_params`).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from functools import cache
from pathlib import Path
from typing import Any

from quatsync_env.config import SyncConfig

from .gains import Gains

TUNED_FILE = Path(__file__).with_name("tuned_gains.json")


@dataclass(frozen=True)
class Law:
    """A law by name: its row label and how to build it from a parameter dict."""

    name: str
    label: str
    keys: tuple[str, ...]
    """Parameter names (``k_1`` / ``k_d`` are added in leader-follower mode)."""
    measures_omega: bool = False
    observer: bool = False
    """Built with the slew law's disturbance observer."""
    leader_follower_only: bool = False
    """Defined in leader-follower mode only (:func:`applies`)."""
    leaderless_only: bool = False
    """Defined in leaderless mode only (:func:`applies`)."""


LAWS: dict[str, Law] = {
    "paper": Law("paper", "velocity-free, paper (eqs. 16/40)", ("k_q", "k_p")),
    "diff_raw": Law("diff_raw", "velocity-free by differentiation (raw)", ("k_q", "k_w")),
    "diff_lp": Law("diff_lp", "velocity-free by differentiation (low-pass)", ("k_q", "k_w", "filter_time")),
    "rate_ref": Law("rate_ref", "rate feedback (REFERENCE: measures omega)", ("k_q", "k_w"), measures_omega=True),
    "slew": Law("slew", "velocity-free slew law (saturation-aware)", ("k_e", "a_c", "k_w", "filter_time")),
    "slew_dob": Law(
        "slew_dob", "velocity-free slew law + disturbance observer", ("k_e", "a_c", "k_w", "l_w", "t_d"), observer=True
    ),
    "slew_ff": Law(
        "slew_ff",
        "velocity-free slew law + rate feed-forward",
        ("k_e", "a_c", "k_w", "filter_time", "ff_max"),
        leader_follower_only=True,
    ),
    "regulation": Law(
        "regulation",
        "independent regulation (reads no neighbour)",
        ("k_q", "k_w", "filter_time"),
        leaderless_only=True,
    ),
}
SLEW_LAWS = ("slew", "slew_dob", "slew_ff")
"""The laws built on :class:`~baselines.saturated.SaturatedSlewController` (leader weight ``k_d``)."""
OWN_DEFAULTS = (*SLEW_LAWS, "regulation")
"""The laws whose untuned parameters are their own defaults, not the paper's gains: a comparison shows them
tuned where they were tuned, untuned only elsewhere."""
REGULATION_DEFAULTS = {"k_q": 10.0, "k_w": 40.0, "filter_time": 0.0}
"""The regulator's untuned gains (the best of a first 3 x 2 probe grid on the default scenario)."""
FF_MAX = 0.1
"""The slew law's default feed-forward bound ``ff_max`` [rad/s] (twice the ``rotating_reference`` scenario's 0.05)."""


def _law(name: str) -> Law:
    if name not in LAWS:
        raise ValueError(f"unknown law {name!r}; expected one of {sorted(LAWS)}")
    return LAWS[name]


def applies(name: str, config: SyncConfig) -> bool:
    """Whether law ``name`` is defined on ``config`` (``slew_ff`` needs leader-follower mode, ``regulation``
    leaderless mode)."""
    law = _law(name)
    return not law.leaderless_only if config.leader_follower else not law.leader_follower_only


def law_keys(name: str, config: SyncConfig) -> tuple[str, ...]:
    """The parameters of law ``name`` on ``config`` (with the leader's gain in leader-follower mode)."""
    law = _law(name)
    lead = ("k_d",) if name in SLEW_LAWS else ("k_1",)
    return law.keys + (lead if config.leader_follower else ())


def default_params(name: str, config: SyncConfig) -> dict[str, float]:
    """The untuned parameters: the paper's Section VII gains for ``paper``, the paper's ``k_Q`` (and ``k_1``)
    with ``k_w = 0.03`` for the rate laws (low-pass ``T = 0.05`` s), :data:`~baselines.saturated.SLEW_DEFAULTS`
    for the slew laws (``slew_dob``: no filter, :data:`~baselines.saturated.OBSERVER_DEFAULTS` and the dead-beat
    rate loop ``k_w = 1 / dt``; ``slew_ff``: ``ff_max`` :data:`FF_MAX`), :data:`REGULATION_DEFAULTS` for the
    regulator."""
    from .differentiated import DEFAULT_FILTER_TIME
    from .saturated import OBSERVER_DEFAULTS, SLEW_DEFAULTS

    _law(name)
    if not applies(name, config):
        need = "leaderless" if _law(name).leaderless_only else "leader-follower"
        raise ValueError(f"law {name!r} needs a {need} config, got mode={config.mode!r}")
    if name == "regulation":
        return dict(REGULATION_DEFAULTS)
    g = Gains.paper(config.mode)
    if name in SLEW_LAWS:
        out = dict(SLEW_DEFAULTS)
        if not config.leader_follower:
            out.pop("k_d")
        if name == "slew_dob":
            out.pop("filter_time")
            out.update(OBSERVER_DEFAULTS, k_w=1.0 / config.dt)
        if name == "slew_ff":
            out["ff_max"] = FF_MAX
        return out
    out = {"k_q": g.k_q}
    if name == "paper":
        out["k_p"] = g.k_p
    else:
        out["k_w"] = 0.03
    if name == "diff_lp":
        out["filter_time"] = DEFAULT_FILTER_TIME
    if config.leader_follower:
        out["k_1"] = float(g.k_1 or 0.0)
    return out


def config_for(name: str, config: SyncConfig) -> SyncConfig:
    """The config law ``name`` runs on: ``config``, or its copy that observes omega for the reference."""
    return config.replace(include_angular_velocity=True) if _law(name).measures_omega else config


def make_law(name: str, config: SyncConfig, params: dict[str, Any] | None = None, n_envs: int = 1) -> Any:
    """Law ``name`` on ``config`` (use :func:`config_for` to run it) with ``params`` (missing keys take
    :func:`default_params`)."""
    from .controllers import RateFeedbackController, VelocityFreeController
    from .differentiated import DifferentiatedRateController
    from .regulation import IndependentRegulationController
    from .saturated import SaturatedSlewController

    p = {**default_params(name, config), **(params or {})}
    unknown = sorted(set(p) - set(law_keys(name, config)))
    if unknown:
        raise ValueError(f"law {name!r} on a {config.mode} config takes {list(law_keys(name, config))}, got {unknown}")
    if name == "paper":
        base = Gains.paper(config.mode)
        gains = Gains(
            k_q=p["k_q"], k_p=p["k_p"], c_rho=base.c_rho, c_gamma=base.c_gamma, k_1=p.get("k_1"), c_d=base.c_d
        )
        return VelocityFreeController(config, gains=gains, n_envs=n_envs)
    if name in ("diff_raw", "diff_lp"):
        return DifferentiatedRateController(
            config, k_q=p["k_q"], k_w=p["k_w"], k_1=p.get("k_1"), filter_time=p.get("filter_time", 0.0), n_envs=n_envs
        )
    if name == "regulation":
        return IndependentRegulationController(
            config, k_q=p["k_q"], k_w=p["k_w"], filter_time=p["filter_time"], n_envs=n_envs
        )
    if name == "rate_ref":
        return RateFeedbackController(
            config_for(name, config), k_q=p["k_q"], k_w=p["k_w"], k_1=p.get("k_1"), n_envs=n_envs
        )
    return SaturatedSlewController(config, n_envs=n_envs, observer=_law(name).observer, **p)


@cache
def _tuned_table() -> dict[str, Any]:
    if not TUNED_FILE.exists():
        return {"scenarios": {}}
    with open(TUNED_FILE) as fh:
        return json.load(fh)


def tuned_entry(name: str, scenario: str) -> dict[str, Any] | None:
    """The search record of law ``name`` on named scenario ``scenario`` (params, budget, seeds, command), or
    None when it was not tuned there."""
    _law(name)
    return _tuned_table()["scenarios"].get(scenario, {}).get(name)


def tuned_params(name: str, scenario: str) -> dict[str, float] | None:
    """The tuned parameters of law ``name`` on named scenario ``scenario``, or None."""
    e = tuned_entry(name, scenario)
    return None if e is None else dict(e["params"])

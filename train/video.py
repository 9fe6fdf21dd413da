"""Side-by-side GIF of two policies on the same initial condition: ``python -m train.video --help``.

Left: the paper's velocity-free controller (``baselines.VelocityFreeController``, ``eq:distributed_torque2`` / ``lt``).
Right: a policy trained by :mod:`train.ppo` or :mod:`train.sac` (``--policy RUN`` or
``RUN::best|final|pretrained``, loaded with ``train.policy.LoadedPolicy``: frame stack, VecNormalize
statistics) or, by default, zero torque.

Both run in their own ``Simulator`` reset with the same seed, so they start from the same attitudes,
rates and ``Q_d``. Frames are drawn every ``frame_interval(dt, fps)`` control periods (4 at dt = 0.01 s
and 25 fps), so the GIF plays at real time: ``--seconds 40`` at 25 fps is a 40 s, 1000-frame GIF.
Prints the CPU time of the recording. Scenario: ``--scenario`` (default: the run's own scenario with
``--policy``, else ``paper_leader_follower``) and ``--override key=value``.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import time
import warnings
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from quatsync_env.config import SyncConfig
from quatsync_env.core import Simulator
from quatsync_env.render import VIDEO_FPS, Renderer, frame_interval

from . import cli

DEFAULT_SCENARIO = "paper_leader_follower"


def build_parser() -> argparse.ArgumentParser:
    from .common import WHICH

    p = cli.parser(__name__, __doc__.splitlines()[0], epilog="\n".join(__doc__.splitlines()[2:]))
    p.add_argument(
        "--policy",
        help="the right panel's model, RUN or RUN::best|final|pretrained (a train.ppo/train.sac run folder; "
        "default: zero torque)",
    )
    p.add_argument(
        "--which",
        default=None,
        choices=WHICH,
        help="model of a --policy RUN given alone (default: best, or final for a run without periodic evaluation)",
    )
    p.add_argument("--scenario", help=f"scenario name (default: the run's, else {DEFAULT_SCENARIO})")
    p.add_argument("--override", nargs="*", default=[], help="SyncConfig overrides key=value (JSON values)")
    p.add_argument("--seed", type=int, default=0, help="seed of the initial condition")
    p.add_argument("--seconds", type=float, default=40.0, help="simulated seconds to record")
    p.add_argument("--fps", type=float, default=VIDEO_FPS, help="frames per second")
    p.add_argument("--size", type=int, default=320, help="height and width of each panel in pixels")
    p.add_argument("--out", help="output .gif (must not exist; default videos/side_by_side-<UTC time>.gif)")
    return p


def _policies(args: argparse.Namespace) -> tuple[SyncConfig, list[tuple[str, Any]]]:
    """The scenario and the [(label, policy)] pair, checked to fit the scenario's observations."""
    from baselines import VelocityFreeController, ZeroTorquePolicy

    from . import common
    from .policy import LoadedPolicy

    loaded = None
    if args.policy is not None:
        try:
            run, which, model = common.resolve_model(args.policy, args.which)
        except ValueError as e:
            raise ValueError(f"--policy {args.policy!r}: {e}") from None
        print(f"[video] model {args.policy}: {model}", flush=True)
        loaded = LoadedPolicy(run, which=which, n_envs=1)
    if args.scenario is None and loaded is not None:
        from .compare import evaluation_config  # the run's scenario less its training-only keys (max_steps, ...)

        name, ov = evaluation_config(loaded.meta)
        config = common.make_config(name, ov + list(args.override))
    else:
        config = common.make_config(args.scenario or DEFAULT_SCENARIO, args.override)
    if loaded is not None:
        if loaded.n_agents != config.n_agents:
            loaded = LoadedPolicy(loaded.run_dir, which=loaded.which, n_envs=1, n_agents=config.n_agents)
        sim_dim = Simulator(config, 1).obs_dim
        if loaded.obs_dim != sim_dim or loaded.config.include_angular_velocity != config.include_angular_velocity:
            raise ValueError(
                f"the policy in {args.policy!r} takes per-agent observations of size {loaded.obs_dim} "
                f"(include_angular_velocity={loaded.config.include_angular_velocity}); the scenario gives {sim_dim} "
                f"(include_angular_velocity={config.include_angular_velocity})"
            )
        right = (f"{loaded.algo.upper()}: {loaded.run_dir.name} [{loaded.which}]", loaded)
    else:
        right = ("zero torque", ZeroTorquePolicy(config))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the paper's gains give repeated eigenvalues (reported by verify_theory)
        left = ("velocity-free controller (paper)", VelocityFreeController(config))
    return config, [left, right]


def record(
    config: SyncConfig,
    policies: list[tuple[str, Any]],
    seconds: float,
    fps: float,
    seed: int,
    size: int,
) -> Iterator[NDArray]:
    """Run every policy from the same initial condition for ``seconds``, yielding the side-by-side RGB
    frames: the first at t = 0, then one every ``frame_interval(dt, fps)`` control periods."""
    every = frame_interval(config.dt, fps)
    n_steps = min(config.horizon, round(seconds / config.dt))
    panels = []
    for label, policy in policies:
        sim = Simulator(config, n_envs=1)
        obs = sim.reset(seed=seed)
        policy.reset()
        panels.append([sim, obs, policy, Renderer(config, size_px=(size, size), label=label)])
    qd = config.leader_follower

    def frame() -> NDArray:
        return np.concatenate(
            [r.draw(s.quat[0], s.quat_d[0] if qd else None, t=s.steps[0] * config.dt) for s, _, _, r in panels],
            axis=1,
        )

    try:
        yield frame()
        for t in range(1, n_steps + 1):
            for p in panels:
                sim, obs, policy, _ = p
                p[1] = sim.step(policy.act_batch(obs))[0]
            if t % every == 0:
                yield frame()
    finally:
        for p in panels:
            p[3].close()


def write_gif(frames: Iterable[NDArray], path: Path, frame_s: float) -> int:
    """Write RGB frames as a looping GIF, ``frame_s`` seconds per frame (GIF stores hundredths of a second),
    with the first frame's 128-colour palette for all; returns the number of frames."""
    from PIL import Image

    it = iter(frames)
    first = next(it)
    shape = first.shape
    palette = Image.fromarray(first).quantize(colors=128, dither=Image.Dither.NONE)
    count = 1

    def rest() -> Iterator[Any]:
        nonlocal count
        for f in it:
            if f.shape != shape:
                raise ValueError(f"frame {count} has shape {f.shape}, the first {shape}")
            count += 1
            yield Image.fromarray(f).quantize(palette=palette, dither=Image.Dither.NONE)

    palette.save(path, save_all=True, append_images=rest(), duration=round(1000 * frame_s), loop=0, disposal=1)
    return count


def main(argv: list[str] | None = None) -> Path:
    args = cli.parse(build_parser(), argv)
    if not args.seconds > 0:
        raise ValueError(f"--seconds must be positive, got {args.seconds}")
    if not args.fps > 0:
        raise ValueError(f"--fps must be positive, got {args.fps}")
    if args.size < 64:
        raise ValueError(f"--size must be at least 64 pixels, got {args.size}")
    if args.out is None:
        stamp = _dt.datetime.now(_dt.UTC).strftime("%Y%m%d-%H%M%S")
        out = Path("videos") / f"side_by_side-{stamp}.gif"
    else:
        out = Path(args.out)
        if out.suffix.lower() != ".gif":
            raise ValueError(f"--out must end in .gif, got {args.out!r}")
    if out.exists():
        raise FileExistsError(f"{out} already exists; refusing to overwrite it")
    config, policies = _policies(args)
    frame_s = frame_interval(config.dt, args.fps) * config.dt
    out.parent.mkdir(parents=True, exist_ok=True)
    c0 = time.process_time()
    n = write_gif(record(config, policies, args.seconds, args.fps, args.seed, args.size), out, frame_s)
    cpu = time.process_time() - c0
    print(
        f"{out}: {n} frames, {(n - 1) * frame_s:g} s simulated, one frame per {frame_s:g} s of simulated time "
        f"shown for {frame_s:g} s (real time), {2 * args.size}x{args.size} px; {cpu:.1f} s of CPU to simulate, "
        "draw and encode"
    )
    return out


if __name__ == "__main__":
    cli.run(main)

"""What PPO and SAC training share: argument checks, the run set-up, the callbacks and the final save.

:func:`prepare` checks the arguments, builds the training and evaluation stacks (:func:`train.common.build_env`)
and only then creates the run folder (:mod:`train.common`); :func:`callbacks` gives the atomic checkpoints,
the wall-time stop, the periodic evaluation and the TensorBoard synchronisation metrics; :func:`finish`
writes ``final_model.zip`` and ``timing.txt``.
"""

from __future__ import annotations

import functools
import time
from pathlib import Path

import numpy as np

from . import checks, common
from .atomic import save_atomic, write_atomic
from .evaluate import EVAL_CALLBACK_OFFSET


def check_args(args) -> None:
    """Every argument check that needs no environment (:func:`train.checks.validate_args`, then the scenario and
    its overrides); ``ValueError`` listing the bad flags, a usage error on the command line."""
    checks.validate_args(args)
    if getattr(args, "resume", None) is None:
        common.make_config(args.scenario, args.override)  # unknown scenario, bad override values


def prepare(args, algo: str):
    """Config, run folder, train and eval envs (shared by PPO and SAC)."""
    check_args(args)  # every flag (incl. the training seed, train.evaluate), before any folder
    resumed_from = None
    if args.resume is not None:
        # the resumed run keeps the original settings; only the budget and bookkeeping change
        conflicts = checks.resume_conflicts(args, common.read_config_json(args.resume)["args"])
        if conflicts:
            raise ValueError(
                f"--resume {args.resume!r} continues that run with its own settings; these flags disagree "
                "with it (drop them, or start a new run):\n  " + "\n  ".join(conflicts)
            )
        args, config = common.resumed_args(args, algo, set(checks.RESUME_MAY_CHANGE))
        ckpt, vn, n_done = common.latest_checkpoint(args.resume)
        res_rec = common.read_config_json(args.resume).get("residual_params")
        resumed_from = {"run_dir": str(args.resume), "checkpoint": str(ckpt), "timesteps": n_done}
    else:
        config = common.make_config(args.scenario, args.override)
        ckpt = vn = None
        res_rec = common.residual_params(getattr(args, "residual", None), args.scenario)
    eval_config = config.replace(**common.parse_overrides(args.eval_override)) if args.eval_override else config
    if args.run_dir is not None and Path(args.run_dir).exists():  # before building anything
        raise FileExistsError(f"run folder {args.run_dir!r} already exists; refusing to overwrite it")
    common.set_torch_threads(args.torch_threads)
    run_stack = functools.partial(  # the run's wrapper stack, the same for training and evaluation
        common.build_env,
        frame_stack=args.frame_stack,
        normalize_reward=args.normalize_reward,
        normalize_obs=args.normalize_obs,
        gamma=getattr(args, "gamma", 0.99),
        frame_diff=args.frame_diff,
        action_scale=args.action_scale,
        error_scaling=common.error_scaling_of(vars(args)),
        residual=getattr(args, "residual", None),
        scenario=getattr(args, "scenario", None),
        residual_recorded=res_rec,
    )
    env = run_stack(config, args.n_copies, args.seed, vecnormalize_path=vn)
    eval_env = run_stack(eval_config, args.eval_copies, args.seed + EVAL_CALLBACK_OFFSET, training=False)
    # the folder comes last, once everything that can refuse the arguments has accepted them
    run_dir = common.new_run_dir(
        args.runs_root,
        algo + ("_lstm" if getattr(args, "recurrent", False) else ""),
        args.scenario,
        args.seed,
        args.run_dir,
        overrides=args.override,
    )
    common.write_config_json(
        run_dir,
        algo,
        args,
        config,
        eval_sync_config=eval_config.to_dict(),
        resumed_from=resumed_from,
        residual_params=res_rec,
    )
    return args, config, eval_config, run_dir, env, eval_env, ckpt, resumed_from


def callbacks(args, run_dir: Path, env, eval_env, n_agents: int):
    """Atomic checkpoints, the wall-time stop, periodic evaluation (best model saved atomically) and the
    synchronisation metrics of :mod:`train.tb_metrics`."""
    from stable_baselines3.common.callbacks import BaseCallback, CheckpointCallback, EvalCallback

    class SaveBestAtomically(BaseCallback):
        """On a new best evaluation: best_vecnormalize.pkl, then best_model.zip, each atomically."""

        def _on_step(self) -> bool:
            vn = self.model.get_vec_normalize_env()
            if vn is not None:
                save_atomic(run_dir / "best_vecnormalize.pkl", vn.save)
            save_atomic(run_dir / "best_model.zip", self.model.save)
            return True

    class AtomicCheckpointCallback(CheckpointCallback):
        """CheckpointCallback whose files appear complete or not at all (VecNormalize first, so a
        checkpoint zip never lacks its statistics)."""

        def _on_step(self) -> bool:
            if self.n_calls % self.save_freq == 0:
                vn = self.model.get_vec_normalize_env()
                if self.save_vecnormalize and vn is not None:
                    save_atomic(self._checkpoint_path("vecnormalize_", extension="pkl"), vn.save)
                save_atomic(self._checkpoint_path(extension="zip"), self.model.save)
            return True

    class StopOnWallTime(BaseCallback):
        def __init__(self, seconds: float):
            super().__init__()
            self.deadline = time.time() + seconds

        def _on_step(self) -> bool:
            return time.time() < self.deadline

    class SaveEvaluationsAtomically(BaseCallback):
        """After each evaluation: eval/evaluations.npz (EvalCallback's arrays) written atomically; SB3's
        own non-atomic copy goes to a scratch name that nothing reads and is removed."""

        def _on_step(self) -> bool:
            ev = self.parent
            save_atomic(
                run_dir / "eval" / "evaluations.npz",
                lambda tmp: np.savez(
                    tmp,
                    timesteps=ev.evaluations_timesteps,
                    results=ev.evaluations_results,
                    ep_lengths=ev.evaluations_length,
                ),
            )
            Path(ev.log_path + ".npz").unlink(missing_ok=True)
            return True

    n_slots = env.num_envs
    cbs = [
        AtomicCheckpointCallback(
            save_freq=max(args.checkpoint_freq // n_slots, 1),
            save_path=str(run_dir / "checkpoints"),
            name_prefix="ckpt",
            save_vecnormalize=True,
        )
    ]
    if getattr(args, "max_minutes", 0.0) > 0:
        cbs.append(StopOnWallTime(60.0 * args.max_minutes))
    if args.eval_freq > 0:
        cbs.append(
            EvalCallback(
                eval_env,
                n_eval_episodes=eval_env.num_envs,
                eval_freq=max(args.eval_freq // n_slots, 1),
                log_path=str(run_dir / "eval"),
                best_model_save_path=None,  # saved by SaveBestAtomically
                deterministic=True,
                callback_on_new_best=SaveBestAtomically(),
                callback_after_eval=SaveEvaluationsAtomically(),
                verbose=0,
            )
        )
        cbs[-1].log_path = str(run_dir / "eval" / ".evaluations_scratch")  # see SaveEvaluationsAtomically
    from .tb_metrics import sync_metric_callbacks

    cbs += sync_metric_callbacks(env, eval_env if args.eval_freq > 0 else None)
    return cbs


def finish(model, run_dir: Path, args, t0: float, steps_before: int, algo: str) -> Path:
    """Save the final model (and its VecNormalize statistics) and ``timing.txt``; returns the run folder."""
    vn = model.get_vec_normalize_env()
    if vn is not None:
        save_atomic(run_dir / "vecnormalize.pkl", vn.save, overwrite=False)
    save_atomic(run_dir / "final_model.zip", model.save, overwrite=False)
    wall = time.time() - t0
    cpu = time.process_time()
    done = model.num_timesteps - steps_before
    text = f"wall_s {wall:.1f}\ncpu_s {cpu:.1f}\nagent_steps {done}\nagent_steps_per_s {done / max(wall, 1e-9):.0f}\n"
    write_atomic(run_dir / "timing.txt", lambda fh: fh.write(text), overwrite=False)
    print(f"[{algo}] run folder: {run_dir} ({done} agent-steps in {wall:.0f} s)")
    return run_dir

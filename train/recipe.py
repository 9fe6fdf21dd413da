"""What PPO and SAC training share: argument checks, the run set-up, the callbacks, learning and the final save.

:func:`prepare` checks the arguments, builds the training and evaluation stacks (:func:`train.common.build_env`)
and only then creates the run folder (:mod:`train.common`); with ``--resume RUN`` (or ``RUN::best|final|
pretrained``) it continues that run's newest checkpoint (or the named model) to ``--total-timesteps``, by default
the budget the run recorded, and says from which file and step. :func:`callbacks` gives the atomic checkpoints,
the wall-time stop, the periodic evaluation and the TensorBoard synchronisation metrics; :func:`learn` runs
``model.learn`` with a progress bar on a terminal and progress lines otherwise, and on Ctrl-C saves a checkpoint
and raises :class:`train.cli.Interrupted` saying how to resume; :func:`finish` writes ``final_model.zip`` and
``timing.txt``.
"""

from __future__ import annotations

import dataclasses
import functools
import sys
import time
from pathlib import Path

import numpy as np

from . import checks, cli, common
from .atomic import save_atomic, write_atomic
from .evaluate import EVAL_CALLBACK_OFFSET


def check_args(args) -> None:
    """Every argument check that needs no environment (:func:`train.checks.validate_args`, then the scenario and
    its overrides); ``ValueError`` listing the bad flags, a usage error on the command line."""
    checks.validate_args(args)
    if getattr(args, "resume", None) is None:
        common.make_config(args.scenario, args.override)  # unknown scenario, bad override values


def resume_point(run: str, which: str | None) -> tuple[Path, Path | None, int]:
    """Where ``--resume RUN[::which]`` starts: (model zip, VecNormalize statistics or None, agent-steps done);
    ``which`` None: the newest loadable checkpoint (:func:`train.common.latest_checkpoint`, which skips a corrupt
    one with a warning), else that model (:func:`train.common.model_files`)."""
    if which is None:
        return common.latest_checkpoint(run)
    model, vn = common.model_files(run, which)
    return model, vn, common.checkpoint_timesteps(model) or 0


def prepare(args, algo: str, default_budget: int):
    """Config, run folder, train and eval envs (shared by PPO and SAC); ``args.total_timesteps`` None becomes the
    resumed run's recorded budget, or ``default_budget``."""
    check_args(args)  # every flag (incl. the training seed, train.evaluate), before any folder
    resumed_from = None
    if args.resume is not None:
        # the resumed run keeps the original settings; only the budget and bookkeeping change
        run, which = common.model_spec(args.resume)
        saved = common.read_config_json(run)["args"]
        conflicts = checks.resume_conflicts(args, saved)
        if conflicts:
            raise ValueError(
                f"--resume {args.resume!r} continues that run with its own settings; these flags disagree "
                "with it (drop them, or start a new run):\n  " + "\n  ".join(conflicts)
            )
        args, config = common.resumed_args(args, algo, set(checks.RESUME_MAY_CHANGE), run_dir=run)
        ckpt, vn, n_done = resume_point(run, which)
        budget = args.total_timesteps if args.total_timesteps is not None else saved.get("total_timesteps")
        budget = int(budget if budget is not None else default_budget)
        if budget <= n_done:
            raise ValueError(
                f"--resume {args.resume!r}: {ckpt} is at {n_done:,} agent-steps, the budget is {budget:,} "
                f"({'--total-timesteps' if args.total_timesteps is not None else 'the run recorded it'}); give "
                f"--total-timesteps above {n_done} to train further"
            )
        args = dataclasses.replace(args, total_timesteps=budget)
        res_rec = common.read_config_json(run).get("residual_params")
        resumed_from = {"run_dir": str(run), "checkpoint": str(ckpt), "timesteps": n_done, "model": which or "latest"}
    else:
        if args.total_timesteps is None:
            args = dataclasses.replace(args, total_timesteps=int(default_budget))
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
    if resumed_from is not None:
        print(
            f"[{algo}] resuming {resumed_from['run_dir']} from {ckpt} at {resumed_from['timesteps']:,} agent-steps; "
            f"training to {args.total_timesteps:,} agent-steps in {run_dir}",
            flush=True,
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


def progress_lines(every: int, total: int, algo: str, cbs: list):
    """A callback printing one line every ``every`` agent-steps: the step count out of ``total``, the agent-steps
    per second since the start, and the last periodic evaluation of the ``EvalCallback`` in ``cbs`` (mean return;
    success at 1 deg and the final error from its :mod:`train.tb_metrics` callback). What a log gets when the
    output is not a terminal."""
    from stable_baselines3.common.callbacks import BaseCallback, EvalCallback

    from .tb_metrics import SyncMetricsCallback

    class ProgressLines(BaseCallback):
        def __init__(self) -> None:
            super().__init__()
            self.evaluation = next((c for c in cbs if isinstance(c, EvalCallback)), None)
            self.sync_eval = next(
                (c for c in cbs if isinstance(c, SyncMetricsCallback) and c.prefix == "sync_eval"), None
            )

        def _on_training_start(self) -> None:
            self.t0, self.n0 = time.time(), self.num_timesteps
            self.next = (self.num_timesteps // every + 1) * every

        def _on_step(self) -> bool:
            if self.num_timesteps >= self.next:
                self.next = (self.num_timesteps // every + 1) * every
                print(self.line(), flush=True)
            return True

        def line(self) -> str:
            n = self.num_timesteps
            rate = (n - self.n0) / max(time.time() - self.t0, 1e-9)
            text = f"[{algo}] {n:,}/{total:,} agent-steps ({100 * n / max(total, 1):.0f}%), {rate:,.0f} agent-steps/s"
            ev = self.evaluation
            if ev is not None and ev.evaluations_timesteps:
                text += f"; eval at {ev.evaluations_timesteps[-1]:,}: return {ev.last_mean_reward:.3g}"
                s = self.sync_eval.last_summary if self.sync_eval is not None else {}
                if "success_1deg" in s:
                    text += f", success 1 deg {100 * s['success_1deg']:.0f}%"
                if "final_error_deg" in s:
                    text += f", final error {s['final_error_deg']:.3g} deg"
            return text

    return ProgressLines()


INTERRUPT_CHECKPOINT = "ckpt_{n}_steps.zip"
"""The checkpoint Ctrl-C leaves (the periodic checkpoints' name, so ``--resume RUN`` picks it up)."""


def save_checkpoint(model, run_dir: Path) -> Path:
    """A checkpoint at the model's step count in ``RUN/checkpoints`` (VecNormalize statistics first), atomically."""
    ck = run_dir / "checkpoints"
    ck.mkdir(parents=True, exist_ok=True)
    n = model.num_timesteps
    vn = model.get_vec_normalize_env()
    if vn is not None:
        save_atomic(ck / f"ckpt_vecnormalize_{n}_steps.pkl", vn.save)
    return save_atomic(ck / INTERRUPT_CHECKPOINT.format(n=n), model.save)


def learn(model, args, run_dir: Path, algo: str, remaining: int, cbs: list, reset: bool) -> None:
    """``model.learn`` for ``remaining`` agent-steps: SB3's progress bar when ``--progress-bar`` and stdout is a
    terminal, else a progress line every ``--progress-every`` agent-steps (:func:`progress_lines`). Ctrl-C saves a
    checkpoint (:func:`save_checkpoint`) and raises :class:`train.cli.Interrupted` naming it and the command that
    resumes the run."""
    bar = bool(args.progress_bar) and sys.stdout.isatty()
    cbs = list(cbs)
    every = int(getattr(args, "progress_every", 0) or 0)
    if not bar and every > 0:
        cbs.append(progress_lines(every, int(args.total_timesteps), algo, cbs))
    try:
        model.learn(
            total_timesteps=remaining, callback=cbs, progress_bar=bar, reset_num_timesteps=reset, tb_log_name=algo
        )
    except KeyboardInterrupt:
        path = save_checkpoint(model, run_dir)
        raise cli.Interrupted(
            f"stopped at {model.num_timesteps:,} agent-steps; checkpoint saved to {path}; resume with: "
            f"python -m train.{algo} --resume {run_dir}"
        ) from None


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

"""Behaviour cloning with DAgger from an analytic expert, as a warm start for PPO (``train.ppo --pretrain``).

The expert (``--pretrain``, :data:`EXPERTS`) is velocity-free: it reads the same observation rows as the
policy, is precise (1e-6 deg without noise) and cheap:

- ``diff``: velocity-free by differentiation (``baselines.DifferentiatedRateController``) with its default
  gains (the paper's ``k_Q``, ``k_w = 0.03``): precise but slow (about 10 s to 1 deg on the default scenario);
- ``diff_tuned``: the same law (raw difference, ``baselines.tuned`` law ``diff_raw``) with the gains tuned for
  the training scenario, ``baselines.tuned.tuned_params("diff_raw", scenario)``;
- ``slew_tuned``: the saturation-aware slew law (``baselines.saturated``, law ``slew``) with its tuned gains.

A tuned expert needs a tuned entry for the run's named scenario (``python -m train.tune_gains``); the run
refuses to start without one and writes the expert's parameters to ``RUN/pretrain.json``. A tuned law
asks for more torque per unit error than the default ``--error-gain 0.2`` gives the policy (its targets
clip at 1 on about 17% of the tuned ``diff_raw`` law's samples of the default scenario, 0.8% at gain 1):
pair it with ``--error-gain 1`` or more. The expert runs on the
simulator's raw observations; the policy learns on the error-scaled features of its own training stack
(:mod:`train.features`), with targets ``clip(a_expert / (gain * min(s, scale_cap)), -1, 1)``, the expert's
action in the policy's units, so one MSE weighs every scale alike.

**Settled samples** (``--pretrain-min-scale``, off by default). A fast expert spends most of an episode
settled: under the tuned ``diff_raw`` law of the default scenario the median error is 2e-4 deg at 5 s and
1e-14 deg at 20 s, far below what the float32 observations resolve (about 1e-7 in a unit vector, so the
rate parts of the frame difference are mostly quantisation noise below an error scale of about 1e-5). Such
samples pair noise features with targets near zero. ``min_scale`` leaves out the samples of a smaller error
scale (below ``10**level_low`` = 1e-2 the features are scale-free, so the samples above ``min_scale`` still
teach the settled regime). Measured on the default scenario (seed 1, gain 1, 100 held-out episodes): it did
not help the clone of the tuned law (72% / 49% at 1 / 0.1 deg with every sample; 59% / 17% with
``min_scale`` 1e-3, 49% / 34% with 1e-4), since it also leaves out about 90% of the expert-driven round.

Round 0 is driven by the expert; each later round is driven by the current policy (deterministic mean)
and labelled by the expert (DAgger, Ross et al. 2011), so the clone also learns to recover from its own
mistakes. The data of every round is kept. Then PPO starts from the cloned actor.

A policy pretrained this way is not learned from reward alone: the comparison labels it with its
``pretrain`` setting.
"""

from __future__ import annotations

from typing import Any

import numpy as np

EXPERTS = ("diff", "diff_tuned", "slew_tuned")
"""The demonstrators ``--pretrain`` accepts (module docstring)."""

TUNED_EXPERTS = {"diff_tuned": "diff_raw", "slew_tuned": "slew"}
"""Expert name -> the :mod:`baselines.tuned` law it runs with the training scenario's tuned gains."""


def expert_params(name: str, scenario: str | None, flag: str = "--pretrain") -> tuple[str, dict[str, float]]:
    """The :mod:`baselines.tuned` law and parameters of expert ``name`` for named scenario ``scenario``:
    ``("diff_raw", {})`` (the law's default gains) for ``diff``; the tuned gains for ``diff_tuned`` / ``slew_tuned``
    (also the tuned bases of ``--residual``: ``flag`` names the option in the errors).

    Raises ``ValueError`` naming the expert, the law and the scenario when no tuned entry exists."""
    if name not in EXPERTS:
        raise ValueError(f"{flag} must be one of {EXPERTS} (or omitted), got {name!r}")
    if name not in TUNED_EXPERTS:
        return "diff_raw", {}
    from baselines.tuned import TUNED_FILE, tuned_params

    law = TUNED_EXPERTS[name]
    params = None if scenario is None else tuned_params(law, scenario)
    if params is None:
        raise ValueError(
            f"{flag} {name!r} needs the gains of law {law!r} tuned for scenario {scenario!r}, and "
            f"{TUNED_FILE.name} has none (python -m train.tune_gains --scenarios {scenario} --laws {law})"
        )
    return law, params


def _expert(name: str, config: Any, n_envs: int, scenario: str | None = None):
    """Expert ``name`` (:data:`EXPERTS`) on ``config`` for ``n_envs`` copies; ``scenario`` names the tuned
    gains of a tuned expert."""
    law, params = expert_params(name, scenario)
    if name not in TUNED_EXPERTS:  # the untuned expert, built exactly as before the tuned ones existed
        from baselines import DifferentiatedRateController

        return DifferentiatedRateController(config, n_envs=n_envs)
    from baselines.tuned import make_law

    return make_law(law, config, params, n_envs=n_envs)


def collect(
    model: Any, env: Any, expert: Any, steps: int, use_policy: bool, min_scale: float = 0.0
) -> tuple[np.ndarray, np.ndarray]:
    """``steps`` control periods of ``env`` (an error-scaled training stack) driven by the expert or by the
    policy's mean; returns (features (n, F), expert targets (n, 3)) of the ``n <= steps * slots`` samples
    whose error scale is at least ``min_scale`` (all with the default 0)."""
    es_env = _find(env, "VecErrorScaling")
    sim = env.unwrapped.sim
    B, N = sim.n_envs, sim.n_agents
    obs = env.reset()
    expert.reset()
    feats, targets = [], []
    for _ in range(steps):
        a_exp = expert.act_batch(sim.obs).reshape(B * N, 3)
        scale = np.minimum(es_env._scale, es_env.params.scale_cap)
        target = np.clip(a_exp / (es_env.params.gain * scale[:, None]), -1.0, 1.0)
        keep = es_env._scale >= min_scale
        feats.append(obs[keep])
        targets.append(target[keep].astype(np.float32))
        if use_policy:
            act, _ = model.predict(obs, deterministic=True)
        else:
            act = target  # the expert's own action where the target is not clipped
        obs, _, done, _ = env.step(act)
        if done.any():
            expert.reset(np.flatnonzero(done.reshape(B, N).any(axis=1)))
    return np.concatenate(feats), np.concatenate(targets)


def _find(env: Any, cls_name: str) -> Any:
    e = env
    while e is not None:
        if type(e).__name__ == cls_name:
            return e
        e = getattr(e, "venv", None)
    raise ValueError(f"--pretrain needs {cls_name} in the training stack (use --error-scaling)")


def fit(model: Any, x: np.ndarray, y: np.ndarray, epochs: int, batch: int = 4096, lr: float = 1e-3, seed: int = 0):
    """Fit the actor's mean (mlp_extractor + action_net of an SB3 ActorCriticPolicy) to ``y`` by MSE."""
    import torch

    pol = model.policy
    params = list(pol.mlp_extractor.policy_net.parameters()) + list(pol.action_net.parameters())
    if pol.features_extractor is not None:
        params += list(pol.features_extractor.parameters())
    opt = torch.optim.Adam(params, lr=lr)
    xt, yt = torch.as_tensor(x), torch.as_tensor(y)
    g = torch.Generator().manual_seed(seed)
    loss = torch.tensor(float("nan"))
    for _ in range(epochs):
        perm = torch.randperm(len(xt), generator=g)
        for k in range(0, len(xt), batch):
            idx = perm[k : k + batch]
            feats = pol.extract_features(xt[idx], pol.pi_features_extractor)
            mean = pol.action_net(pol.mlp_extractor.forward_actor(feats))
            loss = torch.mean((mean - yt[idx]) ** 2)
            opt.zero_grad()
            loss.backward()
            opt.step()
    return float(loss.detach())


def pretrain(
    model: Any,
    env: Any,
    config: Any,
    expert: str,
    rounds: int,
    steps: int,
    epochs: int,
    seed: int,
    scenario: str | None = None,
    min_scale: float = 0.0,
) -> list:
    """Behaviour cloning (round 0) then ``rounds - 1`` DAgger rounds; returns the loss after each round.
    ``scenario``: the named training scenario whose tuned gains a tuned expert uses; ``min_scale``: samples
    of a smaller error scale are left out (see the module docstring)."""
    sim = env.unwrapped.sim
    exp = _expert(expert, config, sim.n_envs, scenario)
    xs, ys, losses = [], [], []
    for r in range(rounds):
        x, y = collect(model, env, exp, steps, use_policy=r > 0, min_scale=min_scale)
        xs.append(x)
        ys.append(y)
        losses.append(fit(model, np.concatenate(xs), np.concatenate(ys), epochs, seed=seed + r))
        print(f"[pretrain] round {r}: {sum(len(v) for v in xs)} samples, mse {losses[-1]:.2e}", flush=True)
    return losses

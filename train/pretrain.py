"""Behaviour cloning with DAgger from an analytic expert, as a warm start for PPO (``train.ppo --pretrain``).

The expert is velocity-free by differentiation (``baselines.DifferentiatedRateController``): it reads
the same observation rows as the policy, is precise (1e-6 deg without noise) and cheap. It runs on the
simulator's raw observations; the policy learns on the error-scaled features of its own training stack
(:mod:`train.features`), with targets ``clip(a_expert / (gain * min(s, scale_cap)), -1, 1)``, the expert's
action in the policy's units, so one MSE weighs every scale alike.

Round 0 is driven by the expert; each later round is driven by the current policy (deterministic mean)
and labelled by the expert (DAgger, Ross et al. 2011), so the clone also learns to recover from its own
mistakes. The data of every round is kept. Then PPO starts from the cloned actor.

A policy pretrained this way is not learned from reward alone: the comparison labels it with its
``pretrain`` setting.
"""

from __future__ import annotations

from typing import Any

import numpy as np

EXPERTS = ("diff",)


def _expert(name: str, config: Any, n_envs: int):
    if name not in EXPERTS:
        raise ValueError(f"--pretrain must be one of {EXPERTS} (or omitted), got {name!r}")
    from baselines import DifferentiatedRateController

    return DifferentiatedRateController(config, n_envs=n_envs)


def collect(model: Any, env: Any, expert: Any, steps: int, use_policy: bool) -> tuple[np.ndarray, np.ndarray]:
    """``steps`` control periods of ``env`` (an error-scaled training stack) driven by the expert or by the
    policy's mean; returns (features (steps * slots, F), expert targets (steps * slots, 3))."""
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
        feats.append(obs.copy())
        targets.append(target.astype(np.float32))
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


def pretrain(model: Any, env: Any, config: Any, expert: str, rounds: int, steps: int, epochs: int, seed: int) -> list:
    """Behaviour cloning (round 0) then ``rounds - 1`` DAgger rounds; returns the loss after each round."""
    sim = env.unwrapped.sim
    exp = _expert(expert, config, sim.n_envs)
    xs, ys, losses = [], [], []
    for r in range(rounds):
        x, y = collect(model, env, exp, steps, use_policy=r > 0)
        xs.append(x)
        ys.append(y)
        losses.append(fit(model, np.concatenate(xs), np.concatenate(ys), epochs, seed=seed + r))
        print(f"[pretrain] round {r}: {sum(len(v) for v in xs)} samples, mse {losses[-1]:.2e}", flush=True)
    return losses

"""PPO with an anchor toward its starting policy: ``loss += c * KL(pi_start || pi)`` on the rollout states.

``train.ppo --anchor-coef C`` (C > 0) trains :class:`AnchoredPPO`: SB3's PPO loss (clipped surrogate,
value and entropy terms) plus ``C`` times the mean over each minibatch's observations of the KL divergence

    KL(pi_0(.|o) || pi(.|o)) = sum_k [ log(sigma_k / sigma_0k) + (sigma_0k^2 + (mu_0k - mu_k)^2) / (2 sigma_k^2) - 1/2 ]

between the diagonal Gaussians of the frozen starting policy ``pi_0`` (the behaviour-cloned policy of
``--pretrain``) and the current one, per agent-step, in the policy's action units. Plain PPO fine-tuning
of a clone loses its precision near the desired set (the 10 s training episodes rarely visit it and the
return barely pays for it), while the anchor keeps the policy there unless the advantage pays to move;
the cost is one extra forward pass of the frozen actor per minibatch.

The anchor is not saved in the model zip: a resumed run takes it again from its ``pretrained_model.zip``
(or, without one, from the checkpoint it resumes).
"""

from __future__ import annotations

import copy
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3 import PPO
from stable_baselines3.common.utils import explained_variance
from torch.nn import functional as F


def anchor_kl(anchor: Any, policy: Any, obs: th.Tensor) -> th.Tensor:
    """Mean over ``obs`` (B, F) of ``KL(anchor(.|o) || policy(.|o))`` summed over the action dimensions;
    ``anchor`` and ``policy`` are SB3 ``ActorCriticPolicy`` objects with diagonal Gaussian actions, the
    anchor's side without gradient."""
    with th.no_grad():
        p0 = anchor.get_distribution(obs).distribution
    p = policy.get_distribution(obs).distribution
    return th.distributions.kl_divergence(p0, p).sum(dim=-1).mean()


class AnchoredPPO(PPO):
    """SB3 PPO whose loss adds ``anchor_coef * KL(pi_anchor || pi)`` (module docstring).

    Set the anchor with :meth:`set_anchor` before ``learn``; with ``anchor_coef = 0`` or no anchor the
    update is SB3's PPO. ``train/anchor_kl`` is logged beside SB3's scalars.
    """

    anchor_coef: float = 0.0
    anchor_policy: Any = None

    def set_anchor(self, policy: Any, coef: float) -> None:
        """Anchor to a frozen copy of ``policy`` (an ``ActorCriticPolicy`` like ``self.policy``) with weight
        ``coef`` (>= 0)."""
        if not (isinstance(coef, (int, float)) and np.isfinite(coef) and coef >= 0):
            raise ValueError(f"anchor coefficient must be a finite number >= 0, got {coef!r}")
        frozen = copy.deepcopy(policy)
        frozen.set_training_mode(False)
        for p in frozen.parameters():
            p.requires_grad_(False)
        self.anchor_policy, self.anchor_coef = frozen, float(coef)

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "anchor_policy", "anchor_coef"]

    def train(self) -> None:
        """SB3 2.x ``PPO.train`` with the anchor term added to the loss (the rest unchanged)."""
        self.policy.set_training_mode(True)
        self._update_learning_rate(self.policy.optimizer)
        clip_range = self.clip_range(self._current_progress_remaining)  # type: ignore[operator]
        if self.clip_range_vf is not None:
            clip_range_vf = self.clip_range_vf(self._current_progress_remaining)  # type: ignore[operator]
        anchored = self.anchor_policy is not None and self.anchor_coef > 0
        entropy_losses, pg_losses, value_losses, clip_fractions, anchor_kls = [], [], [], [], []
        approx_kl_divs: list[float] = []
        continue_training = True
        loss = th.tensor(float("nan"))
        for _epoch in range(self.n_epochs):
            approx_kl_divs = []
            for rollout_data in self.rollout_buffer.get(self.batch_size):
                actions = rollout_data.actions
                if isinstance(self.action_space, spaces.Discrete):
                    actions = rollout_data.actions.long().flatten()
                values, log_prob, entropy = self.policy.evaluate_actions(rollout_data.observations, actions)
                values = values.flatten()
                advantages = rollout_data.advantages
                if self.normalize_advantage and len(advantages) > 1:
                    advantages = (advantages - advantages.mean()) / (advantages.std() + 1e-8)
                ratio = th.exp(log_prob - rollout_data.old_log_prob)
                policy_loss_1 = advantages * ratio
                policy_loss_2 = advantages * th.clamp(ratio, 1 - clip_range, 1 + clip_range)
                policy_loss = -th.min(policy_loss_1, policy_loss_2).mean()
                pg_losses.append(policy_loss.item())
                clip_fractions.append(th.mean((th.abs(ratio - 1) > clip_range).float()).item())
                if self.clip_range_vf is None:
                    values_pred = values
                else:
                    values_pred = rollout_data.old_values + th.clamp(
                        values - rollout_data.old_values, -clip_range_vf, clip_range_vf
                    )
                value_loss = F.mse_loss(rollout_data.returns, values_pred)
                value_losses.append(value_loss.item())
                entropy_loss = -th.mean(-log_prob) if entropy is None else -th.mean(entropy)
                entropy_losses.append(entropy_loss.item())
                loss = policy_loss + self.ent_coef * entropy_loss + self.vf_coef * value_loss
                if anchored:
                    kl = anchor_kl(self.anchor_policy, self.policy, rollout_data.observations)
                    anchor_kls.append(kl.item())
                    loss = loss + self.anchor_coef * kl
                with th.no_grad():
                    log_ratio = log_prob - rollout_data.old_log_prob
                    approx_kl_div = th.mean((th.exp(log_ratio) - 1) - log_ratio).cpu().numpy()
                    approx_kl_divs.append(approx_kl_div)
                if self.target_kl is not None and approx_kl_div > 1.5 * self.target_kl:
                    continue_training = False
                    break
                self.policy.optimizer.zero_grad()
                loss.backward()
                th.nn.utils.clip_grad_norm_(self.policy.parameters(), self.max_grad_norm)
                self.policy.optimizer.step()
            self._n_updates += 1
            if not continue_training:
                break
        explained_var = explained_variance(self.rollout_buffer.values.flatten(), self.rollout_buffer.returns.flatten())
        self.logger.record("train/entropy_loss", np.mean(entropy_losses))
        self.logger.record("train/policy_gradient_loss", np.mean(pg_losses))
        self.logger.record("train/value_loss", np.mean(value_losses))
        self.logger.record("train/approx_kl", np.mean(approx_kl_divs))
        self.logger.record("train/clip_fraction", np.mean(clip_fractions))
        self.logger.record("train/loss", loss.item())
        self.logger.record("train/explained_variance", explained_var)
        if anchor_kls:
            self.logger.record("train/anchor_kl", np.mean(anchor_kls))
        if hasattr(self.policy, "log_std"):
            self.logger.record("train/std", th.exp(self.policy.log_std).mean().item())
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        self.logger.record("train/clip_range", clip_range)
        if self.clip_range_vf is not None:
            self.logger.record("train/clip_range_vf", clip_range_vf)

"""TorchRL MAPPO (critic on the global state) or IPPO (critic on each agent's observation), shared weights.

``python -m train.torchrl_mappo --help``; needs the ``torchrl`` extra. An example of quatsync in TorchRL
(the batched :class:`train.torchrl_env.QuatSyncTorchEnv`: ``--n-envs`` copies stepped by one simulator),
written after TorchRL's multi-agent PPO tutorial: one policy network shared by all agents (a ``MultiAgentMLP`` with
``share_params=True``, Tanh-Normal actions in [-1, 1]), a clipped PPO loss and GAE.

- ``--critic state`` (MAPPO): one MLP reads the global state ``[quat, omega]`` (7N, float32) and outputs
  the N agents' values; centralised training, decentralised execution (the actors still see only their
  own velocity-free observation).
- ``--critic local`` (IPPO): a shared per-agent MLP on the agent's own observation.

Prints one line per iteration (mean per-agent reward per control period, which is ``-dt * cost``, and the
synchronisation metrics of the collected batch: the mean edge angle and, over the episodes that ended in it,
the final error and the success rate at 1 deg, :func:`train.torchrl_env.sync_episode_metrics`) and
writes nothing unless ``--save PATH`` (a new file) is given. Frames count env-steps (one per control
period of one environment copy, N agent-steps each), as TorchRL does.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from . import cli, common
from .torchrl_env import GROUP, make_torchrl_env, sync_episode_metrics


def build_modules(env: Any, critic: str, hidden: int = 128, depth: int = 2):
    """(policy, value module) for ``env`` (a :func:`make_torchrl_env`); ``critic`` is ``state`` or ``local``."""
    import torch
    from tensordict.nn import NormalParamExtractor, TensorDictModule
    from torch import nn
    from torchrl.modules import MLP, MultiAgentMLP, ProbabilisticActor, TanhNormal

    obs_dim = env.observation_spec[GROUP, "observation"].shape[-1]
    n_agents = env.observation_spec[GROUP, "observation"].shape[-2]
    act_spec = env.full_action_spec[GROUP, "action"]
    n_act = act_spec.shape[-1]

    def shared_mlp(n_out: int) -> nn.Module:
        """One MLP applied to every agent's own observation (parameter sharing, decentralised)."""
        return MultiAgentMLP(
            n_agent_inputs=obs_dim,
            n_agent_outputs=n_out,
            n_agents=n_agents,
            centralised=False,
            share_params=True,
            depth=depth,
            num_cells=hidden,
            activation_class=nn.Tanh,
        )

    actor_net = nn.Sequential(shared_mlp(2 * n_act), NormalParamExtractor())
    actor = TensorDictModule(actor_net, in_keys=[(GROUP, "observation")], out_keys=[(GROUP, "loc"), (GROUP, "scale")])
    policy = ProbabilisticActor(
        module=actor,
        spec=act_spec,
        in_keys=[(GROUP, "loc"), (GROUP, "scale")],
        out_keys=[(GROUP, "action")],
        distribution_class=TanhNormal,
        distribution_kwargs={"low": act_spec.space.low, "high": act_spec.space.high},
        return_log_prob=True,
        log_prob_key=(GROUP, "sample_log_prob"),
    )
    if critic == "state":
        if "state" not in env.observation_spec.keys():
            raise ValueError("critic='state' needs the env's global state (make_torchrl_env(return_state=True))")
        state_dim = env.observation_spec["state"].shape[-1]

        class StateCritic(nn.Module):
            """Global state (..., 7N) -> one value per agent (..., N, 1)."""

            def __init__(self):
                super().__init__()
                self.mlp = MLP(
                    in_features=state_dim,
                    out_features=n_agents,
                    depth=depth,
                    num_cells=hidden,
                    activation_class=nn.Tanh,
                )

            def forward(self, state: torch.Tensor) -> torch.Tensor:
                return self.mlp(state).unsqueeze(-1)

        value = TensorDictModule(StateCritic(), in_keys=["state"], out_keys=[(GROUP, "state_value")])
    elif critic == "local":
        value = TensorDictModule(shared_mlp(1), in_keys=[(GROUP, "observation")], out_keys=[(GROUP, "state_value")])
    else:
        raise ValueError(f"critic must be 'state' (MAPPO) or 'local' (IPPO), got {critic!r}")
    return policy, value


def train(
    scenario: str = "default",
    overrides: list[str] | None = None,
    critic: str = "state",
    iterations: int = 10,
    frames_per_batch: int = 1000,
    n_envs: int = 1,
    num_epochs: int = 5,
    minibatch_size: int = 200,
    lr: float = 3e-4,
    gamma: float = 0.99,
    lmbda: float = 0.95,
    clip_epsilon: float = 0.2,
    entropy_coef: float = 0.0,
    seed: int = 1,
    save: str | None = None,
    verbose: bool = True,
    on_iteration: Callable[[], None] | None = None,
) -> dict[str, Any]:
    """Train; returns ``{"mean_reward": [per iteration], "sync": [per iteration: the batch's
    :func:`~train.torchrl_env.sync_episode_metrics`], "agent_steps": n, "wall_s": s, "policy": module}``."""
    import torch
    from tensordict.nn import set_composite_lp_aggregate
    from torchrl.collectors import Collector
    from torchrl.data.replay_buffers import ReplayBuffer
    from torchrl.data.replay_buffers.samplers import SamplerWithoutReplacement
    from torchrl.data.replay_buffers.storages import LazyTensorStorage
    from torchrl.objectives import ClipPPOLoss, ValueEstimators

    if save is not None and Path(save).exists():
        raise FileExistsError(f"{save!r} already exists; refusing to overwrite it")
    if iterations < 1 or frames_per_batch < 1 or n_envs < 1:
        raise ValueError(
            f"iterations, frames_per_batch and n_envs must be >= 1, got {iterations}, {frames_per_batch}, {n_envs}"
        )
    set_composite_lp_aggregate(False).set()
    torch.manual_seed(seed)
    config = common.make_config(scenario, overrides or [])
    env = make_torchrl_env(config, seed=seed, num_envs=n_envs)
    policy, value = build_modules(env, critic)
    collector = Collector(
        env, policy, frames_per_batch=frames_per_batch, total_frames=frames_per_batch * iterations, device="cpu"
    )
    buffer = ReplayBuffer(
        storage=LazyTensorStorage(frames_per_batch),
        sampler=SamplerWithoutReplacement(),
        batch_size=minibatch_size,
    )
    loss = ClipPPOLoss(
        actor_network=policy,
        critic_network=value,
        clip_epsilon=clip_epsilon,
        entropy_coeff=entropy_coef,
        normalize_advantage=False,
    )
    loss.set_keys(
        reward=env.reward_key,
        action=env.action_key,
        sample_log_prob=(GROUP, "sample_log_prob"),
        value=(GROUP, "state_value"),
        done=(GROUP, "done"),
        terminated=(GROUP, "terminated"),
    )
    loss.make_value_estimator(ValueEstimators.GAE, gamma=gamma, lmbda=lmbda)
    optim = torch.optim.Adam(loss.parameters(), lr)
    n_agents = env.observation_spec[GROUP, "observation"].shape[-2]
    t0 = time.time()
    history, sync_history = [], []
    frames = 0
    for it, data in enumerate(collector):
        with torch.no_grad():
            loss.value_estimator(
                data, params=loss.critic_network_params, target_params=loss.target_critic_network_params
            )
        flat = data.reshape(-1)
        frames += flat.numel()
        buffer.extend(flat)
        for _ in range(num_epochs):
            for _ in range(max(flat.numel() // minibatch_size, 1)):
                batch = buffer.sample()
                parts = loss(batch)
                total = parts["loss_objective"] + parts["loss_critic"] + parts["loss_entropy"]
                optim.zero_grad()
                total.backward()
                torch.nn.utils.clip_grad_norm_(loss.parameters(), 1.0)
                optim.step()
        collector.update_policy_weights_()
        if on_iteration is not None:  # e.g. a clock (benchmarks/libraries.py)
            on_iteration()
        mean_reward = float(data["next", GROUP, "reward"].mean())
        history.append(mean_reward)
        sync = sync_episode_metrics(data)
        sync_history.append(sync)
        if verbose:
            metrics = ""
            if sync:
                metrics = f", mean edge angle {sync['sync/max_edge_angle_deg']:.2f} deg"
            if sync.get("sync/episodes"):
                metrics += (
                    f", {sync['sync/episodes']:.0f} episodes ended: final error {sync['sync/final_error_deg']:.2f} deg,"
                    f" success at 1 deg {sync['sync/success_1deg']:.2f}"
                )
            print(
                f"[torchrl {critic}] it {it + 1}: {frames * n_agents} agent-steps, mean reward {mean_reward:.5f}"
                f"{metrics}, {time.time() - t0:.0f} s",
                flush=True,
            )
    collector.shutdown()
    if save is not None:
        torch.save(policy.state_dict(), save)
    wall = time.time() - t0
    return {
        "mean_reward": history,
        "sync": sync_history,
        "agent_steps": frames * n_agents,
        "wall_s": wall,
        "policy": policy,
    }


def main(argv: list[str] | None = None) -> dict[str, Any]:
    p = cli.parser(__name__, __doc__.splitlines()[0])
    p.add_argument("--scenario", default="default", help="scenario name (quatsync_env.scenarios)")
    p.add_argument("--override", nargs="*", default=[], help="SyncConfig overrides key=value, e.g. max_steps=1000")
    p.add_argument("--critic", choices=["state", "local"], default="state", help="state: MAPPO; local: IPPO")
    p.add_argument("--iterations", type=int, default=10)
    p.add_argument("--frames-per-batch", type=int, default=1000, help="env-steps collected per iteration")
    p.add_argument("--n-envs", type=int, default=1, help="environment copies, stepped together (one batched env)")
    p.add_argument("--num-epochs", type=int, default=5)
    p.add_argument("--minibatch-size", type=int, default=200, help="env-steps per minibatch")
    p.add_argument("--lr", type=float, default=3e-4)
    p.add_argument("--gamma", type=float, default=0.99)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--save", default=None, help="write the policy's state_dict here (must not exist)")
    a = cli.parse(p, argv)
    return train(
        scenario=a.scenario,
        overrides=a.override,
        critic=a.critic,
        iterations=a.iterations,
        frames_per_batch=a.frames_per_batch,
        n_envs=a.n_envs,
        num_epochs=a.num_epochs,
        minibatch_size=a.minibatch_size,
        lr=a.lr,
        gamma=a.gamma,
        seed=a.seed,
        save=a.save,
    )


if __name__ == "__main__":
    cli.run(main)

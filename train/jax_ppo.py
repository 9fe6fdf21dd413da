"""PPO with parameter sharing in one compiled JAX program (PureJaxRL style) over the twin's MARL env.

Every agent of every environment copy is an actor of one shared Gaussian MLP policy and value network
(flax/optax), as in JaxMARL's IPPO and as the SB3 recipe shares one policy over the agents' slots
(``train.vec_env``): the rollout (``jax.vmap`` of :meth:`~quatsync_env.jax.marl.QuatSyncMARLEnv.step`
over ``num_envs`` copies, ``lax.scan`` over ``num_steps``), GAE and the clipped-surrogate epochs all run
inside one ``jax.jit``. Observations are the agents' raw rows (:class:`~quatsync_env.layout.ObsLayout`);
actions are the unclipped Gaussian samples (the environment clips them to [-1, 1], as SB3 does).

Written on flax/optax rather than taken from a library: JaxMARL's baselines are scripts outside its
package (and the package does not install beside our gymnasium pin), and the update is short.
``python -m train.jax_ppo --updates 50`` trains on the default scenario and prints agent-steps/s.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax

from quatsync_env.jax.marl import QuatSyncMARLEnv
from train import cli


@dataclasses.dataclass(frozen=True)
class PPOConfig:
    """PPO settings (the SB3 recipe's defaults of ``train.ppo`` where they have one)."""

    num_envs: int = 64  # environment copies (actors = num_envs x N agents)
    num_steps: int = 64  # rollout length per update
    num_updates: int = 10
    update_epochs: int = 5
    num_minibatches: int = 4
    lr: float = 1e-4
    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip_eps: float = 0.2
    ent_coef: float = 0.0
    vf_coef: float = 0.5
    max_grad_norm: float = 0.5
    hidden: tuple[int, ...] = (128, 128)
    log_std_init: float = -1.5


class ActorCritic(nn.Module):
    """Separate tanh MLPs for the Gaussian policy's mean (state-independent log std) and the value."""

    hidden: tuple[int, ...]
    log_std_init: float

    @nn.compact
    def __call__(self, x):
        a = x
        for h in self.hidden:
            a = nn.tanh(nn.Dense(h, kernel_init=nn.initializers.orthogonal(np.sqrt(2)))(a))
        mean = nn.Dense(3, kernel_init=nn.initializers.orthogonal(0.01))(a)
        log_std = self.param("log_std", nn.initializers.constant(self.log_std_init), (3,))
        v = x
        for h in self.hidden:
            v = nn.tanh(nn.Dense(h, kernel_init=nn.initializers.orthogonal(np.sqrt(2)))(v))
        value = nn.Dense(1, kernel_init=nn.initializers.orthogonal(1.0))(v)[..., 0]
        return mean, log_std, value


def _log_prob(mean, log_std, a):
    return jnp.sum(-0.5 * ((a - mean) / jnp.exp(log_std)) ** 2 - log_std - 0.5 * jnp.log(2 * jnp.pi), axis=-1)


def init_params(env: QuatSyncMARLEnv, cfg: PPOConfig, key: Any):
    """The network's initial parameters (the same as :func:`make_train`'s for the same key)."""
    net = ActorCritic(cfg.hidden, cfg.log_std_init)
    return net.init(jax.random.split(key)[1], jnp.zeros((1, env.layout.dim)))


def make_train(env: QuatSyncMARLEnv, cfg: PPOConfig):
    """``train(key) -> {"params", "metrics"}``: ``cfg.num_updates`` PPO updates, pure and jit-able.

    Metrics per update: ``loss``, ``mean_reward`` (per agent and step), ``episode_return`` (the mean
    per-agent return of the episodes finished so far, 0 before the first)."""
    N = env.num_agents
    E = cfg.num_envs
    A = E * N
    batch = A * cfg.num_steps
    if batch % cfg.num_minibatches:
        raise ValueError(f"num_envs x agents x num_steps = {batch} is not divisible by num_minibatches")
    mb = batch // cfg.num_minibatches
    net = ActorCritic(cfg.hidden, cfg.log_std_init)
    tx = optax.chain(optax.clip_by_global_norm(cfg.max_grad_norm), optax.adam(cfg.lr, eps=1e-5))
    env_reset = jax.vmap(env.reset)
    env_step = jax.vmap(env.step)

    def flat_obs(obs):
        return env.batch_obs(obs).reshape(A, -1)

    def train(key):
        key, k_init = jax.random.split(key)
        params = init_params(env, cfg, key)
        opt_state = tx.init(params)
        obs, state = env_reset(jax.random.split(k_init, E))
        zeros = jnp.zeros((E, N))
        carry0 = (params, opt_state, state, flat_obs(obs), zeros, zeros, jnp.zeros(()), key)

        def rollout_step(c, _):
            params, state, x, ep_ret, last_ret, n_done, key = c
            key, k_act, k_env = jax.random.split(key, 3)
            mean, log_std, value = net.apply(params, x)
            action = mean + jnp.exp(log_std) * jax.random.normal(k_act, mean.shape)
            logp = _log_prob(mean, log_std, action)
            acts = action.reshape(E, N, 3)
            obs, state, rewards, dones, _ = env_step(
                jax.random.split(k_env, E), state, {a: acts[:, i] for i, a in enumerate(env.agents)}
            )
            r = jnp.stack([rewards[a] for a in env.agents], axis=-1)  # (E, N)
            d = dones["__all__"][:, None] & jnp.ones((1, N), bool)
            ep_ret = ep_ret + r
            last_ret = jnp.where(d, ep_ret, last_ret)
            n_done = n_done + jnp.sum(dones["__all__"])
            ep_ret = jnp.where(d, 0.0, ep_ret)
            tr = (x, action, logp, value, r.reshape(A), d.reshape(A))
            return (params, state, flat_obs(obs), ep_ret, last_ret, n_done, key), tr

        def update(carry, _):
            params, opt_state, state, x, ep_ret, last_ret, n_done, key = carry
            c, (xs, acts, logps, values, rews, dones) = jax.lax.scan(
                rollout_step, (params, state, x, ep_ret, last_ret, n_done, key), None, cfg.num_steps
            )
            _, state, x, ep_ret, last_ret, n_done, key = c
            _, _, last_v = net.apply(params, x)

            def gae(carry, t):
                adv, next_v = carry
                v, r, d = t
                delta = r + cfg.gamma * next_v * (1.0 - d) - v
                adv = delta + cfg.gamma * cfg.gae_lambda * (1.0 - d) * adv
                return (adv, v), adv

            _, advs = jax.lax.scan(
                gae, (jnp.zeros_like(last_v), last_v), (values, rews, dones.astype(rews.dtype)), reverse=True
            )
            targets = advs + values

            def loss_fn(params, b):
                x, a, old_logp, old_v, adv, target = b
                mean, log_std, v = net.apply(params, x)
                logp = _log_prob(mean, log_std, a)
                ratio = jnp.exp(logp - old_logp)
                adv = (adv - adv.mean()) / (adv.std() + 1e-8)
                pg = -jnp.minimum(ratio * adv, jnp.clip(ratio, 1 - cfg.clip_eps, 1 + cfg.clip_eps) * adv).mean()
                vf = 0.5 * jnp.mean((v - target) ** 2)
                ent = jnp.sum(log_std + 0.5 * jnp.log(2 * jnp.pi * jnp.e))
                return pg + cfg.vf_coef * vf - cfg.ent_coef * ent

            data = jax.tree.map(lambda z: z.reshape((batch,) + z.shape[2:]), (xs, acts, logps, values, advs, targets))

            def epoch(c, _):
                params, opt_state, key = c
                key, k = jax.random.split(key)
                perm = jax.random.permutation(k, batch)
                shuffled = jax.tree.map(lambda z: z[perm].reshape((cfg.num_minibatches, mb) + z.shape[1:]), data)

                def minibatch(c, b):
                    params, opt_state = c
                    loss, grads = jax.value_and_grad(loss_fn)(params, b)
                    updates, opt_state = tx.update(grads, opt_state, params)
                    return (optax.apply_updates(params, updates), opt_state), loss

                (params, opt_state), losses = jax.lax.scan(minibatch, (params, opt_state), shuffled)
                return (params, opt_state, key), losses

            (params, opt_state, key), losses = jax.lax.scan(epoch, (params, opt_state, key), None, cfg.update_epochs)
            metrics = {
                "loss": losses.mean(),
                "log_std": params["params"]["log_std"].mean(),
                "mean_abs_action": jnp.abs(acts).mean(),
                "mean_reward": rews.mean(),
                "episode_return": jnp.where(n_done > 0, last_ret.mean(), 0.0),
            }
            return (params, opt_state, state, x, ep_ret, last_ret, n_done, key), metrics

        carry, metrics = jax.lax.scan(update, carry0, None, cfg.num_updates)
        return {"params": carry[0], "metrics": metrics}

    return train


def agent_steps_per_update(env: QuatSyncMARLEnv, cfg: PPOConfig) -> int:
    return cfg.num_envs * env.num_agents * cfg.num_steps


def main(argv: list[str] | None = None) -> None:
    ap = cli.parser(__name__, __doc__.splitlines()[0])
    ap.add_argument("--updates", type=int, default=20)
    ap.add_argument("--num-envs", type=int, default=64)
    ap.add_argument("--seed", type=int, default=0)
    args = cli.parse(ap, argv)
    env = QuatSyncMARLEnv(include_angular_velocity=True)
    per_update = args.num_envs * env.num_agents * PPOConfig.num_steps
    cfg = PPOConfig(num_envs=args.num_envs, num_updates=args.updates, num_minibatches=max(1, per_update // 1024))
    train = jax.jit(make_train(env, cfg))
    t0 = time.perf_counter()
    out = jax.block_until_ready(train(jax.random.PRNGKey(args.seed)))
    wall = time.perf_counter() - t0
    steps = agent_steps_per_update(env, cfg) * cfg.num_updates
    ret = np.asarray(out["metrics"]["mean_reward"])
    print(f"{steps} agent-steps in {wall:.1f} s (compile included): {steps / wall:,.0f} agent-steps/s")
    print(f"mean reward per agent-step, first -> last update: {ret[0]:.4g} -> {ret[-1]:.4g}")


if __name__ == "__main__":
    cli.run(main)

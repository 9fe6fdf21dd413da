"""quatsync as a batched TorchRL environment: :class:`QuatSyncTorchEnv`, one ``EnvBase`` over ``B`` copies.

Used by :mod:`train.torchrl_mappo` and the BenchMARL task (:mod:`train.benchmarl_task`). Needs the
``torchrl`` extra. Like VMAS's TorchRL wrapper, the env has ``batch_size = (B,)`` and steps one
:class:`quatsync_env.core.Simulator` for all ``B`` copies at once (no Python loop over copies or agents).
All agents form one group ``"agents"`` (one shared policy). Keys, with their shapes:

- ``("agents", "observation")`` (B, N, obs_dim) float32: each agent's velocity-free observation
  (:class:`quatsync_env.layout.ObsLayout`);
- ``("agents", "action")`` (B, N, 3) in [-1, 1] (normalised torques, ``max_torque`` per unit);
- ``("agents", "reward")`` (B, N, 1) float32: each agent's ``-dt * cost`` (``quatsync_env.rewards``);
- ``"done"``, ``"terminated"``, ``"truncated"`` (B, 1) bool per copy, and the same per agent under
  ``"agents"`` (B, N, 1) (every agent of a copy ends with it): ``truncated`` at the horizon (``max_steps``),
  ``terminated`` when a body's rate exceeds ``config.max_rate``;
- ``"state"`` (B, 7N) float32 (if ``return_state``): ``[quat (N x 4), omega (N x 3)]`` clipped as
  :func:`quatsync_env.front_end.state_space_for`, for centralised critics (TorchRL and BenchMARL critics are
  float32: a float64 state crashes them with "expected scalar type Float but found Double");
- ``"sync"`` (B,) float32 entries, the synchronisation metrics of :mod:`train.evaluate`: every step
  ``error_deg`` (the synchronisation error [deg]) and ``max_edge_angle_deg``; at the step where a copy's
  episode ends (``done``), ``final_error_deg``, ``final_max_edge_deg``, ``success_1deg`` (1.0 or 0.0),
  ``time_to_1deg_s`` (``inf`` without success), ``saturation`` and, in leader-follower mode,
  ``final_max_angle_to_ref_deg`` (:class:`train.sync_episodes.SyncEpisodeTracker`); 0 on other steps.
  :func:`sync_episode_metrics` reads them from a collected batch.

Resets: ``reset()`` resets every copy; a ``"_reset"`` (B, 1) mask (or ``("agents", "_reset")``, any agent)
resets only those copies, which is how TorchRL's collectors and ``rollout(break_when_any_done=False)``
restart the copies that ended. Stepping a copy whose episode ended, without resetting it, raises
``ResetNeededError``. Seeding: ``set_seed(s)`` (or ``seed=s``) makes the next reset draw copy ``b`` from
``s + b``, as the other front ends do.
"""

from __future__ import annotations

from typing import Any

import gymnasium
import numpy as np
import torch
from pettingzoo.utils.wrappers import BaseParallelWrapper
from tensordict import TensorDict
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

import quatsync_env
from quatsync_env.config import SyncConfig
from quatsync_env.core import ResetNeededError, Simulator, agent_name, check_seed
from quatsync_env.front_end import global_states, state_space_for
from quatsync_env.parallel_env import observation_space_for

from .evaluate import max_edge_angle_deg, step_error_deg, sync_error_deg
from .sync_episodes import SyncEpisodeTracker

GROUP = "agents"
STEP_METRICS = ("error_deg", "max_edge_angle_deg")
"""``"sync"`` entries of every step."""
EPISODE_METRICS = ("final_error_deg", "final_max_edge_deg", "success_1deg", "time_to_1deg_s", "saturation")
"""``"sync"`` entries set at the step where a copy's episode ends (plus ``final_max_angle_to_ref_deg`` in
leader-follower mode)."""
_FLOAT32_MAX = float(np.finfo(np.float32).max)


def sync_keys(config: SyncConfig) -> tuple[str, ...]:
    """The ``"sync"`` entries of an env of this scenario."""
    lf = ("final_max_angle_to_ref_deg",) if config.leader_follower else ()
    return STEP_METRICS + EPISODE_METRICS + lf


def _check_num_envs(num_envs: Any) -> int:
    if isinstance(num_envs, (bool, np.bool_)) or not isinstance(num_envs, (int, np.integer)) or num_envs < 1:
        raise ValueError(f"num_envs must be a positive integer, got {num_envs!r}")
    return int(num_envs)


class QuatSyncTorchEnv(EnvBase):
    """``B`` copies of a quatsync scenario as one TorchRL env of ``batch_size = (B,)`` (module docstring).

    Args:
        config: the scenario.
        num_envs: number ``B`` of copies, stepped together by one ``Simulator``.
        seed: if given, ``set_seed(seed)`` (copy ``b`` draws from ``seed + b``).
        device: torch device of the tensordicts (the simulator runs on the CPU).
        return_state: add the global ``"state"``.
        threshold_deg: the desired-set threshold of ``success_1deg`` and ``time_to_1deg_s``.
    """

    batch_locked = True

    def __init__(
        self,
        config: SyncConfig,
        num_envs: int = 1,
        seed: int | None = None,
        device: Any = "cpu",
        return_state: bool = True,
        threshold_deg: float = 1.0,
    ) -> None:
        if not isinstance(config, SyncConfig):
            raise TypeError(f"config must be a SyncConfig, got {type(config).__name__}")
        B = _check_num_envs(num_envs)
        super().__init__(device=device, batch_size=torch.Size([B]))
        self.config = config
        self.sim = Simulator(config, n_envs=B)
        self.num_envs, self.n_agents = B, config.n_agents
        self.return_state = bool(return_state)
        self.group_map = {GROUP: [agent_name(i) for i in range(self.n_agents)]}
        self.tracker = SyncEpisodeTracker(B, self.n_agents, config.dt, threshold_deg)
        self._sync_keys = sync_keys(config)
        self._ended = np.zeros(B, dtype=bool)
        self._make_specs()
        if seed is not None:
            self.set_seed(check_seed(seed))

    def _make_specs(self) -> None:
        B, N = self.num_envs, self.n_agents
        dev = self.device
        f32 = torch.float32
        space = observation_space_for(self.sim)
        shape = (B, N, space.shape[0])
        low = torch.as_tensor(np.broadcast_to(space.low, shape).astype(np.float32))
        high = torch.as_tensor(np.broadcast_to(space.high, shape).astype(np.float32))
        obs = {GROUP: Composite({"observation": Bounded(low, high, shape, dtype=f32, device=dev)}, shape=(B, N))}
        if self.return_state:
            s = state_space_for(self.config, np.dtype(np.float32))
            sh = torch.as_tensor(np.broadcast_to(s.high, (B, s.shape[0])).copy())
            obs["state"] = Bounded(-sh, sh, (B, s.shape[0]), dtype=f32, device=dev)
        obs["sync"] = Composite(
            {k: Unbounded((B,), dtype=f32, device=dev) for k in self._sync_keys}, shape=(B,), device=dev
        )
        self.full_observation_spec = Composite(obs, shape=(B,), device=dev)
        self.full_action_spec = Composite(
            {GROUP: Composite({"action": Bounded(-1.0, 1.0, (B, N, 3), dtype=f32, device=dev)}, shape=(B, N))},
            shape=(B,),
            device=dev,
        )
        self.full_reward_spec = Composite(
            {GROUP: Composite({"reward": Unbounded((B, N, 1), dtype=f32, device=dev)}, shape=(B, N))},
            shape=(B,),
            device=dev,
        )

        def flags(shape: tuple[int, ...]) -> dict[str, Any]:
            return {k: Categorical(2, shape, dtype=torch.bool, device=dev) for k in ("done", "terminated", "truncated")}

        self.full_done_spec = Composite(
            {**flags((B, 1)), GROUP: Composite(flags((B, N, 1)), shape=(B, N))}, shape=(B,), device=dev
        )

    # ------------------------------------------------------------------------------
    def _set_seed(self, seed: int | None) -> None:
        self.sim.seed(check_seed(seed))

    def _reset_indices(self, tensordict: Any) -> np.ndarray | None:
        """The copies a ``"_reset"`` mask selects (None: all)."""
        if tensordict is None:
            return None
        mask = tensordict.get("_reset", None)
        if mask is None:
            mask = tensordict.get((GROUP, "_reset"), None)
            if mask is None:
                return None
            mask = mask.reshape(self.num_envs, -1).any(-1)
        return np.flatnonzero(mask.reshape(self.num_envs).cpu().numpy())

    def _reset(self, tensordict: Any = None, **kwargs: Any) -> Any:
        idx = self._reset_indices(tensordict)
        if idx is None or idx.size == self.num_envs:
            idx = None
        if idx is None or idx.size:
            self.sim.reset(env_indices=idx)
            self.tracker.on_reset(self.sim, idx)
            if idx is None:
                self._ended[:] = False
            else:
                self._ended[idx] = False
        sync = {k: np.zeros(self.num_envs, dtype=np.float32) for k in self._sync_keys}
        sync["error_deg"][:] = sync_error_deg(self.sim)
        sync["max_edge_angle_deg"][:] = max_edge_angle_deg(self.sim)
        ended = self._ended.copy()
        return self._out(self.sim.obs, None, ended, np.zeros_like(ended), sync)

    def _step(self, tensordict: Any) -> Any:
        if self._ended.any():
            raise ResetNeededError(
                f"copies {np.flatnonzero(self._ended).tolist()} ended; reset them (a '_reset' mask) before "
                "stepping them again"
            )
        action = tensordict.get((GROUP, "action")).detach()
        action = action.cpu().numpy() if action.device.type != "cpu" else action.numpy()
        obs, reward, truncated, info = self.sim.step(action)
        if reward.min() < -_FLOAT32_MAX or reward.max() > _FLOAT32_MAX:
            raise ValueError(refused_reward_message(self.config, reward, "TorchRL's float32 reward"))
        terminated = self.sim.terminated.copy()
        truncated = truncated & ~terminated
        ended = terminated | truncated
        self.tracker.on_step(action, info, ended)
        sync = {k: np.zeros(self.num_envs, dtype=np.float32) for k in self._sync_keys}
        sync["error_deg"][:] = step_error_deg(info, self.config.leader_follower)
        sync["max_edge_angle_deg"][:] = info["max_edge_angle_deg"]
        if ended.any():
            for b, ep in zip(np.flatnonzero(ended), self.tracker.pop_finished(), strict=True):
                for k, v in ep.items():
                    sync[k][b] = v
            self._ended = ended
        return self._out(obs, reward, terminated, truncated, sync)

    def _out(self, obs: Any, reward: Any, terminated: Any, truncated: Any, sync: dict[str, Any]) -> Any:
        B, N = self.num_envs, self.n_agents
        dev = self.device
        done = torch.from_numpy((terminated | truncated).reshape(B, 1))
        term = torch.from_numpy(np.ascontiguousarray(terminated).reshape(B, 1))
        trunc = torch.from_numpy(np.ascontiguousarray(truncated).reshape(B, 1))
        group = {
            "observation": torch.from_numpy(obs.astype(np.float32)),
            "done": done.unsqueeze(1).expand(B, N, 1).clone(),
            "terminated": term.unsqueeze(1).expand(B, N, 1).clone(),
            "truncated": trunc.unsqueeze(1).expand(B, N, 1).clone(),
        }
        if reward is not None:
            group["reward"] = torch.from_numpy(reward.astype(np.float32)).unsqueeze(-1)
        source: dict[str, Any] = {
            GROUP: TensorDict(group, batch_size=(B, N), device=dev),
            "done": done,
            "terminated": term,
            "truncated": trunc,
            "sync": TensorDict({k: torch.from_numpy(v) for k, v in sync.items()}, batch_size=(B,), device=dev),
        }
        if self.return_state:
            source["state"] = torch.from_numpy(global_states(self.sim, np.dtype(np.float32)))
        return TensorDict(source, batch_size=(B,), device=dev)


def refused_reward_message(config: SyncConfig, reward: np.ndarray, where: str) -> str:
    """The error of a reward beyond float32 range (it would become +-inf in ``where``), naming the weights."""
    big = float(np.abs(reward).max())
    weights = {k: getattr(config, k) for k in ("w_attitude", "w_leader", "w_kinetic", "w_effort", "w_precision")}
    return (
        f"a reward of magnitude {big:.3g} is beyond float32 range ({_FLOAT32_MAX:.3g}) of {where}; scale the "
        f"reward weights down ({', '.join(f'{k}={v:g}' for k, v in weights.items())})"
    )


def make_torchrl_env(
    config: SyncConfig,
    seed: int | None = None,
    device: str = "cpu",
    return_state: bool = True,
    num_envs: int = 1,
    threshold_deg: float = 1.0,
):
    """The batched TorchRL env (:class:`QuatSyncTorchEnv`, ``batch_size = (num_envs,)``)."""
    return QuatSyncTorchEnv(
        config, num_envs=num_envs, seed=seed, device=device, return_state=return_state, threshold_deg=threshold_deg
    )


def sync_episode_metrics(batch: Any, prefix: str = "sync/") -> dict[str, float]:
    """Means of the ``"sync"`` metrics over a collected batch (any batch shape, ``("next", "sync")`` and
    ``("next", "done")``): ``error_deg`` and ``max_edge_angle_deg`` over every step, the episode metrics over
    the episodes that ended in it (``time_to_1deg_s`` over the successful ones), and ``episodes``; ``{}``
    for a batch without them."""
    sync = batch.get(("next", "sync"), None)
    if sync is None:  # an env without the "sync" entries (the PettingZooWrapper path)
        return {}
    done = batch.get(("next", "done")).reshape(sync.batch_size)
    out = {prefix + k: float(sync.get(k).float().mean()) for k in STEP_METRICS}
    n = int(done.sum())
    out[prefix + "episodes"] = float(n)
    if n:
        for k in sync.keys():
            if k in STEP_METRICS:
                continue
            v = sync.get(k)[done].double()
            v = v[torch.isfinite(v)]
            if v.numel():
                out[prefix + k] = float(v.mean())
    return out


# --------------------------------------------------------------------------------------------
# The former path, kept as a reference: TorchRL's PettingZooWrapper over one parallel env (one copy,
# stepped in Python agent by agent). tests/test_torchrl.py checks the batched env against it.
class Float32State(BaseParallelWrapper):
    """``state()`` and ``state_space`` as float32 (the env's own are float64 until it changes)."""

    def __init__(self, env: Any):
        super().__init__(env)
        space = env.state_space
        self.state_space = gymnasium.spaces.Box(
            space.low.astype(np.float32), space.high.astype(np.float32), space.shape, dtype=np.float32
        )

    def state(self) -> np.ndarray:
        return np.asarray(self.env.state(), dtype=np.float32)


def float32_state_env(config: SyncConfig, render_mode: str | None = None) -> Any:
    """``quatsync_env.parallel_env(config)``, wrapped in :class:`Float32State` if its state is not float32."""
    env = quatsync_env.parallel_env(config, render_mode=render_mode)
    return env if env.state_space.dtype == np.float32 else Float32State(env)


def make_pettingzoo_torchrl_env(
    config: SyncConfig,
    seed: int | None = None,
    device: str = "cpu",
    return_state: bool = True,
    render_mode: str | None = None,
):
    """TorchRL's ``PettingZooWrapper`` over one :func:`quatsync_env.parallel_env` (one copy, ``batch_size = ()``):
    the same keys as :class:`QuatSyncTorchEnv` without the batch dimension and without ``"sync"``."""
    from torchrl.envs.libs.pettingzoo import PettingZooWrapper

    env = float32_state_env(config, render_mode=render_mode)
    return PettingZooWrapper(
        env,
        return_state=return_state,
        group_map={GROUP: list(env.possible_agents)},
        categorical_actions=False,
        use_mask=False,
        seed=seed,
        device=device,
    )

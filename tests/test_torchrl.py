"""TorchRL adapter and the MAPPO/IPPO example (the ``torchrl`` extra; skipped only when it is not installed)."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("torchrl")
import torch  # noqa: E402
from tensordict.nn import TensorDictModule  # noqa: E402
from torchrl.envs.utils import check_env_specs  # noqa: E402

import quatsync_env as qs  # noqa: E402
from train import torchrl_mappo  # noqa: E402
from train.common import make_config  # noqa: E402
from train.torchrl_env import GROUP, make_pettingzoo_torchrl_env, make_torchrl_env, sync_episode_metrics  # noqa: E402

pytestmark = pytest.mark.filterwarnings("ignore::UserWarning", "ignore::DeprecationWarning")


def test_wrapper_matches_parallel_env():
    """The former PettingZooWrapper path (kept as the reference): same seed and actions give the PettingZoo
    env's observations, rewards and state (as float32), and its done flag at the horizon."""
    config = make_config("default", ["max_steps=6"])
    env = make_pettingzoo_torchrl_env(config, seed=3)
    pz = qs.parallel_env(config)
    pz.reset(seed=3)  # TorchRL seeds with a reset of its own, then resets again
    obs, _ = pz.reset()
    td = env.reset()
    assert td["state"].dtype == torch.float32 and td["state"].shape == (7 * config.n_agents,)
    np.testing.assert_allclose(td[GROUP, "observation"].numpy(), np.stack(list(obs.values())), rtol=1e-6)
    rng = np.random.default_rng(0)
    for k in range(6):
        act = rng.uniform(-1, 1, (config.n_agents, 3)).astype(np.float32)
        td[GROUP, "action"] = torch.from_numpy(act)
        td = env.step(td)
        o, r, _, trunc, _ = pz.step({a: act[i] for i, a in enumerate(pz.possible_agents)})
        nxt = td["next"]
        np.testing.assert_allclose(nxt[GROUP, "reward"].numpy()[:, 0], list(r.values()), rtol=1e-5)
        assert bool(nxt["done"]) == (k == 5) == all(trunc.values())
        td = td["next"]


def test_batched_env_specs_and_copies_match_parallel_env():
    """TorchRL's own checks pass on the batched env, and copy b (seed s) steps as the PettingZoo env seeded
    s + b: observations, rewards, the float32 state, the done flags at the horizon."""
    config = make_config("default", ["max_steps=6"])
    check_env_specs(make_torchrl_env(config, seed=0, num_envs=3))
    check_env_specs(make_torchrl_env(make_config("paper_leader_follower", ["max_steps=4"]), seed=0, num_envs=2))
    B, N = 3, config.n_agents
    env = make_torchrl_env(config, seed=3, num_envs=B)
    assert env.batch_size == (B,) and env.full_action_spec[GROUP, "action"].shape == (B, N, 3)
    assert env.observation_spec["state"].dtype == torch.float32
    td = env.reset()
    pzs = [qs.parallel_env(config) for _ in range(B)]
    obs = [pz.reset(seed=3 + b)[0] for b, pz in enumerate(pzs)]
    assert td["state"].shape == (B, 7 * N) and td[GROUP, "observation"].shape == (B, N, env.sim.obs_dim)
    for b in range(B):
        np.testing.assert_allclose(td[GROUP, "observation"][b].numpy(), np.stack(list(obs[b].values())), rtol=1e-6)
    rng = np.random.default_rng(0)
    for k in range(6):
        act = rng.uniform(-1, 1, (B, N, 3)).astype(np.float32)
        td[GROUP, "action"] = torch.from_numpy(act)
        nxt = env.step(td)["next"]
        for b, pz in enumerate(pzs):
            _, r, _, trunc, _ = pz.step({a: act[b, i] for i, a in enumerate(pz.possible_agents)})
            np.testing.assert_allclose(nxt[GROUP, "reward"][b, :, 0].numpy(), list(r.values()), rtol=1e-5)
            np.testing.assert_allclose(nxt["state"][b].numpy(), pz.state().astype(np.float32), rtol=1e-6)
            assert bool(nxt["done"][b]) == bool(nxt["truncated"][b]) == (k == 5) == all(trunc.values())
            assert bool(nxt[GROUP, "done"][b].all()) == (k == 5)
        td = nxt


def test_partial_reset_of_done_copies_only():
    """Copies that end at different steps: a rollout resets only the copy that ended (through "_reset"), the
    other keeps its episode; stepping an ended copy without a reset is refused."""
    config = make_config("default", ["max_steps=5"])
    env = make_torchrl_env(config, seed=0, num_envs=2)
    td0 = env.reset()
    env.sim.steps[0] = 2  # copy 0 is 2 steps ahead: it ends first
    td = env.rollout(4, break_when_any_done=False, auto_reset=False, tensordict=td0)
    done = td["next", "done"][..., 0]  # (B, T)
    assert done[0].tolist() == [False, False, True, False] and not done[1].any()
    assert env.sim.steps.tolist() == [1, 4]  # copy 0 restarted after its end, copy 1 went on
    # the observation after the partial reset is copy 0's fresh episode, copy 1's is its next step's
    np.testing.assert_array_equal(td["next", GROUP, "observation"][1, -1].numpy(), env.sim.obs[1].astype(np.float32))
    step = env.rand_action(env.reset())
    env.sim.steps[:] = [4, 0]
    out = env.step(step)["next"]
    assert out["done"][:, 0].tolist() == [True, False]
    with pytest.raises(qs.ResetNeededError, match=r"copies \[0\] ended"):
        env.step(env.rand_action(out))
    td = out.clone()
    td["_reset"] = out["done"].clone()
    td = env.reset(td)
    assert env.sim.steps.tolist() == [0, 1] and not td["done"].any()


def test_sync_metrics_at_episode_end():
    """The "sync" entries: every step the error, at the end the episode metrics of train.evaluate (success
    and a zero time to 1 deg from a synchronised rest state, no success from random attitudes)."""
    still = make_config("default", {"max_steps": 30, "init_quat": [[0, 0, 0, 1]] * 10, "init_omega": [[0, 0, 0]] * 10})
    env = make_torchrl_env(still, seed=0, num_envs=2)
    zero = TensorDictModule(lambda o: torch.zeros(*o.shape[:-1], 3), [(GROUP, "observation")], [(GROUP, "action")])
    td = env.rollout(30, policy=zero)
    sync = td["next", "sync"]
    assert td["next", "done"][:, -1].all() and not td["next", "done"][:, :-1].any()
    assert sync["success_1deg"][:, -1].tolist() == [1.0, 1.0] and sync["time_to_1deg_s"][:, -1].tolist() == [0, 0]
    assert float(sync["error_deg"].abs().max()) < 1e-3
    m = sync_episode_metrics(td)
    assert m["sync/episodes"] == 2 and m["sync/success_1deg"] == 1.0
    env = make_torchrl_env(make_config("default", ["max_steps=10"]), seed=0, num_envs=3)
    td = env.rollout(10)
    sync = td["next", "sync"]
    m = sync_episode_metrics(td)
    assert m["sync/episodes"] == 3 and m["sync/success_1deg"] == 0.0 and "sync/time_to_1deg_s" not in m
    np.testing.assert_allclose(sync["final_error_deg"][:, -1], sync["error_deg"][:, -1])
    assert float(sync["error_deg"].min()) > 1.0
    np.testing.assert_allclose(m["sync/max_edge_angle_deg"], float(sync["max_edge_angle_deg"].mean()), rtol=1e-6)


def test_bad_inputs_refused():
    config = make_config("default", ["max_steps=5"])
    with pytest.raises(ValueError, match="num_envs must be a positive integer, got 0"):
        make_torchrl_env(config, num_envs=0)
    with pytest.raises(ValueError, match="seed"):
        make_torchrl_env(config, seed=-1)
    env = make_torchrl_env(make_config("default", ["max_steps=5", "w_attitude=1e42"]), seed=0, num_envs=2)
    with pytest.raises(ValueError, match="beyond float32 range.*w_attitude=1e\\+42"):
        env.rollout(2)
    env = make_torchrl_env(config, seed=0, num_envs=2)
    td = env.reset()
    td[GROUP, "action"] = torch.full((2, 10, 3), float("nan"))
    with pytest.raises(ValueError, match="not finite"):
        env.step(td)


def _initial_policy(critic):
    torch.manual_seed(1)  # train()'s seed: the same initial weights
    return torchrl_mappo.build_modules(make_torchrl_env(make_config("default", ["max_steps=20"])), critic)[0]


def _train(critic, num_epochs):
    return torchrl_mappo.train(
        overrides=["max_steps=20"],
        critic=critic,
        iterations=2,
        frames_per_batch=40,
        minibatch_size=20,
        num_epochs=num_epochs,
        seed=1,
        verbose=False,
    )


@pytest.mark.parametrize("critic", ["state", "local"])
def test_mappo_ippo_train_and_update(critic):
    """Two short iterations of MAPPO (global-state critic) and IPPO run and change the shared policy."""
    out = _train(critic, num_epochs=1)
    assert len(out["mean_reward"]) == 2 and np.all(np.isfinite(out["mean_reward"]))
    assert out["agent_steps"] == 2 * 40 * 10
    trained = dict(out["policy"].named_parameters())
    assert any(not torch.equal(p, trained[n]) for n, p in _initial_policy(critic).named_parameters())


def test_no_epochs_no_update():
    """The control of the test above: without PPO epochs the policy keeps its initial weights."""
    trained = dict(_train("state", num_epochs=0)["policy"].named_parameters())
    assert all(torch.equal(p, trained[n]) for n, p in _initial_policy("state").named_parameters())


def test_bad_critic_and_existing_save(tmp_path):
    env = make_torchrl_env(make_config("default", ["max_steps=5"]), return_state=False)
    with pytest.raises(ValueError, match="global state"):
        torchrl_mappo.build_modules(env, "state")
    with pytest.raises(ValueError, match="'bogus'"):
        torchrl_mappo.build_modules(env, "bogus")
    existing = tmp_path / "policy.pt"
    existing.write_text("keep me")
    with pytest.raises(FileExistsError):
        torchrl_mappo.train(overrides=["max_steps=5"], save=str(existing))
    assert existing.read_text() == "keep me"

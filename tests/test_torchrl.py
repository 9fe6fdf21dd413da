"""TorchRL adapter and the MAPPO/IPPO example (the ``torchrl`` extra; skipped only when it is not installed)."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("torchrl")
import torch  # noqa: E402

import quatsync_env as qs  # noqa: E402
from train import torchrl_mappo  # noqa: E402
from train.common import make_config  # noqa: E402
from train.torchrl_env import GROUP, make_torchrl_env  # noqa: E402

pytestmark = pytest.mark.filterwarnings("ignore::UserWarning", "ignore::DeprecationWarning")


def test_wrapper_matches_parallel_env():
    """Same seed and actions: the TorchRL env gives the PettingZoo env's observations, rewards and state
    (as float32), and its done flag at the horizon."""
    config = make_config("default", ["max_steps=6"])
    env = make_torchrl_env(config, seed=3)
    pz = qs.parallel_env(config)
    pz.reset(seed=3)  # TorchRL seeds with a reset of its own, then resets again
    obs, _ = pz.reset()
    td = env.reset()
    assert td["state"].dtype == torch.float32 and td["state"].shape == (7 * config.n_agents,)
    assert env.observation_spec["state"].dtype == torch.float32
    np.testing.assert_allclose(td[GROUP, "observation"].numpy(), np.stack(list(obs.values())), rtol=1e-6)
    rng = np.random.default_rng(0)
    for k in range(6):
        act = rng.uniform(-1, 1, (config.n_agents, 3)).astype(np.float32)
        td[GROUP, "action"] = torch.from_numpy(act)
        td = env.step(td)
        o, r, _, trunc, _ = pz.step({a: act[i] for i, a in enumerate(pz.possible_agents)})
        nxt = td["next"]
        np.testing.assert_allclose(nxt[GROUP, "reward"].numpy()[:, 0], list(r.values()), rtol=1e-5)
        np.testing.assert_allclose(nxt["state"].numpy(), pz.state().astype(np.float32), rtol=1e-6)
        assert bool(nxt["done"]) == (k == 5) == all(trunc.values())
        td = td["next"]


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

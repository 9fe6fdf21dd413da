"""Analytic policy gradients through the JAX twin (train.apg): the policy's formula, training, the run folder."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

jax = pytest.importorskip("jax")
jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402

from quatsync_env import SyncConfig  # noqa: E402
from quatsync_env.core import Simulator  # noqa: E402
from quatsync_env.layout import ObsLayout  # noqa: E402
from train import apg, common  # noqa: E402
from train import evaluate as ev  # noqa: E402
from train.features import ErrorScaling, error_scaled, feature_dim  # noqa: E402


def _obs_pair(config: SyncConfig, n: int = 4):
    sim = Simulator(config, n_envs=n)
    prev = sim.reset(seed=3).copy()
    obs, *_ = sim.step(np.random.default_rng(0).uniform(-1, 1, (n, config.n_agents, 3)))
    return obs, prev


def _weights(layout: ObsLayout, seed: int = 0, hidden=(16, 16)):
    sizes = [feature_dim(layout), *hidden, 3]
    return [
        (np.asarray(W, np.float64), np.asarray(b, np.float64) + 0.01)
        for W, b in apg.init_weights(jax.random.PRNGKey(seed), sizes)
    ]


@pytest.mark.parametrize("mode", ["leaderless", "leader_follower"])
def test_numpy_and_jax_policies_are_one_formula(mode):
    config = SyncConfig(n_agents=5, mode=mode)
    layout = ObsLayout.from_config(config)
    obs, prev = _obs_pair(config)
    p = ErrorScaling(gain=5.0)
    aug = np.concatenate((obs, (obs - prev) / config.dt), axis=-1)
    f_np, s_np = error_scaled(aug, layout, p)
    f_j, s_j = error_scaled(jnp.asarray(aug), layout, p, xp=jnp)
    np.testing.assert_allclose(np.asarray(f_j), f_np, rtol=1e-6, atol=1e-6)  # numpy's features are float32
    np.testing.assert_allclose(np.asarray(s_j), s_np, rtol=1e-12)
    w = _weights(layout)
    u_np = apg.act(w, obs, prev, layout, p, config.dt)
    u_j = apg.act(
        [(jnp.asarray(W), jnp.asarray(b)) for W, b in w], jnp.asarray(obs), jnp.asarray(prev), layout, p, config.dt, jnp
    )
    np.testing.assert_allclose(np.asarray(u_j), u_np, rtol=1e-6, atol=1e-9)  # float32 features in numpy
    assert u_np.shape == (4, 5, 3) and np.all(np.abs(u_np) < 1.0) and np.abs(u_np).max() > 1e-4


def test_the_scale_has_a_finite_gradient_at_synchronisation():
    config = SyncConfig(n_agents=3)
    layout = ObsLayout.from_config(config)
    sim = Simulator(config, n_envs=1)
    sim.reset(seed=0, options={"quat": np.tile([0.0, 0.0, 0.0, 1.0], (3, 1)), "omega": np.zeros((3, 3))})
    obs = jnp.asarray(sim.obs)
    w = [(jnp.asarray(W), jnp.asarray(b)) for W, b in _weights(layout)]

    def f(x):
        return jnp.sum(apg.act(w, x, x, layout, ErrorScaling(), config.dt, jnp))

    g = jax.grad(f)(obs)
    assert np.all(np.isfinite(np.asarray(g)))


def test_config_and_args_refuse_bad_values():
    with pytest.raises(ValueError, match="episode_steps .* multiple of window"):
        apg.APGConfig(episode_steps=100, window=30)
    with pytest.raises(ValueError, match="n_envs"):
        apg.APGConfig(n_envs=0)
    with pytest.raises(ValueError, match="gamma"):
        apg.APGConfig(gamma=1.5)
    with pytest.raises(ValueError, match="hidden"):
        apg.APGConfig(hidden=())
    with pytest.raises(ValueError, match="--hidden"):
        apg.phase_configs(apg.Args(hidden="64,x"))
    with pytest.raises(ValueError, match="multiple of window"):
        apg.phase_configs(apg.Args(fine_tune_window=300))  # 1000-step episodes
    p1, p2 = apg.phase_configs(apg.Args(fine_tune_window=500))
    assert (p1.window, p2.window) == (100, 500)
    with pytest.raises(ValueError, match="seed"):
        apg.check_args(apg.Args(seed=10**8))
    with pytest.raises(ValueError, match="--scale-cap 0.0"):
        apg.check_args(apg.Args(scale_cap=0.0))
    with pytest.raises(ValueError, match="velocity-free"):
        apg.check_args(apg.Args(override=["include_angular_velocity=true"]))
    assert apg.args_scaling(apg.Args(rate_time=0.05)).rate_time == 0.05
    with pytest.raises(ValueError, match="--rate-time 0.0: error scaling rate_time must be"):
        apg.check_args(apg.Args(rate_time=0.0))
    with pytest.raises(ValueError, match="--w-follow 1.0 is for leader-follower"):
        apg.check_args(apg.Args(w_follow=1.0))
    with pytest.raises(ValueError, match="w_follow must be"):
        apg.APGConfig(w_follow=-1.0)


@pytest.mark.slow
def test_training_improves_a_small_formation_and_the_run_loads_everywhere(tmp_path):
    """A short APG run on 3 bodies (path graph, 1.5 s episodes): the policy it saves synchronises the numba
    environment's held-out episodes far better than no torque, through every loader of a run folder."""
    run = tmp_path / "apg_run"
    argv = [
        "--override", "n_agents=3", "max_steps=300",
        "--n-envs", "16", "--episode-steps", "150", "--window", "50",
        "--iterations", "150", "--fine-tune-iterations", "20", "--substep-bound", "1",
        "--hidden", "32,32", "--eval-episodes", "16", "--run-dir", str(run),
        "--select-every", "75", "--select-episodes", "4",
    ]  # fmt: skip
    out = apg.main(argv)
    assert out == run
    meta = json.loads((run / "config.json").read_text())
    assert meta["algo"] == apg.ALGO and len(meta["phases"]) == 2 and meta["agent_steps"] == 170 * 16 * 50 * 3
    summary = json.loads((run / "eval.json").read_text())
    assert summary["episodes"] == 16 and [e["phase"] for e in summary["phases"]] == [1, 2]
    history = json.loads((run / "history.json").read_text())
    assert [h["phase"] for h in history["updates"]] == [1] * 150 + [2] * 20
    # scored at updates 75 and 150 of phase 1, then at its start and its end in phase 2; the kept policy is the
    # best by the ranking, and phase 2 never ends below its start
    sel = history["selections"]
    assert [(x["phase"], x["iteration"]) for x in sel] == [(1, 75), (1, 150), (2, 0), (2, 20)]
    assert sel[2]["kept"] and (sel[3]["kept"] == (ev.rank_key(sel[3]) < ev.rank_key(sel[2])))

    config = common.make_config("default", ["n_agents=3", "max_steps=300"])
    pol = apg.APGPolicy(run)
    trained = ev.rollout(pol, config, 16)
    zero = ev.rollout(_Zero(), config, 16)
    assert np.median(trained["final_error_deg"]) < 0.1 * np.median(zero["final_error_deg"])
    assert summary["success_1deg"] == pytest.approx(trained["success_1deg"].mean())

    # the comparison's loaders: RUN (= RUN::best, the selected policy) and RUN::final (the last update)
    from train.compare import load_trained

    assert common.model_files(run) == (run / apg.POLICY_FILE, None)
    assert common.resolve_model(str(run))[1:] == ("best", run / apg.POLICY_FILE)
    assert common.resolve_model(f"{run}::final")[1:] == ("final", run / apg.FINAL_POLICY_FILE)
    with pytest.raises(ValueError, match="models best .* and final"):
        common.model_files(run, "pretrained")
    assert apg.APGPolicy(run, which="final").which == "final"
    loaded = load_trained(str(run), None, 4, 3)
    assert isinstance(loaded, apg.APGPolicy)
    with pytest.raises(ValueError, match="trained for 3 agents"):
        apg.APGPolicy(run, n_agents=4)

    # called like a baseline: a dict of observations in, a dict of actions out, the same as act_batch
    sim = Simulator(config, n_envs=1)
    obs = sim.reset(seed=7)
    loaded.reset()
    d = loaded({f"agent_{i}": obs[0, i] for i in range(3)})
    pol.reset()
    np.testing.assert_allclose(np.stack([d[f"agent_{i}"] for i in range(3)]), pol.act_batch(obs)[0])
    with pytest.raises(ValueError, match="finite"):
        pol.act_batch(np.full_like(obs, np.nan))
    with pytest.raises(ValueError, match="observations must be"):
        pol.act_batch(obs[0])
    with pytest.raises(FileExistsError, match="exists"):
        apg.main(argv)  # never overwrites a run folder


def test_a_run_folder_of_another_algorithm_is_refused(tmp_path):
    (tmp_path / "config.json").write_text(json.dumps({"algo": "ppo"}))
    with pytest.raises(ValueError, match="not an APG run"):
        apg.APGPolicy(tmp_path)


class _Zero:
    def reset(self, env_indices=None):
        pass

    def act_batch(self, obs):
        return np.zeros(obs.shape[:-1] + (3,))


def test_the_action_offset_learns_a_constant_disturbance_and_round_trips(tmp_path):
    """``action_offset``: a constant body-frame disturbance torque is met by a learned constant inside the tanh
    (its sign opposite the disturbance), saved in the run folder and applied by the loaded policy; without the
    option the offset stays exactly zero and is not written."""
    # one body: no attitude error to correct, only the rate the disturbance builds (the cleanest gradient)
    config = SyncConfig(n_agents=1, max_steps=100, disturbance_torque=(0.3, -0.2, 0.0))
    scaling = ErrorScaling(gain=5.0)
    kw = dict(n_envs=8, episode_steps=50, window=50, iterations=40, hidden=(16, 16), critic=False, lr=1e-2)
    on, *_ = apg.train(config, apg.APGConfig(action_offset=True, **kw), scaling, log_every=0)
    off, *_ = apg.train(config, apg.APGConfig(**kw), scaling, log_every=0)
    assert on[1][0] < -0.05 and on[1][1] > 0.03  # against (0.3, -0.2, 0)
    assert np.all(off[1] == 0.0)

    cfg = apg.APGConfig(action_offset=True, **kw)
    apg.save_run(tmp_path / "run", on, config, cfg, scaling, {})
    apg.save_run(tmp_path / "plain", off, config, apg.APGConfig(**kw), scaling, {})
    with np.load(tmp_path / "plain" / apg.POLICY_FILE) as z:
        assert "offset" not in z.files
    assert apg.APGPolicy(tmp_path / "plain").offset is None
    pol = apg.APGPolicy(tmp_path / "run")
    np.testing.assert_allclose(pol.offset, on[1])
    obs, prev = _obs_pair(config)
    pol.act_batch(prev)
    u = pol.act_batch(obs)
    np.testing.assert_allclose(u, apg.act(on[0], obs, prev, pol.layout, scaling, config.dt, offset=on[1]))
    assert not np.allclose(u, apg.act(on[0], obs, prev, pol.layout, scaling, config.dt))


def test_leader_follower_training_logs_the_angle_to_the_reference():
    """In leader-follower mode the logged error is train.evaluate's, the larger of the edge angle and the angle to
    ``Q_d``: a formation synchronised at rest but 90 deg from ``Q_d`` logs about 90 deg, not its edges' 0."""
    ident = np.tile([0.0, 0.0, 0.0, 1.0], (3, 1))
    quat_d = np.array([0.0, 0.0, np.sin(np.pi / 4), np.cos(np.pi / 4)])  # 90 deg about z
    config = SyncConfig(
        n_agents=3, mode="leader_follower", max_steps=100, init_quat=ident, init_omega=np.zeros((3, 3)), quat_d=quat_d
    )
    kw = dict(n_envs=2, episode_steps=10, window=10, iterations=2, hidden=(8,), critic=False)
    _, h, *_ = apg.train(config, apg.APGConfig(**kw), ErrorScaling(gain=5.0), log_every=0)
    assert 80.0 < h[-1]["final_error_deg"] < 91.0
    # w_follow charges every agent the leader's term: on the first update's (same) trajectory, about 90 deg from
    # Q_d at rest, the loss grows by dt w_follow sum_t gamma^t mean_i reference_error_i
    _, hf, *_ = apg.train(config, apg.APGConfig(w_follow=2.0, **kw), ErrorScaling(gain=5.0), log_every=0)
    from quatsync_env.jax import TwinParams, reference_error

    tp = TwinParams.from_config(config)
    err = float(jnp.mean(reference_error(jnp.asarray(ident), jnp.asarray(quat_d), tp)))
    extra = config.dt * 2.0 * sum(0.99**t for t in range(10)) * err
    assert hf[0]["loss"] - h[0]["loss"] == pytest.approx(extra, rel=1e-3)
    with pytest.raises(ValueError, match="w_follow .* leaderless"):
        apg.train(SyncConfig(n_agents=3, max_steps=100), apg.APGConfig(w_follow=1.0, **kw), ErrorScaling())


def test_the_observation_filter_is_the_policys_memory_in_training_and_inference(tmp_path):
    """``ObsFilter``: the policy acts on low-passed observations (stages in cascade) and their frame difference,
    the same recursion in numpy inference and in the JAX training step; it shrinks the rate noise of noisy
    measurements, more with a second stage; a run folder keeps it, ``--init`` inherits it and refuses a
    contradiction; without a filter the policy is the plain frame difference's."""
    config = SyncConfig(n_agents=3, max_steps=50)
    layout = ObsLayout.from_config(config)
    scaling = ErrorScaling(gain=5.0)
    params = (_weights(layout), None)
    sim = Simulator(config, n_envs=2)
    rng = np.random.default_rng(1)
    o = [sim.reset(seed=5).copy()]
    for _ in range(2):
        o.append(sim.step(rng.uniform(-1, 1, (2, 3, 3)))[0].copy())
    two = apg.ObsFilter(0.05, 2)
    beta = two.beta(config.dt)
    assert beta == pytest.approx(1 - np.exp(-0.2)) and apg.ObsFilter().beta(config.dt) == 1.0
    pol = apg.APGPolicy.from_params(params, config, scaling, two)
    u = [pol.act_batch(x) for x in o]
    g0 = h0 = o[0]  # the two stages, by hand
    g1 = g0 + beta * (o[1] - g0)
    h1 = h0 + beta * (g1 - h0)
    g2 = g1 + beta * (o[2] - g1)
    h2 = h1 + beta * (g2 - h1)
    np.testing.assert_allclose(u[1], apg.act(params[0], h1, h0, layout, scaling, config.dt), rtol=1e-12)
    np.testing.assert_allclose(u[2], apg.act(params[0], h2, h1, layout, scaling, config.dt), rtol=1e-12)
    jparams = ([(jnp.asarray(W), jnp.asarray(b)) for W, b in params[0]], None)
    mem = jnp.concatenate((jnp.asarray(g1), jnp.asarray(h1)), axis=-1)
    uj, new = apg.policy_step(jparams, jnp.asarray(o[2]), mem, layout, scaling, config.dt, two, jnp)
    np.testing.assert_allclose(np.asarray(new), np.concatenate((g2, h2), axis=-1), rtol=1e-12)
    np.testing.assert_allclose(np.asarray(uj), u[2], rtol=1e-6, atol=1e-9)
    plain = apg.APGPolicy.from_params(params, config, scaling)
    plain.act_batch(o[1])
    np.testing.assert_allclose(plain.act_batch(o[2]), apg.act(params[0], o[2], o[1], layout, scaling, config.dt))

    # noisy samples of a still formation: the filtered frame difference is a fraction of the raw one
    noisy = o[0][None] + 0.01 * rng.standard_normal((400, *o[0].shape))

    def rate_noise(f: apg.ObsFilter) -> float:
        mem, d = f.init(noisy[0]), []
        for x in noisy[1:]:
            new = f.step(x, mem, config.dt)
            d.append((new[..., -x.shape[-1] :] - mem[..., -x.shape[-1] :]) / config.dt)
            mem = new
        return float(np.std(d[50:]))

    raw, one, second = rate_noise(apg.ObsFilter()), rate_noise(apg.ObsFilter(0.05)), rate_noise(two)
    assert 0.1 < one / raw < 0.4  # sqrt(beta / (2 (2 - beta))) = 0.23 for white noise
    assert second / one < 0.5  # about sqrt(beta / 2) = 0.3 more

    # the run folder, --init and the flags' checks
    cfg = apg.APGConfig(filter_time=0.05, filter_order=2, n_envs=2, episode_steps=10, window=10, iterations=2)
    apg.save_run(tmp_path / "run", params, config, cfg, scaling, {})
    loaded = apg.APGPolicy(tmp_path / "run")
    assert loaded.obs_filter == two
    np.testing.assert_allclose(np.stack([loaded.act_batch(x) for x in o]), np.stack(u))
    args = apg.Args(init=str(tmp_path / "run"))
    assert apg.run_obs_filter(args, loaded) == two
    p1 = apg.phase_configs(args, apg.run_obs_filter(args, loaded))[0]
    assert (p1.filter_time, p1.filter_order) == (0.05, 2)
    with pytest.raises(ValueError, match="--filter-time 0.1 differs from the --init run's"):
        apg.run_obs_filter(apg.Args(init=str(tmp_path / "run"), filter_time=0.1), loaded)
    with pytest.raises(ValueError, match="--filter-order 1 differs from the --init run's"):
        apg.run_obs_filter(apg.Args(init=str(tmp_path / "run"), filter_order=1), loaded)
    assert apg.run_obs_filter(apg.Args(), None) == apg.ObsFilter()
    with pytest.raises(ValueError, match="--filter-time -1.0 .*filter time must be"):
        apg.check_args(apg.Args(filter_time=-1.0))
    with pytest.raises(ValueError, match="--filter-order 2: a filter of order 2 needs a filter time"):
        apg.check_args(apg.Args(filter_order=2))
    with pytest.raises(ValueError, match="filter time must be"):
        apg.APGConfig(filter_time=math.inf)
    # and the JAX training step runs with it
    _, h, *_ = apg.train(config, cfg, scaling, log_every=0)
    assert len(h) == 2 and all(np.isfinite(x["loss"]) for x in h)


def test_the_rate_precision_term_charges_each_decade_of_rate():
    """``w_rest``: on the first update's (same) trajectory of a synchronised pair turning at 0.02 rad/s, the loss
    grows by ``dt w_rest sum_t gamma^t log10(1 + |omega|^2 / REST_RATE^2)``."""
    omega = np.tile([0.0, 0.0, 0.02], (2, 1))
    config = SyncConfig(n_agents=2, max_steps=100, init_quat=np.tile([0.0, 0.0, 0.0, 1.0], (2, 1)), init_omega=omega)
    kw = dict(n_envs=2, episode_steps=10, window=10, iterations=1, hidden=(8,), critic=False)
    _, h, *_ = apg.train(config, apg.APGConfig(**kw), ErrorScaling(gain=5.0), log_every=0)
    _, hr, *_ = apg.train(config, apg.APGConfig(w_rest=0.5, **kw), ErrorScaling(gain=5.0), log_every=0)
    term = np.log10(1.0 + 0.02**2 / apg.REST_RATE**2)
    extra = config.dt * 0.5 * sum(0.99**t for t in range(10)) * term
    assert hr[0]["loss"] - h[0]["loss"] == pytest.approx(extra, rel=1e-2)
    with pytest.raises(ValueError, match="w_rest must be"):
        apg.APGConfig(w_rest=-0.1)

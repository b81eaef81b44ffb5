"""Population PPO: configs, vmapped-vs-sequential equality, recompiles, padding, controllers and the CLI."""

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import misco_jax
from misco_jax.rl import networks as nets
from misco_jax.rl.config import PPOConfig, PPOHyperparams
from misco_jax.rl.controller import (
    actor_action,
    closed_loop_returns,
    export_controller,
    load_controller,
    save_controller,
)
from misco_jax.rl.normalize import init_rms, update_rms
from misco_jax.rl.ppo import PopulationTrainer, _normalised_obs, prepare, train

WALKER_BODY = [[3, 3, 3, 3, 3], [3, 3, 3, 3, 3], [3, 3, 0, 3, 3], [3, 3, 0, 3, 3], [3, 3, 0, 3, 3]]
SMALL_BODIES = [WALKER_BODY, [[4, 4, 4], [1, 0, 3]], [[3, 2, 4, 1, 3]]]
SMALL = PPOConfig(num_envs=2, num_steps=16, num_minibatches=2, update_epochs=2, num_updates=3, eval_interval=2)


@pytest.fixture(scope="module")
def walker():
    return misco_jax.make("Walker-v0")


@pytest.fixture(scope="module")
def trained_together(walker):
    keys = jax.random.split(jax.random.PRNGKey(7), len(SMALL_BODIES))
    return keys, train(keys, walker, SMALL_BODIES, SMALL)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(num_envs=0), "num_envs"),
        (dict(num_steps=-4), "num_steps"),
        (dict(num_updates=0), "num_updates"),
        (dict(num_minibatches=3), "does not divide"),
        (dict(update_epochs=1.5), "update_epochs"),
        (dict(protocol="best"), "protocol"),
        (dict(hidden_sizes=(64, 0)), "hidden_sizes"),
        (dict(hyper=PPOHyperparams(gamma=1.5)), "gamma"),
        (dict(hyper=PPOHyperparams(learning_rate=0.0)), "learning_rate"),
    ],
)
def test_bad_configs_raise_clear_errors(kwargs, message):
    with pytest.raises(ValueError, match=message):
        PPOConfig(**kwargs)


def test_bad_hyperparameter_shape_and_keys(walker):
    with pytest.raises(ValueError, match="shape"):
        PPOHyperparams(clip_eps=np.array([0.1, 0.2])).as_arrays(3)
    with pytest.raises(ValueError, match="key"):
        train(jnp.zeros((2, 2), jnp.uint32), walker, SMALL_BODIES, SMALL)


def test_schedule_matches_misco():
    blocks = PPOConfig().blocks()
    assert sum(n for _, n, _ in blocks) == 1001
    evals = [first + n - 1 for first, n, at_eval in blocks if at_eval]
    assert evals == list(range(0, 1001, 50))  # 21 evaluation points, j = 0 included (skipped at run time)
    assert PPOConfig().env_steps == 1001 * 512


def test_running_mean_std_matches_numpy():
    rng = np.random.default_rng(0)
    data = rng.normal(size=(40, 3)) * 3 + 1
    rms = init_rms((3,))
    for chunk in np.split(data, 10):
        rms = update_rms(rms, chunk)
    # VecNormalize's prior (mean 0, var 1, count 1e-4) is negligible after 40 samples
    np.testing.assert_allclose(rms.mean, data.mean(0), rtol=1e-5)
    np.testing.assert_allclose(rms.var, data.var(0), rtol=1e-4)


def test_vmapped_training_equals_one_by_one(walker, trained_together):
    keys, (controllers, fitness, metrics) = trained_together
    for i, body in enumerate(SMALL_BODIES):
        c_i, f_i, m_i = train(keys[i : i + 1], walker, [body], SMALL)
        together = jax.tree.map(lambda x: np.asarray(x[i]), controllers.params)
        alone = jax.tree.map(lambda x: np.asarray(x[0]), c_i.params)
        jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, atol=1e-5), together, alone)
        # float32 matmuls batch differently, so weights agree to ~1e-6 and returns only closely: a
        # deterministic episode amplifies the difference (0.0108 measured for one of these bodies)
        np.testing.assert_allclose(fitness[i], f_i[0], atol=0.03)
    assert metrics["policy_loss"].shape == (3, 3) and np.all(np.isfinite(metrics["value_loss"]))
    assert metrics["eval_updates"].tolist() == [0, 2]


def test_new_population_does_not_recompile(walker, trained_together):
    import chex

    chex.clear_trace_counter()
    trainer = PopulationTrainer(walker, dataclasses.replace(SMALL, hyper=PPOHyperparams()), max_traces=1)
    other = [[[1, 3, 3], [4, 0, 4]], [[3, 3], [3, 3]], WALKER_BODY]
    hyper = PPOHyperparams(learning_rate=np.array([1e-4, 2e-4, 3e-4]), clip_eps=0.2)
    for key, bodies, h in [(jax.random.PRNGKey(2), SMALL_BODIES, None), (jax.random.PRNGKey(3), other, hyper)]:
        _, args = prepare(key, walker, bodies, SMALL, h)
        trainer.run(*args)  # a second trace of init, block or finish raises (chex.assert_max_traces)


def test_padded_slots_get_no_weight_and_no_gradient(walker, trained_together):
    _, (controllers, _, _) = trained_together
    params = walker.make_batch_params(SMALL_BODIES)
    for i in range(len(SMALL_BODIES)):
        member = params.replace(body=jax.tree.map(lambda x: x[i], params.body))
        obs_mask = np.asarray(walker.obs_mask(member))
        n_act = int(params.body.n_actuators[i])
        p = jax.tree.map(lambda x: np.asarray(x[i]), controllers.params)
        assert np.all(p["actor"][0]["w"][~obs_mask] == 0) and np.all(p["critic"][0]["w"][~obs_mask] == 0)
        assert np.all(p["mean"]["w"][:, n_act:] == 0) and np.all(p["mean"]["b"][n_act:] == 0)
        assert np.all(p["log_std"][n_act:] == 0)
        assert np.any(p["log_std"][:n_act] != 0)  # the real ones did train


def test_init_is_orthogonal_on_the_real_block():
    obs_mask = jnp.arange(100) < 30  # fewer real inputs than hidden units: rows orthonormal
    act_mask = jnp.arange(25) < 7
    p = nets.init_policy(jax.random.PRNGKey(0), obs_mask, act_mask)
    w0 = np.asarray(p["actor"][0]["w"])[:30]
    np.testing.assert_allclose(w0 @ w0.T, 2.0 * np.eye(30), atol=1e-5)
    wm = np.asarray(p["mean"]["w"])[:, :7]
    np.testing.assert_allclose(wm.T @ wm, np.eye(7), atol=1e-5)
    # torch's orthogonal_: the Q of the Gaussian draw's QR with R's diagonal positive
    g = np.asarray(jax.random.normal(jax.random.PRNGKey(5), (64, 7), jnp.float32), np.float64)
    q = np.asarray(nets.orthogonal(jax.random.PRNGKey(5), 64, 7, 1.0))
    q_ref, r_ref = np.linalg.qr(g)
    np.testing.assert_allclose(q, q_ref * np.sign(np.diag(r_ref)), atol=1e-6)
    # a square draw, wider than tall after masking, and the transposed side
    q = np.asarray(nets.orthogonal(jax.random.PRNGKey(6), 64, 64, 1.0, in_mask=jnp.arange(64) < 20))
    np.testing.assert_allclose(q[:20] @ q[:20].T, np.eye(20), atol=1e-6)
    assert np.all(q[20:] == 0)
    assert float(nets.entropy(p["log_std"], act_mask)) == pytest.approx(7 * (0.5 + 0.5 * np.log(2 * np.pi)))


def test_controller_file_roundtrip_and_errors(walker, trained_together, tmp_path):
    _, (controllers, _, metrics) = trained_together
    body = SMALL_BODIES[1]
    params = walker.make_params(body)
    one = jax.tree.map(lambda x: x[1], controllers)
    path = tmp_path / "c.npz"
    save_controller(path, export_controller(walker, params, one, body))
    ctrl = misco_jax.load_controller(path)
    obs_padded, _ = walker.reset(jax.random.PRNGKey(0), params)
    obs = np.asarray(obs_padded)[np.asarray(walker.obs_mask(params))]
    assert ctrl(obs).shape == (int(params.body.n_actuators),)
    hyper = PPOHyperparams().as_arrays(1)
    hyper = jax.tree.map(lambda x: x[0], hyper)
    mean = nets.action_mean(one.params, _normalised_obs(one.obs_rms, obs_padded, walker.obs_mask(params), hyper))
    np.testing.assert_allclose(ctrl.policy_mean(obs), np.asarray(mean)[: len(ctrl.mean_b)], atol=1e-5)
    assert np.all((ctrl(obs * 1e3) >= 0.6) & (ctrl(obs * 1e3) <= 1.6))
    # the padded in-graph actor (used for the run directory's animations) acts like the numpy callable
    actor = ctrl.padded_actor(walker.obs_mask(params), walker.action_size)
    for scale in (1.0, 1e3):
        padded = jnp.asarray(obs_padded) * scale
        np.testing.assert_allclose(
            np.asarray(actor_action(actor, padded)),
            walker.pad_action(ctrl(np.asarray(padded)[np.asarray(walker.obs_mask(params))]), params),
            atol=1e-5,
        )
    with pytest.raises(ValueError, match="selects"):
        ctrl.padded_actor(np.ones(walker.obs_size, bool), walker.action_size)
    with pytest.raises(ValueError, match="shape"):
        ctrl(obs[:-1])
    with pytest.raises(ValueError, match="NaN"):
        ctrl(np.full_like(obs, np.nan))
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="controller"):
        load_controller(bad)


def test_short_run_improves_walker_return(walker):
    config = PPOConfig(num_updates=31, eval_interval=10)
    _, fitness, metrics = train(jax.random.PRNGKey(1), walker, [WALKER_BODY], config)
    first = np.nanmean(metrics["train_return"][0, :6])
    last = np.nanmean(metrics["train_return"][0, -6:])
    # measured: training return 0.17 -> 0.38, evaluations 0.25, 0.50, 0.46 at updates 10, 20, 30
    assert last > first + 0.15, (first, last)
    assert fitness[0] == pytest.approx(np.nanmax(metrics["eval_return"][0]))
    assert fitness[0] > 2 * first


def test_cli_writes_results_and_loadable_controllers(tmp_path, capsys):
    from experiments.train import main

    out = tmp_path / "run"
    bodies = json.dumps([[[3, 3, 3], [3, 0, 3]], WALKER_BODY])
    main(
        [
            "--task",
            "Walker-v0",
            "--bodies",
            bodies,
            "--updates",
            "2",
            "--seeds",
            "0",
            "5",
            "--out",
            str(out),
            "--json",
            "--no-progress",
        ]
    )
    printed = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    on_disk = json.loads((out / "results.json").read_text())
    assert printed == on_disk and len(on_disk) == 4
    assert [(r["seed"], len(r["body"])) for r in on_disk] == [(0, 2), (5, 2), (0, 5), (5, 5)]
    env = misco_jax.make("Walker-v0")
    # Closed loop through the env on the host, every member: the callables loaded from the files
    # reproduce final_return (Walker-v0's reset draws nothing, so any reset key will do)
    loaded = [load_controller(out / entry["controller"]) for entry in on_disk]
    params = env.make_batch_params([entry["body"] for entry in on_disk])
    totals = closed_loop_returns(env, params, loaded, jax.random.split(jax.random.PRNGKey(0), len(on_disk)))
    np.testing.assert_allclose(totals, [entry["final_return"] for entry in on_disk], rtol=0, atol=1e-3)
    with pytest.raises(SystemExit):
        main(["--task", "Walker-v9", "--bodies", bodies, "--out", str(out)])
    with pytest.raises(SystemExit):
        main(["--task", "Walker-v0", "--bodies", "[[[0, 0], [0, 0]]]", "--out", str(out)])


def test_typed_keys_give_the_legacy_member_keys():
    """train and make_train take one key or one per member, typed (jax.random.key) or legacy (PRNGKey):
    both kinds give the same raw member keys, so the same training."""
    from misco_jax.rl.ppo import _member_keys

    one_t, one_l = _member_keys(jax.random.key(1), 3), _member_keys(jax.random.PRNGKey(1), 3)
    np.testing.assert_array_equal(one_t, one_l)
    many = jax.random.split(jax.random.key(2), 3)
    np.testing.assert_array_equal(_member_keys(many, 3), jax.random.key_data(many))
    with pytest.raises(ValueError, match="one per body"):
        _member_keys(jax.random.split(jax.random.key(2), 4), 3)

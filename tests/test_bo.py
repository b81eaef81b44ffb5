"""The BO baseline: GP maths against numpy, EI's closed form, batch selection, the -10 quirk, budget, recompiles."""

import dataclasses
import math

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import misco_jax  # noqa: F401
from misco_jax.algorithms import bo
from misco_jax.algorithms.base import run_generation
from misco_jax.bodies import codes as body_codes
from misco_jax.bodies import is_valid, valid_mask
from misco_jax.models import gp
from fakes import fake_evaluate


def _matern_np(a, b, v, ell):
    r = np.sqrt(((a[:, None] - b[None]) ** 2).sum(-1)) / ell
    return v * (1 + math.sqrt(5) * r + 5 / 3 * r**2) * np.exp(-math.sqrt(5) * r)


def test_gp_posterior_and_evidence_match_numpy_with_padding():
    x = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 2.0]])
    y = np.array([0.5, -1.0, 2.0])
    v, ell, noise = 1.7, 0.8, 0.05
    xs = np.array([[0.5, 0.5], [1.0, 0.0]])
    k = _matern_np(x, x, v, ell) + noise * np.eye(3)
    ks = _matern_np(xs, x, v, ell)
    mean = ks @ np.linalg.solve(k, y)
    var = v - np.einsum("ij,ji->i", ks, np.linalg.solve(k, ks.T)) + noise
    lml = -0.5 * y @ np.linalg.solve(k, y) - 0.5 * np.linalg.slogdet(k)[1] - 1.5 * math.log(2 * math.pi)
    # capacity 5 with 2 padded rows of junk: the result must not see them
    xp = np.concatenate([x, [[9.0, 9.0], [0.1, 0.1]]])
    yp = np.concatenate([y, [100.0, -100.0]])
    mask = np.array([True, True, True, False, False])
    theta = gp.make_theta(v, ell, noise)
    np.testing.assert_allclose(np.asarray(gp.hyperparameters(theta)), [v, ell, noise], rtol=1e-12)
    post = gp.posterior(theta, xp, yp, mask)
    m, s2 = gp.predict(post, xs)
    np.testing.assert_allclose(m, mean, rtol=1e-10)
    np.testing.assert_allclose(s2, var, rtol=1e-10)
    _, s2_latent = gp.predict(post, xs, include_noise=False)
    np.testing.assert_allclose(s2_latent, np.maximum(var - noise, 1e-10), rtol=1e-8, atol=1e-12)
    assert float(gp.log_marginal_likelihood(theta, xp, yp, mask)) == pytest.approx(lml, rel=1e-10)
    fmin = (_matern_np(x, x, v, ell) @ np.linalg.solve(k, y)).min()
    assert float(gp.train_mean_min(post)) == pytest.approx(fmin, rel=1e-10)
    ys, mu, sd = gp.standardize(yp, mask)
    np.testing.assert_allclose(np.asarray(ys), np.concatenate([(y - y.mean()) / y.std(), [0, 0]]), rtol=1e-12)
    # the fit never lowers the evidence of its warm start and keeps the noise in bounds
    theta_fit, lml_fit = gp.fit(jax.random.PRNGKey(0), theta, xp, yp, mask, restarts=2, max_iters=50)
    assert float(lml_fit) >= lml - 1e-9
    assert gp.NOISE_BOUNDS[0] <= float(gp.hyperparameters(theta_fit)[2]) <= gp.NOISE_BOUNDS[1]


def test_initial_theta_is_gpyopts():
    y, mask = jnp.array([1.0, 2.0, 4.0, 0.0]), jnp.array([True, True, True, False])
    v, ell, noise = gp.hyperparameters(gp.initial_theta(y, mask))
    assert (float(v), float(ell)) == pytest.approx((1.0, 1.0))
    assert float(noise) == pytest.approx(0.01 * np.var([1.0, 2.0, 4.0]))


def test_expected_improvement_closed_form():
    def ei_ref(m, s, fmin, jitter):
        u = (fmin - m - jitter) / s
        pdf = math.exp(-0.5 * u * u) / math.sqrt(2 * math.pi)
        cdf = 0.5 * (1 + math.erf(u / math.sqrt(2)))
        return s * (u * cdf + pdf)

    for m, s in [(0.0, 1.0), (-0.3, 0.2), (1.5, 0.7), (0.1, 1e-12)]:
        got = float(gp.expected_improvement(np.float64(m), np.float64(s), 0.2, 0.01))
        assert got == pytest.approx(ei_ref(m, max(s, 1e-10), 0.2, 0.01), rel=1e-9, abs=1e-300)
    # minimisation: a lower predicted cost has the larger EI
    assert float(gp.expected_improvement(-1.0, 0.5, 0.0)) > float(gp.expected_improvement(1.0, 0.5, 0.0))


def test_valid_mask_and_uniform_sampler():
    rng = np.random.default_rng(0)
    bodies = np.concatenate(
        [
            rng.integers(0, 5, (500, 5, 5)),
            rng.choice(5, (500, 5, 5), p=[0.7, 0.1, 0.1, 0.05, 0.05]),
            np.zeros((1, 5, 5), np.int64),
        ]
    )
    np.testing.assert_array_equal(valid_mask(bodies), [is_valid(b) for b in bodies])
    first = bo.sample_uniform_valid(rng, 300)
    more = bo.sample_uniform_valid(rng, 300, body_codes(first))
    both = np.concatenate([first, more])
    assert all(is_valid(b) for b in both)
    assert len(np.unique(body_codes(both))) == 600
    # every voxel uniform over the 5 materials before rejection: empty is rarer than 0.2 after it
    share = np.bincount(both.reshape(-1), minlength=5) / both.size
    assert 0.1 < share[0] < 0.2 and np.all(np.abs(share[1:] - share[1:].mean()) < 0.03)


def test_select_batch_keeps_invalid_optima_at_minus_ten_or_rechecks():
    rng = np.random.default_rng(1)
    anchors = bo.sample_uniform_valid(rng, 4)
    reserve = bo.sample_uniform_valid(rng, 2, body_codes(anchors))
    invalid = np.zeros((5, 5), np.int64)
    invalid[0, 0], invalid[4, 4] = 3, 1  # disconnected
    rounded = np.stack([invalid, anchors[0], anchors[0], reserve[0]])
    seen = body_codes(reserve[:1])  # reserve[0] was evaluated already
    bodies, preset, stats = bo.select_batch(anchors, rounded, reserve, seen, 4)
    # invalid optimum kept at -10; anchors[0] as an optimum; its duplicate falls back to anchors[2]; the
    # evaluated reserve[0] falls back to anchors[3]
    np.testing.assert_array_equal(bodies, np.stack([invalid, anchors[0], anchors[2], anchors[3]]))
    assert preset[0] == bo.INVALID_FITNESS and np.isnan(preset[1:]).all()
    assert (stats["from_optimum"], stats["from_anchor"], stats["invalid"]) == (2, 2, 1)
    bodies, preset, stats = bo.select_batch(anchors, rounded, reserve, seen, 4, recheck_constraint=True)
    np.testing.assert_array_equal(bodies[0], anchors[0])  # the invalid optimum's anchor instead
    assert np.isnan(preset).all() and stats["rechecked"] == 1 and stats["invalid"] == 0
    # anchors exhausted: the reserve fills the batch, never a seen body
    bodies, _, stats = bo.select_batch(anchors[:1], anchors[:1], reserve, seen, 2)
    np.testing.assert_array_equal(bodies, np.stack([anchors[0], reserve[1]]))
    assert stats["from_reserve"] == 1


SMALL = dict(pop_size=8, generations=8, n_candidates=1000, ei_steps=30, gp_restarts=3, gp_max_iters=60)


@pytest.fixture(scope="module")
def run():
    config = bo.Config(**SMALL)
    chex.clear_trace_counter()
    algo = bo.Algorithm(config, programs=bo.BOPrograms(config, max_traces=1))  # a retrace raises
    state = algo.init(jax.random.PRNGKey(0))
    reports = []
    while not algo.done(state):
        [(state, report)] = run_generation([(algo, state)], fake_evaluate)
        reports.append(report)
    return config, algo, state, reports


def test_budget_validity_uniqueness_and_no_retrace(run):
    config, algo, state, reports = run
    assert int(state.generation) == config.generations and algo.evaluations(state) == {"Walker-v0": config.budget}
    bodies = np.asarray(state.pool.bodies[0], np.int64)
    assert len(np.unique(body_codes(bodies))) == config.budget  # new across the whole run
    for r in reports:
        task = r["tasks"]["Walker-v0"]
        assert len(task["bodies"]) == config.pop_size
        valid = valid_mask(task["bodies"])
        np.testing.assert_array_equal(task["fitness"][~valid], bo.INVALID_FITNESS)
    assert reports[-1]["gp"]["Walker-v0"]["refit"] is False and reports[0]["gp"]["Walker-v0"]["refit"] is True


def test_bo_beats_random_search_on_actuator_count(run):
    config, _, state, _ = run
    fitness = np.sort(np.asarray(state.pool.fitness[0]))[::-1]
    random = [
        np.sort(np.isin(bo.sample_uniform_valid(np.random.default_rng(s), config.budget), (3, 4)).sum((1, 2)))[::-1]
        for s in range(5)
    ]
    assert fitness[0] > max(r[0] for r in random)
    assert fitness[:5].mean() > max(r[:5].mean() for r in random)


def test_invalid_rounded_optimum_is_preset_not_trained(run, monkeypatch):
    config, algo, _, _ = run
    state = algo.init(jax.random.PRNGKey(3))
    [(state, _)] = run_generation([(algo, state)], fake_evaluate)
    progs = algo.programs()
    real = progs.propose

    def invalid_optima(*args):
        order, rounded, ei0, ei1 = real(*args)
        return order, jnp.zeros_like(rounded), ei0, ei1  # every optimum rounds to the empty body

    monkeypatch.setattr(progs, "propose", invalid_optima)
    trained = []

    def recording(task, bodies, *a, **k):
        trained.extend(bodies)
        return fake_evaluate(task, bodies, *a, **k)

    again = algo.ask(state)[1]["Walker-v0"].bodies
    [(state, report)] = run_generation([(algo, state)], recording)
    task = report["tasks"]["Walker-v0"]
    np.testing.assert_array_equal(again, task["bodies"])  # ask is a pure function of the state
    assert not task["bodies"][0].any() and task["fitness"][0] == bo.INVALID_FITNESS
    assert task["invalid"] == 1 and task["from_anchor"] == config.pop_size - 1  # duplicates fall back
    assert len(trained) == config.pop_size - 1 and all(is_valid(b) for b in trained)
    assert float(state.pool.fitness[0, config.pop_size]) == bo.INVALID_FITNESS and int(state.pool.count[0]) == 16
    # with the re-check, the anchor replaces it and nothing is preset
    checked = bo.Algorithm(dataclasses.replace(config, recheck_constraint=True))
    monkeypatch.setattr(bo.programs_for(checked.config), "propose", invalid_optima)
    prop = checked.ask(state)[1]["Walker-v0"]
    assert np.isnan(prop.preset).all() and valid_mask(prop.bodies).all()


def test_config_validation():
    with pytest.raises(ValueError, match="n_candidates"):
        bo.Config(pop_size=25, n_candidates=100)
    with pytest.raises(ValueError, match="ei_steps"):
        bo.Config(ei_steps=0)
    with pytest.raises(ValueError, match="recheck_constraint"):
        bo.Config(recheck_constraint=1)
    for preset, sizes in (("tiny", dict(pop_size=3, generations=2)), ("smoke", dict(pop_size=6, generations=4))):
        bo.Config(**sizes, **bo.PRESET_OVERRIDES[preset])

"""RoboGAN (our approximation): straight-through sampling, the GAN losses, learning a toy target, the GA
mutation, budget accounting with pending children, uniqueness across the run, no retrace, exact resume."""

import dataclasses

import misco_jax  # noqa: F401  (x64 on: the networks must stay float32 explicitly)
import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import serialization

from misco_jax.algorithms import robogan as algo_mod
from misco_jax.algorithms.base import run_generation
from misco_jax.algorithms.pool import add_to_pool
from misco_jax.bodies import body_hash, is_valid
from misco_jax.models import robogan as gan
from fakes import TINY_PPO, fake_evaluate as _fake_evaluate

GCFG = gan.GANConfig()
SINGLE = algo_mod.Config(pop_size=8, generations=3, gan_updates=10, batch_size=32, ppo=TINY_PPO)
_init = jax.jit(lambda key: gan.init_params(key, GCFG))
_generate = jax.jit(lambda p, key: gan.generate(p, key, 7, GCFG))


def test_generator_output_and_param_shapes():
    params = _init(jax.random.PRNGKey(0))
    assert params["generator"]["hidden_0"]["kernel"].shape == (32, 128)
    assert params["generator"]["out"]["kernel"].shape == (128, 125)
    assert params["discriminator"]["hidden_1"]["kernel"].shape == (128, 128)
    assert params["discriminator"]["out"]["kernel"].shape == (128, 1)
    onehot, bodies = _generate(params["generator"], jax.random.PRNGKey(1))
    assert onehot.shape == (7, 125) and onehot.dtype == jnp.float32
    assert bodies.shape == (7, 5, 5) and bodies.dtype == jnp.int32
    blocks = np.asarray(onehot).reshape(7, 25, 5)
    assert set(np.unique(blocks)) <= {0.0, 1.0} and np.all(blocks.sum(-1) == 1)
    assert np.array_equal(blocks.argmax(-1).reshape(7, 5, 5), np.asarray(bodies))
    assert gan.discriminate(params["discriminator"], onehot, GCFG).shape == (7,)


def test_straight_through_gumbel():
    logits = jnp.array([[1.0, -0.5, 0.3, 2.0, 0.0]], jnp.float32)
    key, tau = jax.random.PRNGKey(3), 0.7
    w = jnp.array([[0.3, -1.0, 2.0, 0.5, 1.5]], jnp.float32)
    g = jax.random.gumbel(key, logits.shape, jnp.float32)
    hard = gan.gumbel_straight_through(key, logits, tau)
    assert hard.tolist() == jax.nn.one_hot(jnp.argmax(logits + g, -1), 5).tolist()  # forward: a one-hot sample
    st = jax.grad(lambda lg: jnp.sum(w * gan.gumbel_straight_through(key, lg, tau)))(logits)
    soft = jax.grad(lambda lg: jnp.sum(w * jax.nn.softmax((lg + g) / tau, -1)))(logits)
    np.testing.assert_allclose(st, soft, rtol=1e-6)  # backward: the relaxed sample's gradient
    assert float(jnp.abs(st).sum()) > 0
    # the forward samples follow softmax(logits) (Gumbel-max)
    samples = jax.jit(gan.gumbel_straight_through)(jax.random.PRNGKey(4), jnp.tile(logits, (40_000, 1)), tau)
    np.testing.assert_allclose(samples.mean(0), jax.nn.softmax(logits[0]), atol=0.01)


def test_losses_are_the_non_saturating_gan_loss():
    params = _init(jax.random.PRNGKey(0))
    real, _ = gan.generate(params["generator"], jax.random.PRNGKey(5), 6, GCFG)
    fake, _ = gan.generate(params["generator"], jax.random.PRNGKey(6), 6, GCFG)
    d = params["discriminator"]
    sig = lambda x: 1 / (1 + np.exp(-np.asarray(x, np.float64)))  # noqa: E731
    bce = -np.mean(np.log(sig(gan.discriminate(d, real, GCFG)))) - np.mean(
        np.log(1 - sig(gan.discriminate(d, fake, GCFG)))
    )
    assert float(gan.discriminator_loss(d, real, fake, GCFG)) == pytest.approx(bce, rel=1e-5)
    fake_g, _ = gan.generate(params["generator"], jax.random.PRNGKey(7), 6, GCFG)
    ns = -np.mean(np.log(sig(gan.discriminate(d, fake_g, GCFG))))  # -log D(G(z)), not log(1 - D(G(z)))
    g_loss = gan.generator_loss(params["generator"], d, jax.random.PRNGKey(7), 6, GCFG)
    assert float(g_loss) == pytest.approx(ns, rel=1e-5)


def test_gan_moves_its_samples_towards_the_positives():
    """Toy case: the fittest half of the pool is vertical actuators, the rest soft; after training the
    generator draws mostly vertical actuators (about 1 in 5 at init)."""
    config = SINGLE
    assert config.num_positives == 4
    algo = algo_mod.Algorithm(config)
    state = algo.init(jax.random.PRNGKey(0))
    good = np.full((4, 5, 5), 4)
    good[np.arange(4), 0, np.arange(4)] = 1  # four distinct mostly-vertical-actuator bodies
    bad = np.full((4, 5, 5), 2)
    pool = add_to_pool(state.pool, 0, np.concatenate([bad, good]), np.array([0, 0, 0, 0, 9, 9, 9, 9.0]), 0)
    chex.clear_trace_counter()
    progs = algo_mod.Programs(config, max_traces=1)  # 300 updates instead of the config's 10: data, one trace

    def share_of_4(params):
        bodies = jnp.concatenate([progs.sample(params, jax.random.PRNGKey(i), 0) for i in range(20)])
        return float(jnp.mean(bodies == 4))

    before = share_of_4(state.params)
    params, _, d_loss, g_loss = progs.update(state.params, state.opt_state, jax.random.PRNGKey(1), pool, jnp.int32(300))
    after = share_of_4(params)
    assert before < 0.35 and after > 0.75, (before, after)
    assert np.isfinite(d_loss).all() and np.isfinite(g_loss).all()


def test_elite_indices_ignore_padding():
    idx, n = algo_mod.elite_indices(jnp.array([1.0, 5.0, 3.0, 5.0, 99.0]), 4, 3)
    assert idx.tolist() == [1, 3, 2] and int(n) == 3  # best first, ties stable, padding (99) never ranked
    _, n = algo_mod.elite_indices(jnp.array([1.0, 5.0, 0.0, 0.0]), 2, 3)
    assert int(n) == 2


def test_mutation_is_evogyms():
    rng = np.random.default_rng(0)
    parent = np.full((5, 5), 4)
    children = [algo_mod.mutate(parent, rng, 0.1, attempts=1) for _ in range(4000)]
    children = np.stack([c for c in children if c is not None])
    changed = children != 4
    # a voxel is redrawn with p 0.1 from (3/7, 1/7, 1/7, 1/7, 1/7); redrawing a 4 leaves it unchanged
    assert changed.mean() == pytest.approx(0.1 * 6 / 7, abs=0.01)
    new = children[changed]
    assert np.mean(new == 0) == pytest.approx(0.5, abs=0.05)  # 3/7 out of the 6/7 that change it
    assert all(is_valid(c) for c in children)
    seen = {body_hash(parent)}
    kids = algo_mod.ga_children(parent[None], 6, rng, seen, max_tries=4)
    assert len(kids) <= 4 and len({body_hash(k) for k in kids}) == len(kids)
    assert body_hash(parent) not in {body_hash(k) for k in kids} and len(seen) == 1 + len(kids)


def _run(config, key, programs=None):
    algo = algo_mod.Algorithm(config, programs)
    state = algo.init(key)
    reports = []
    while not algo.done(state):
        [(state, report)] = run_generation([(algo, state)], _fake_evaluate)
        reports.append(report)
    return algo, state, reports


def test_loop_budget_children_uniqueness_improvement_and_no_retrace():
    config = algo_mod.Config(
        tasks=("Walker-v0", "Climber-v0"), pop_size=10, generations=5, gan_updates=100, batch_size=32, ppo=TINY_PPO
    )
    chex.clear_trace_counter()
    progs = algo_mod.Programs(config, max_traces=1)  # a second trace of init, sample or update raises
    algo, state, reports = _run(config, jax.random.PRNGKey(0), progs)
    assert state.pool.count.tolist() == [50, 50] == [config.budget] * 2
    assert int(state.pending_count.sum()) == 0  # none made after the last generation
    for report in reports:
        for rep in report["tasks"].values():
            assert len(rep["bodies"]) == 10 and all(is_valid(b) for b in rep["bodies"])
            expected_children = 0 if report["generation"] == 0 else config.num_children
            assert rep["mutated"] == expected_children and rep["generated"] == 10 - expected_children
    for t in range(2):  # new across the whole run, children and generated alike
        bodies = np.asarray(state.pool.bodies[t])
        assert len({body_hash(b) for b in bodies}) == 50
        gen = np.asarray(state.pool.generation[t])
        fit = np.asarray(state.pool.fitness[t])
        assert fit[gen == 4].mean() > fit[gen == 0].mean() + 1.0


def test_checkpoint_round_trip_resumes_exactly():
    config = SINGLE
    algo = algo_mod.Algorithm(config)
    state = algo.init(jax.random.PRNGKey(2))
    [(state, _)] = run_generation([(algo, state)], _fake_evaluate)
    assert int(state.pending_count[0]) == config.num_children > 0
    template = algo.init(jax.random.PRNGKey(99))  # init doubles as the restore template
    restored = serialization.from_bytes(template, serialization.to_bytes(state))
    restored = jax.tree.map(jnp.asarray, restored)  # as orbax restores into a template of jax arrays
    [(a, rep_a)] = run_generation([(algo, state)], _fake_evaluate)
    [(b, rep_b)] = run_generation([(algo, restored)], _fake_evaluate)
    assert np.array_equal(rep_a["tasks"]["Walker-v0"]["bodies"], rep_b["tasks"]["Walker-v0"]["bodies"])
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        assert np.array_equal(np.asarray(x), np.asarray(y))


def test_config_validation():
    with pytest.raises(ValueError, match="mutated_fraction"):
        algo_mod.Config(mutated_fraction=1.0)
    with pytest.raises(ValueError, match="positive_fraction"):
        algo_mod.Config(positive_fraction=0.0)
    with pytest.raises(ValueError, match="gan_updates"):
        algo_mod.Config(gan_updates=-1)
    with pytest.raises(ValueError, match="gumbel_tau"):
        algo_mod.Config(gumbel_tau=0.0)
    config = algo_mod.Config()
    assert (config.pop_size, config.generations, config.budget) == (25, 40, 1000)
    assert (config.num_positives, config.num_children) == (12, 12)
    assert set(algo_mod.PRESET_OVERRIDES["tiny"]) <= {f.name for f in dataclasses.fields(algo_mod.Config)}

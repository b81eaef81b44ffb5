"""MorphVAE: the reference's parameter count, init, the ELBO by hand, the Adam reset, and the EDA loop."""

import dataclasses
import math

import misco_jax  # noqa: F401  (x64 on: the model must stay float32 explicitly)
import chex
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from misco_jax.algorithms import morphvae as algo_mod
from misco_jax.algorithms.eda import EDAPrograms
from misco_jax.algorithms.base import run_generation
from misco_jax.algorithms.pool import add_to_pool
from misco_jax.bodies import is_valid
from misco_jax.models import morphvae as m
from misco_jax.models.mecvae import param_count
from fakes import TINY_PPO, fake_evaluate as _fake_evaluate

CFG = m.MorphVAEConfig(num_tasks=3)


@pytest.fixture(scope="module")
def params():
    return jax.jit(m.init_params)(jax.random.PRNGKey(0), CFG)


def _shapes(config):
    return jax.eval_shape(lambda k: m.init_params(k, config), jax.random.PRNGKey(0))


def test_param_count_is_the_references():
    shapes = _shapes(CFG)
    assert param_count(shapes) == 230_909
    assert m.block_param_counts(shapes) == {"emb_y": 512, "prior": 82_560, "decoder": 65_661, "encoder": 82_176}
    # the encoder reads the 125-dim body only; the task embedding has one input per task
    assert shapes["encoder"]["hidden_0"]["kernel"].shape == (125, 128)
    assert param_count(_shapes(m.MorphVAEConfig(num_tasks=2))) == 230_909 - 128


def test_init_follows_custom_mlp(params):
    assert {x.dtype for x in jax.tree_util.tree_leaves(params)} == {jnp.dtype(jnp.float32)}
    hidden = params["decoder"]["hidden_1"]["kernel"]
    assert abs(float(hidden.std()) - 1e-3) < 1e-4
    emb = params["emb_y"]["out"]["kernel"]  # an output layer: torch's U(+-1/sqrt(3))
    assert float(jnp.abs(emb).max()) <= 1 / math.sqrt(3) and float(emb.std()) > 0.3
    # an untrained model is close to i.i.d. per voxel: the decoder's output bias at every latent
    bodies = m.sample_bodies(params, jax.random.PRNGKey(1), jnp.zeros(400, jnp.int32), CFG)
    assert bodies.shape == (400, 5, 5) and bodies.dtype == jnp.int32
    assert 0.1 < float(jnp.mean(bodies == 0)) < 0.35


def test_elbo_by_hand(params):
    bodies = jax.random.randint(jax.random.PRNGKey(2), (4, 5, 5), 0, 5)
    tasks = jnp.array([0, 1, 2, 1], jnp.int32)
    key = jax.random.PRNGKey(3)
    terms = m.elbo_terms(params, key, bodies, tasks, CFG)
    q_loc, q_scale = m.encode(params, bodies, CFG)
    p_loc, p_scale = m.prior(params, tasks, CFG)
    h = q_loc + q_scale * jax.random.normal(key, q_loc.shape, jnp.float32)
    logits = np.asarray(m.decode_logits(params, h, CFG), np.float64).reshape(4, 25, 5)
    x = np.asarray(bodies).reshape(4, 25)
    log_px = np.array(
        [sum(logits[b, v, x[b, v]] - np.log(np.exp(logits[b, v]).sum()) for v in range(25)) for b in range(4)]
    )

    def logpdf(z, loc, scale):
        z, loc, scale = (np.asarray(a, np.float64) for a in (z, loc, scale))
        return np.sum(-0.5 * ((z - loc) / scale) ** 2 - np.log(scale) - 0.5 * np.log(2 * np.pi), axis=-1)

    kl = logpdf(h, q_loc, q_scale) - logpdf(h, p_loc, p_scale)  # one-sample Monte Carlo, as coded
    np.testing.assert_allclose(terms["log_px"], log_px, rtol=1e-4)
    np.testing.assert_allclose(terms["kl"], kl, rtol=1e-3, atol=1e-2)
    weights = jnp.array([1.0, 0.0, 1.0, 1.0])
    expected = -np.sum(np.asarray(weights) * (log_px - kl))  # summed over the batch, masked rows dropped
    assert float(m.elbo_loss(params, key, bodies, tasks, CFG, weights)) == pytest.approx(expected, rel=1e-4)


def test_gradients_reach_the_samples(params):
    """With a large step size the model learns a one-design batch, so loss and sampling are wired up."""
    update = jax.jit(m.make_update(CFG, optax.adam(3e-3)))
    opt = optax.adam(3e-3).init(params)
    bodies = jnp.full((16, 5, 5), 4, jnp.int32)
    tasks = jnp.zeros(16, jnp.int32)
    p = params
    for i in range(150):
        p, opt, _ = update(p, opt, jax.random.PRNGKey(i), bodies, tasks)
    sampled = m.sample_bodies(p, jax.random.PRNGKey(9), tasks, CFG)
    assert float(jnp.mean(sampled == 4)) > 0.8


def test_generation0_adam_reset_and_update_count():
    config = algo_mod.Config(tasks=("Walker-v0", "Climber-v0"), pop_size=4, generations=2, ppo=TINY_PPO)
    algo = algo_mod.Algorithm(config)
    state = algo.init(jax.random.PRNGKey(0))
    pool = state.pool
    for t in range(2):
        pool = add_to_pool(pool, t, np.full((4, 5, 5), 3), np.arange(4.0), 0)
    chex.clear_trace_counter()
    progs = EDAPrograms(config, max_traces=1)  # n_updates and the reset flag are data: one trace
    count = lambda opt: int(opt[0].count)  # noqa: E731  (optax adam: (ScaleByAdamState, EmptyState))
    _, opt, _ = progs.update(state.params, state.opt_state, state.key, pool, jnp.int32(3), jnp.asarray(True))
    assert count(opt) == 1  # re-created before each of the 3 steps, as in the code's generation 0
    _, opt, _ = progs.update(state.params, state.opt_state, state.key, pool, jnp.int32(3), jnp.asarray(False))
    assert count(opt) == 3
    same, _, _ = progs.update(state.params, state.opt_state, state.key, pool, jnp.int32(0), jnp.asarray(False))
    assert all(bool(jnp.all(a == b)) for a, b in zip(jax.tree.leaves(same), jax.tree.leaves(state.params)))


def test_loop_valid_unique_budget_and_no_retrace():
    config = algo_mod.Config(
        tasks=("Walker-v0", "Climber-v0"),
        pop_size=8,
        generations=3,
        vae_updates_low=5,
        vae_updates_high=9,
        ppo=TINY_PPO,
    )
    assert [config.vae_updates(g) for g in range(3)] == [5, 7, 9]
    chex.clear_trace_counter()
    algo = algo_mod.Algorithm(config, programs=EDAPrograms(config, max_traces=1))  # a retrace raises
    state = algo.init(jax.random.PRNGKey(0))
    while not algo.done(state):
        [(state, report)] = run_generation([(algo, state)], _fake_evaluate)
        assert report["model_updates"] == config.vae_updates(report["generation"])
        for rep in report["tasks"].values():
            assert len({b.tobytes() for b in rep["bodies"]}) == 8 and all(is_valid(b) for b in rep["bodies"])
    assert state.pool.count.tolist() == [24, 24] and int(state.generation) == 3
    assert algo.evaluations(state) == {"Walker-v0": 24, "Climber-v0": 24}


def test_config_validation():
    assert algo_mod.Config().tasks == ("Walker-v0", "Climber-v0", "DownStepper-v0")
    with pytest.raises(ValueError, match="max_batch"):
        algo_mod.Config(max_batch=0)
    with pytest.raises(ValueError, match="tau"):
        algo_mod.Config(tau=0.0)
    with pytest.raises(ValueError, match="algo"):
        algo_mod.Config(algo="misco-a")
    assert set(algo_mod.PRESET_OVERRIDES["tiny"]) <= {f.name for f in dataclasses.fields(algo_mod.Config)}

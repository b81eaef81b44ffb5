"""MEC-VAE and UMDA: parameter counts, init, encoding, NCA wiring, sampling, loss, training steps, retracing."""

import math

import misco_jax  # noqa: F401  (x64 on: everything below must stay float32 explicitly)
import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.scipy.stats import norm

from misco_jax.bodies import from_one_hot, one_hot
from misco_jax.models import mecvae as m
from misco_jax.models import umda

CFG = m.MECVAEConfig(num_tasks=3)


@pytest.fixture(scope="module")
def params():
    return jax.jit(m.init_params)(jax.random.PRNGKey(0), CFG)  # jitted, so the persistent cache keeps it


@pytest.fixture(scope="module")
def batch():
    bodies = jax.random.randint(jax.random.PRNGKey(5), (12, 5, 5), 0, 5).astype(jnp.int32)
    bodies = bodies.at[:6, 2:, :].set(3)  # a skewed batch so that a few Adam steps have something to fit
    return bodies, jnp.arange(12, dtype=jnp.int32) % 3


def _shapes(config):
    return jax.eval_shape(lambda k: m.init_params(k, config), jax.random.PRNGKey(0))


@pytest.mark.parametrize(
    "config,total",
    [
        (CFG, 322_693),
        (m.MECVAEConfig(variant="no_nca"), 297_989),
        (m.MECVAEConfig(variant="attention"), 347_909),
        (m.MECVAEConfig(variant="attention", attention_mask="local"), 347_909),
        (m.MECVAEConfig(condition_encoder=False), 322_693 - 128 * 128),
        (m.MECVAEConfig(nca_update="concat"), 322_693 + 128 * 64 + 64),
    ],
)
def test_param_counts(config, total):
    assert m.param_count(_shapes(config)) == total


def test_block_counts():
    assert m.block_param_counts(_shapes(CFG)) == {
        "encoder": 98_560,
        "embeddings": 704,
        "prior": 82_560,
        "phi": 74_176,
        "nca": 24_704,
        "output": 41_989,
    }
    assert m.block_param_counts(_shapes(m.MECVAEConfig(variant="attention")))["attention"] == 3 * (
        3 * 64 * 64 + 3 * 64 + 64 * 64 + 64
    )


def test_init_float32_and_distributions(params):
    assert {x.dtype for x in jax.tree_util.tree_leaves(params)} == {jnp.dtype(jnp.float32)}
    for table in (params["emb_y"], params["emb_x"]):
        assert table.min() >= 0.0 and table.max() < 1.0 and 0.4 < float(table.mean()) < 0.6
    hidden = params["phi"]["hidden_1"]["kernel"]  # custom_mlp hidden layer: N(0, 1e-3^2)
    assert abs(float(hidden.std()) - 1e-3) < 1e-4 and abs(float(params["phi"]["hidden_1"]["bias"].std()) - 1e-3) < 3e-4
    out = params["output"]["out"]  # torch default: U(+-1/sqrt(128)) for kernel and bias
    bound = 1 / math.sqrt(128)
    for leaf in (out["kernel"], out["bias"]):
        assert float(jnp.abs(leaf).max()) <= bound
    assert float(jnp.abs(out["kernel"]).max()) > 0.8 * bound
    assert float(jnp.abs(params["nca"]["rule"]["out"]["kernel"]).max()) > 0.8 / math.sqrt(64)


def test_onehot_order_and_roundtrip():
    body = jnp.zeros((5, 5), jnp.int32).at[1, 3].set(4).at[4, 0].set(2)
    onehot = one_hot(body)
    assert onehot.shape == (125,) and onehot.dtype == jnp.float32 and float(onehot.sum()) == 25
    assert onehot[5 * (5 * 1 + 3) + 4] == 1 and onehot[5 * (5 * 4 + 0) + 2] == 1 and onehot[5 * 7 + 0] == 1
    bodies = jax.random.randint(jax.random.PRNGKey(1), (3, 5, 5), 0, 5)
    np.testing.assert_array_equal(from_one_hot(one_hot(bodies)), bodies)


def test_neighbour_stack_zero_padding():
    h = (10.0 * jnp.arange(5)[:, None] + jnp.arange(5)[None, :]).astype(jnp.float32)[..., None] + 1.0
    nb = m.neighbour_stack(h[None])[0]  # (5, 5, 5): up, down, left, right, self
    assert nb.shape == (5, 5, 5) and nb.dtype == jnp.float32
    np.testing.assert_array_equal(nb[0, 0], [0, 11, 0, 2, 1])  # corner: no up, no left
    np.testing.assert_array_equal(nb[4, 4], [35, 0, 44, 0, 45])  # corner: no down, no right
    np.testing.assert_array_equal(nb[2, 3], [14, 34, 23, 25, 24])
    np.testing.assert_array_equal(nb[0, 2, 0], 0.0)


def test_attention_masks():
    code, local = m.attention_allowed("code"), m.attention_allowed("local")
    v = lambda r, c: 5 * r + c  # noqa: E731
    assert bool(code[v(2, 2), v(2, 2)]) and not bool(code[v(2, 2), v(1, 2)]) and bool(code[v(2, 2), v(1, 1)])
    assert bool(code[v(0, 0), v(4, 4)]) and int(code.sum()) == 625 - 2 * 40
    assert bool(local[v(2, 2), v(1, 2)]) and not bool(local[v(2, 2), v(1, 1)]) and int(local.sum()) == 25 + 80


def _mlp(p, x, heads=False):
    i = 0
    while f"hidden_{i}" in p:
        x = jax.nn.relu(x @ p[f"hidden_{i}"]["kernel"] + p[f"hidden_{i}"]["bias"])
        i += 1
    if heads:
        return x @ p["loc"]["kernel"] + p["loc"]["bias"], jnp.exp(x @ p["scale"]["kernel"] + p["scale"]["bias"])
    return x @ p["out"]["kernel"] + p["out"]["bias"]


@jax.jit
def _decoder_wiring(params, key):
    # Larger random weights than the near-zero init, so that a wiring error cannot hide; one draw for all
    # leaves because every separate draw is a separate threefry program to compile.
    leaves, tree = jax.tree_util.tree_flatten(params)
    noise = 0.05 * jax.random.normal(key, (sum(x.size for x in leaves),), jnp.float32)
    offsets = np.cumsum([0] + [x.size for x in leaves])
    big = jax.tree_util.tree_unflatten(
        tree, [noise[a:b].reshape(x.shape) for a, b, x in zip(offsets[:-1], offsets[1:], leaves)]
    )
    latents = jax.random.normal(jax.random.fold_in(key, 1), (2, 128), jnp.float32)
    rows = jnp.repeat(jnp.arange(5), 5)
    cols = jnp.tile(jnp.arange(5), 5)
    pos = jnp.concatenate([big["emb_x"][rows], big["emb_x"][cols]], -1)
    h = _mlp(
        big["phi"],
        jnp.concatenate([jnp.broadcast_to(latents[:, None], (2, 25, 128)), jnp.broadcast_to(pos, (2, 25, 128))], -1),
    ).reshape(2, 5, 5, 64)
    h = jax.lax.fori_loop(0, 30, lambda _, h: h + _mlp(big["nca"]["rule"], m.neighbour_stack(h)), h)
    return m.decode_logits(big, latents, CFG), _mlp(big["output"], h)


def test_decoder_wiring_matches_hand_written_nca(params):
    got, want = _decoder_wiring(params, jax.random.PRNGKey(3))
    assert got.shape == (2, 5, 5, 5) and got.dtype == jnp.float32
    assert float(jnp.std(want)) > 0.1  # the check is not vacuous
    np.testing.assert_allclose(got, want, rtol=2e-4, atol=2e-4)


def test_generation0_is_near_uniform(params):
    bodies = jax.jit(m.sample_bodies)(params, jax.random.PRNGKey(11), jnp.arange(1000) % 3, CFG)
    assert bodies.shape == (1000, 5, 5) and bodies.dtype == jnp.int32
    shares = np.bincount(np.asarray(bodies).ravel(), minlength=5) / bodies.size
    assert shares.shape == (5,) and np.all(np.abs(shares - 0.2) < 0.05), shares


def test_sampling_shapes_keys_and_no_retrace(params):
    # Task ids and keys are data: one trace serves every task mix and key of the same batch size.
    sample = jax.jit(chex.assert_max_traces(m.sample_bodies, n=1))
    tasks = jnp.array([0, 1, 2, 2], jnp.int32)
    first = sample(params, jax.random.PRNGKey(2), tasks, CFG)
    assert first.shape == (4, 5, 5) and first.dtype == jnp.int32
    assert int(first.min()) >= 0 and int(first.max()) <= 4
    np.testing.assert_array_equal(sample(params, jax.random.PRNGKey(2), tasks, CFG), first)
    for seed, other in [(3, [0, 0, 0, 0]), (4, [2, 1, 0, 1]), (5, [1, 1, 1, 1])]:
        out = sample(params, jax.random.PRNGKey(seed), jnp.asarray(other, jnp.int32), CFG)
        assert out.shape == (4, 5, 5) and not np.array_equal(out, first)


def test_prior_and_latents(params):
    tasks = jnp.array([0, 1, 2], jnp.int32)
    loc, scale = m.prior(params, tasks, CFG)
    assert loc.shape == scale.shape == (3, 128) and loc.dtype == scale.dtype == jnp.float32
    np.testing.assert_allclose(scale, 1.0, atol=0.2)  # exp of a small linear head
    latents = m.sample_latents(params, jax.random.PRNGKey(2), tasks, CFG)
    assert latents.shape == (3, 128) and latents.dtype == jnp.float32
    assert not np.array_equal(loc[0], loc[1])  # tasks differ through the learned embedding


def _loss_two_embeddings(params, emb_enc, emb_prior, key, bodies, tasks):
    """The ELBO written out independently, with separate emb_y copies on the encoder and prior sides."""
    q_loc, q_scale = m.encode({**params, "emb_y": emb_enc}, bodies, tasks, CFG)
    p_loc, p_scale = m.prior({**params, "emb_y": emb_prior}, tasks, CFG)
    h = q_loc + q_scale * jax.random.normal(key, q_loc.shape, jnp.float32)
    logp_x = jax.nn.log_softmax(m.decode_logits(params, h, CFG), -1)
    recon = jnp.take_along_axis(logp_x, bodies[..., None], -1).sum()
    return -(recon + norm.logpdf(h, p_loc, p_scale).sum() - norm.logpdf(h, q_loc, q_scale).sum())


@jax.jit
def _loss_checks(params, key, bodies, tasks):
    weights = jnp.zeros(bodies.shape[0], jnp.float32).at[:5].set(1.0)
    loss, grads = jax.value_and_grad(m.elbo_loss)(params, key, bodies, tasks, CFG)
    emb = params["emb_y"]
    ref, (g_enc, g_prior) = jax.value_and_grad(_loss_two_embeddings, argnums=(1, 2))(
        params, emb, emb, key, bodies, tasks
    )
    return {
        "loss": loss,
        "grads": grads,
        "terms": m.elbo_terms(params, key, bodies, tasks, CFG),
        "weighted": m.elbo_loss(params, key, bodies, tasks, CFG, weights),
        "ref": ref,
        "g_enc": g_enc,
        "g_prior": g_prior,
    }


@pytest.fixture(scope="module")
def loss_checks(params, batch):
    return _loss_checks(params, jax.random.PRNGKey(7), *batch)


def test_loss_is_finite_and_summed(loss_checks):
    loss, terms = loss_checks["loss"], loss_checks["terms"]
    assert loss.shape == () and loss.dtype == jnp.float32 and bool(jnp.isfinite(loss))
    assert all(v.shape == (12,) and v.dtype == jnp.float32 for v in terms.values())
    np.testing.assert_allclose(loss, -jnp.sum(terms["elbo"]), rtol=1e-6)
    np.testing.assert_allclose(terms["kl"], terms["log_q"] - terms["log_p"], rtol=1e-5, atol=1e-5)
    # Summed, not averaged: at init each robot costs ~ 25 log 5 nats of reconstruction.
    assert abs(float(loss) / 12 - 25 * math.log(5)) < 3.0
    np.testing.assert_allclose(loss_checks["weighted"], -jnp.sum(terms["elbo"][:5]), rtol=1e-6)
    chex.assert_tree_all_finite(loss_checks["grads"])
    assert {x.dtype for x in jax.tree_util.tree_leaves(loss_checks["grads"])} == {jnp.dtype(jnp.float32)}


def test_loss_matches_independent_elbo_and_emb_y_gets_both_gradients(loss_checks):
    np.testing.assert_allclose(loss_checks["loss"], loss_checks["ref"], rtol=1e-5)
    g_enc, g_prior = loss_checks["g_enc"], loss_checks["g_prior"]
    # Every task occurs in the batch, so every row of emb_y is reached through both the encoder and the prior.
    assert float(jnp.abs(g_enc).min()) > 0 and float(jnp.abs(g_prior).min()) > 0
    np.testing.assert_allclose(loss_checks["grads"]["emb_y"], g_enc + g_prior, rtol=1e-3, atol=1e-7)


def test_adam_steps_reduce_loss(params, batch):
    bodies, tasks = batch
    opt = m.make_optimizer()
    update = jax.jit(m.make_update(CFG, opt))
    state = opt.init(params)
    eval_keys = [jax.random.PRNGKey(100), jax.random.PRNGKey(101)]
    # update() returns the loss at its input params, so the same program also measures before and after.
    before = np.mean([float(update(params, state, k, bodies, tasks)[2]) for k in eval_keys])
    p = params
    for i in range(15):
        p, state, loss = update(p, state, jax.random.PRNGKey(200 + i), bodies, tasks)
        assert bool(jnp.isfinite(loss))
    after = np.mean([float(update(p, state, k, bodies, tasks)[2]) for k in eval_keys])
    assert after < before - 1.0, (before, after)
    assert {x.dtype for x in jax.tree_util.tree_leaves(p)} == {jnp.dtype(jnp.float32)}
    assert all(x.dtype in (jnp.float32, jnp.int32) for x in jax.tree_util.tree_leaves(state))


@pytest.mark.parametrize(
    "config,with_grad",
    [
        # Gradients only where a variant adds a risk of its own (attention's -inf mask inside a softmax).
        (m.MECVAEConfig(variant="no_nca"), False),
        (m.MECVAEConfig(variant="attention"), True),
        (m.MECVAEConfig(nca_update="concat", kl="analytic", condition_encoder=False, num_tasks=2), False),
    ],
    ids=["no_nca", "attention", "concat_analytic_no_condition"],
)
def test_variants_init_and_train(config, with_grad, batch):
    # Sampling differs from the loss's decoder pass only in the variant-independent prior and categorical
    # draws, so the loss (and its gradient) covers each variant's decoder; each compile costs seconds.
    bodies, tasks = batch
    tasks = tasks % config.num_tasks

    @jax.jit
    def run(key):
        p = m.init_params(key, config)
        loss_key = jax.random.fold_in(key, 1)
        if with_grad:
            loss, grads = jax.value_and_grad(m.elbo_loss)(p, loss_key, bodies, tasks, config)
        else:
            loss, grads = m.elbo_loss(p, loss_key, bodies, tasks, config), None
        enc = [m.encode(p, bodies[:2], jnp.full((2,), t, jnp.int32), config) for t in (0, 1)]
        return p, loss, grads, enc

    p, loss, grads, (enc0, enc1) = run(jax.random.PRNGKey(1))
    assert {x.dtype for x in jax.tree_util.tree_leaves(p)} == {jnp.dtype(jnp.float32)}
    assert bool(jnp.isfinite(loss)) and abs(float(loss) / 12 - 25 * math.log(5)) < 3.0
    if with_grad:
        chex.assert_tree_all_finite(grads)
        assert all(float(jnp.abs(g).max()) > 0 for g in jax.tree_util.tree_leaves(grads))
    if config.condition_encoder:
        assert not np.array_equal(enc0[0], enc1[0])
    else:
        chex.assert_trees_all_equal(enc0, enc1)  # w/o C: the posterior ignores the task


def test_config_validation_and_hashing():
    with pytest.raises(ValueError):
        m.MECVAEConfig(variant="transformer")
    with pytest.raises(ValueError):
        m.MECVAEConfig(nca_update="gru")
    with pytest.raises(ValueError):
        m.MECVAEConfig(num_tasks=0)
    assert hash(m.MECVAEConfig(hidden=[128, 128, 128])) == hash(CFG)
    assert jax.tree_util.tree_leaves(CFG) == []


@jax.jit
def _umda_run(key, bodies):
    return {
        "gen0": umda.sample_bodies(key, umda.uniform_probs(), 400),
        "probs": umda.fit_frequencies(bodies),
        "drawn": umda.sample_bodies(key, umda.fit_frequencies(bodies), 300),
        "masked": umda.fit_frequencies(bodies, jnp.array([1.0, 0.0, 1.0])),
        "subset": umda.fit_frequencies(bodies[jnp.array([0, 2])]),
        "top": umda.fit_top_fraction(bodies, jnp.array([1.0, 5.0, 3.0]), fraction=0.6),  # best 2: bodies 1, 2
        "log_prob": umda.log_prob(umda.fit_frequencies(bodies), bodies),
        "log_prob_empty": umda.log_prob(umda.fit_frequencies(bodies), jnp.zeros((5, 5), jnp.int32)),
    }


def test_umda():
    bodies = jnp.stack(
        [jnp.full((5, 5), 3, jnp.int32), jnp.full((5, 5), 3, jnp.int32).at[0, 0].set(1), jnp.full((5, 5), 4, jnp.int32)]
    )
    r = jax.tree_util.tree_map(np.asarray, _umda_run(jax.random.PRNGKey(0), bodies))
    assert r["gen0"].shape == (400, 5, 5) and r["gen0"].dtype == np.int32
    assert np.all(np.abs(np.bincount(r["gen0"].ravel(), minlength=5) / r["gen0"].size - 0.2) < 0.02)
    assert r["probs"].dtype == np.float32
    np.testing.assert_allclose(r["probs"][0, 0], [0, 1 / 3, 0, 1 / 3, 1 / 3], rtol=1e-6)
    np.testing.assert_allclose(r["probs"][2, 2], [0, 0, 0, 2 / 3, 1 / 3], rtol=1e-6)
    # No smoothing: a material absent at a position is never drawn there again.
    assert set(np.unique(r["drawn"][:, 2, 2])) == {3, 4} and not np.any(r["drawn"][:, 1, 1] == 0)
    np.testing.assert_allclose(r["masked"], r["subset"])
    np.testing.assert_allclose(r["top"][0, 0], [0, 0.5, 0, 0, 0.5])
    assert r["log_prob"].shape == (3,) and np.isclose(r["log_prob"][2], 25 * math.log(1 / 3), rtol=1e-5)
    assert r["log_prob_empty"] == -np.inf

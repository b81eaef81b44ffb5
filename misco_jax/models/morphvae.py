"""MorphVAE, the task-conditioned VAE baseline MISCO was built from, as pure functions of Flax params.

Architecture and initialisation follow the authors' code (`MorphVAE/VAE.py` in WoodySJR/MorphVAE; see
docs/evogym.md#morphvae), with hidden layers [128, 128, 128] and ReLU:

* task embedding `emb_y`: Linear(T -> 128) on the one-hot task. It is a custom_mlp with no hidden layer,
  i.e. a single *output* layer, so it gets torch's default U(+-1/sqrt(T)) init (MEC-VAE's emb_y is instead
  a free U[0, 1) table);
* prior `prior`: 128 -> 128 -> 128 -> 128 -> (loc 128, scale = exp(linear) 128), a diagonal std;
* decoder `decoder`: latent 128 -> 128 -> 128 -> 128 -> 125 logits, read as 25 x 5 categoricals (no
  per-voxel network, no position embedding, no NCA);
* encoder `encoder`: the 125-dim one-hot body only (not task-conditioned) -> 128 -> 128 -> 128 ->
  (loc 128, scale 128).

The layers are MEC-VAE's (`mecvae.MLP`, Pyro's custom_mlp init: hidden weights and biases N(0, 1e-3^2),
output layers torch's default), so an untrained model's logits are nearly the decoder's output bias and
generation 0 is close to i.i.d. per-voxel categoricals. The SS-VAE leftover `encoder_y` is never used
and is not built. T = 3 gives 230,909 trainable parameters, the authors' count: emb_y 3*128 + 128 =
512, prior 3 * 16,512 + 2 * 16,512 = 82,560, decoder 3 * 16,512 + 128 * 125 + 125 = 65,661, encoder
(125 * 128 + 128) + 2 * 16,512 + 2 * 16,512 = 82,176. The published script hard-codes 3 inputs to emb_y;
here it has `num_tasks` inputs, which is the same model for T = 3.

Loss: the negative ELBO with one reparameterised latent per robot and the single-sample Monte Carlo KL
(log q - log p at that latent), summed over the batch, as Pyro's TraceEnum_ELBO computes it there
(enumeration does nothing: every discrete site is observed), exactly as `mecvae.elbo_loss`.

Conventions (bodies, one-hot layout, task ids as int data) are MEC-VAE's; see misco_jax.models.mecvae.

API (all pure; keys explicit; `config` is a leafless pytree, so `jax.jit(f)` takes it as an argument):

    init_params(key, config) -> params
    prior(params, task_ids, config) -> (loc, scale)                 # (n, 128) each
    encode(params, bodies, config) -> (loc, scale)                  # q(H | X), no task input
    decode_logits(params, latents, config) -> (n, 5, 5, 5) float32
    sample_bodies(params, key, task_ids, config) -> (n, 5, 5) int32
    elbo_terms(params, key, bodies, task_ids, config) -> dict of (n,) arrays
    elbo_loss(params, key, bodies, task_ids, config, weights=None) -> scalar, summed over the batch
    make_update(config, optimizer=None) -> update(params, opt_state, key, bodies, task_ids, weights=None)
    block_param_counts(params); mecvae.param_count works on these params too
"""

from __future__ import annotations

from typing import Optional

import jax
import jax.numpy as jnp
import optax
from flax import linen as nn
from flax import struct
from jax.scipy.stats import norm

from misco_jax.bodies import one_hot
from misco_jax.models.mecvae import GRID, NUM_MATERIALS, NUM_VOXELS, ONEHOT_DIM, MLP, make_optimizer, param_count


@struct.dataclass
class MorphVAEConfig:
    """Static sizes of one MorphVAE (every field is static: a change recompiles)."""

    num_tasks: int = struct.field(pytree_node=False, default=3)
    hidden: tuple = struct.field(pytree_node=False, default=(128, 128, 128))
    task_dim: int = struct.field(pytree_node=False, default=128)
    latent_dim: int = struct.field(pytree_node=False, default=128)

    def __post_init__(self):
        for name in ("num_tasks", "task_dim", "latent_dim"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value <= 0:
                raise ValueError(f"MorphVAEConfig.{name} must be a positive integer, got {value!r}")
        sizes = tuple(self.hidden)
        if any(not isinstance(s, int) or isinstance(s, bool) or s <= 0 for s in sizes):
            raise ValueError(f"MorphVAEConfig.hidden must be positive integers, got {sizes!r}")
        object.__setattr__(self, "hidden", sizes)  # lists would make the config unhashable


class MorphVAE(nn.Module):
    """The Flax module behind the pure functions below; methods take float32 inputs."""

    config: MorphVAEConfig

    def setup(self):
        c = self.config
        self.emb_y = MLP((), c.task_dim)  # no hidden layer: one Linear with torch's default init
        self.prior = MLP(c.hidden, c.latent_dim, two_heads=True)
        self.decoder = MLP(c.hidden, ONEHOT_DIM)
        self.encoder = MLP(c.hidden, c.latent_dim, two_heads=True)

    def prior_dist(self, task_ids):
        return self.prior(self.emb_y(jax.nn.one_hot(task_ids, self.config.num_tasks, dtype=jnp.float32)))

    def encode(self, onehot):
        return self.encoder(onehot)

    def decode(self, latents):
        logits = self.decoder(latents)
        return logits.reshape(logits.shape[:-1] + (GRID, GRID, NUM_MATERIALS))

    def __call__(self, onehot, task_ids, eps):
        loc, scale = self.encode(onehot)
        self.prior_dist(task_ids)
        return self.decode(loc + scale * eps)


def init_params(key, config: MorphVAEConfig):
    """Fresh parameters (a dict pytree of float32 arrays) drawn with the reference's initialisation."""
    onehot = jnp.zeros((1, ONEHOT_DIM), jnp.float32)
    task_ids = jnp.zeros((1,), jnp.int32)
    eps = jnp.zeros((1, config.latent_dim), jnp.float32)
    return MorphVAE(config).init({"params": key}, onehot, task_ids, eps)["params"]


def _apply(params, config, method, *args):
    return MorphVAE(config).apply({"params": params}, *args, method=method)


def prior(params, task_ids, config: MorphVAEConfig):
    """p(H | t) = N(loc, diag(scale^2)) for task ids (n,): returns (loc, scale), each (n, latent_dim)."""
    return _apply(params, config, MorphVAE.prior_dist, jnp.asarray(task_ids))


def encode(params, bodies, config: MorphVAEConfig):
    """q(H | X) for bodies (n, 5, 5) int: (loc, scale), each (n, latent_dim). The task is not an input."""
    return _apply(params, config, MorphVAE.encode, one_hot(bodies))


def decode_logits(params, latents, config: MorphVAEConfig):
    """Per-voxel material logits (n, 5, 5, 5) float32 for latents (n, latent_dim)."""
    return _apply(params, config, MorphVAE.decode, jnp.asarray(latents, jnp.float32))


def sample_bodies(params, key, task_ids, config: MorphVAEConfig):
    """Ancestral samples (n, 5, 5) int32: H ~ p(H | t), then each voxel ~ Categorical(softmax(logits_v))
    independently given H (the code's OneHotCategorical over 25 x 5); no repair (the EDA loop filters)."""
    key_latent, key_voxels = jax.random.split(key)
    loc, scale = prior(params, task_ids, config)
    latents = loc + scale * jax.random.normal(key_latent, loc.shape, jnp.float32)
    logits = decode_logits(params, latents, config)
    return jax.random.categorical(key_voxels, logits, axis=-1).astype(jnp.int32)


def elbo_terms(params, key, bodies, task_ids, config: MorphVAEConfig):
    """Per-robot ELBO pieces, each (n,) float32, with one reparameterised latent h ~ q(H | x) each:
    log_px = sum_v log softmax(logits_v)[x_v], log_p = log p(h | t), log_q = log q(h | x),
    kl = log_q - log_p (the code's Monte Carlo estimate), elbo = log_px - kl."""
    model = MorphVAE(config)
    variables = {"params": params}
    onehot = one_hot(bodies)
    q_loc, q_scale = model.apply(variables, onehot, method=MorphVAE.encode)
    p_loc, p_scale = model.apply(variables, jnp.asarray(task_ids), method=MorphVAE.prior_dist)
    h = q_loc + q_scale * jax.random.normal(key, q_loc.shape, jnp.float32)
    logits = model.apply(variables, h, method=MorphVAE.decode)
    log_softmax = jax.nn.log_softmax(logits.reshape(logits.shape[:-3] + (NUM_VOXELS, NUM_MATERIALS)), axis=-1)
    log_px = jnp.sum(onehot.reshape(log_softmax.shape) * log_softmax, axis=(-2, -1))
    log_p = jnp.sum(norm.logpdf(h, p_loc, p_scale), axis=-1)
    log_q = jnp.sum(norm.logpdf(h, q_loc, q_scale), axis=-1)
    kl = log_q - log_p
    return {"log_px": log_px, "log_p": log_p, "log_q": log_q, "kl": kl, "elbo": log_px - kl}


def elbo_loss(params, key, bodies, task_ids, config: MorphVAEConfig, weights: Optional[jnp.ndarray] = None):
    """Negative ELBO summed (not averaged) over the batch; `weights` (n,) masks padded rows (0/1)."""
    elbo = elbo_terms(params, key, bodies, task_ids, config)["elbo"]
    if weights is not None:
        elbo = jnp.asarray(weights, jnp.float32) * elbo
    return -jnp.sum(elbo)


def make_update(config: MorphVAEConfig, optimizer: Optional[optax.GradientTransformation] = None):
    """A pure step update(params, opt_state, key, bodies, task_ids, weights=None) -> (params, opt_state, loss),
    one Adam step of elbo_loss (the reference's Adam 1e-4, betas (0.95, 0.999) unless `optimizer` is given)."""
    optimizer = make_optimizer() if optimizer is None else optimizer

    def update(params, opt_state, key, bodies, task_ids, weights=None):
        loss, grads = jax.value_and_grad(elbo_loss)(params, key, bodies, task_ids, config, weights)
        updates, opt_state = optimizer.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state, loss

    return update


def block_param_counts(params) -> dict:
    """Trainable scalars per top-level block (emb_y, prior, decoder, encoder)."""
    return {name: param_count(sub) for name, sub in params.items()}

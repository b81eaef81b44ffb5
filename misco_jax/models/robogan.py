"""A minimal GAN over 5x5 voxel bodies for the RoboGAN baseline (our own reading; RoboGAN has no public code).

APPROXIMATION. RoboGAN (Hu et al., ICRA 2022) is known only from the papers (docs/evogym.md#robogan): the
network sizes, noise, loss and the handling of discrete outputs are unpublished. This module is
a minimal re-implementation, and every choice below is ours:

* generator: z ~ N(0, I_32) -> 128 -> 128 -> 128 (ReLU) -> 125 logits, read as 25 x 5 categoricals; a
  body is drawn with the straight-through Gumbel-softmax: the forward value is the one-hot of
  argmax(logits + g) (an exact categorical sample), the backward pass is that of
  softmax((logits + g) / gumbel_tau);
* discriminator: the 125-dim one-hot -> 128 -> 128 (LeakyReLU 0.2, the usual GAN choice to keep
  gradients through D alive) -> 1 logit;
* every Linear has torch's default init U(+-1/sqrt(fan_in)) (`mecvae.Linear`, hidden=False), what a
  PyTorch re-implementation gets by default. The VAEs' custom_mlp N(0, 1e-3^2) hidden init is not used:
  it would make the generator's output almost independent of z at the start;
* loss: the non-saturating GAN loss, D: softplus(-D(real)) + softplus(D(fake)), G: softplus(-D(G(z))),
  each a batch mean; one D step then one G step per update, on fresh fakes;
* optimiser: Adam lr 2e-4, betas (0.5, 0.999) for both nets (the DCGAN setting, Radford et al. 2016).

API (pure; keys explicit; `config` is a leafless pytree):

    init_params(key, config) -> {"generator": ..., "discriminator": ...}
    generator_logits(gen_params, z, config) -> (n, 5, 5, 5) float32
    gumbel_straight_through(key, logits, tau) -> (n, 5, 5, 5) one-hot forward, soft gradient
    generate(gen_params, key, n, config) -> (onehot (n, 125) float32, bodies (n, 5, 5) int32)
    discriminate(disc_params, onehot, config) -> (n,) logits
    discriminator_loss / generator_loss; make_optimizer(config); make_update(config, optimizer)
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import optax
from flax import linen as nn
from flax import struct

from misco_jax.models.mecvae import GRID, NUM_MATERIALS, ONEHOT_DIM, Linear, make_optimizer as _adam


@struct.dataclass
class GANConfig:
    """Static sizes and settings of one RoboGAN pair (every field is static: a change recompiles)."""

    noise_dim: int = struct.field(pytree_node=False, default=32)
    gen_hidden: tuple = struct.field(pytree_node=False, default=(128, 128, 128))
    disc_hidden: tuple = struct.field(pytree_node=False, default=(128, 128))
    gumbel_tau: float = struct.field(pytree_node=False, default=1.0)
    learning_rate: float = struct.field(pytree_node=False, default=2e-4)
    b1: float = struct.field(pytree_node=False, default=0.5)
    b2: float = struct.field(pytree_node=False, default=0.999)

    def __post_init__(self):
        if not isinstance(self.noise_dim, int) or isinstance(self.noise_dim, bool) or self.noise_dim <= 0:
            raise ValueError(f"GANConfig.noise_dim must be a positive integer, got {self.noise_dim!r}")
        for name in ("gen_hidden", "disc_hidden"):
            sizes = tuple(getattr(self, name))
            if any(not isinstance(s, int) or isinstance(s, bool) or s <= 0 for s in sizes):
                raise ValueError(f"GANConfig.{name} must be positive integers, got {sizes!r}")
            object.__setattr__(self, name, sizes)  # lists would make the config unhashable
        for name in ("gumbel_tau", "learning_rate"):
            if not getattr(self, name) > 0:
                raise ValueError(f"GANConfig.{name} must be > 0, got {getattr(self, name)!r}")
        for name in ("b1", "b2"):
            if not 0 <= getattr(self, name) < 1:
                raise ValueError(f"GANConfig.{name} must be in [0, 1), got {getattr(self, name)!r}")


class _Net(nn.Module):
    """Linear -> activation per hidden layer, then a linear output; torch's default init throughout."""

    hidden: tuple
    out: int
    leaky: bool = False

    @nn.compact
    def __call__(self, x):
        for i, width in enumerate(self.hidden):
            x = Linear(width, name=f"hidden_{i}")(x)
            x = nn.leaky_relu(x, 0.2) if self.leaky else nn.relu(x)
        return Linear(self.out, name="out")(x)


def _generator(config: GANConfig) -> _Net:
    return _Net(config.gen_hidden, ONEHOT_DIM)


def _discriminator(config: GANConfig) -> _Net:
    return _Net(config.disc_hidden, 1, leaky=True)


def init_params(key, config: GANConfig) -> dict:
    k_gen, k_disc = jax.random.split(key)
    gen = _generator(config).init({"params": k_gen}, jnp.zeros((1, config.noise_dim), jnp.float32))["params"]
    disc = _discriminator(config).init({"params": k_disc}, jnp.zeros((1, ONEHOT_DIM), jnp.float32))["params"]
    return {"generator": gen, "discriminator": disc}


def generator_logits(gen_params, z, config: GANConfig):
    """Per-voxel material logits (n, 5, 5, 5) float32 for noise z (n, noise_dim)."""
    logits = _generator(config).apply({"params": gen_params}, jnp.asarray(z, jnp.float32))
    return logits.reshape(logits.shape[:-1] + (GRID, GRID, NUM_MATERIALS))


def gumbel_straight_through(key, logits, tau):
    """One-hot samples of Categorical(softmax(logits)) along the last axis, with the gradient of
    softmax((logits + g) / tau) (Jang et al. 2017, straight-through variant)."""
    g = jax.random.gumbel(key, logits.shape, jnp.float32)
    soft = jax.nn.softmax((logits + g) / tau, axis=-1)
    hard = jax.nn.one_hot(jnp.argmax(logits + g, axis=-1), logits.shape[-1], dtype=jnp.float32)
    return soft + jax.lax.stop_gradient(hard - soft)


def generate(gen_params, key, n: int, config: GANConfig):
    """n generator samples: (one-hot (n, 125) float32 with straight-through gradient, bodies (n, 5, 5) int32)."""
    k_z, k_g = jax.random.split(key)
    z = jax.random.normal(k_z, (n, config.noise_dim), jnp.float32)
    onehot = gumbel_straight_through(k_g, generator_logits(gen_params, z, config), config.gumbel_tau)
    bodies = jnp.argmax(onehot, axis=-1).astype(jnp.int32)
    return onehot.reshape((n, ONEHOT_DIM)), bodies


def discriminate(disc_params, onehot, config: GANConfig):
    """Discriminator logits (n,) for one-hot bodies (n, 125): large means 'looks like a positive'."""
    return _discriminator(config).apply({"params": disc_params}, jnp.asarray(onehot, jnp.float32))[..., 0]


def discriminator_loss(disc_params, real, fake, config: GANConfig):
    """Mean of softplus(-D(real)) + softplus(D(fake)) (= binary cross-entropy with real 1, fake 0)."""
    return jnp.mean(jax.nn.softplus(-discriminate(disc_params, real, config))) + jnp.mean(
        jax.nn.softplus(discriminate(disc_params, fake, config))
    )


def generator_loss(gen_params, disc_params, key, n: int, config: GANConfig):
    """The non-saturating generator loss, mean softplus(-D(G(z))) over n fresh samples."""
    fake, _ = generate(gen_params, key, n, config)
    return jnp.mean(jax.nn.softplus(-discriminate(disc_params, fake, config)))


def make_optimizer(config: GANConfig) -> optax.GradientTransformation:
    return _adam(config.learning_rate, b1=config.b1, b2=config.b2)


def make_update(config: GANConfig, optimizer: optax.GradientTransformation | None = None):
    """A pure step update(params, opt_state, key, real) -> (params, opt_state, (d_loss, g_loss)).

    params and opt_state are {"generator", "discriminator"} dicts (opt_state from
    `init_opt_state(optimizer, params)`); real (B, 125) one-hot positives; B fakes per net step."""
    optimizer = make_optimizer(config) if optimizer is None else optimizer

    def update(params, opt_state, key, real):
        k_d, k_g = jax.random.split(key)
        n = real.shape[0]
        fake, _ = generate(params["generator"], k_d, n, config)
        d_loss, d_grads = jax.value_and_grad(discriminator_loss)(
            params["discriminator"], real, jax.lax.stop_gradient(fake), config
        )
        d_updates, d_opt = optimizer.update(d_grads, opt_state["discriminator"], params["discriminator"])
        disc = optax.apply_updates(params["discriminator"], d_updates)
        g_loss, g_grads = jax.value_and_grad(generator_loss)(params["generator"], disc, k_g, n, config)
        g_updates, g_opt = optimizer.update(g_grads, opt_state["generator"], params["generator"])
        gen = optax.apply_updates(params["generator"], g_updates)
        return (
            {"generator": gen, "discriminator": disc},
            {"generator": g_opt, "discriminator": d_opt},
            (d_loss, g_loss),
        )

    return update


def init_opt_state(optimizer: optax.GradientTransformation, params: dict) -> dict:
    return {name: optimizer.init(p) for name, p in params.items()}

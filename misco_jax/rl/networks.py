"""Separate actor and critic MLPs over padded observations, and a masked diagonal Gaussian policy.

Parameters are a plain pytree of float32 arrays (no Flax module state), so a population is just a
leading axis and export to numpy is trivial. Padded observation rows of the first layer and padded
action columns of the mean head are zero at initialisation and never receive gradient (the inputs are
masked to zero, and padded action dimensions are masked out of log-probabilities and entropy), so the
real sub-network is exactly the one a non-padded implementation would train."""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp

LOG_2PI = math.log(2.0 * math.pi)
SQRT2 = math.sqrt(2.0)


def orthogonal(key, n_in: int, n_out: int, gain: float, in_mask=None, out_mask=None) -> jnp.ndarray:
    """A (n_in, n_out) kernel drawn like torch's orthogonal_ on its unmasked sub-block, zero elsewhere.

    The polar factor U V^T of a Gaussian matrix is Haar-distributed, as torch's sign-corrected QR is;
    unlike QR it stays correct when masked rows or columns make the matrix rank deficient (the
    arbitrary singular vectors of zero singular values live only in the masked rows or columns)."""
    rows = jnp.ones(n_in, bool) if in_mask is None else in_mask
    cols = jnp.ones(n_out, bool) if out_mask is None else out_mask
    keep = (rows[:, None] & cols[None, :]).astype(jnp.float32)
    g = jax.random.normal(key, (n_in, n_out), jnp.float32) * keep
    u, _, vt = jnp.linalg.svd(g, full_matrices=False)
    return gain * (u @ vt) * keep


def init_policy(key, obs_mask, action_mask, hidden_sizes=(64, 64)) -> dict:
    """ikostrikov's MLPBase + DiagGaussian: tanh hidden layers with orthogonal init (gain sqrt 2), zero
    biases, a critic head with gain sqrt 2, a mean head with gain 1 and a state-independent log-std at 0."""
    n_obs, n_act = obs_mask.shape[0], action_mask.shape[0]
    sizes = (n_obs,) + tuple(hidden_sizes)
    k_actor, k_critic, k_mean, k_value = jax.random.split(key, 4)

    def trunk(k):
        layers = []
        for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:])):
            mask = obs_mask if i == 0 else None
            layers.append({"w": orthogonal(jax.random.fold_in(k, i), a, b, SQRT2, in_mask=mask),
                           "b": jnp.zeros(b, jnp.float32)})
        return layers

    h = sizes[-1]
    return {
        "actor": trunk(k_actor),
        "critic": trunk(k_critic),
        "mean": {"w": orthogonal(k_mean, h, n_act, 1.0, out_mask=action_mask), "b": jnp.zeros(n_act, jnp.float32)},
        "value": {"w": orthogonal(k_value, h, 1, SQRT2), "b": jnp.zeros(1, jnp.float32)},
        "log_std": jnp.zeros(n_act, jnp.float32),
    }


def _trunk(layers, x):
    for layer in layers:
        x = jnp.tanh(x @ layer["w"] + layer["b"])
    return x


def action_mean(params, obs) -> jnp.ndarray:
    return _trunk(params["actor"], obs) @ params["mean"]["w"] + params["mean"]["b"]


def value(params, obs) -> jnp.ndarray:
    return (_trunk(params["critic"], obs) @ params["value"]["w"] + params["value"]["b"])[..., 0]


def log_prob(mean, log_std, action, action_mask) -> jnp.ndarray:
    z = (action - mean) * jnp.exp(-log_std)
    per_dim = -0.5 * z * z - log_std - 0.5 * LOG_2PI
    return jnp.sum(jnp.where(action_mask, per_dim, 0.0), axis=-1)


def entropy(log_std, action_mask) -> jnp.ndarray:
    return jnp.sum(jnp.where(action_mask, 0.5 + 0.5 * LOG_2PI + log_std, 0.0), axis=-1)

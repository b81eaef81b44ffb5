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

from misco_jax.sim.numerics import with_x64

LOG_2PI = math.log(2.0 * math.pi)
SQRT2 = math.sqrt(2.0)


def _orthonormal_columns(a: jnp.ndarray) -> jnp.ndarray:
    """The Q of a = QR with R's diagonal positive (what torch's orthogonal_ keeps), by Gram-Schmidt with
    re-orthogonalisation, left to right. A column in the span of the earlier ones (a zero, masked
    column, or one past the rank) becomes zero. Plain matrix products only: XLA-CPU's LAPACK QR and SVD
    calls deadlock when several host devices run them at once (see DEVELOPERS.md)."""
    m = a.shape[1]
    scale = jnp.linalg.norm(a, axis=0)

    def column(j, q):
        earlier = q * (jnp.arange(m) < j)
        v = q[:, j]
        v = v - earlier @ (earlier.T @ v)
        v = v - earlier @ (earlier.T @ v)  # twice is enough for full orthogonality
        norm = jnp.linalg.norm(v)
        independent = norm > 1e-9 * scale[j]
        return q.at[:, j].set(jnp.where(independent, v / jnp.where(independent, norm, 1.0), 0.0))

    return jax.lax.fori_loop(0, m, column, a)


@with_x64
def orthogonal(key, n_in: int, n_out: int, gain: float, in_mask=None, out_mask=None) -> jnp.ndarray:
    """A (n_in, n_out) kernel drawn like torch's orthogonal_ on its unmasked sub-block, zero elsewhere.

    torch draws a Gaussian matrix and keeps the Q of its QR decomposition with R's diagonal made
    positive (Haar-distributed), orthonormal along the longer side: columns of this kernel when the
    real inputs are at least as many as the real outputs, rows otherwise. Masks are data, so which side
    is decided in the program. Computed in float64, returned in float32."""
    rows = jnp.ones(n_in, bool) if in_mask is None else in_mask
    cols = jnp.ones(n_out, bool) if out_mask is None else out_mask
    keep = rows[:, None] & cols[None, :]
    g = jnp.where(keep, jax.random.normal(key, (n_in, n_out), jnp.float32), 0.0).astype(jnp.float64)
    tall = jnp.sum(rows) >= jnp.sum(cols)
    q = jnp.where(tall, _orthonormal_columns(g), _orthonormal_columns(g.T).T)
    return jnp.where(keep, gain * q, 0.0).astype(jnp.float32)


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
            layers.append(
                {"w": orthogonal(jax.random.fold_in(k, i), a, b, SQRT2, in_mask=mask), "b": jnp.zeros(b, jnp.float32)}
            )
        return layers

    h = sizes[-1]
    return {
        "actor": trunk(k_actor),
        "critic": trunk(k_critic),
        "mean": {"w": orthogonal(k_mean, h, n_act, 1.0, out_mask=action_mask), "b": jnp.zeros(n_act, jnp.float32)},
        "value": {"w": orthogonal(k_value, h, 1, SQRT2), "b": jnp.zeros(1, jnp.float32)},
        "log_std": jnp.zeros(n_act, jnp.float32),
    }


def mlp_forward(layers, head_w, head_b, x, xp=jnp):
    """tanh hidden layers [(w, b), ...], then a linear head: the one forward pass of the actor (and the
    critic), in jax.numpy for training and the in-graph actor, in numpy (xp=np) for the exported controller."""
    for w, b in layers:
        x = xp.tanh(x @ w + b)
    return x @ head_w + head_b


def _pairs(layers):
    return [(layer["w"], layer["b"]) for layer in layers]


def action_mean(params, obs) -> jnp.ndarray:
    return mlp_forward(_pairs(params["actor"]), params["mean"]["w"], params["mean"]["b"], obs)


def value(params, obs) -> jnp.ndarray:
    return mlp_forward(_pairs(params["critic"]), params["value"]["w"], params["value"]["b"], obs)[..., 0]


def log_prob(mean, log_std, action, action_mask) -> jnp.ndarray:
    z = (action - mean) * jnp.exp(-log_std)
    per_dim = -0.5 * z * z - log_std - 0.5 * LOG_2PI
    return jnp.sum(jnp.where(action_mask, per_dim, 0.0), axis=-1)


def entropy(log_std, action_mask) -> jnp.ndarray:
    return jnp.sum(jnp.where(action_mask, 0.5 + 0.5 * LOG_2PI + log_std, 0.0), axis=-1)

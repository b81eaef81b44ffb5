"""The "without VAE" ablation: an independent per-voxel multinomial (a UMDA) over 5x5 bodies, as pure functions.

As coded (`Ablation_MISCO_A_without_VAE.py`; docs/evogym.md#misco-b-and-ablations): generation 0 samples every
voxel uniformly over the 5 materials; afterwards p(material | position) is set to the *raw* frequencies
of a selected sample, with no smoothing towards the previous model and no Laplace prior, so a material
that vanishes at a position never comes back. Version A selects that sample with the pool's A-B rule
(the EDA loop's job; pass its bodies to `fit_frequencies`), version B takes the top 60% of the current
generation (`fit_top_fraction`). The runs were single-task: one model per task.

A model is `probs`, a (5, 5, 5) float32 array: probs[row, col, material]. Bodies are (..., 5, 5) int
arrays of materials 0..4."""

from __future__ import annotations

from typing import Optional

import jax
import jax.numpy as jnp

GRID = 5
NUM_MATERIALS = 5


def uniform_probs() -> jnp.ndarray:
    """Generation 0: every voxel uniform over the 5 materials (not EvoGym's sample_robot prior)."""
    return jnp.full((GRID, GRID, NUM_MATERIALS), 1.0 / NUM_MATERIALS, jnp.float32)


def fit_frequencies(bodies: jnp.ndarray, weights: Optional[jnp.ndarray] = None) -> jnp.ndarray:
    """Raw per-position material frequencies of bodies (n, 5, 5); no smoothing.

    `weights` (n,), optional, counts each body that many times (0 drops padded rows). At least one
    weight must be positive, else the result is NaN."""
    onehot = jax.nn.one_hot(jnp.asarray(bodies), NUM_MATERIALS, dtype=jnp.float32)  # (n, 5, 5, 5)
    w = jnp.ones(onehot.shape[0], jnp.float32) if weights is None else jnp.asarray(weights, jnp.float32)
    counts = jnp.einsum("n,nrcm->rcm", w, onehot)
    return counts / jnp.sum(w)


def fit_top_fraction(bodies: jnp.ndarray, fitness: jnp.ndarray, fraction: float = 0.6) -> jnp.ndarray:
    """Version B: raw frequencies of the best round(fraction * n) bodies (15 of 25 for 0.6).

    Ties go to the earlier body. `fraction` is static (it fixes a shape). A failed evaluation (NaN)
    ranks below every real one and is left out while the top holds a real one."""
    n = bodies.shape[0]
    k = max(1, int(round(fraction * n)))
    fitness = jnp.asarray(fitness)
    real = jnp.isfinite(fitness)
    top_f, top = jax.lax.top_k(jnp.where(real, fitness, -jnp.inf), k)
    keep = jnp.isfinite(top_f)
    weights = jnp.where(jnp.any(keep), keep, True).astype(jnp.float32)
    return fit_frequencies(jnp.asarray(bodies)[top], weights)


def sample_bodies(key, probs: jnp.ndarray, num: int) -> jnp.ndarray:
    """`num` (static) independent bodies (num, 5, 5) int32 from probs (5, 5, 5); zero-probability
    materials are never drawn."""
    logits = jnp.log(jnp.asarray(probs, jnp.float32))
    return jax.random.categorical(key, logits, axis=-1, shape=(num, GRID, GRID)).astype(jnp.int32)


def log_prob(probs: jnp.ndarray, bodies: jnp.ndarray) -> jnp.ndarray:
    """log p(body) (...,) under the factorised model; -inf where a body uses a zero-probability material."""
    onehot = jax.nn.one_hot(jnp.asarray(bodies), NUM_MATERIALS, dtype=jnp.float32)
    return jnp.sum(jnp.log(jnp.sum(onehot * jnp.asarray(probs, jnp.float32), axis=-1)), axis=(-2, -1))

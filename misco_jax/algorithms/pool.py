"""The morphology-fitness pool (fixed capacity, masked) and MISCO's A-B balancing of training batches."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from misco_jax.bodies import SHAPE
from misco_jax.sim.numerics import with_x64


@struct.dataclass
class Pool:
    """Every evaluated body per task, in evaluation order: bodies (T, N, H, W) int8, fitness (T, N),
    generation (T, N) int32 and count (T,) int32; entries at index >= count are padding."""

    bodies: jnp.ndarray
    fitness: jnp.ndarray
    generation: jnp.ndarray
    count: jnp.ndarray

    @property
    def capacity(self) -> int:
        return int(self.fitness.shape[1])


def real_entries(fitness, count):
    """Which entries of one task's pool (fitness (N,)) hold a real evaluation: index < count and a finite
    fitness. A failed training (a non-finite loss, parameter or return) is stored as NaN: it is never
    a real entry, so no selection, elite, survivor or surrogate uses it while a real one exists."""
    xp = np if isinstance(fitness, np.ndarray) else jnp
    return (xp.arange(fitness.shape[0]) < count) & xp.isfinite(fitness)


def rank_order(fitness, real=None):
    """Indices of `fitness` (N,), fittest first, ties in index order (a stable sort): the one top-k of the
    pool (elites, survivors, positives). Entries that are not `real` (default: not finite, a failed
    training) come after every real one, in index order, so a pool's failures (index < count) precede its
    padding. numpy in, numpy out; jax in, jax out."""
    xp = np if isinstance(fitness, np.ndarray) else jnp
    real = xp.isfinite(fitness) if real is None else real
    key = xp.where(real, -fitness, xp.inf)
    return np.argsort(key, kind="stable") if xp is np else jnp.argsort(key, stable=True)


@with_x64
def empty_pool(num_tasks: int, capacity: int, shape=SHAPE) -> Pool:
    return Pool(
        bodies=jnp.zeros((num_tasks, capacity) + tuple(shape), jnp.int8),
        fitness=jnp.zeros((num_tasks, capacity), jnp.float64),
        generation=jnp.full((num_tasks, capacity), -1, jnp.int32),
        count=jnp.zeros(num_tasks, jnp.int32),
    )


@with_x64
def add_to_pool(pool: Pool, task: int, bodies: np.ndarray, fitness: np.ndarray, generation: int) -> Pool:
    """Host-side append of one task's evaluated generation (raises if the pool is full)."""
    n = len(bodies)
    start = int(pool.count[task])
    if start + n > pool.capacity:
        raise ValueError(f"pool for task {task} is full ({pool.capacity}); raise the pool capacity")
    sl = slice(start, start + n)
    pool = jax.tree.map(jnp.asarray, pool)  # a pool restored or copied to numpy still appends
    return pool.replace(
        bodies=pool.bodies.at[task, sl].set(jnp.asarray(np.asarray(bodies), jnp.int8)),
        fitness=pool.fitness.at[task, sl].set(jnp.asarray(fitness, jnp.float64)),
        generation=pool.generation.at[task, sl].set(generation),
        count=pool.count.at[task].add(n),
    )


def batch_sizes(pool_size, max_batch: int, max_elites: int, elites: bool):
    """(n, nA): n = min(floor(0.5 |P|), max_batch), nA = min(floor(0.1 |P|), max_elites) (0 for MISCO-B)."""
    n = jnp.minimum(pool_size // 2, max_batch)
    n_elite = jnp.where(elites, jnp.minimum(pool_size // 10, max_elites), 0)
    return n, n_elite


def batch_slots(max_batch: int, pool_capacity: int) -> int:
    """The static size of a training batch: n = min(floor(0.5 |P|), max_batch) never exceeds it, so a
    short run's small pool is not padded to max_batch (50) slots that its mask would all zero."""
    return max(1, min(max_batch, pool_capacity // 2))


@with_x64
def ab_select(
    key, fitness, count, *, max_batch: int, max_elites: int, elites, tau, paper_alpha, slots: int | None = None
):
    """Indices (slots,) into one task's pool and their mask, as MISCO's code draws a training batch.

    Code (default): the nA fittest bodies (A part), then n - nA draws with replacement from the whole
    pool with p proportional to exp(tau * f) (B part). paper_alpha (a bool, data): the paper's fixed
    alpha = 0.7 elite share of n and softmax(f) without the 1.5. tau, elites and paper_alpha are data.
    slots (static, default max_batch) must be at least the largest n the pool can reach."""
    slots = max_batch if slots is None else slots
    valid = real_entries(fitness, count)  # failed trainings (NaN) are never drawn
    n, n_elite = batch_sizes(jnp.sum(valid, dtype=jnp.asarray(count).dtype), max_batch, max_elites, elites)
    n_elite = jnp.where(paper_alpha, jnp.where(elites, jnp.floor(0.7 * n).astype(n.dtype), 0), n_elite)
    scale = jnp.where(paper_alpha, 1.0, tau)
    ranked = rank_order(fitness, valid)
    logits = jnp.where(valid, scale * fitness, -jnp.inf)
    drawn = jax.random.categorical(key, logits, shape=(slots,))
    slot = jnp.arange(slots)
    idx = jnp.where(slot < n_elite, ranked[jnp.minimum(slot, fitness.shape[0] - 1)], drawn)
    return idx.astype(jnp.int32), slot < n

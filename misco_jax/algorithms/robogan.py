"""The RoboGAN baseline as we re-implement it: a GAN trained towards the fittest designs, plus one GA step a generation.

APPROXIMATION, our own reading. RoboGAN (Hu et al., ICRA 2022) has no public code, and the MISCO
authors' soft-robot re-implementation is not in their repo (docs/evogym.md#robogan: each
generation a GAN generates robots, GA steps turn them into positives, the GAN is trained towards the
positives; the number of GA steps, the accounting, the networks, the loss and the handling of discrete
outputs are unknown). This module is a minimal re-implementation of our own; results
must be reported as an approximation. Our choices:

* single-task: one GAN per task; several tasks run independent searches inside one state (leading task
  axis);
* networks, loss and optimiser: misco_jax.models.robogan (z ~ N(0, I_32), generator 128 x 3 ReLU ->
  25 x 5 logits with straight-through Gumbel-softmax, discriminator 125 -> 128 x 2 -> 1, non-saturating
  loss, Adam 2e-4 with betas (0.5, 0.999));
* a generation evaluates exactly `pop_size` designs, so the budget is pop_size * generations (1,000 at
  25 x 40) evaluations, GA children included: generation 0 is `pop_size` generator samples; every later
  generation is the `floor(mutated_fraction * pop_size)` (12 of 25) mutated children made at the end of
  the previous generation (fewer if the GA step found fewer new ones) plus generator samples for the
  rest. Generator samples go through `propose` (valid, unique, `max_draws` = 400 candidates, then
  EvoGym's sampler) and are new across the whole run, as the children are;
* elite set = the top `floor(positive_fraction * pop_size)` (12 of 25) designs of everything evaluated
  so far for the task (generated and mutated alike), by fitness. It is both the GAN's positives and the
  GA's parents;
* GAN training: `gan_updates` (200) updates after each generation's evaluation, each one discriminator
  and one generator step on `batch_size` (64) positives drawn uniformly with replacement from the elite
  set and as many fresh generator samples;
* GA step: EvoGym's GA mutation (`examples/utils/algo_utils.py` mutate, docs/evogym.md#ga; the GA
  baseline's `misco_jax.bodies.mutate`): copy a parent drawn uniformly from the elite set; each
  voxel mutates with probability 0.1 to a material from the sampler prior (3/7 empty, 1/7 each other);
  repeat on the same child, up to 50 times, until it is valid; keep it only if it has never been
  evaluated or already made this step. EvoGym's loop over parents is unbounded; here it stops after
  `ga_max_tries` parents, and the generator fills any shortfall. The children wait in the state
  (fixed-shape `pending` with a count) for the next generation, so a checkpoint resumes exactly; none
  are made after the last generation.

A trained generator can collapse onto the elite designs, which are already evaluated and so rejected;
`propose` then fills from EvoGym's sampler, and the proposal stats (`from_random`) show how often."""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from misco_jax import tracing
from misco_jax.algorithms import base
from misco_jax.algorithms.base import Proposal, numpy_rng, pool_hashes
from misco_jax.algorithms.pool import Pool, add_to_pool, empty_pool, rank_order, real_entries
from misco_jax.algorithms.propose import propose
from misco_jax.bodies import SHAPE, body_hash, draw_unique, mutate, one_hot
from misco_jax.models import robogan as gan

NAME = "robogan"

# The tiny preset: a few GAN updates and few draws, so a generation takes seconds.
PRESET_OVERRIDES = {"tiny": {"gan_updates": 4, "batch_size": 16, "max_draws": 30}}


@dataclasses.dataclass(frozen=True)
class Config(base.LoopConfig):
    """RoboGAN settings (our choices; see the module docstring)."""

    algo: str = NAME
    gan_updates: int = 200
    batch_size: int = 64
    positive_fraction: float = 0.5
    mutated_fraction: float = 0.5
    mutation_rate: float = 0.1
    mutation_attempts: int = 50
    ga_max_tries: int = 1000
    max_draws: int = 400
    noise_dim: int = 32
    gumbel_tau: float = 1.0
    gan_lr: float = 2e-4
    gan_b1: float = 0.5
    gan_b2: float = 0.999

    def __post_init__(self):
        super().__post_init__()
        if self.algo != NAME:
            raise ValueError(f"algo must be {NAME!r} for this config, got {self.algo!r}")
        for name in ("batch_size", "mutation_attempts", "ga_max_tries", "max_draws"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v <= 0:
                raise ValueError(f"{name} must be a positive integer, got {v!r}")
        if not isinstance(self.gan_updates, int) or isinstance(self.gan_updates, bool) or self.gan_updates < 0:
            raise ValueError(f"gan_updates must be a non-negative integer, got {self.gan_updates!r}")
        if not 0 < self.positive_fraction <= 1:
            raise ValueError(f"positive_fraction must be in (0, 1], got {self.positive_fraction!r}")
        if not 0 <= self.mutated_fraction < 1:
            raise ValueError(f"mutated_fraction must be in [0, 1), got {self.mutated_fraction!r}")
        if not 0 < self.mutation_rate <= 1:
            raise ValueError(f"mutation_rate must be in (0, 1], got {self.mutation_rate!r}")
        self.gan_config()  # validates the network settings

    @property
    def num_positives(self) -> int:
        return max(1, math.floor(self.positive_fraction * self.pop_size))

    @property
    def num_children(self) -> int:
        return math.floor(self.mutated_fraction * self.pop_size)

    def gan_config(self) -> gan.GANConfig:
        return gan.GANConfig(
            noise_dim=self.noise_dim,
            gumbel_tau=self.gumbel_tau,
            learning_rate=self.gan_lr,
            b1=self.gan_b1,
            b2=self.gan_b2,
        )


@struct.dataclass
class State:
    params: dict  # {"generator", "discriminator"}, every leaf with a leading task axis
    opt_state: object  # the same layout
    pending: jnp.ndarray  # (T, pop_size, 5, 5) int8: GA children awaiting evaluation next generation
    pending_count: jnp.ndarray  # (T,) int32: how many rows of `pending` are real
    pool: Pool
    key: jnp.ndarray
    generation: jnp.ndarray  # () int32: generations completed


def elite_indices(fitness, count, k: int):
    """(indices (k,) of the k fittest pool entries, best first; how many of them are real: at most k, and
    never a failed training, NaN, which ranks after every real entry)."""
    valid = real_entries(fitness, count)
    return rank_order(fitness, valid)[:k], jnp.minimum(k, jnp.sum(valid, dtype=jnp.asarray(count).dtype))


class Programs:
    """The compiled programs of one config: init, sampling, and the per-generation GAN training.

    The task, key, pool contents and the number of updates are data, so after the first generation
    nothing recompiles (with max_traces, tracing one more often raises: misco_jax.tracing.jit)."""

    def __init__(self, config: Config, max_traces: int | None = None):
        self.config = config
        gan_cfg = config.gan_config()
        n_tasks, pop, k, batch = len(config.tasks), config.pop_size, config.num_positives, config.batch_size
        self.optimizer = gan.make_optimizer(gan_cfg)
        gan_step = gan.make_update(gan_cfg, self.optimizer)

        def init(key):
            params = jax.vmap(lambda kk: gan.init_params(kk, gan_cfg))(jax.random.split(key, n_tasks))
            return params, jax.vmap(lambda p: gan.init_opt_state(self.optimizer, p))(params)

        def sample(params, key, task):
            gen = jax.tree.map(lambda x: x[task], params["generator"])
            return gan.generate(gen, key, pop, gan_cfg)[1]

        def train_one(params, opt_state, key, bodies, fitness, count, n_updates):
            elite, n_real = elite_indices(fitness, count, k)
            elite_onehot = one_hot(bodies[elite].astype(jnp.int32))  # (k, 125)

            def one(_, carry):
                params, opt_state, key, d_total, g_total = carry
                key, k_real, k_step = jax.random.split(key, 3)
                real = elite_onehot[jax.random.randint(k_real, (batch,), 0, jnp.maximum(n_real, 1))]
                params, opt_state, (d_loss, g_loss) = gan_step(params, opt_state, k_step, real)
                return params, opt_state, key, d_total + d_loss, g_total + g_loss

            zero = jnp.zeros((), jnp.float32)
            params, opt_state, _, d_total, g_total = jax.lax.fori_loop(
                0, n_updates, one, (params, opt_state, key, zero, zero)
            )
            n = jnp.maximum(n_updates, 1)
            return params, opt_state, d_total / n, g_total / n

        def update(params, opt_state, key, pool: Pool, n_updates):
            keys = jax.random.split(key, n_tasks)
            return jax.vmap(train_one, in_axes=(0, 0, 0, 0, 0, 0, None))(
                params, opt_state, keys, pool.bodies, pool.fitness, pool.count, n_updates
            )

        self.init = tracing.jit(init, max_traces)
        self.sample = tracing.jit(sample, max_traces)
        self.update = tracing.jit(update, max_traces)


# One set of compiled programs per config (configs are frozen, hence hashable).
programs_for = functools.cache(Programs)


# ------------------------------------------------------------------------------------------- the GA step
def ga_children(
    parents: np.ndarray,
    count: int,
    rng: np.random.Generator,
    seen: set,
    *,
    rate: float = 0.1,
    attempts: int = 50,
    max_tries: int = 1000,
) -> np.ndarray:
    """Up to `count` new mutated children (n, 5, 5) of parents drawn uniformly from `parents`; hashes not
    in `seen` (which gains them). At most `max_tries` parents are tried, so a crowded elite cannot hang."""
    return draw_unique(
        lambda: mutate(parents[rng.integers(len(parents))], rng, rate, attempts),
        count,
        seen,
        max_tries=max_tries,
        exhausted="stop",
        shape=parents.shape[1:],
    )


# ------------------------------------------------------------------------------------------- the contract
class Algorithm(base.Algorithm):
    """RoboGAN (our approximation) behind the common ask/tell contract (see base.py)."""

    shared_programs = staticmethod(programs_for)

    def init(self, key) -> State:
        config, progs = self.config, self.programs()
        key, k_model = jax.random.split(jnp.asarray(key))
        params, opt_state = progs.init(k_model)
        n_tasks = len(config.tasks)
        return State(
            params=params,
            opt_state=opt_state,
            pending=jnp.zeros((n_tasks, config.pop_size) + SHAPE, jnp.int8),
            pending_count=jnp.zeros(n_tasks, jnp.int32),
            pool=empty_pool(n_tasks, config.budget),
            key=key,
            generation=jnp.int32(0),
        )

    def ask(self, state: State):
        config, progs = self.config, self.programs()
        k_propose = jax.random.split(state.key, 3)[1]
        pending, counts = np.asarray(state.pending, np.int64), np.asarray(state.pending_count)
        proposals = {}
        for t, task in enumerate(config.tasks):
            k_task = jax.random.fold_in(k_propose, t)
            children = pending[t, : int(counts[t])]
            seen = pool_hashes(state.pool, t) | {body_hash(b) for b in children}
            need = config.pop_size - len(children)
            generated, stats = propose(
                lambda i: progs.sample(state.params, jax.random.fold_in(k_task, i), t),
                need,
                numpy_rng(k_task),
                max_draws=config.max_draws,
                seen=seen,
            )
            stats = {**stats, "generated": need, "mutated": len(children)}
            proposals[task] = Proposal(np.concatenate([generated, children]), stats=stats)
        return state, proposals

    def tell(self, state: State, proposals: dict, fitness: dict):
        config, progs = self.config, self.programs()
        generation = int(state.generation)
        key, _, k_tell = jax.random.split(state.key, 3)
        k_update, k_ga = jax.random.split(k_tell)
        pool = state.pool
        for t, task in enumerate(config.tasks):
            pool = add_to_pool(pool, t, proposals[task].bodies, fitness[task], generation)
        params, opt_state, d_loss, g_loss = progs.update(
            state.params, state.opt_state, k_update, pool, jnp.int32(config.gan_updates)
        )

        # One GA step on the elite set; its children are evaluated next generation (none after the last).
        n_children = config.num_children if generation + 1 < config.generations else 0
        pending = np.zeros(state.pending.shape, np.int8)
        counts = np.zeros(len(config.tasks), np.int32)
        for t in range(len(config.tasks)):
            if n_children == 0:
                break
            n = int(pool.count[t])
            fit = np.asarray(pool.fitness[t, :n])
            n_real = int(np.isfinite(fit).sum())  # failed trainings are parents only if nothing real exists
            elite = rank_order(fit)[: min(config.num_positives, n_real or n)]
            children = ga_children(
                np.asarray(pool.bodies[t, elite], np.int64),
                n_children,
                numpy_rng(jax.random.fold_in(k_ga, t)),
                pool_hashes(pool, t),
                rate=config.mutation_rate,
                attempts=config.mutation_attempts,
                max_tries=config.ga_max_tries,
            )
            pending[t, : len(children)] = children
            counts[t] = len(children)
        new_state = State(
            params=params,
            opt_state=opt_state,
            pending=jnp.asarray(pending),
            pending_count=jnp.asarray(counts),
            pool=pool,
            key=key,
            generation=jnp.int32(generation + 1),
        )
        return new_state, {
            "model_updates": config.gan_updates,
            "model_loss": float(jnp.mean(g_loss)),
            "d_loss": float(jnp.mean(d_loss)),
            "children": int(counts.sum()),
        }

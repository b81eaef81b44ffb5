"""The GA baseline as EvoGym's examples run it: mutation only, a survivor share falling from 60 % to 2 bodies.

docs/evogym.md#ga (`examples/ga/run.py`, `examples/utils/algo_utils.py`):

* generation 0: `pop_size` bodies from EvoGym's `sample_robot`, new across the run;
* after each generation the population (survivors plus new children) is ranked by fitness and the top
  max(2, ceil(pop_size * 0.6 (M - n - 1) / (M - 1))) survive, n being the evaluations so far and M the
  budget; survivors keep their fitness and are not re-trained;
* children: a survivor drawn uniformly, each voxel mutated with probability 0.1 to a material drawn from
  (0.6, 0.2, 0.2, 0.2, 0.2) / 1.4; up to 50 attempts until valid, and, as in EvoGym's `mutate`, the
  attempts keep mutating the same copy; a child whose hash was seen in the run is discarded;
* the run ends when M bodies were evaluated (63 generations for M = 1000), so unlike MISCO the number
  of generations follows from the budget.

The paper's "mutation and crossover" wording does not match this code; the code is reproduced. EvoGym
can loop forever when no new child can be found; here the search for one child is bounded
(`max_child_tries`) and then falls back to `sample_robot`."""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from misco_jax.algorithms import base
from misco_jax.algorithms.base import LoopConfig, Proposal, numpy_rng, pool_hashes
from misco_jax.algorithms.pool import Pool, add_to_pool, empty_pool, rank_order
from misco_jax.bodies import SHAPE, draw_unique, mutate, sample_robot


@dataclasses.dataclass(frozen=True)
class Config(LoopConfig):
    algo: str = "ga"
    mutation_rate: float = 0.1
    mutation_attempts: int = 50
    survival_high: float = 0.6
    min_survivors: int = 2
    max_child_tries: int = 10_000

    def __post_init__(self):
        super().__post_init__()
        if not 0.0 <= self.mutation_rate <= 1.0:
            raise ValueError(f"mutation_rate must lie in [0, 1], got {self.mutation_rate}")
        if not 0.0 <= self.survival_high <= 1.0:
            raise ValueError(f"survival_high must lie in [0, 1], got {self.survival_high}")
        if not 1 <= self.min_survivors < self.pop_size:
            raise ValueError(f"min_survivors must lie in [1, pop_size), got {self.min_survivors}")
        for name in ("mutation_attempts", "max_child_tries"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")


PRESET_OVERRIDES: dict = {}


@struct.dataclass
class GAState:
    pool: Pool
    survivors: jnp.ndarray  # (T, pop_size) int32 pool indices of the current survivors, best first
    n_survivors: jnp.ndarray  # (T,) int32
    key: jnp.ndarray
    generation: jnp.ndarray


def num_survivors(evaluations: int, config: Config) -> int:
    """EvoGym's get_percent_survival_evals: the share falls linearly from survival_high to 0 over the budget."""
    m = config.budget
    share = (m - evaluations - 1) / max(m - 1, 1) * config.survival_high
    return max(config.min_survivors, math.ceil(config.pop_size * share))


class Algorithm(base.Algorithm):
    generations_bound = False

    def init(self, key) -> GAState:
        t, pop = len(self.config.tasks), self.config.pop_size
        return GAState(
            pool=empty_pool(t, self.config.budget),
            survivors=jnp.zeros((t, pop), jnp.int32),
            n_survivors=jnp.zeros(t, jnp.int32),
            key=jnp.asarray(key),
            generation=jnp.int32(0),
        )

    def ask(self, state: GAState):
        config = self.config
        key, k_ask = jax.random.split(state.key)
        proposals = {}
        for t, task in enumerate(config.tasks):
            count = int(state.pool.count[t])
            if count >= config.budget:
                continue
            rng = numpy_rng(jax.random.fold_in(k_ask, t))
            seen = pool_hashes(state.pool, t)
            if count == 0:
                bodies = draw_unique(lambda: sample_robot(rng), min(config.pop_size, config.budget), seen)
                proposals[task] = Proposal(bodies, stats={"initial_random": len(bodies)})  # by design, not a fallback
                continue
            parents = np.asarray(state.pool.bodies[t])[np.asarray(state.survivors[t, : int(state.n_survivors[t])])]
            n_children = min(config.pop_size - len(parents), config.budget - count)
            children, fallback = self._children(parents, n_children, seen, rng)
            proposals[task] = Proposal(children, stats={"survivors": len(parents), "from_random": fallback})
        return state.replace(key=key), proposals

    def _children(self, parents, n_children, seen, rng):
        config, children, fallback = self.config, [], 0

        def child():
            return mutate(parents[rng.integers(len(parents))], rng, config.mutation_rate, config.mutation_attempts)

        for _ in range(n_children):
            found = draw_unique(child, 1, seen, max_tries=config.max_child_tries, exhausted="stop")
            if not len(found):  # the neighbourhood of the survivors is exhausted: a fresh random body instead
                found = draw_unique(lambda: sample_robot(rng), 1, seen)
                fallback += 1
            children.append(found[0])
        return np.stack(children) if children else np.zeros((0,) + SHAPE, np.int64), fallback

    def tell(self, state: GAState, proposals: dict, fitness: dict):
        config, generation = self.config, int(state.generation)
        pool, survivors, n_surv = state.pool, np.array(state.survivors), np.array(state.n_survivors)
        for t, task in enumerate(config.tasks):
            if task not in proposals:
                continue
            start = int(pool.count[t])
            pool = add_to_pool(pool, t, proposals[task].bodies, fitness[task], generation)
            count = int(pool.count[t])
            # survivors first, then this generation's children, ranked stably as Python's sorted() does
            population = np.concatenate([survivors[t, : n_surv[t]], np.arange(start, count)])
            fit = np.asarray(pool.fitness[t])[population]
            ranked = population[rank_order(fit)]
            n_real = int(np.isfinite(fit).sum())  # a failed training survives only if nothing real is left
            k = min(num_survivors(count, config), n_real if n_real else len(ranked))
            survivors[t, :k], n_surv[t] = ranked[:k], k
        new = state.replace(
            pool=pool,
            survivors=jnp.asarray(survivors, jnp.int32),
            n_survivors=jnp.asarray(n_surv, jnp.int32),
            generation=jnp.int32(generation + 1),
        )
        return new, {"survivors": {task: int(n) for task, n in zip(config.tasks, n_surv)}}

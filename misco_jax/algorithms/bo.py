"""The BO baseline as EvoGym's examples run it: a GP on one-hot bodies, Thompson-batch anchors, EI ascent.

docs/evogym.md#bo (`examples/bo/{run,optimizer}.py`, EvoGym's GPyOpt fork), one
independent search per task:

* space: 25 categorical voxels {0..4}, one-hot relaxed to 125 dims; the constraint is a valid body
  (connected, with an actuator);
* generation 0: `pop_size` designs, every voxel uniform over the 5 materials (p(empty) = 0.2, not
  `sample_robot`'s 3/7), rejected until valid, unique;
* surrogate (`misco_jax.models.gp`): GP regression on cost = -fitness standardised, isotropic
  Matérn-5/2, refitted after every batch from the previous optimum plus random restarts (the fit that
  GPyOpt also does after the last batch is skipped: nothing uses it);
* a batch (GPyOpt's `ThompsonBatch` with de-duplication): `n_candidates` (25,000) new valid designs
  drawn as in generation 0, each scored by one marginal Thompson draw N(mu, sigma) of its cost; the
  `anchor_factor * pop_size` (125) lowest become anchors; from each, EI (jitter 0.01, minimising cost as
  GPyOpt does) is maximised in the relaxed space and the result rounded (argmax per voxel). Walking the
  anchors best first, the rounded optimum is taken if new (not evaluated, not already in the batch),
  else the anchor itself if new, until `pop_size` are chosen. The Thompson draw and EI use the
  predictive std including the noise and EI's incumbent is the lowest posterior mean at the evaluated
  designs, as GPyOpt's `predict(with_noise=True)` and `get_fmin` do;
* the code's quirk, kept by default: the rounded optimum is not checked against the constraint, so an
  invalid design is "evaluated" at cost 10 (fitness -10) without PPO (Proposal.preset = -10), joins the
  pool and the GP's data, and counts toward the budget. `recheck_constraint=True` puts the anchor in
  its place instead (the anchor is valid);
* budget: `generations` batches of `pop_size` (1 initial + generations - 1), 1,000 for 25 x 40.

Deviations, all for JAX (static shapes, one compiled program per config):

* EI is maximised by `ei_steps` projected Adam steps on the box [0, 1]^125 (GPyOpt: scipy's L-BFGS-B
  on the same box, up to 1000 iterations, stopping at a small projected gradient); all anchors move
  in one vectorised program;
* the GP's hyper-parameters are fitted with optax's L-BFGS in an unconstrained space (see gp.py), up
  to `gp_max_iters` iterations from each of `gp_restarts` starts (GPyOpt: L-BFGS-B, 5 restarts, 1000);
* GPyOpt returns a short batch when the anchors run out of new designs; here the batch is filled from
  the next Thompson-ranked candidates, then from fresh random designs, so the budget is always spent;
* generation 0 is made unique (GPyOpt's `initial_design('random')` does not de-duplicate; a repeat
  among 25 uniform designs is vanishingly rare);
* GPyOpt's acquisition multiplies EI by the space's constraint indicator at the relaxed point; how the
  fork evaluates its callable constraint there could not be checked (the fork is not public in the
  reference), so EI is not masked; the -10 quirk above is what the reference documents.

Candidates are sampled on the host with numpy (seeded from the run's key) and checked for validity
in one vectorised pass; the GP, the Thompson draw and the EI ascent run in one jitted program."""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from misco_jax import tracing
from misco_jax.algorithms import base
from misco_jax.bodies import NUM_MATERIALS, SHAPE, body_hash, codes, one_hot, valid_mask
from misco_jax.algorithms.base import LoopConfig, Proposal, numpy_rng
from misco_jax.algorithms.pool import Pool, add_to_pool, empty_pool, real_entries
from misco_jax.models import gp

INVALID_FITNESS = -10.0  # EvoGym's eval_genome_cost returns cost 10 for an invalid design


@dataclasses.dataclass(frozen=True)
class Config(LoopConfig):
    algo: str = "bo"
    n_candidates: int = 25_000  # ThompsonSamplingAnchorPointsGenerator's num_samples
    anchor_factor: int = 5  # SamplingBasedBatchEvaluator: num_anchor = 5 * batch_size
    ei_jitter: float = 0.01  # AcquisitionEI's default jitter
    ei_steps: int = 100
    ei_lr: float = 0.05
    gp_restarts: int = 5  # GPModel's optimize_restarts
    gp_max_iters: int = 1000  # GPModel's max_iters
    gp_tol: float = 1e-5  # scipy L-BFGS-B's default pgtol
    recheck_constraint: bool = False  # True: an invalid rounded optimum is replaced by its anchor
    score_chunk: int = 5000  # candidates scored per step (bounds memory, not results)

    def __post_init__(self):
        super().__post_init__()
        for name in ("n_candidates", "anchor_factor", "ei_steps", "gp_restarts", "gp_max_iters", "score_chunk"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v <= 0:
                raise ValueError(f"{name} must be a positive integer, got {v!r}")
        if self.n_candidates < self.n_anchors + self.pop_size:
            raise ValueError(
                f"n_candidates must be at least (anchor_factor + 1) * pop_size = "
                f"{self.n_anchors + self.pop_size}, got {self.n_candidates}"
            )
        if not self.ei_jitter >= 0:
            raise ValueError(f"ei_jitter must be >= 0, got {self.ei_jitter}")
        for name in ("ei_lr", "gp_tol"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        if not isinstance(self.recheck_constraint, bool):
            raise ValueError(f"recheck_constraint must be a bool, got {self.recheck_constraint!r}")

    @property
    def n_anchors(self) -> int:
        return self.anchor_factor * self.pop_size


# Measured on the shared 2-core development CPU with the fake objective (no PPO): tiny 4 s and 2 s for its
# two generations (compiling the fit, then the proposal); smoke 5-6 s, 3-4 s, then about 1 s a generation.
PRESET_OVERRIDES = {
    "tiny": {"n_candidates": 200, "ei_steps": 10, "gp_restarts": 2, "gp_max_iters": 30},
    "smoke": {"n_candidates": 2000, "ei_steps": 30, "gp_restarts": 3, "gp_max_iters": 100},
}


@struct.dataclass
class BOState:
    pool: Pool
    theta: jnp.ndarray  # (T, 3) float64: each task's GP hyper-parameters (gp.py's theta), the warm start
    key: jnp.ndarray
    generation: jnp.ndarray  # () int32: generations completed


# ------------------------------------------------------------------------------------------- host helpers
def sample_uniform_valid(rng: np.random.Generator, count: int, exclude=(), *, max_rounds: int = 1000) -> np.ndarray:
    """`count` distinct valid bodies, every voxel uniform over the 5 materials (GPyOpt's random design of
    a categorical space under the constraint), none whose code is in `exclude`."""
    taken = np.asarray(list(exclude) if not isinstance(exclude, np.ndarray) else exclude, np.int64)
    out, drawn = [], np.zeros(0, np.int64)
    for _ in range(max_rounds):
        need = count - sum(len(o) for o in out)
        if need <= 0:
            break
        draw = rng.integers(0, NUM_MATERIALS, size=(max(256, int(1.5 * need)),) + SHAPE)
        draw = draw[valid_mask(draw)]
        c = codes(draw)
        _, first = np.unique(c, return_index=True)
        first.sort()
        draw, c = draw[first], c[first]
        new = ~np.isin(c, taken) & ~np.isin(c, drawn)
        draw, c = draw[new][:need], c[new][:need]
        out.append(draw)
        drawn = np.concatenate([drawn, c])
    got = sum(len(o) for o in out)
    if got < count:
        raise RuntimeError(f"found only {got} of {count} new valid designs in {max_rounds} rounds")
    return np.concatenate(out).astype(np.int64) if out else np.zeros((0,) + SHAPE, np.int64)


def select_batch(anchors, rounded, reserve, seen, count: int, *, recheck_constraint: bool = False):
    """GPyOpt's de-duplicated batch: for each anchor (best first) its rounded optimum if new, else the
    anchor if new; then the reserve (next-ranked candidates). seen: codes already evaluated.

    Returns (bodies (k, 5, 5), preset (k,), stats), k <= count; preset is -10 for an invalid body
    (only a rounded optimum can be one) and NaN otherwise."""
    taken = set(int(c) for c in seen)
    anchors, rounded = np.asarray(anchors, np.int64), np.asarray(rounded, np.int64)
    ok_rounded = valid_mask(rounded)
    bodies, preset = [], []
    stats = {"from_optimum": 0, "from_anchor": 0, "from_reserve": 0, "invalid": 0, "rechecked": 0}

    def take(body, valid, source):
        taken.add(body_hash(body))
        bodies.append(body)
        preset.append(np.nan if valid else INVALID_FITNESS)
        stats[source] += 1
        stats["invalid"] += int(not valid)

    for a, x, ok in zip(anchors, rounded, ok_rounded):
        if len(bodies) == count:
            break
        replaced = bool(recheck_constraint and not ok)
        if replaced:
            stats["rechecked"] += 1
            x, ok = a, True
        if body_hash(x) not in taken:
            take(x, bool(ok), "from_anchor" if replaced else "from_optimum")
        elif body_hash(a) not in taken:
            take(a, True, "from_anchor")
    for r in np.asarray(reserve, np.int64):
        if len(bodies) == count:
            break
        if body_hash(r) not in taken:
            take(r, True, "from_reserve")
    out = np.stack(bodies) if bodies else np.zeros((0,) + SHAPE, np.int64)
    return out, np.asarray(preset, np.float64), stats


# ------------------------------------------------------------------------------------------- programs
class BOPrograms:
    """The compiled programs for one config: the hyper-parameter fit (all tasks) and one task's batch
    proposal. Pool contents, counts and keys are data, so nothing retraces after the first generation;
    with max_traces, tracing one more often raises (misco_jax.tracing.jit)."""

    def __init__(self, config: Config, max_traces: int | None = None):
        self.config = config
        n_cand, n_anchor = config.n_candidates, config.n_anchors
        n_rank = n_anchor + config.pop_size
        chunk = min(config.score_chunk, n_cand)
        n_chunks = -(-n_cand // chunk)

        def data(bodies, fitness, count):
            fitness = jnp.asarray(fitness, jnp.float64)
            mask = real_entries(fitness, count)  # the GP never sees a failed training
            y, _, _ = gp.standardize(-jnp.where(mask, fitness, 0.0), mask)  # GPyOpt minimises cost
            return one_hot(bodies, jnp.float64), y, mask

        def fit_one(key, theta_prev, first, bodies, fitness, count):
            x, y, mask = data(bodies, fitness, count)
            start = jnp.where(first, gp.initial_theta(y, mask), theta_prev)
            return gp.fit(
                key, start, x, y, mask, restarts=config.gp_restarts, max_iters=config.gp_max_iters, tol=config.gp_tol
            )

        def fit(keys, theta, first, bodies, fitness, count):
            # tasks side by side only off the CPU, where batched Cholesky kernels can deadlock (gp.py)
            return gp.over_batch(
                lambda a: fit_one(a[0], a[1], first, *a[2:]),
                (keys, theta, bodies, fitness, count),
                gp.batch_restarts_default(),
            )

        def propose(key, theta, bodies, fitness, count, candidates):
            x, y, mask = data(bodies, fitness, count)
            post = gp.posterior(theta, x, y, mask)
            xc = one_hot(candidates, jnp.float64)
            padded = jnp.concatenate([xc, jnp.zeros((n_chunks * chunk - n_cand, xc.shape[1]), xc.dtype)])
            mean, var = jax.lax.map(lambda xb: gp.predict(post, xb), padded.reshape(n_chunks, chunk, -1))
            mean, std = mean.reshape(-1)[:n_cand], jnp.sqrt(var.reshape(-1)[:n_cand])
            # one marginal Thompson draw of each candidate's cost; the lowest become anchors
            draw = mean + std * jax.random.normal(key, (n_cand,), jnp.float64)
            _, order = jax.lax.top_k(-draw, n_rank)
            fmin = gp.train_mean_min(post)

            def ei(xr):
                m, v = gp.predict(post, xr)
                return gp.expected_improvement(m, jnp.sqrt(v), fmin, config.ei_jitter)

            opt = optax.adam(config.ei_lr)
            start = xc[order[:n_anchor]]

            def step(_, carry):
                xr, opt_state = carry
                grad = jax.grad(lambda z: -jnp.sum(ei(z)))(xr)  # each anchor's EI depends on its row only
                updates, opt_state = opt.update(grad, opt_state, xr)
                return jnp.clip(optax.apply_updates(xr, updates), 0.0, 1.0), opt_state

            xr, _ = jax.lax.fori_loop(0, config.ei_steps, step, (start, opt.init(start)))
            rounded = jnp.argmax(xr.reshape(n_anchor, SHAPE[0] * SHAPE[1], NUM_MATERIALS), axis=-1)
            return order, rounded.reshape((n_anchor,) + SHAPE), ei(start), ei(xr)

        self.fit = tracing.jit(fit, max_traces)
        self.propose = tracing.jit(propose, max_traces)


# One set of compiled programs per config (configs are frozen, hence hashable).
programs_for = functools.cache(BOPrograms)


# ------------------------------------------------------------------------------------------- algorithm
class Algorithm(base.Algorithm):
    """GPyOpt-style batch BO per task behind the common ask/tell contract (see base.py)."""

    shared_programs = staticmethod(programs_for)

    def init(self, key) -> BOState:
        t = len(self.config.tasks)
        theta = jnp.tile(gp.make_theta(1.0, 1.0, gp.NOISE_INIT_FACTOR)[None], (t, 1))
        return BOState(
            pool=empty_pool(t, self.config.budget), theta=theta, key=jnp.asarray(key), generation=jnp.int32(0)
        )

    def ask(self, state: BOState):
        config, progs = self.config, self.programs()
        key, k_ask = jax.random.split(state.key)
        proposals = {}
        for t, task in enumerate(config.tasks):
            count = int(state.pool.count[t])
            n = min(config.pop_size, config.budget - count)
            if n <= 0:
                continue
            k_np, k_draw = jax.random.split(jax.random.fold_in(k_ask, t))
            rng = numpy_rng(k_np)
            seen = codes(np.asarray(state.pool.bodies[t, :count]))
            if count == 0:
                # the initial design is random by design: not a fallback
                proposals[task] = Proposal(sample_uniform_valid(rng, n, seen), stats={"initial_random": n})
                continue
            candidates = sample_uniform_valid(rng, config.n_candidates, seen)
            order, rounded, ei_anchor, ei_opt = progs.propose(
                k_draw,
                state.theta[t],
                state.pool.bodies[t],
                state.pool.fitness[t],
                state.pool.count[t],
                jnp.asarray(candidates, jnp.int8),
            )
            order = np.asarray(order)
            bodies, preset, stats = select_batch(
                candidates[order[: config.n_anchors]],
                np.asarray(rounded),
                candidates[order[config.n_anchors :]],
                seen,
                n,
                recheck_constraint=config.recheck_constraint,
            )
            if len(bodies) < n:  # the ranked candidates ran out of new designs: fresh random ones
                extra = sample_uniform_valid(rng, n - len(bodies), np.concatenate([seen, codes(bodies)]))
                bodies = np.concatenate([bodies, extra])
                preset = np.concatenate([preset, np.full(len(extra), np.nan)])
            stats.update(
                from_random=n - sum(stats[k] for k in ("from_optimum", "from_anchor", "from_reserve")),
                ei_anchor_mean=float(np.mean(ei_anchor)),
                ei_optimum_mean=float(np.mean(ei_opt)),
            )
            proposals[task] = Proposal(bodies, preset=preset, stats=stats)
        return state.replace(key=key), proposals

    def tell(self, state: BOState, proposals: dict, fitness: dict):
        config, progs = self.config, self.programs()
        generation = int(state.generation)
        key, k_fit = jax.random.split(state.key)
        pool = state.pool
        for t, task in enumerate(config.tasks):
            if task in proposals:
                pool = add_to_pool(pool, t, proposals[task].bodies, fitness[task], generation)
        theta, refit = state.theta, generation + 1 < config.generations
        lml = [None] * len(config.tasks)
        if refit:  # the fit after the last batch would never be used
            keys = jax.random.split(k_fit, len(config.tasks))
            theta, lml = progs.fit(keys, theta, jnp.asarray(generation == 0), pool.bodies, pool.fitness, pool.count)
            lml = [float(v) for v in np.asarray(lml)]
        variance, lengthscale, noise = (np.asarray(v) for v in gp.hyperparameters(theta))
        info = {
            "gp": {
                task: {
                    "variance": float(variance[t]),
                    "lengthscale": float(lengthscale[t]),
                    "noise": float(noise[t]),
                    "log_marginal_likelihood": lml[t],
                    "refit": bool(refit),
                }
                for t, task in enumerate(config.tasks)
            }
        }
        return state.replace(
            pool=pool, theta=jnp.asarray(theta, jnp.float64), key=key, generation=jnp.int32(generation + 1)
        ), info

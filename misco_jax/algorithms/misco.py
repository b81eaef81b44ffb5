"""The MISCO estimation-of-distribution loop (propose -> evaluate -> keep -> update), purely functional.

`init(key, config) -> state` and `step(state, config) -> (state, report)` per generation, with the
state a pytree (model parameters, optimiser state, morphology-fitness pool, key, generation), so it
checkpoints as one object and a resumed run continues exactly. Behaviour follows the authors' code
(misco-reference.md sections 1.6, 2 and 4); the paper's readings are flags:

* propose: per task, draw batches of `pop_size` bodies from the model until `pop_size` valid bodies,
  unique within the generation, are found or `max_draws` (400) were drawn; the rest come from
  EvoGym's random sampler, so the loop never hangs (the code's uncapped retry could);
* evaluate: population PPO, every job seeded alike (the code seeds torch with 1 in every job);
* keep: every evaluated body joins its task's pool;
* update: n(g) = int((G-g-1)/(G-1) * (low - high) + high) Adam steps (50 -> 250), each on a fresh A-B
  batch per task (MISCO-A: the floor(0.1|P|) <= 35 fittest plus draws from softmax(1.5 f) up to
  floor(0.5|P|) <= 50; MISCO-B: no elites); `selection="paper"` uses a fixed alpha = 0.7 and softmax(f).
  In generation 0 Adam's state is reset before every step, as the code re-creates its optimiser there
  (`reset_adam_gen0=False` turns that off);
* without VAE: one independent multinomial per task; A refits raw frequencies of one A-B sample per
  generation, B of the top 60 % of the current generation."""
from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from misco_jax import tracing
from misco_jax.algorithms.base import Algorithm, Proposal, numpy_rng, ppo_evaluate, run_generation, validate_common
from misco_jax.algorithms.pool import Pool, ab_select, add_to_pool, batch_slots, empty_pool
from misco_jax.algorithms.propose import propose
from misco_jax.models import mecvae, umda
from misco_jax.rl.config import PPOConfig

GROUPS = {
    "g1": ("Walker-v0", "Climber-v0", "DownStepper-v0"),
    "g2": ("Carrier-v0", "Pusher-v0", "Catcher-v0"),
    # A deliberate deviation: the authors grouped Flipper and Jumper with Balancer-v0 and PlatformJumper
    # with two traversal tasks that misco-jax does not implement.
    "g3": ("Flipper-v0", "Jumper-v0", "PlatformJumper-v0"),
}

_ABLATIONS = {"": {}, "-no-nca": {"variant": "no_nca"}, "-attention": {"variant": "attention"},
              "-no-condition": {"condition_encoder": False}, "-no-vae": None}
ALGOS = {f"misco-{v}{suffix}": (v, model) for v in ("a", "b") for suffix, model in _ABLATIONS.items()}


@dataclasses.dataclass(frozen=True)
class MiscoConfig:
    tasks: tuple = GROUPS["g1"]
    algo: str = "misco-a"
    pop_size: int = 25
    generations: int = 40
    vae_updates_low: int = 50
    vae_updates_high: int = 250
    max_batch: int = 50  # per task
    max_elites: int = 35
    tau: float = 1.5
    selection: str = "code"  # or "paper": alpha = 0.7, softmax(f)
    max_draws: int = 400
    reset_adam_gen0: bool = True
    umda_b_fraction: float = 0.6
    ppo: PPOConfig = PPOConfig()
    ppo_seed: int = 1
    nca_update: str = "residual"  # or "concat" (the paper's eq. 5)
    attention_mask: str = "code"  # or "local" (the paper's neighbourhood)

    def __post_init__(self):
        if self.algo not in ALGOS:
            raise ValueError(f"unknown algo {self.algo!r}; choose from {', '.join(sorted(ALGOS))}")
        validate_common(self)
        for name in ("vae_updates_low", "vae_updates_high", "max_batch", "max_draws"):
            v = getattr(self, name)
            if not isinstance(v, int) or v <= 0:
                raise ValueError(f"{name} must be a positive integer, got {v!r}")
        if self.selection not in ("code", "paper"):
            raise ValueError(f"selection must be 'code' or 'paper', got {self.selection!r}")
        if self.max_elites < 0 or self.tau <= 0:
            raise ValueError("max_elites must be >= 0 and tau > 0")
        self.model_config()  # validates the model flags

    @property
    def elites(self) -> bool:
        return ALGOS[self.algo][0] == "a"

    @property
    def uses_vae(self) -> bool:
        return ALGOS[self.algo][1] is not None

    @property
    def budget(self) -> int:
        return self.pop_size * self.generations

    @property
    def pool_capacity(self) -> int:
        return self.pop_size * self.generations

    @property
    def batch_slots(self) -> int:
        return batch_slots(self.max_batch, self.pool_capacity)

    def model_config(self) -> mecvae.MECVAEConfig:
        overrides = ALGOS[self.algo][1] or {}
        return mecvae.MECVAEConfig(num_tasks=len(self.tasks), nca_update=self.nca_update,
                                   attention_mask=self.attention_mask, **overrides)

    def vae_updates(self, generation: int) -> int:
        g, big_g = generation, self.generations
        if big_g == 1:
            return self.vae_updates_high
        return int((big_g - g - 1) / (big_g - 1) * (self.vae_updates_low - self.vae_updates_high)
                   + self.vae_updates_high)


@struct.dataclass
class MiscoState:
    params: dict  # MEC-VAE parameters, or per-task multinomials (T, 5, 5, 5) without VAE
    opt_state: object
    pool: Pool
    key: jnp.ndarray
    generation: jnp.ndarray  # () int32: generations completed


class MiscoPrograms:
    """The loop's compiled programs for one config: sampling and the per-generation model update.

    Generation, key, pool contents and the number of updates are data, so after the first generation
    nothing recompiles (with max_traces, tracing one more often raises: misco_jax.tracing.jit)."""

    def __init__(self, config: MiscoConfig, max_traces: int | None = None):
        self.config = config
        model_cfg = config.model_config()
        n_tasks, pop = len(config.tasks), config.pop_size
        self.optimizer = mecvae.make_optimizer()
        vae_step = mecvae.make_update(model_cfg, self.optimizer)

        def sample(params, key, task):
            if config.uses_vae:
                return mecvae.sample_bodies(params, key, jnp.full((pop,), task, jnp.int32), model_cfg)
            return umda.sample_bodies(key, params[task], pop)

        def select(key, pool: Pool):
            keys = jax.random.split(key, n_tasks)
            idx, mask = jax.vmap(lambda k, f, c: ab_select(
                k, f, c, max_batch=config.max_batch, slots=config.batch_slots, max_elites=config.max_elites, elites=config.elites,
                tau=config.tau, paper_alpha=config.selection == "paper"))(keys, pool.fitness, pool.count)
            bodies = jnp.take_along_axis(pool.bodies, idx[:, :, None, None], axis=1)
            return bodies, mask

        def update(params, opt_state, key, pool: Pool, n_updates, reset_adam):
            task_ids = jnp.repeat(jnp.arange(n_tasks, dtype=jnp.int32), config.batch_slots)
            if not config.uses_vae:
                return _update_umda(params, key, pool, select, config), opt_state, jnp.zeros(())

            def one(_, carry):
                params, opt_state, key, total = carry
                key, k_sel, k_loss = jax.random.split(key, 3)
                bodies, mask = select(k_sel, pool)
                fresh = self.optimizer.init(params)
                opt_state = jax.tree.map(lambda f, o: jnp.where(reset_adam, f, o), fresh, opt_state)
                params, opt_state, loss = vae_step(params, opt_state, k_loss, bodies.reshape((-1,) + bodies.shape[2:]),
                                                   task_ids, mask.reshape(-1).astype(jnp.float32))
                return params, opt_state, key, total + loss

            params, opt_state, _, total = jax.lax.fori_loop(0, n_updates, one,
                                                            (params, opt_state, key, jnp.zeros((), jnp.float32)))
            return params, opt_state, total / jnp.maximum(n_updates, 1)

        self.sample = tracing.jit(sample, max_traces)
        self.update = tracing.jit(update, max_traces)


def _update_umda(probs, key, pool: Pool, select, config: MiscoConfig):
    if config.elites:  # A: raw frequencies of one A-B sample per task
        bodies, mask = select(key, pool)
        return jax.vmap(lambda b, m: umda.fit_frequencies(b, m.astype(jnp.float32)))(bodies, mask)
    # B: top fraction of the newest generation of each task
    gen_size = config.pop_size
    last = pool.count - gen_size

    def one(bodies, fitness, start):
        recent_b = jax.lax.dynamic_slice_in_dim(bodies, start, gen_size, axis=0)
        recent_f = jax.lax.dynamic_slice_in_dim(fitness, start, gen_size, axis=0)
        return umda.fit_top_fraction(recent_b, recent_f, config.umda_b_fraction)

    return jax.vmap(one)(pool.bodies, pool.fitness, last)


# One set of compiled programs per config (configs are frozen, hence hashable).
programs_for = functools.cache(MiscoPrograms)


def init(key, config: MiscoConfig) -> MiscoState:
    key, k_model = jax.random.split(jnp.asarray(key))
    if config.uses_vae:
        params = mecvae.init_params(k_model, config.model_config())
        opt_state = programs_for(config).optimizer.init(params)
    else:
        params = jnp.stack([umda.uniform_probs() for _ in config.tasks])
        opt_state = jnp.zeros(())
    return MiscoState(params=params, opt_state=opt_state, pool=empty_pool(len(config.tasks), config.pool_capacity),
                      key=key, generation=jnp.int32(0))


class ModelEDA(Algorithm):
    """The EDA skeleton MISCO and MorphVAE share: propose from the model per task (bounded, with the random
    fallback), keep every evaluated body, then `vae_updates(generation)` model updates. Subclasses give
    `shared_programs` (config -> an object with `sample(params, key, task)` and `update(params, opt_state,
    key, pool, n_updates, reset_adam)`) and `init`."""

    def ask(self, state):
        config, progs = self.config, self.programs()
        k_propose = jax.random.split(state.key, 3)[1]
        proposals = {}
        for t, task in enumerate(config.tasks):
            k_task = jax.random.fold_in(k_propose, t)
            bodies, stats = propose(lambda i: progs.sample(state.params, jax.random.fold_in(k_task, i), t),
                                    config.pop_size, numpy_rng(k_task), max_draws=config.max_draws)
            proposals[task] = Proposal(bodies, stats=stats)
        return state, proposals

    def tell(self, state, proposals: dict, fitness: dict):
        config, progs = self.config, self.programs()
        generation = int(state.generation)
        key, _, k_update = jax.random.split(state.key, 3)
        pool = state.pool
        for t, task in enumerate(config.tasks):
            pool = add_to_pool(pool, t, proposals[task].bodies, fitness[task], generation)
        n_updates = config.vae_updates(generation)
        reset = bool(config.reset_adam_gen0 and generation == 0)
        params, opt_state, loss = progs.update(state.params, state.opt_state, k_update, pool, jnp.int32(n_updates),
                                               jnp.asarray(reset))
        new_state = state.replace(params=params, opt_state=opt_state, pool=pool, key=key,
                                  generation=jnp.int32(generation + 1))
        return new_state, {"model_updates": n_updates, "model_loss": float(loss)}


class MiscoAlgorithm(ModelEDA):
    """MISCO-A/B and their ablations behind the common ask/tell contract (see base.py)."""

    shared_programs = staticmethod(programs_for)

    def init(self, key) -> MiscoState:
        return init(key, self.config)


def step(state: MiscoState, config: MiscoConfig, evaluate=ppo_evaluate, progress=None):
    """One generation of one run. Returns (new state, report) as base.run_generation reports it."""
    [(state, report)] = run_generation([(MiscoAlgorithm(config), state)], evaluate, progress=progress)
    return state, report

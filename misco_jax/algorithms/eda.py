"""The model-based EDA loop MISCO and MorphVAE share (docs/evogym.md#morphvae: the authors'
`MorphVAE.py` is `MISCO_A.py` almost line for line), parameterised by the model.

* propose: per task, batches of `pop_size` model samples until `pop_size` valid bodies, unique within the
  generation, or `max_draws` (400) were drawn; EvoGym's random sampler fills any shortfall, so the loop
  never hangs (the code's uncapped retry could);
* keep: every evaluated body joins its task's pool;
* update: n(g) = int((G-g-1)/(G-1) * (low - high) + high) Adam steps (50 -> 250), each on a fresh batch per
  task drawn by `pool.ab_select` with the config's selection rule. In generation 0 Adam's state is reset
  before every step, as the code re-creates its optimiser there (`reset_adam_gen0=False` turns that off).

A config says which model (`model()`: the model module and its config) and which selection rule
(`elites`, `max_elites`, `paper_selection`); without a VAE (`uses_vae` False, MISCO's ablation) the model is
one multinomial per task (`models.umda`)."""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
from flax import struct

from misco_jax import tracing
from misco_jax.algorithms.base import Algorithm, LoopConfig, Proposal, numpy_rng
from misco_jax.algorithms.pool import Pool, ab_select, add_to_pool, batch_slots
from misco_jax.algorithms.propose import propose
from misco_jax.models import mecvae, umda

GROUPS = {
    "g1": ("Walker-v0", "Climber-v0", "DownStepper-v0"),
    "g2": ("Carrier-v0", "Pusher-v0", "Catcher-v0"),
    "g3": ("Flipper-v0", "Jumper-v0", "Balancer-v0"),
    # the authors' code leaves G4 ambiguous (docs/evogym.md#task-groups); this is its most frequent list
    "g4": ("PlatformJumper-v0", "GapJumper-v0", "Traverser-v0"),
    # the substitute g3 of earlier versions (before Balancer-v0 existed), kept so their runs can be repeated
    "g3-platform": ("Flipper-v0", "Jumper-v0", "PlatformJumper-v0"),
}


@dataclasses.dataclass(frozen=True)
class EDAConfig(LoopConfig):
    """Settings of the model-based EDA loop; the defaults are the authors' code's."""

    tasks: tuple = GROUPS["g1"]
    vae_updates_low: int = 50
    vae_updates_high: int = 250
    max_batch: int = 50  # per task
    tau: float = 1.5
    max_draws: int = 400
    reset_adam_gen0: bool = True

    def __post_init__(self):
        super().__post_init__()
        for name in ("vae_updates_low", "vae_updates_high", "max_batch", "max_draws"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v <= 0:
                raise ValueError(f"{name} must be a positive integer, got {v!r}")
        if not self.tau > 0:
            raise ValueError(f"tau must be > 0, got {self.tau!r}")
        if not isinstance(self.reset_adam_gen0, bool):
            raise ValueError(f"reset_adam_gen0 must be a bool, got {self.reset_adam_gen0!r}")

    # the selection rule of the batches the model trains on (MISCO-B's and MorphVAE's: no elites)
    elites = False
    max_elites = 0
    paper_selection = False
    uses_vae = True

    def model(self):
        """(the model module: init_params, make_update, sample_bodies; its config)."""
        raise NotImplementedError

    @property
    def pool_capacity(self) -> int:
        return self.budget  # the pool holds every evaluation of the run

    @property
    def batch_slots(self) -> int:
        return batch_slots(self.max_batch, self.pool_capacity)

    def vae_updates(self, generation: int) -> int:
        g, big_g = generation, self.generations
        if big_g == 1:
            return self.vae_updates_high
        return int(
            (big_g - g - 1) / (big_g - 1) * (self.vae_updates_low - self.vae_updates_high) + self.vae_updates_high
        )


@struct.dataclass
class EDAState:
    params: dict  # the model's parameters, or per-task multinomials (T, 5, 5, 5) without VAE
    opt_state: object
    pool: Pool
    key: jnp.ndarray
    generation: jnp.ndarray  # () int32: generations completed


class EDAPrograms:
    """The loop's compiled programs for one config: sampling and the per-generation model update.

    Generation, key, pool contents, the number of updates and the Adam reset flag are data, so after the
    first generation nothing recompiles (with max_traces, tracing one more often raises:
    misco_jax.tracing.jit)."""

    def __init__(self, config: EDAConfig, max_traces: int | None = None):
        self.config = config
        n_tasks, pop = len(config.tasks), config.pop_size
        self.optimizer = mecvae.make_optimizer()
        if config.uses_vae:
            model, model_cfg = config.model()
            vae_step = model.make_update(model_cfg, self.optimizer)

        def sample(params, key, task):
            if config.uses_vae:
                return model.sample_bodies(params, key, jnp.full((pop,), task, jnp.int32), model_cfg)
            return umda.sample_bodies(key, params[task], pop)

        def select(key, pool: Pool):
            keys = jax.random.split(key, n_tasks)
            idx, mask = jax.vmap(
                lambda k, f, c: ab_select(
                    k,
                    f,
                    c,
                    max_batch=config.max_batch,
                    slots=config.batch_slots,
                    max_elites=config.max_elites,
                    elites=config.elites,
                    tau=config.tau,
                    paper_alpha=config.paper_selection,
                )
            )(keys, pool.fitness, pool.count)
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
                params, opt_state, loss = vae_step(
                    params,
                    opt_state,
                    k_loss,
                    bodies.reshape((-1,) + bodies.shape[2:]),
                    task_ids,
                    mask.reshape(-1).astype(jnp.float32),
                )
                return params, opt_state, key, total + loss

            params, opt_state, _, total = jax.lax.fori_loop(
                0, n_updates, one, (params, opt_state, key, jnp.zeros((), jnp.float32))
            )
            return params, opt_state, total / jnp.maximum(n_updates, 1)

        if config.uses_vae:
            self.init_params = jax.jit(lambda key: model.init_params(key, model_cfg))
        self.sample = tracing.jit(sample, max_traces)
        self.update = tracing.jit(update, max_traces)


def _update_umda(probs, key, pool: Pool, select, config):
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
programs_for = functools.cache(EDAPrograms)


class ModelEDA(Algorithm):
    """The loop behind the common ask/tell contract (see base.py); subclasses give `init`."""

    shared_programs = staticmethod(programs_for)

    def ask(self, state):
        config, progs = self.config, self.programs()
        k_propose = jax.random.split(state.key, 3)[1]
        proposals = {}
        for t, task in enumerate(config.tasks):
            k_task = jax.random.fold_in(k_propose, t)
            bodies, stats = propose(
                lambda i: progs.sample(state.params, jax.random.fold_in(k_task, i), t),
                config.pop_size,
                numpy_rng(k_task),
                max_draws=config.max_draws,
            )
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
        params, opt_state, loss = progs.update(
            state.params, state.opt_state, k_update, pool, jnp.int32(n_updates), jnp.asarray(reset)
        )
        new_state = state.replace(
            params=params, opt_state=opt_state, pool=pool, key=key, generation=jnp.int32(generation + 1)
        )
        return new_state, {"model_updates": n_updates, "model_loss": float(loss)}

"""The MorphVAE baseline: MISCO's EDA loop around the plain task-conditioned VAE of misco_jax.models.morphvae.

The loop is MISCO's (misco-reference.md section 6.4: `MISCO_A.py` is almost line for line `MorphVAE.py`),
mirrored from misco_jax.algorithms.misco:

* multi-task: one model for all of `config.tasks`, conditioned on the task through its embedding;
* propose: per task, batches of `pop_size` model samples until `pop_size` valid bodies, unique within the
  generation, or `max_draws` (400) were drawn; EvoGym's sampler fills any shortfall (the published
  script's final loop is unbounded);
* keep: every evaluated body joins its task's pool;
* update: n(g) = int((G-g-1)/(G-1) * (low - high) + high) Adam steps (50 -> 250; the formula of
  MiscoConfig.vae_updates), Adam 1e-4, betas (0.95, 0.999), each on a fresh batch per task of
  n = min(floor(0.5 |P|), 50) draws with replacement from softmax(1.5 f) over the whole pool (MISCO-B's
  rule: `ab_select` without elites). Adam's state is reset before every step of generation 0, as the code
  re-creates its optimiser there (`reset_adam_gen0=False` turns that off);
* the exploration/exploitation re-balancing (sim_thr, explore_rate) is off as shipped and not built.

Deviations: the task embedding takes `len(tasks)` inputs (the script hard-codes 3 and so breaks with its
own 6-task list; the reference recommends the 3-task groups); the model is seeded from the run's key
(the script never seeds torch in the main process)."""
from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
from flax import struct

from misco_jax import tracing
from misco_jax.algorithms import base
from misco_jax.algorithms.base import Proposal, numpy_rng
from misco_jax.algorithms.misco import GROUPS, MiscoConfig, ModelEDA
from misco_jax.algorithms.pool import Pool, ab_select, add_to_pool, batch_slots, empty_pool
from misco_jax.algorithms.propose import propose
from misco_jax.models import mecvae
from misco_jax.models import morphvae as model

NAME = "morphvae"

# The tiny preset: a couple of model updates and few draws, so a generation takes seconds.
PRESET_OVERRIDES = {"tiny": {"vae_updates_low": 2, "vae_updates_high": 4, "max_draws": 30}}


@dataclasses.dataclass(frozen=True)
class Config(base.LoopConfig):
    """MorphVAE's loop settings; the defaults are the published script's (reference section 6.4)."""

    tasks: tuple = GROUPS["g1"]
    algo: str = NAME
    vae_updates_low: int = 50
    vae_updates_high: int = 250
    max_batch: int = 50  # per task
    tau: float = 1.5
    max_draws: int = 400
    reset_adam_gen0: bool = True

    def __post_init__(self):
        super().__post_init__()
        if self.algo != NAME:
            raise ValueError(f"algo must be {NAME!r} for this config, got {self.algo!r}")
        for name in ("vae_updates_low", "vae_updates_high", "max_batch", "max_draws"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v <= 0:
                raise ValueError(f"{name} must be a positive integer, got {v!r}")
        if not self.tau > 0:
            raise ValueError(f"tau must be > 0, got {self.tau!r}")
        if not isinstance(self.reset_adam_gen0, bool):
            raise ValueError(f"reset_adam_gen0 must be a bool, got {self.reset_adam_gen0!r}")

    @property
    def batch_slots(self) -> int:
        return batch_slots(self.max_batch, self.budget)  # the pool holds the whole budget

    def model_config(self) -> model.MorphVAEConfig:
        return model.MorphVAEConfig(num_tasks=len(self.tasks))

    def vae_updates(self, generation: int) -> int:
        # MISCO's schedule, borrowed rather than restated: it reads only generations and vae_updates_*.
        return MiscoConfig.vae_updates(self, generation)


@struct.dataclass
class State:
    params: dict  # MorphVAE parameters
    opt_state: object
    pool: Pool
    key: jnp.ndarray
    generation: jnp.ndarray  # () int32: generations completed


class Programs:
    """The compiled programs of one config: sampling, and the per-generation model update.

    The task, key, pool contents, the number of updates and the Adam reset flag are data, so after the
    first generation nothing recompiles (with max_traces, tracing one more often raises: misco_jax.tracing.jit)."""

    def __init__(self, config: Config, max_traces: int | None = None):
        self.config = config
        model_cfg = config.model_config()
        n_tasks, pop = len(config.tasks), config.pop_size
        self.optimizer = mecvae.make_optimizer()
        vae_step = model.make_update(model_cfg, self.optimizer)

        def sample(params, key, task):
            return model.sample_bodies(params, key, jnp.full((pop,), task, jnp.int32), model_cfg)

        def select(key, pool: Pool):
            keys = jax.random.split(key, n_tasks)
            idx, mask = jax.vmap(lambda k, f, c: ab_select(
                k, f, c, max_batch=config.max_batch, slots=config.batch_slots, max_elites=0, elites=False, tau=config.tau,
                paper_alpha=False))(keys, pool.fitness, pool.count)
            bodies = jnp.take_along_axis(pool.bodies, idx[:, :, None, None], axis=1)
            return bodies, mask

        def update(params, opt_state, key, pool: Pool, n_updates, reset_adam):
            task_ids = jnp.repeat(jnp.arange(n_tasks, dtype=jnp.int32), config.batch_slots)

            def one(_, carry):
                params, opt_state, key, total = carry
                key, k_sel, k_loss = jax.random.split(key, 3)
                bodies, mask = select(k_sel, pool)
                fresh = self.optimizer.init(params)
                opt_state = jax.tree.map(lambda f, o: jnp.where(reset_adam, f, o), fresh, opt_state)
                params, opt_state, loss = vae_step(params, opt_state, k_loss,
                                                   bodies.reshape((-1,) + bodies.shape[2:]), task_ids,
                                                   mask.reshape(-1).astype(jnp.float32))
                return params, opt_state, key, total + loss

            params, opt_state, _, total = jax.lax.fori_loop(
                0, n_updates, one, (params, opt_state, key, jnp.zeros((), jnp.float32)))
            return params, opt_state, total / jnp.maximum(n_updates, 1)

        self.init_params = jax.jit(lambda key: model.init_params(key, model_cfg))
        self.sample = tracing.jit(sample, max_traces)
        self.update = tracing.jit(update, max_traces)


# One set of compiled programs per config (configs are frozen, hence hashable).
programs_for = functools.cache(Programs)


class Algorithm(ModelEDA):
    """MorphVAE behind the common ask/tell contract (see base.py)."""

    shared_programs = staticmethod(programs_for)

    def init(self, key) -> State:
        config, progs = self.config, self.programs()
        key, k_model = jax.random.split(jnp.asarray(key))
        params = progs.init_params(k_model)
        return State(params=params, opt_state=progs.optimizer.init(params),
                     pool=empty_pool(len(config.tasks), config.budget), key=key, generation=jnp.int32(0))

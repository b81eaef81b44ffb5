"""The MorphVAE baseline: MISCO's EDA loop around the plain task-conditioned VAE of misco_jax.models.morphvae.

The loop is MISCO's (docs/evogym.md#morphvae: `MISCO_A.py` is almost line for line `MorphVAE.py`):
one program, `misco_jax.algorithms.eda`, serves both, with this module's model and MISCO-B's selection:

* multi-task: one model for all of `config.tasks`, conditioned on the task through its embedding;
* propose: per task, batches of `pop_size` model samples until `pop_size` valid bodies, unique within the
  generation, or `max_draws` (400) were drawn; EvoGym's sampler fills any shortfall (the published
  script's final loop is unbounded);
* keep: every evaluated body joins its task's pool;
* update: n(g) = int((G-g-1)/(G-1) * (low - high) + high) Adam steps (50 -> 250;
  eda.EDAConfig.vae_updates), Adam 1e-4, betas (0.95, 0.999), each on a fresh batch per task of
  n = min(floor(0.5 |P|), 50) draws with replacement from softmax(1.5 f) over the whole pool (MISCO-B's
  rule: `ab_select` without elites). Adam's state is reset before every step of generation 0, as the code
  re-creates its optimiser there (`reset_adam_gen0=False` turns that off);
* the exploration/exploitation re-balancing (sim_thr, explore_rate) is off as shipped and not built.

Deviations: the task embedding takes `len(tasks)` inputs (the script hard-codes 3 and so breaks with its
own 6-task list; it is run on the 3-task groups, docs/evogym.md#task-groups); the model is seeded from
the run's key (the script never seeds torch in the main process)."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from misco_jax.algorithms.eda import GROUPS, EDAConfig, EDAState, ModelEDA
from misco_jax.algorithms.pool import empty_pool
from misco_jax.models import morphvae as model

NAME = "morphvae"

# The tiny preset: a couple of model updates and few draws, so a generation takes seconds.
PRESET_OVERRIDES = {"tiny": {"vae_updates_low": 2, "vae_updates_high": 4, "max_draws": 30}}


@dataclasses.dataclass(frozen=True)
class Config(EDAConfig):
    """MorphVAE's loop settings (eda.EDAConfig's, with no elites); the defaults are the published
    script's (docs/evogym.md#morphvae)."""

    tasks: tuple = GROUPS["g1"]
    algo: str = NAME

    def __post_init__(self):
        super().__post_init__()
        if self.algo != NAME:
            raise ValueError(f"algo must be {NAME!r} for this config, got {self.algo!r}")

    def model_config(self) -> model.MorphVAEConfig:
        return model.MorphVAEConfig(num_tasks=len(self.tasks))

    def model(self):
        return model, self.model_config()


State = EDAState  # params: MorphVAE parameters


class Algorithm(ModelEDA):
    """MorphVAE behind the common ask/tell contract (see base.py)."""

    def init(self, key) -> State:
        config, progs = self.config, self.programs()
        key, k_model = jax.random.split(jnp.asarray(key))
        params = progs.init_params(k_model)
        return State(
            params=params,
            opt_state=progs.optimizer.init(params),
            pool=empty_pool(len(config.tasks), config.budget),
            key=key,
            generation=jnp.int32(0),
        )

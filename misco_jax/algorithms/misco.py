"""The MISCO estimation-of-distribution loop (propose -> evaluate -> keep -> update), purely functional.

`init(key, config) -> state` and `step(state, config) -> (state, report)` per generation, with the
state a pytree (model parameters, optimiser state, morphology-fitness pool, key, generation), so it
checkpoints as one object and a resumed run continues exactly. Behaviour follows the authors' code
(docs/evogym.md, "MISCO code"); the paper's readings are flags:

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
  generation, B of the top 60 % of the current generation.

The loop itself (proposals, pool, programs, update) is `algorithms.eda`'s, shared with MorphVAE; this
module adds MISCO's model (MEC-VAE), its selection rule and its ablations."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from misco_jax.algorithms.base import ppo_evaluate, run_generation
from misco_jax.algorithms.eda import EDAConfig, EDAState, ModelEDA, programs_for
from misco_jax.algorithms.pool import empty_pool
from misco_jax.models import mecvae, umda

_ABLATIONS = {
    "": {},
    "-no-nca": {"variant": "no_nca"},
    "-attention": {"variant": "attention"},
    "-no-condition": {"condition_encoder": False},
    "-no-vae": None,
}
ALGOS = {f"misco-{v}{suffix}": (v, model) for v in ("a", "b") for suffix, model in _ABLATIONS.items()}


@dataclasses.dataclass(frozen=True)
class MiscoConfig(EDAConfig):
    """MISCO's settings on top of the EDA loop's (eda.EDAConfig); the defaults are the authors' code's."""

    algo: str = "misco-a"
    max_elites: int = 35
    selection: str = "code"  # or "paper": alpha = 0.7, softmax(f)
    umda_b_fraction: float = 0.6
    nca_update: str = "residual"  # or "concat" (the paper's eq. 5)
    attention_mask: str = "code"  # or "local" (the paper's neighbourhood)

    def __post_init__(self):
        if self.algo not in ALGOS:
            raise ValueError(f"unknown algo {self.algo!r}; choose from {', '.join(sorted(ALGOS))}")
        super().__post_init__()
        if self.selection not in ("code", "paper"):
            raise ValueError(f"selection must be 'code' or 'paper', got {self.selection!r}")
        if self.max_elites < 0:
            raise ValueError("max_elites must be >= 0")
        self.model_config()  # validates the model flags

    @property
    def elites(self) -> bool:
        return ALGOS[self.algo][0] == "a"

    @property
    def uses_vae(self) -> bool:
        return ALGOS[self.algo][1] is not None

    @property
    def paper_selection(self) -> bool:
        return self.selection == "paper"

    def model(self):
        return mecvae, self.model_config()

    def model_config(self) -> mecvae.MECVAEConfig:
        overrides = ALGOS[self.algo][1] or {}
        return mecvae.MECVAEConfig(
            num_tasks=len(self.tasks), nca_update=self.nca_update, attention_mask=self.attention_mask, **overrides
        )


MiscoState = EDAState  # params: MEC-VAE parameters, or per-task multinomials (T, 5, 5, 5) without VAE


def init(key, config: MiscoConfig) -> MiscoState:
    key, k_model = jax.random.split(jnp.asarray(key))
    if config.uses_vae:
        params = mecvae.init_params(k_model, config.model_config())
        opt_state = programs_for(config).optimizer.init(params)
    else:
        params = jnp.stack([umda.uniform_probs() for _ in config.tasks])
        opt_state = jnp.zeros(())
    return MiscoState(
        params=params,
        opt_state=opt_state,
        pool=empty_pool(len(config.tasks), config.pool_capacity),
        key=key,
        generation=jnp.int32(0),
    )


class MiscoAlgorithm(ModelEDA):
    """MISCO-A/B and their ablations behind the common ask/tell contract (see base.py)."""

    def init(self, key) -> MiscoState:
        return init(key, self.config)


def step(state: MiscoState, config: MiscoConfig, evaluate=ppo_evaluate, progress=None):
    """One generation of one run. Returns (new state, report) as base.run_generation reports it."""
    [(state, report)] = run_generation([(MiscoAlgorithm(config), state)], evaluate, progress=progress)
    return state, report

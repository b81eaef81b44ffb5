"""The contract every design algorithm meets (init, ask, tell), and the driver that evaluates what they ask.

A generation is `ask -> evaluate -> tell`:

* `algo.ask(state)` returns, per task, a `Proposal`: the bodies to evaluate this generation (valid, and
  new where the method requires it) and, for each, a fitness known without training (NaN where PPO must
  train it; BO's code scores an invalid design -10 without a run, for instance);
* the driver trains the bodies whose fitness is NaN with the population PPO; `run_generation` does this
  for many runs at once, concatenating every run's bodies of one task into one PPO batch;
* `algo.tell(state, proposals, fitness)` records the results (every evaluated body joins the state's pool) and
  updates the method's model.

State contract: a flax struct pytree of arrays whose shapes depend only on the config, with a
`pool: Pool` (every evaluated body per task, in evaluation order) and `generation` (() int32, generations
completed). `algo.init(key)` therefore also serves as the template an orbax checkpoint restores into.
A method whose natural state is Python objects (NEAT genomes) stores them serialised in a fixed-capacity
uint8 array. Single-task methods given several tasks run one independent search per task."""

from __future__ import annotations

import abc
import dataclasses
import functools
import time
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from misco_jax.bodies import SHAPE, body_hash
from misco_jax.keys import raw_key
from misco_jax.rl.config import PPOConfig
from misco_jax.sim.numerics import with_x64


@dataclasses.dataclass(frozen=True)
class LoopConfig:
    """Settings every algorithm has. `budget` = pop_size * generations evaluations per task."""

    tasks: tuple = ("Walker-v0",)
    algo: str = ""
    pop_size: int = 25
    generations: int = 40
    ppo: PPOConfig = PPOConfig()
    ppo_seed: int = 1  # every PPO job is seeded alike, as the authors' code seeds torch with 1 in every job

    def __post_init__(self):
        validate_common(self)

    @property
    def budget(self) -> int:
        return self.pop_size * self.generations


def validate_common(config) -> None:
    from misco_jax.envs.tasks import TASKS

    if not config.tasks:
        raise ValueError("at least one task is needed")
    bad = [t for t in config.tasks if t not in TASKS]
    if bad:
        raise ValueError(f"unknown task(s) {bad}; choose from {', '.join(sorted(TASKS))}")
    if len(set(config.tasks)) != len(config.tasks):
        raise ValueError(f"tasks repeat: {config.tasks}")
    for name in ("pop_size", "generations"):
        v = getattr(config, name)
        if not isinstance(v, int) or isinstance(v, bool) or v <= 0:
            raise ValueError(f"{name} must be a positive integer, got {v!r}")
    if not isinstance(config.ppo, PPOConfig):
        raise ValueError(f"ppo must be a PPOConfig, got {type(config.ppo).__name__}")


@dataclasses.dataclass
class Proposal:
    """One task's bodies for this generation: bodies (n, H, W) int64 and preset (n,) float64 fitness
    (NaN: train it with PPO). stats: anything worth logging (draws, fallbacks)."""

    bodies: np.ndarray
    preset: np.ndarray | None = None
    stats: dict = dataclasses.field(default_factory=dict)

    def __post_init__(self):
        self.bodies = np.asarray(self.bodies, np.int64).reshape((-1,) + np.shape(self.bodies)[-2:])
        if self.preset is None:
            self.preset = np.full(len(self.bodies), np.nan)
        self.preset = np.asarray(self.preset, np.float64)
        if self.preset.shape != (len(self.bodies),):
            raise ValueError(f"preset has shape {self.preset.shape}, expected ({len(self.bodies)},)")


class Algorithm(abc.ABC):
    """A design algorithm for `config.tasks`. Subclasses implement init, ask and tell, which run with
    JAX's 64-bit types on (`with_x64`, applied to each subclass's own methods): the pool's fitness and
    the models' float64 statistics stay float64 whatever the caller's configuration."""

    # a function config -> this algorithm's compiled programs (cached per config), for those that have any
    shared_programs = None

    def __init__(self, config, programs=None):
        self.config = config
        self._programs = programs  # programs to use instead of the shared ones (tests that bound tracing)

    def programs(self):
        """This algorithm's compiled programs: those given to the constructor, else the config's shared set."""
        return self._programs if self._programs is not None else type(self).shared_programs(self.config)

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        for name in ("init", "ask", "tell"):
            if name in cls.__dict__:
                setattr(cls, name, with_x64(cls.__dict__[name]))
        if "init" in cls.__dict__:  # a typed key becomes its raw data, so states and checkpoints are plain arrays
            init = cls.__dict__["init"]
            setattr(cls, "init", functools.wraps(init)(lambda self, key: init(self, raw_key(key))))

    @abc.abstractmethod
    def init(self, key):
        """The state before generation 0 (also the checkpoint template)."""

    @abc.abstractmethod
    def ask(self, state) -> tuple[object, dict[str, Proposal]]:
        """(state, {task: Proposal}) for the next generation. A task whose budget is spent may be absent."""

    @abc.abstractmethod
    def tell(self, state, proposals: dict[str, Proposal], fitness: dict[str, np.ndarray]) -> tuple[object, dict]:
        """Record the fitness of every body ask proposed (fitness[task] aligned with proposals[task].bodies,
        presets included) and update the model.
        Must add every proposed body to state.pool and advance state.generation. Returns (state, info)."""

    def evaluations(self, state) -> dict[str, int]:
        return {t: int(c) for t, c in zip(self.config.tasks, np.asarray(state.pool.count))}

    def done(self, state) -> bool:
        """True after `generations` generations, or (generations_bound False) once every task has spent its
        budget of evaluations."""
        if self.generations_bound:
            return int(state.generation) >= self.config.generations
        return all(n >= self.config.budget for n in self.evaluations(state).values())

    # MISCO and the model-based methods run exactly `generations` generations; GA runs until its budget of
    # evaluations is spent (survivors are not re-evaluated, so it takes more generations).
    generations_bound = True


# ------------------------------------------------------------------------------------------- helpers
def numpy_rng(key) -> np.random.Generator:
    """A numpy Generator seeded from a JAX key, for host-side sampling that must follow the run's seed."""
    key = jnp.asarray(key)
    if jnp.issubdtype(key.dtype, jax.dtypes.prng_key):
        key = jax.random.key_data(key)
    return np.random.default_rng(np.asarray(key).astype(np.uint64))


def pool_hashes(pool, task: int) -> set:
    """Hashes of every body already evaluated for one task."""
    n = int(pool.count[task])
    return {body_hash(b) for b in np.asarray(pool.bodies[task, :n])}


# ------------------------------------------------------------------------------------------- evaluation
@dataclasses.dataclass
class Evaluation:
    """Fitness of n bodies of one task, and a way to export any one's controller."""

    fitness: np.ndarray  # (n,) NaN where the training failed
    contact_overflow: np.ndarray  # (n,) bool
    export: Callable[[int], dict]  # i -> the npz arrays of body i's controller (rl.controller layout)
    failed: np.ndarray | None = None  # (n,) bool; None: wherever the fitness is not finite


def failed_members(fitness, controllers, metrics) -> np.ndarray:
    """(n,) which members' training failed: a non-finite return (fitness), controller parameter or loss.
    Such a member's fitness is NaN, and it ranks below every real evaluation (pool.real_entries)."""
    bad = ~np.isfinite(np.asarray(fitness, np.float64))
    for leaf in jax.tree.leaves(controllers):
        leaf = np.asarray(leaf)
        if leaf.dtype.kind == "f":
            bad |= ~np.isfinite(leaf.reshape(len(bad), -1)).all(axis=1)
    for name in ("policy_loss", "value_loss"):
        if name in metrics:  # one value per update run
            curve = np.asarray(metrics[name], np.float64).reshape(len(bad), -1)
            bad |= ~np.isfinite(curve).all(axis=1)
    return bad


def ppo_evaluate(
    task: str, bodies: np.ndarray, ppo: PPOConfig, ppo_seed: int, *, mesh=None, progress=None
) -> Evaluation:
    """Train one PPO controller per body (population PPO, every member seeded `ppo_seed`).

    With a mesh (axis 'bodies', sharding.body_mesh), the population trains as one slice per device
    (`shard_map`): on a CPU with host devices that is how one process uses every core. Every member is
    independent: a body's result depends on its batch only through float32
    rounding of the vectorised network maths (tests/test_make_train.py measures it)."""
    import misco_jax
    from misco_jax.rl.controller import export_controller
    from misco_jax.rl.ppo import train as ppo_train

    bodies = np.asarray(bodies, np.int64)
    n = len(bodies)
    if n == 0:
        return Evaluation(np.zeros(0), np.zeros(0, bool), lambda i: {})
    env = misco_jax.make(task, physics=ppo.physics)
    env_params = env.make_batch_params(list(bodies))
    keys = jnp.stack([jax.random.key_data(jax.random.key(ppo_seed))] * n)
    controllers, fitness, metrics = ppo_train(keys, env, env_params, ppo, progress=progress, mesh=mesh)
    failed = failed_members(fitness, controllers, metrics)
    fitness = np.where(failed, np.nan, np.asarray(fitness, np.float64))
    overflow = np.asarray(metrics["contact_overflow"]) > 0

    def export(i: int) -> dict:
        member = env_params.replace(body=jax.tree.map(lambda x: np.asarray(x)[i], env_params.body))
        return export_controller(
            env,
            member,
            jax.tree.map(lambda x: np.asarray(x)[i], controllers),
            bodies[i],
            obs_clip=ppo.hyper.obs_clip,
            obs_eps=ppo.hyper.norm_eps,
        )

    return Evaluation(fitness, overflow, export, failed)


def run_generation(members, evaluate=ppo_evaluate, *, mesh=None, progress=None):
    """One generation of several runs at once: members is a list of (algorithm, state).

    Every run asks; the bodies of each task that need training are concatenated across runs into one PPO
    population (the runs must share the PPO settings), trained over the mesh's devices if one is given;
    then every run is told its fitness. Returns a list of
    (new state, report), report['tasks'][task] holding bodies, fitness, seconds (the task's training time,
    shared out per body), failed (which trainings failed: their fitness is NaN, and every algorithm ranks
    them below every real evaluation), best_controller (export of the run's fittest real new body, or
    None), contact_overflow and the proposal's stats."""
    if not members:
        return []
    ppo, seed = members[0][0].config.ppo, members[0][0].config.ppo_seed
    for algo, _ in members:
        if algo.config.ppo != ppo or algo.config.ppo_seed != seed:
            raise ValueError("runs evaluated together must share their PPO settings and seed")
    asked = []
    for algo, state in members:
        generation = int(state.generation)
        state, proposals = algo.ask(state)
        asked.append((state, proposals, generation))
    tasks = list(dict.fromkeys(t for _, props, _ in asked for t in props))
    fitness = [{t: p.preset.copy() for t, p in props.items()} for _, props, _ in asked]
    extras = [{} for _ in asked]
    wheres, task_bodies = {}, {}
    for task in tasks:
        where, bodies = [], []
        for m, (_, props, _) in enumerate(asked):
            if task in props:
                for i in np.flatnonzero(np.isnan(props[task].preset)):
                    where.append((m, int(i)))
                    bodies.append(props[task].bodies[i])
        wheres[task] = where
        task_bodies[task] = np.stack(bodies) if bodies else np.zeros((0,) + SHAPE, np.int64)
    evaluated = {}
    for task in tasks:
        t0 = time.perf_counter()
        ev = evaluate(task, task_bodies[task], ppo, seed, mesh=mesh, progress=progress)
        evaluated[task] = (ev, time.perf_counter() - t0)
    for task in tasks:
        where = wheres[task]
        ev, seconds = evaluated[task]
        per_member: dict[int, list[tuple[int, int]]] = {}
        failed = ~np.isfinite(ev.fitness) if ev.failed is None else np.asarray(ev.failed, bool)
        for j, (m, i) in enumerate(where):
            fitness[m][task][i] = np.nan if failed[j] else ev.fitness[j]
            per_member.setdefault(m, []).append((i, j))
        for m, (_, props, _) in enumerate(asked):
            if task not in props:
                continue
            trained = per_member.get(m, [])
            real = [ij for ij in trained if not failed[ij[1]]]
            best = max(real, key=lambda ij: ev.fitness[ij[1]], default=None)
            extras[m][task] = {
                "seconds": seconds * len(trained) / max(len(where), 1),
                "best_controller": ev.export(best[1]) if best is not None else None,
                "contact_overflow": int(sum(ev.contact_overflow[j] for _, j in trained)),
            }
    out = []
    for m, ((algo, _), (state, props, generation)) in enumerate(zip(members, asked)):
        # a failed training stays NaN: every algorithm ranks it below every real evaluation
        fit = {t: np.where(np.isfinite(f), f, np.nan) for t, f in fitness[m].items()}
        state, info = algo.tell(state, props, fit)
        report = {"generation": generation, **info, "tasks": {}}
        for task, p in props.items():
            report["tasks"][task] = {
                "bodies": p.bodies,
                "fitness": fit[task],
                "failed": ~np.isfinite(fit[task]),
                **p.stats,
                **extras[m][task],
            }
        out.append((state, report))
    return out

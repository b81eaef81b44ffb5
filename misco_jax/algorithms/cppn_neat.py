"""CPPN-NEAT (EvoGym's examples/cppn_neat, docs/evogym.md#cppn-neat): neat-python evolves CPPNs that
paint bodies.

A genome is a neat-python `DefaultGenome` (inputs x, y, d = keys -1, -2, -3; outputs empty, rigid, soft,
horizontal, vertical = keys 0..4 = the material codes; one initial hidden node); its body is the per-voxel
argmax of the CPPN's outputs, evaluated the way PyTorch-NEAT's `create_cppn` evaluates it, in float32 (see
`cppn_outputs`). A generation follows the fork's
`Population.run` (examples/cppn_neat/population.py):

* ask: the constraint step. A genome is invalid if its body is disconnected, has no actuator, or was seen
  before in the run (the pool, plus earlier genomes of this generation); invalid genomes are dropped and the
  shortfall is filled with brand-new random genomes (`create_new`, not offspring) until `pop_size` are valid,
  then the population is re-speciated. Unlike the fork's uncapped loop, at most `max_new_genomes` fresh
  genomes are tried per generation and task; past that a RuntimeError says so (never a hang);
* tell: the fitness goes to the genomes, then neat-python's own stagnation, reproduction (fitness sharing,
  top 20 % parents, crossover + mutation, no elitism) and speciation make the next population; on complete
  extinction (every species stagnant) a fresh population replaces it (reset_on_extinction).

neat-python's state (genomes, species, the genome, species and node indexers and the innovation tracker) is
written as JSON data (`encode_run`, format STATE_FORMAT; no pickle) into a fixed-capacity uint8 array per
task, so the state is a pytree of arrays that orbax checkpoints and `init(key)` is its restore template; a
state of another format is refused with a message. neat-python
draws from Python's global `random`; every ask and tell seeds it from a key derived from the state's key and
restores the caller's generator afterwards, so a resumed run reproduces a straight one exactly.

Differences from the reference, all forced by or chosen for neat-python 2.0 (EvoGym ran a 0.92-era fork):
* 2.0 aligns crossover genes by innovation number, gives a split connection's new node bias 0 (0.92: a
  random bias), applies the NEAT paper's 75 % disable rule in crossover, and never picks an output node as a
  new connection's source (0.92 could; PyTorch-NEAT then ignored such connections);
* 2.0 makes every generation exactly `pop_size` (0.92's rounding could miss it either way; the fork then
  topped a short population up with fresh genomes and evaluated an overlong one whole). Where 2.0's exact
  adjustment gives up (more species than pop_size / min_species_size, or more excess than one decrement per
  species), `Reproduction` lowers the per-species minimum to what fits (at least 1) and decrements the
  largest species until the total matches;
* 2.0 returns a missing config item's default unconverted (single_structural_mutation's 'false' is a truthy
  string), so the config text below names every item, with 0.92's defaults;
* the reproduction's `ancestors` record (never read by neat) is not stored, to keep the state bounded;
* Python's `random` is re-seeded from the run's key at every ask and tell (the fork used one stream seeded
  once), so the state needs no generator state of its own."""

from __future__ import annotations

import contextlib
import dataclasses
import itertools
import json
import os
import random
import tempfile

import jax
import jax.numpy as jnp
import neat
import numpy as np
from flax import struct
from neat.graphs import required_for_output
from neat.reporting import ReporterSet

from misco_jax.algorithms import base
from misco_jax.algorithms.base import LoopConfig, Proposal, pool_hashes
from misco_jax.algorithms.pool import Pool, add_to_pool, empty_pool
from misco_jax.bodies import SHAPE, body_hash, is_valid


@dataclasses.dataclass(frozen=True)
class Config(LoopConfig):
    """LoopConfig plus the neat.cfg values worth varying (the rest are fixed as in EvoGym's neat.cfg)."""

    algo: str = "cppn-neat"
    compatibility_threshold: float = 3.0
    max_stagnation: int = 15
    min_species_size: int = 2  # neat-python 0.92's default, which the EvoGym cfg relied on
    # fresh random genomes tried per generation and task before giving up (measured: 1-45 are needed at pop 25)
    max_new_genomes: int = 20_000
    # Bytes of NEAT state (JSON) per task. Measured over 40 generations at pop 25 (fake fitness): 33-54 KB,
    # not growing with the generation; it scales with pop_size and genome size: 256 KiB is ~5x margin.
    state_bytes: int = 262_144

    def __post_init__(self):
        super().__post_init__()
        if self.algo != "cppn-neat":
            raise ValueError(f"algo must be 'cppn-neat' for this module, got {self.algo!r}")
        t = self.compatibility_threshold
        if isinstance(t, bool) or not isinstance(t, (int, float)) or not t > 0:
            raise ValueError(f"compatibility_threshold must be a positive number, got {t!r}")
        for name in ("max_stagnation", "min_species_size", "max_new_genomes", "state_bytes"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v <= 0:
                raise ValueError(f"{name} must be a positive integer, got {v!r}")


# The NEAT settings already run in milliseconds per generation, so the presets only shrink pop_size.
PRESET_OVERRIDES = {"tiny": {}}

# EvoGym's examples/cppn_neat/neat.cfg, every item explicit (see the module docstring); the empty
# [DefaultStagnation] / [DefaultReproduction] sections get neat-python 0.92's defaults.
NEAT_CFG = """\
[NEAT]
fitness_criterion       = max
fitness_threshold       = 0
no_fitness_termination  = True
pop_size                = {pop_size}
reset_on_extinction     = True

[DefaultGenome]
num_inputs              = 3
num_hidden              = 1
num_outputs             = 5
initial_connection      = partial_direct 0.5
feed_forward            = True
compatibility_disjoint_coefficient = 1.0
compatibility_weight_coefficient   = 0.6
conn_add_prob           = 0.2
conn_delete_prob        = 0.2
node_add_prob           = 0.2
node_delete_prob        = 0.2
single_structural_mutation = False
structural_mutation_surer  = default
activation_default      = sigmoid
activation_options      = sigmoid
activation_mutate_rate  = 0.0
aggregation_default     = sum
aggregation_options     = sum
aggregation_mutate_rate = 0.0
bias_init_type          = gaussian
bias_init_mean          = 0.0
bias_init_stdev         = 1.0
bias_replace_rate       = 0.1
bias_mutate_rate        = 0.7
bias_mutate_power       = 0.5
bias_max_value          = 30.0
bias_min_value          = -30.0
response_init_type      = gaussian
response_init_mean      = 1.0
response_init_stdev     = 0.0
response_replace_rate   = 0.0
response_mutate_rate    = 0.0
response_mutate_power   = 0.0
response_max_value      = 30.0
response_min_value      = -30.0
weight_init_type        = gaussian
weight_max_value        = 30
weight_min_value        = -30
weight_init_mean        = 0.0
weight_init_stdev       = 1.0
weight_mutate_rate      = 0.8
weight_replace_rate     = 0.1
weight_mutate_power     = 0.5
enabled_default         = True
enabled_mutate_rate     = 0.01
enabled_rate_to_true_add  = 0.0
enabled_rate_to_false_add = 0.0

[DefaultSpeciesSet]
compatibility_threshold = {compatibility_threshold}

[DefaultStagnation]
species_fitness_func    = mean
max_stagnation          = {max_stagnation}
species_elitism         = 0

[DefaultReproduction]
elitism                 = 0
survival_threshold      = 0.2
min_species_size        = {min_species_size}
"""


def neat_config(config: Config):
    """A fresh neat.Config for `config` (neat-python reads its config from a file only)."""
    text = NEAT_CFG.format(
        pop_size=config.pop_size,
        compatibility_threshold=float(config.compatibility_threshold),
        max_stagnation=config.max_stagnation,
        min_species_size=config.min_species_size,
    )
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "neat.cfg")
        with open(path, "w") as fh:
            fh.write(text)
        return neat.Config(
            neat.DefaultGenome, neat.DefaultReproduction, neat.DefaultSpeciesSet, neat.DefaultStagnation, path
        )


# ------------------------------------------------------------------------------------------- the CPPN
def cppn_inputs(shape=SHAPE) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """EvoGym's get_cppn_input: x = row index, y = column index, d = distance to the centre, unnormalised,
    flattened row-major, float32 as PyTorch-NEAT's leaves hold them."""
    x, y = np.meshgrid(np.arange(shape[0]), np.arange(shape[1]), indexing="ij")
    x, y = x.reshape(-1).astype(np.float32), y.reshape(-1).astype(np.float32)
    centre = (np.asarray(shape, np.float32) - 1) / 2
    d = np.sqrt((x - centre[0]) ** 2 + (y - centre[1]) ** 2)
    return x, y, d


def _sigmoid5(z: np.ndarray) -> np.ndarray:
    with np.errstate(over="ignore"):  # exp overflow gives the correct limit 0
        return (np.float32(1) / (np.float32(1) + np.exp(np.float32(-5) * z))).astype(np.float32)


def cppn_outputs(genome, genome_config, shape=SHAPE) -> np.ndarray:
    """(5, H*W) float32 outputs of the genome's CPPN, as PyTorch-NEAT's create_cppn computes them.

    * The required nodes are neat's `required_for_output` over every connection gene, enabled or not (as
      PyTorch-NEAT passes genome.connections); enabled connections with a required end are kept, except those
      leaving an output node.
    * A node with inputs computes sigmoid(5 * (response * sum_i w_i in_i + bias)), summed in connection-gene
      order in float32. A node (output or hidden) with no kept incoming connection outputs its **raw bias**,
      with no activation (PyTorch-NEAT's `torch.full(shape, bias)`); neat-python's own FeedForwardNetwork
      would give sigmoid(bias) (2.0) or 0 (0.92) there."""
    inputs, outputs = list(genome_config.input_keys), list(genome_config.output_keys)
    required = required_for_output(inputs, outputs, genome.connections)
    incoming: dict[int, list] = {o: [] for o in outputs}
    for cg in genome.connections.values():
        if not cg.enabled:
            continue
        i, o = cg.key
        if o not in required and i not in required:
            continue
        if i in outputs:
            continue
        incoming.setdefault(o, []).append((i, cg.weight))
        incoming.setdefault(i, [])
    n = shape[0] * shape[1]
    values = dict(zip(inputs, cppn_inputs(shape)))

    def value(k):
        if k not in values:
            node = genome.nodes[k]
            if node.activation != "sigmoid" or node.aggregation != "sum":
                raise ValueError(
                    f"node {k}: only sigmoid/sum nodes are supported, got {node.activation}/{node.aggregation}"
                )
            conns = incoming[k]
            if not conns:
                values[k] = np.full(n, node.bias, np.float32)
            else:
                total = None
                for i, w in conns:
                    term = np.float32(w) * value(i)
                    total = term if total is None else total + term
                values[k] = _sigmoid5(np.float32(node.response) * total + np.float32(node.bias))
        return values[k]

    return np.stack([value(o) for o in outputs])


def genome_body(genome, genome_config, shape=SHAPE) -> np.ndarray:
    """The genome's body (H, W) int64: per voxel, the output with the largest value (the first on ties)."""
    return cppn_outputs(genome, genome_config, shape).argmax(axis=0).reshape(shape).astype(np.int64)


# ------------------------------------------------------------------------------------------- neat objects
class Reproduction(neat.DefaultReproduction):
    """neat's DefaultReproduction with a spawn adjustment that always reaches pop_size (see the module
    docstring)."""

    def _adjust_spawn_exact(self, spawn_amounts, pop_size, min_species_size):
        try:
            return super()._adjust_spawn_exact(list(spawn_amounts), pop_size, min_species_size)
        except RuntimeError:
            return fit_spawn(spawn_amounts, pop_size, min_species_size)


def fit_spawn(spawn_amounts, pop_size: int, min_species_size: int) -> list[int]:
    """Per-species offspring counts summing to pop_size: neat's rule (grow the smallest first, shrink the
    largest first), with the per-species minimum lowered to what fits, and no one-pass limit."""
    spawn = [int(s) for s in spawn_amounts]
    floor = max(1, min(min_species_size, pop_size // len(spawn)))
    if floor * len(spawn) > pop_size:
        raise RuntimeError(f"{len(spawn)} species cannot share {pop_size} offspring")
    while sum(spawn) < pop_size:
        spawn[min(range(len(spawn)), key=lambda j: spawn[j])] += 1
    while sum(spawn) > pop_size:
        j = max(range(len(spawn)), key=lambda j: spawn[j])
        if spawn[j] <= floor:
            raise RuntimeError("internal error: cannot shrink the spawn counts")
        spawn[j] -= 1
    return spawn


@dataclasses.dataclass
class NeatRun:
    """One task's neat-python objects between calls (what Population holds, minus reporters and config)."""

    population: dict  # genome id -> DefaultGenome
    species: object  # DefaultSpeciesSet
    reproduction: object  # Reproduction (stagnation and innovation tracker inside)
    node_next: int | None  # the genome config's node indexer: the id the next new node gets


STATE_FORMAT = 1  # version of the NEAT state's JSON layout (below); another version is refused on resume


def _gene_fields(gene) -> dict:
    return {k: (list(v) if isinstance(v, tuple) else v) for k, v in vars(gene).items()}


def _encode_genome(g) -> dict:
    return {
        "key": g.key,
        "fitness": g.fitness,
        "nodes": [_gene_fields(n) for n in g.nodes.values()],
        "connections": [_gene_fields(c) for c in g.connections.values()],
    }


def _decode_genome(d: dict, genome_type, genome_config):
    g = genome_type(d["key"])
    g.fitness = d["fitness"]
    for fields in d["nodes"]:
        node = genome_config.node_gene_type(fields["key"])
        vars(node).update(fields)
        g.nodes[node.key] = node
    for fields in d["connections"]:
        key = tuple(fields["key"])
        conn = genome_config.connection_gene_type(key, fields.get("innovation"))
        vars(conn).update({**fields, "key": key})
        g.connections[key] = conn
    return g


def encode_run(run: NeatRun, genome_config) -> dict:
    """One task's NEAT state as plain JSON data (format STATE_FORMAT): every genome (id, fitness, node genes,
    connection genes with their innovation numbers), the species (id, created, last improved, representative,
    member ids, fitness, adjusted fitness, fitness history), the genome-to-species map, the next ids of the
    genome, species and node indexers, and the innovation tracker (global counter, this generation's
    innovations). Python's `random` needs no state: every ask and tell seeds it from the run's key."""
    genomes = dict(run.population)
    for sp in run.species.species.values():
        genomes.update(sp.members)
    species = [
        {
            "key": sp.key,
            "created": sp.created,
            "last_improved": sp.last_improved,
            "representative": None if sp.representative is None else _encode_genome(sp.representative),
            "members": list(sp.members),
            "fitness": sp.fitness,
            "adjusted_fitness": sp.adjusted_fitness,
            "fitness_history": list(sp.fitness_history),
        }
        for sp in run.species.species.values()
    ]
    tracker = run.reproduction.innovation_tracker
    next_species = next(run.species.indexer)
    run.species.indexer = itertools.count(next_species)
    next_genome = next(run.reproduction.genome_indexer)
    run.reproduction.genome_indexer = itertools.count(next_genome)
    indexer = genome_config.node_indexer
    node_next = None if indexer is None else next(indexer)
    if indexer is not None:
        genome_config.node_indexer = itertools.count(node_next)
    return {
        "format": STATE_FORMAT,
        "genomes": [_encode_genome(g) for g in genomes.values()],
        "population": list(run.population),
        "species": species,
        "genome_to_species": [[gid, sid] for gid, sid in run.species.genome_to_species.items()],
        "next_species": next_species,
        "next_genome": next_genome,
        "next_node": node_next,
        "innovation": {
            "global_counter": tracker.global_counter,
            "generation": [[*k, v] for k, v in tracker.generation_innovations.items()],
        },
    }


def decode_run(data: dict, neat_cfg) -> NeatRun:
    """The inverse of encode_run, with neat-python objects built from `neat_cfg`; sets the genome config's node
    indexer and innovation tracker, as neat-python's own Population keeps them."""
    if not isinstance(data, dict) or data.get("format") != STATE_FORMAT:
        found = data.get("format") if isinstance(data, dict) else type(data).__name__
        raise ValueError(
            f"CPPN-NEAT state of format {found!r}; this version reads format {STATE_FORMAT} "
            "(a checkpoint written by another version cannot be resumed)"
        )
    gc = neat_cfg.genome_config
    genomes = {d["key"]: _decode_genome(d, neat_cfg.genome_type, gc) for d in data["genomes"]}
    reporters = ReporterSet()
    stagnation = neat.DefaultStagnation(neat_cfg.stagnation_config, reporters)
    reproduction = Reproduction(neat_cfg.reproduction_config, reporters, stagnation)
    reproduction.genome_indexer = itertools.count(data["next_genome"])
    tracker = reproduction.innovation_tracker
    tracker.global_counter = data["innovation"]["global_counter"]
    tracker.generation_innovations = {tuple(item[:-1]): item[-1] for item in data["innovation"]["generation"]}
    species_set = neat.DefaultSpeciesSet(neat_cfg.species_set_config, reporters)
    species_set.indexer = itertools.count(data["next_species"])
    for d in data["species"]:
        sp = neat.species.Species(d["key"], d["created"])
        sp.last_improved, sp.fitness, sp.adjusted_fitness = d["last_improved"], d["fitness"], d["adjusted_fitness"]
        sp.fitness_history = list(d["fitness_history"])
        rep = d["representative"]
        if rep is None:
            sp.representative = None
        elif rep["key"] in genomes and _encode_genome(genomes[rep["key"]]) == rep:
            sp.representative = genomes[rep["key"]]  # a member: the same object, as before the checkpoint
        else:
            sp.representative = _decode_genome(rep, neat_cfg.genome_type, gc)
        sp.members = {gid: genomes[gid] for gid in d["members"]}
        species_set.species[sp.key] = sp
    species_set.genome_to_species = {gid: sid for gid, sid in data["genome_to_species"]}
    gc.node_indexer = None if data["next_node"] is None else itertools.count(data["next_node"])
    gc.innovation_tracker = tracker
    return NeatRun({gid: genomes[gid] for gid in data["population"]}, species_set, reproduction, data["next_node"])


def _pack(run: NeatRun, genome_config, capacity: int) -> tuple[np.ndarray, int]:
    blob = json.dumps(encode_run(run, genome_config), separators=(",", ":")).encode()
    if len(blob) > capacity:
        raise ValueError(
            f"the NEAT state is {len(blob)} bytes of JSON, over state_bytes = {capacity}; raise Config.state_bytes"
        )
    out = np.zeros(capacity, np.uint8)
    out[: len(blob)] = np.frombuffer(blob, np.uint8)
    return out, len(blob)


def _unpack(data, length, neat_cfg) -> NeatRun:
    raw = np.asarray(data[: int(length)], np.uint8).tobytes()
    try:
        decoded = json.loads(raw.decode())
    except (UnicodeDecodeError, ValueError):
        raise ValueError(
            "the CPPN-NEAT state is not JSON: a checkpoint written before format "
            f"{STATE_FORMAT} (a pickle) or a corrupt one; it cannot be resumed"
        ) from None
    return decode_run(decoded, neat_cfg)


def _key_seed(key) -> int:
    key = jnp.asarray(key)
    if jnp.issubdtype(key.dtype, jax.dtypes.prng_key):
        key = jax.random.key_data(key)
    return int.from_bytes(np.asarray(key).astype(np.uint32).tobytes(), "little")


@contextlib.contextmanager
def seeded_random(key):
    """Python's global `random` (which neat-python draws from) seeded from a JAX key; the caller's generator
    state comes back afterwards. neat-python offers no way to pass a generator, so this is not thread-safe."""
    saved = random.getstate()
    random.seed(_key_seed(key))
    try:
        yield
    finally:
        random.setstate(saved)


def new_run(neat_cfg) -> NeatRun:
    """A fresh population and its speciation (neat.Population.__init__ without a seed)."""
    reporters = ReporterSet()
    stagnation = neat.DefaultStagnation(neat_cfg.stagnation_config, reporters)
    reproduction = Reproduction(neat_cfg.reproduction_config, reporters, stagnation)
    population = reproduction.create_new(neat_cfg.genome_type, neat_cfg.genome_config, neat_cfg.pop_size)
    species = neat.DefaultSpeciesSet(neat_cfg.species_set_config, reporters)
    species.speciate(neat_cfg, population, 0)
    return NeatRun(population, species, reproduction, None)


def constrain(run: NeatRun, neat_cfg, seen: set, max_new: int) -> tuple[list, dict]:
    """The fork's constraint step: keep the valid, new genomes in order, fill with fresh random genomes.
    Returns ([(genome id, genome, body)], stats); adds the accepted hashes to `seen`."""
    gc, pop_size = neat_cfg.genome_config, neat_cfg.pop_size
    kept = []

    def check(items):
        for gid, g in items:
            body = genome_body(g, gc)
            h = body_hash(body)
            if h not in seen and is_valid(body):
                seen.add(h)
                kept.append((gid, g, body))

    check(run.population.items())
    from_offspring, fresh = len(kept), 0
    while len(kept) < pop_size:
        if fresh >= max_new:
            raise RuntimeError(
                f"CPPN-NEAT: {fresh} fresh random genomes gave only {len(kept) - from_offspring} "
                f"valid new bodies (needed {pop_size - from_offspring}); raise max_new_genomes"
            )
        n = min(pop_size - len(kept), max_new - fresh)
        fresh += n
        check(run.reproduction.create_new(neat_cfg.genome_type, gc, n).items())
    return kept, {"from_offspring": from_offspring, "fresh_genomes": fresh, "from_fresh": pop_size - from_offspring}


# ------------------------------------------------------------------------------------------- algorithm
@struct.dataclass
class NeatState:
    neat: jnp.ndarray  # (T, state_bytes) uint8: each task's NEAT state as UTF-8 JSON (encode_run), zero-padded
    neat_len: jnp.ndarray  # (T,) int32 bytes in use
    pool: Pool
    key: jnp.ndarray
    generation: jnp.ndarray  # () int32: generations completed


class Algorithm(base.Algorithm):
    """CPPN-NEAT behind the ask/tell contract; one independent NEAT population per task."""

    def init(self, key) -> NeatState:
        config = self.config
        key, k_init = jax.random.split(jnp.asarray(key))
        blobs, lengths = [], []
        for t in range(len(config.tasks)):
            neat_cfg = neat_config(config)
            with seeded_random(jax.random.fold_in(k_init, t)):
                run = new_run(neat_cfg)
            blob, n = _pack(run, neat_cfg.genome_config, config.state_bytes)
            blobs.append(blob)
            lengths.append(n)
        return NeatState(
            neat=jnp.asarray(np.stack(blobs)),
            neat_len=jnp.asarray(lengths, jnp.int32),
            pool=empty_pool(len(config.tasks), config.budget, SHAPE),
            key=key,
            generation=jnp.int32(0),
        )

    def _replace_blobs(self, state, blobs):
        data, lengths = np.array(state.neat), np.array(state.neat_len)
        for t, (blob, n) in blobs.items():
            data[t], lengths[t] = blob, n
        return state.replace(neat=jnp.asarray(data), neat_len=jnp.asarray(lengths, jnp.int32))

    def ask(self, state: NeatState):
        config = self.config
        generation = int(state.generation)
        k_ask = jax.random.split(state.key, 3)[1]
        data, lengths = np.asarray(state.neat), np.asarray(state.neat_len)
        proposals, blobs = {}, {}
        for t, task in enumerate(config.tasks):
            neat_cfg = neat_config(config)
            run = _unpack(data[t], lengths[t], neat_cfg)
            with seeded_random(jax.random.fold_in(k_ask, t)):
                kept, stats = constrain(run, neat_cfg, pool_hashes(state.pool, t), config.max_new_genomes)
                run.population = {gid: g for gid, g, _ in kept}
                run.species.speciate(neat_cfg, run.population, generation)
            stats["species"] = len(run.species.species)
            proposals[task] = Proposal(np.stack([b for _, _, b in kept]), stats=stats)
            blobs[t] = _pack(run, neat_cfg.genome_config, config.state_bytes)
        return self._replace_blobs(state, blobs), proposals

    def tell(self, state: NeatState, proposals: dict, fitness: dict):
        config = self.config
        generation = int(state.generation)
        key, _, k_tell = jax.random.split(state.key, 3)
        data, lengths = np.asarray(state.neat), np.asarray(state.neat_len)
        # a state restored as host arrays (numpy) still appends: add_to_pool needs jax arrays
        pool, blobs, species = jax.tree.map(jnp.asarray, state.pool), {}, {}
        for t, task in enumerate(config.tasks):
            neat_cfg = neat_config(config)
            gc = neat_cfg.genome_config
            run = _unpack(data[t], lengths[t], neat_cfg)
            bodies, fit = np.asarray(proposals[task].bodies), np.asarray(fitness[task], np.float64)
            genomes = list(run.population.values())
            if (
                len(genomes) != len(bodies)
                or len(fit) != len(bodies)
                or any(not np.array_equal(genome_body(g, gc), b) for g, b in zip(genomes, bodies))
            ):
                raise ValueError(
                    f"tell({task}): the bodies and fitness must be those ask proposed from this state, in order"
                )
            # neat-python needs a number: a failed training (NaN) gets one below every real fitness of the
            # pool, so it ranks last in selection, elitism and stagnation; pool and log keep the NaN
            real = np.concatenate([np.asarray(pool.fitness[t, : int(pool.count[t])]), fit])
            real = real[np.isfinite(real)]
            floor = float(real.min()) - 1.0 if real.size else -1.0
            for g, f in zip(genomes, fit):
                g.fitness = float(f) if np.isfinite(f) else floor
            with seeded_random(jax.random.fold_in(k_tell, t)):
                population = run.reproduction.reproduce(neat_cfg, run.species, config.pop_size, generation)
                if not run.species.species:  # complete extinction; reset_on_extinction is True in neat.cfg
                    population = run.reproduction.create_new(neat_cfg.genome_type, gc, config.pop_size)
                run.population = population
                run.species.speciate(neat_cfg, population, generation)
            species[task] = len(run.species.species)
            blobs[t] = _pack(run, gc, config.state_bytes)
            pool = add_to_pool(pool, t, bodies, fit, generation)
        state = self._replace_blobs(state, blobs)
        return state.replace(pool=pool, key=key, generation=jnp.int32(generation + 1)), {"species": species}

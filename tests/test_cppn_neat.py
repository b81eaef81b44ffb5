"""CPPN-NEAT: the CPPN against hand computation, the constraint step, budget, improvement and exact resumption."""

import random

import jax
import neat
import numpy as np
import pytest

import misco_jax  # noqa: F401
from misco_jax.algorithms import cppn_neat, registry
from misco_jax.algorithms.base import run_generation
from misco_jax.bodies import body_hash, is_valid
from fakes import fake_evaluate


def sigmoid5(z):
    return 1.0 / (1.0 + np.exp(-5.0 * z))


def make_genome(nodes, conns):
    """nodes: key -> (bias, response); conns: [((in, out), weight, enabled)] in gene order."""
    g = neat.DefaultGenome(1)
    for k, (bias, response) in nodes.items():
        ng = neat.DefaultNodeGene(k)
        ng.bias, ng.response, ng.activation, ng.aggregation, ng.time_constant = bias, response, "sigmoid", "sum", 1.0
        g.nodes[k] = ng
    for innovation, (key, weight, enabled) in enumerate(conns, 1):
        cg = neat.DefaultConnectionGene(key, innovation=innovation)
        cg.weight, cg.enabled = weight, enabled
        g.connections[key] = cg
    return g


def test_cppn_matches_hand_computation():
    gc = cppn_neat.neat_config(cppn_neat.Config()).genome_config
    x_in, y_in, d_in = -1, -2, -3
    genome = make_genome(
        {0: (0.3, 1.0), 1: (-4.0, 2.0), 2: (-1.5, 1.0), 3: (0.45, 1.0), 4: (-1.0, 1.0), 5: (1.0, 1.0), 6: (0.2, 1.0)},
        [
            ((x_in, 1), 1.0, True),  # rigid = sigmoid(5 (2 x - 4)): response 2
            ((d_in, 5), -1.0, True),
            ((5, 2), 2.0, True),  # soft through hidden node 5
            ((y_in, 3), 1.0, False),  # horizontal's only connection is disabled: it outputs its raw bias
            ((y_in, 4), 0.5, True),
            ((6, 4), 1.0, True),
        ],
    )  # node 6 has no inputs: it feeds its raw bias 0.2
    rows, cols = np.meshgrid(np.arange(5.0), np.arange(5.0), indexing="ij")
    x, y = rows.reshape(-1), cols.reshape(-1)
    d = np.sqrt((x - 2) ** 2 + (y - 2) ** 2)
    hidden = sigmoid5(1.0 - d)
    expected = np.stack(
        [
            np.full(25, 0.3),  # no incoming connection: raw bias, not sigmoid(5 * 0.3)
            sigmoid5(2.0 * x - 4.0),
            sigmoid5(2.0 * hidden - 1.5),
            np.full(25, 0.45),
            sigmoid5(0.5 * y + 0.2 - 1.0),
        ]
    )
    out = cppn_neat.cppn_outputs(genome, gc)
    assert out.dtype == np.float32 and out.shape == (5, 25)
    np.testing.assert_allclose(out, expected, rtol=1e-5, atol=1e-7)
    top2 = np.sort(expected, axis=0)[-2:]
    assert np.all(top2[1] - top2[0] > 1e-3)  # the argmax is not a near tie anywhere
    body = cppn_neat.genome_body(genome, gc)
    np.testing.assert_array_equal(body, expected.argmax(axis=0).reshape(5, 5))
    assert set(np.unique(body)) == {1, 2, 3, 4}  # x is the row: rigid fills the bottom rows
    assert (body[3:] == 1).all() and body[2, 2] == 2 and (body[:2, :2] == 3).all() and (body[:2, 2:] == 4).all()


def test_cppn_inputs_are_unnormalised_row_col_distance():
    x, y, d = cppn_neat.cppn_inputs()
    assert x.reshape(5, 5)[3, 1] == 3 and y.reshape(5, 5)[3, 1] == 1
    assert d.reshape(5, 5)[0, 0] == pytest.approx(np.sqrt(8)) and d.reshape(5, 5)[2, 2] == 0


def test_neat_config_is_the_evogym_cfg():
    cfg = cppn_neat.neat_config(cppn_neat.Config())
    gc = cfg.genome_config
    assert cfg.pop_size == 25 and cfg.reset_on_extinction and cfg.no_fitness_termination
    assert (gc.num_inputs, gc.num_hidden, gc.num_outputs) == (3, 1, 5) and gc.feed_forward
    assert (gc.initial_connection, gc.connection_fraction) == ("partial_direct", 0.5)
    assert gc.single_structural_mutation is False  # neat 2.0 would leave the truthy string 'false' as default
    assert (gc.conn_add_prob, gc.conn_delete_prob, gc.node_add_prob, gc.node_delete_prob) == (0.2, 0.2, 0.2, 0.2)
    assert (gc.weight_mutate_rate, gc.weight_mutate_power, gc.weight_replace_rate) == (0.8, 0.5, 0.1)
    assert (gc.bias_mutate_rate, gc.response_mutate_rate, gc.enabled_mutate_rate) == (0.7, 0.0, 0.01)
    assert gc.activation_options == ["sigmoid"] and gc.aggregation_options == ["sum"]
    assert cfg.species_set_config.compatibility_threshold == 3.0
    r, s = cfg.reproduction_config, cfg.stagnation_config
    assert (r.elitism, r.survival_threshold, r.min_species_size) == (0, 0.2, 2)
    assert (s.species_fitness_func, s.max_stagnation, s.species_elitism) == ("mean", 15, 0)


class _SeenEverything(set):
    def __contains__(self, item):
        return True


def test_constraint_replaces_seen_bodies_and_is_bounded():
    cfg = cppn_neat.neat_config(cppn_neat.Config(pop_size=10))
    with cppn_neat.seeded_random(jax.random.PRNGKey(3)):
        run = cppn_neat.new_run(cfg)
        old = {body_hash(cppn_neat.genome_body(g, cfg.genome_config)) for g in run.population.values()}
        seen = set(old)  # every current body counts as evaluated before: all must be replaced
        kept, stats = cppn_neat.constrain(run, cfg, seen, max_new=10_000)
        assert stats["from_offspring"] == 0 and stats["from_fresh"] == 10 and stats["fresh_genomes"] >= 10
        hashes = [body_hash(b) for _, _, b in kept]
        assert len(set(hashes)) == 10 and not set(hashes) & old and all(is_valid(b) for _, _, b in kept)
        assert set(hashes) <= seen  # the accepted bodies are recorded as seen
        assert all(gid not in run.population for gid, _, _ in kept)  # brand-new genomes, not the old ones
        with pytest.raises(RuntimeError, match="max_new_genomes"):
            cppn_neat.constrain(run, cfg, _SeenEverything(), max_new=50)


def test_spawn_adjustment_always_reaches_pop_size():
    # 12 species at min size 2 and a large one: neat 2.0's one-pass adjustment gives up
    spawn = [12] + [2] * 11
    with pytest.raises(RuntimeError):
        neat.DefaultReproduction._adjust_spawn_exact(None, list(spawn), 25, 2)
    fixed = cppn_neat.fit_spawn(spawn, 25, 2)
    assert sum(fixed) == 25 and min(fixed) >= 1
    assert sum(cppn_neat.fit_spawn([2, 2], 3, 2)) == 3  # tiny populations: the minimum drops to 1
    ok = [10, 9, 8]
    repro = cppn_neat.Reproduction.__new__(cppn_neat.Reproduction)
    assert repro._adjust_spawn_exact(list(ok), 25, 2) == neat.DefaultReproduction._adjust_spawn_exact(
        None, list(ok), 25, 2
    )  # neat's own rule wherever it works
    assert repro._adjust_spawn_exact(list(spawn), 25, 2) == fixed  # the fallback where it does not


def test_run_is_valid_unique_within_budget_and_improves():
    config = cppn_neat.Config(pop_size=25, generations=5)
    algo = cppn_neat.Algorithm(config)
    state = algo.init(jax.random.PRNGKey(0))
    outside = random.getstate()
    means = []
    while not algo.done(state):
        g = int(state.generation)
        before = {body_hash(b) for b in np.asarray(state.pool.bodies[0, : int(state.pool.count[0])])}
        [(state, report)] = run_generation([(algo, state)], fake_evaluate)
        rep = report["tasks"]["Walker-v0"]
        hashes = [body_hash(b) for b in rep["bodies"]]
        assert len(rep["bodies"]) == 25 and len(set(hashes)) == 25 and not set(hashes) & before
        assert all(is_valid(b) for b in rep["bodies"])
        assert int(state.generation) == g + 1 and algo.evaluations(state) == {"Walker-v0": 25 * (g + 1)}
        means.append(rep["fitness"].mean())
    assert random.getstate() == outside  # the caller's `random` is left as it was
    assert int(state.generation) == 5 and int(state.pool.count[0]) == config.budget
    pool = np.asarray(state.pool.bodies[0])
    assert len({body_hash(b) for b in pool}) == config.budget
    assert np.mean(means[2:]) > means[0] + 2  # offspring of the fitter species carry more actuators


def _run(algo, state, n):
    bodies = []
    for _ in range(n):
        [(state, report)] = run_generation([(algo, state)], fake_evaluate)
        bodies.append({t: r["bodies"] for t, r in report["tasks"].items()})
    return state, bodies


def test_resume_reproduces_a_straight_run(tmp_path):
    config = cppn_neat.Config(tasks=("Walker-v0", "Climber-v0"), pop_size=8, generations=3)
    key = jax.random.PRNGKey(7)
    algo = cppn_neat.Algorithm(config)
    straight, bodies = _run(algo, algo.init(key), 3)
    state1, first = _run(algo, algo.init(key), 1)
    copied = jax.tree.map(np.asarray, state1)  # what a checkpoint holds
    random.seed(12345)  # unrelated use of `random` between the runs must not matter
    fresh = cppn_neat.Algorithm(config)
    resumed, rest = _run(fresh, copied, 2)
    assert len(bodies) == 3 and len(first + rest) == 3
    for a, b in zip(bodies, first + rest):
        for task in config.tasks:
            np.testing.assert_array_equal(a[task], b[task])
    for a, b in zip(jax.tree.leaves(straight), jax.tree.leaves(resumed)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # the two tasks' populations are independent searches
    assert not np.array_equal(bodies[0]["Walker-v0"], bodies[0]["Climber-v0"])
    # and through orbax, restoring into init(key) as the CLI does
    from misco_jax.runs import RunDir

    run_dir = RunDir(str(tmp_path))
    run_dir.save_state(state1)
    restored = run_dir.load_state(fresh.init(key))
    _, rest_orbax = _run(cppn_neat.Algorithm(config), restored, 2)
    for a, b in zip(rest, rest_orbax):
        for task in config.tasks:
            np.testing.assert_array_equal(a[task], b[task])


def test_tiny_population_and_registry():
    config = registry.make_config(
        "cppn-neat", tasks=("Walker-v0",), pop_size=3, generations=4, **cppn_neat.PRESET_OVERRIDES["tiny"]
    )
    assert isinstance(config, cppn_neat.Config)
    algo = registry.make_algorithm(config)
    state = algo.init(jax.random.PRNGKey(1))
    while not algo.done(state):  # pop 3 is below 2 species x min_species_size 2: must still run
        [(state, report)] = run_generation([(algo, state)], fake_evaluate)
        assert len(report["tasks"]["Walker-v0"]["bodies"]) == 3
    assert algo.evaluations(state) == {"Walker-v0": 12}


def test_config_validation_and_capacity():
    for field, bad in (
        ("max_new_genomes", 0),
        ("state_bytes", -1),
        ("compatibility_threshold", 0.0),
        ("min_species_size", 1.5),
    ):
        with pytest.raises(ValueError, match=field):
            cppn_neat.Config(**{field: bad})
    with pytest.raises(ValueError, match="state_bytes"):
        cppn_neat.Algorithm(cppn_neat.Config(pop_size=5, generations=1, state_bytes=1000)).init(jax.random.PRNGKey(0))


def test_state_is_json_data_and_another_format_is_refused():
    import json
    import pickle  # only to make a foreign checkpoint: the library never uses it

    config = cppn_neat.Config(tasks=("Walker-v0",), pop_size=6, generations=3)
    algo = cppn_neat.Algorithm(config)
    state = algo.init(jax.random.PRNGKey(2))
    [(state, _)] = run_generation([(algo, state)], fake_evaluate)
    raw = np.asarray(state.neat[0, : int(state.neat_len[0])], np.uint8).tobytes()
    data = json.loads(raw)  # plain JSON: genomes, species, indexers, innovations
    assert data["format"] == cppn_neat.STATE_FORMAT and len(data["population"]) == 6
    neat_cfg = cppn_neat.neat_config(config)
    again = cppn_neat.encode_run(cppn_neat.decode_run(data, neat_cfg), neat_cfg.genome_config)
    assert again == data  # decode then encode gives the same data
    for blob, message in [
        (json.dumps({**data, "format": 99}).encode(), "format 99"),
        (pickle.dumps({"population": {}}), "not JSON"),
    ]:
        buf = np.zeros(config.state_bytes, np.uint8)
        buf[: len(blob)] = np.frombuffer(blob, np.uint8)
        with pytest.raises(ValueError, match=message):
            cppn_neat._unpack(buf, len(blob), neat_cfg)


def test_no_library_module_uses_pickle():
    import pathlib

    root = pathlib.Path(__file__).resolve().parent.parent
    for path in list((root / "misco_jax").rglob("*.py")) + list((root / "experiments").rglob("*.py")):
        text = path.read_text()
        for name in ("import pickle", "import cloudpickle", "import dill", "pickle.load", "pickle.dump"):
            assert name not in text, (path, name)

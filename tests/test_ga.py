"""The GA baseline: EvoGym's survivor schedule, mutation-only children, run-wide uniqueness and the budget."""

import jax
import numpy as np
import pytest

import misco_jax  # noqa: F401
from misco_jax.algorithms import ga
from misco_jax.algorithms.base import run_generation
from misco_jax.bodies import body_hash, is_valid, mutate
from fakes import fake_evaluate as _fake_evaluate


def test_survivor_schedule_matches_evogym():
    config = ga.Config(pop_size=25, generations=40)  # M = 1000
    assert ga.num_survivors(25, config) == 15  # ceil(25 * 0.6 * 974 / 999) = ceil(14.62)
    assert ga.num_survivors(35, config) == 15  # ceil(14.47)
    assert ga.num_survivors(995, config) == 2  # the floor of two survivors
    assert ga.num_survivors(600, config) == 6  # ceil(25 * 0.6 * 399 / 999) = ceil(5.99)


def test_mutate_keeps_rate_and_validity():
    rng = np.random.default_rng(0)
    parent = np.full((5, 5), 3)
    changed = []
    for _ in range(400):
        child = mutate(parent, rng, rate=0.1, attempts=50)
        assert child is not None and is_valid(child)
        changed.append(np.mean(child != parent))
    # a voxel changes with p = 0.1 * (1 - 1/7) (a mutation may redraw the same material) on the first attempt
    assert np.mean(changed) == pytest.approx(0.1 * 6 / 7, abs=0.015)


def test_run_spends_the_budget_in_evogym_generations_with_unique_bodies():
    config = ga.Config(tasks=("Walker-v0", "Climber-v0"), pop_size=25, generations=40)
    algo = ga.Algorithm(config)
    state = algo.init(jax.random.PRNGKey(3))
    cumulative, first_best, reports = [], None, []
    while not algo.done(state):
        [(state, report)] = run_generation([(algo, state)], _fake_evaluate)
        reports.append(report)
        cumulative.append(int(state.pool.count[0]))
        if first_best is None:
            first_best = float(np.max(report["tasks"]["Walker-v0"]["fitness"]))
    assert len(cumulative) == 63 and cumulative[:4] == [25, 35, 45, 55] and cumulative[-1] == 1000
    assert state.pool.count.tolist() == [1000, 1000]
    for t in range(2):
        bodies = np.asarray(state.pool.bodies[t])
        assert len({body_hash(b) for b in bodies}) == 1000 and all(is_valid(b) for b in bodies)
    # survivors are the fittest of the last population, and the search climbs the fake objective
    assert float(np.max(state.pool.fitness[0])) > first_best
    assert reports[1]["tasks"]["Walker-v0"]["survivors"] == 15


def test_config_errors_name_the_field():
    with pytest.raises(ValueError, match="mutation_rate"):
        ga.Config(mutation_rate=1.5)
    with pytest.raises(ValueError, match="min_survivors"):
        ga.Config(pop_size=2, min_survivors=2)


def test_typed_and_legacy_keys_give_the_same_state_and_run():
    """A typed key (jax.random.key) and a legacy one (PRNGKey) of the same seed give the same plain-array
    state (what a checkpoint holds) and the same generation; another seed does not."""
    algo = ga.Algorithm(ga.Config(tasks=("Walker-v0",), pop_size=5, generations=2))
    typed, legacy = algo.init(jax.random.key(3)), algo.init(jax.random.PRNGKey(3))
    leaves_t, leaves_l = jax.tree.leaves(typed), jax.tree.leaves(legacy)
    assert not any(jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key) for x in leaves_t if hasattr(x, "dtype"))
    assert all(np.array_equal(a, b) for a, b in zip(leaves_t, leaves_l))
    [(after_t, _)] = run_generation([(algo, typed)], _fake_evaluate)
    [(after_l, _)] = run_generation([(algo, legacy)], _fake_evaluate)
    np.testing.assert_array_equal(after_t.pool.bodies, after_l.pool.bodies)
    other = algo.init(jax.random.key(4))
    [(after_o, _)] = run_generation([(algo, other)], _fake_evaluate)
    assert not np.array_equal(after_o.pool.bodies, after_l.pool.bodies)

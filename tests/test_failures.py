"""A failed training (non-finite loss, parameter or return) ranks below every real evaluation, is logged
as fitness null / failed true, is left out of the metrics and is counted in the report."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from misco_jax.algorithms.base import Evaluation, failed_members, run_generation
from misco_jax.algorithms.pool import ab_select, rank_order, real_entries
from misco_jax.algorithms.robogan import elite_indices
from misco_jax.models import umda
from misco_jax.runs import Run, build_config


def _negative_fitness(bodies):
    """A stand-in return that is negative for every body (like Jumper's or the -3 instability penalty)."""
    return np.array([float(np.isin(b, (3, 4)).sum()) - 30.0 for b in bodies])


def test_failed_members_reads_returns_parameters_and_losses():
    fitness = np.array([1.0, np.nan, 2.0, 3.0])
    params = {"w": np.ones((4, 3)), "b": np.zeros((4, 2))}
    params["w"][2, 1] = np.inf
    metrics = {"policy_loss": np.zeros((4, 5)), "value_loss": np.zeros((4, 5))}
    metrics["value_loss"][3, 4] = np.nan
    assert failed_members(fitness, params, metrics).tolist() == [False, True, True, True]
    assert not failed_members(np.ones(4), {"w": np.ones((4, 3))}, {"policy_loss": np.zeros((4, 2))}).any()


def test_selection_never_picks_a_failure_while_a_real_one_exists():
    fitness = jnp.array([-3.0, jnp.nan, -5.0, -1.0, jnp.nan, -2.0, 0.0, 0.0])
    count = 6
    assert real_entries(fitness, count).tolist() == [True, False, True, True, False, True, False, False]
    assert rank_order(np.asarray(fitness[:count])).tolist() == [3, 5, 0, 2, 1, 4]  # failures last
    for elites in (True, False):
        idx, mask = ab_select(
            jax.random.PRNGKey(0),
            fitness,
            count,
            max_batch=4,
            max_elites=2,
            elites=elites,
            tau=1.5,
            paper_alpha=False,
            slots=4,
        )
        picked = np.asarray(idx)[np.asarray(mask)]
        assert len(picked) == 2 and not set(picked.tolist()) & {1, 4}, picked  # n = 4 real // 2
    elite, n_real = elite_indices(fitness, count, 6)
    assert int(n_real) == 4 and np.asarray(elite)[:4].tolist() == [3, 5, 0, 2]
    bodies = jnp.stack([jnp.full((5, 5), m) for m in (1, 2, 3, 4, 1)])
    probs = umda.fit_top_fraction(bodies, jnp.array([jnp.nan, 1.0, jnp.nan, 2.0, jnp.nan]), fraction=0.6)
    assert float(probs[0, 0, 2]) == 0.5 and float(probs[0, 0, 4]) == 0.5  # the two real ones only


@pytest.mark.parametrize("algo", ["ga", "bo", "cppn-neat", "misco-b-no-vae"])
def test_an_injected_failure_ranks_last_is_logged_and_counted(tmp_path, algo):
    from experiments.report import make_report

    poisoned = {}

    def evaluate(task, bodies, ppo, ppo_seed, mesh=None, progress=None):
        fitness = _negative_fitness(bodies)
        if not poisoned:  # the first body of the first generation: its training diverged
            fitness[0] = np.nan
            poisoned["body"] = np.asarray(bodies[0]).tolist()
        return Evaluation(fitness, np.zeros(len(bodies), bool), lambda i: None)

    config = build_config(algo, "Walker-v0", "tiny", generations=3)
    out = tmp_path / algo
    run = Run(str(out), config, "tiny", 0, resume=False)
    while not run.done:
        [(state, report)] = run_generation([(run.algo, run.state)], evaluate)
        run.record_generation(state, report)
        if report["generation"] == 0 and algo == "ga":
            survivors = np.asarray(state.survivors[0, : int(state.n_survivors[0])])
            assert 0 not in survivors.tolist()  # the old code gave it fitness 0, above every real return
        if algo == "bo":
            assert np.isfinite(np.asarray(state.theta)).all()  # the GP was fitted on real values only
    run.finish()

    rows = [json.loads(line) for line in open(out / "evaluations.jsonl")]
    failed = [r for r in rows if r["failed"]]
    assert len(failed) == 1 and failed[0]["fitness"] is None and failed[0]["body"] == poisoned["body"]
    assert all(r["fitness"] < 0 for r in rows if not r["failed"])
    pool = np.load(out / "pool.npz")
    assert np.isnan(pool["fitness"][0, 0]) and np.isfinite(pool["fitness"][0, 1 : int(pool["count"][0])]).all()

    rep = make_report([str(out)], str(tmp_path / "report"), log=open(tmp_path / "log", "w"))
    table = rep.tables["failures"]
    assert [algo, "Walker-v0", 0, 3, 1, 0] in table.csv_rows
    assert sum(r[4] for r in table.csv_rows) == 1
    tr = rep.results.cells[(algo, "Walker-v0")][0]
    assert len(tr.fitness) == len(rows) - 1 and np.isfinite(tr.fitness).all()  # the metrics exclude it


def test_physics_is_recorded_and_old_runs_resume_in_exact(tmp_path):
    """A run records the physics its PPO trains in; a run directory from before the field existed
    (no ppo.physics in config.json) resumes in exact, and refuses to resume in fast."""
    from misco_jax.runs import RunError, recorded_physics

    out = str(tmp_path / "old")
    config = build_config("ga", "Walker-v0", "tiny", physics="exact")
    Run(out, config, "tiny", 0, resume=False)
    path = tmp_path / "old" / "config.json"
    saved = json.loads(path.read_text())
    assert saved["config"]["ppo"]["physics"] == "exact"
    del saved["config"]["ppo"]["physics"]  # as written before PPOConfig.physics
    path.write_text(json.dumps(saved))
    assert recorded_physics(out, None) == "exact" and recorded_physics(str(tmp_path / "new"), None) == "fast"
    Run(out, config, "tiny", 0, resume=True)
    with pytest.raises(RunError, match="ppo"):
        Run(out, build_config("ga", "Walker-v0", "tiny"), "tiny", 0, resume=True)

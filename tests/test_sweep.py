"""Sweeps: runs batched per task, and a 4-device sharded sweep against the single-device one."""
import json
import os
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _sweep(out, devices, cli_env, extra=()):
    """A tiny MISCO-A sweep: on 4 host devices, or on the one CPU device of a plain process (whose
    compiled programs the single-run tests have already cached)."""
    env = dict(cli_env)
    if devices > 1:
        env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + f" --xla_force_host_platform_device_count={devices}").strip()
    args = [sys.executable, "-m", "experiments.sweep", "--algos", "misco-a", "--groups", "Walker-v0", "--seeds",
            "0", "1", "--preset", "tiny", "--out", str(out), "--devices", str(devices), "--no-progress", *extra]
    proc = subprocess.run(args, cwd=ROOT, env=env, capture_output=True, text=True, timeout=1200)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return proc.stderr


def _evaluations(path):
    with open(path / "evaluations.jsonl") as fh:
        return [(r["task"], r["generation"], r["body"], r["fitness"]) for r in map(json.loads, fh)]


RUNS = [f"misco-a-Walker-v0-seed{s}" for s in (0, 1)]  # generation 1 depends on generation 0's fitness


@pytest.fixture(scope="module")
def sweeps(tmp_path_factory, cli_env):
    base = tmp_path_factory.mktemp("sweep")
    one, four = base / "one", base / "four"
    log_one = _sweep(one, 1, cli_env)
    log_four = _sweep(four, 4, cli_env)
    return one, four, log_one, log_four


# The 6 bodies of a generation (2 runs x 3) train as one population: on 1 device, or as 4 slices of 2
# (padded to 8) under shard_map. The same bodies then differ only by float32 rounding of the network
# maths (tests/test_make_train.py bounds the parameters), but a fitness is one deterministic
# 500-step episode, which amplifies that: after the tiny preset's 2 updates one body scored 0.029
# against 0.087 (measured, 2-core AMD EPYC). Later generations then propose other bodies. This
# test checks the plumbing (same bodies, fitness of the same size, every artefact written).
FITNESS_SPREAD = 0.15


def test_sharded_sweep_matches_single_device(sweeps):
    one, four, log_one, log_four = sweeps
    assert "on 1 device(s)" in log_one and "on 4 device(s)" in log_four
    for name in RUNS:
        a, b = _evaluations(one / name), _evaluations(four / name)
        assert len(a) == len(b) == 6, name
        first_a, first_b = [r for r in a if r[1] == 0], [r for r in b if r[1] == 0]
        assert [r[:3] for r in first_a] == [r[:3] for r in first_b], name  # generation 0: the same bodies
        for ra, rb in zip(first_a, first_b):
            assert abs(ra[3] - rb[3]) <= FITNESS_SPREAD, (name, ra, rb)
        for f in ("config.json", "pool.npz", "plots/kde.png", "best/Walker-v0.npz"):
            assert (four / name / f).exists(), (name, f)


def test_sweep_resume_of_a_finished_sweep_changes_nothing(sweeps, cli_env):
    one = sweeps[0]
    before = {n: (one / n / "evaluations.jsonl").read_bytes() for n in RUNS}
    log = _sweep(one, 1, cli_env, extra=("--resume",))
    assert "sweep done" in log and "generation" not in log
    assert {n: (one / n / "evaluations.jsonl").read_bytes() for n in RUNS} == before


def test_sweep_refuses_an_existing_sweep_without_resume(sweeps):
    env = dict(os.environ)
    proc = subprocess.run([sys.executable, "-m", "experiments.sweep", "--algos", "misco-a", "--groups", "Walker-v0",
                           "--seeds", "0", "1", "--preset", "tiny", "--out", str(sweeps[0])], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 2 and "already holds a run" in proc.stderr


def test_every_algorithm_runs_end_to_end_and_the_report_reads_them(tmp_path, cli_env):
    """One tiny sweep over every --algo (MISCO, its ablations, the five baselines), then the report."""
    from misco_jax.algorithms.registry import ALGORITHMS
    out = tmp_path / "all"
    proc = subprocess.run([sys.executable, "-m", "experiments.sweep", "--algos", ",".join(ALGORITHMS), "--groups",
                           "Walker-v0", "--seeds", "0", "--preset", "tiny", "--out", str(out), "--no-progress"],
                          cwd=ROOT, env=cli_env, capture_output=True, text=True, timeout=1800)
    assert proc.returncode == 0, proc.stderr[-3000:]
    for algo in ALGORITHMS:
        run = out / f"{algo}-Walker-v0-seed0"
        rows = _evaluations(run)
        assert len(rows) == 6, algo  # the budget: 3 bodies x 2 generations
        for f in ("config.json", "pool.npz", "plots/best_fitness.png", "best/Walker-v0.png"):
            assert (run / f).exists(), (algo, f)
    report = tmp_path / "report"
    proc = subprocess.run([sys.executable, "-m", "experiments.report", str(out), "--out", str(report)], cwd=ROOT,
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    for name in ("best_fitness", "average_fitness", "mds", "ablation", "acr"):
        assert (report / f"{name}.md").stat().st_size > 0 and (report / f"{name}.csv").stat().st_size > 0
    for fig in ("best_fitness_Walker-v0", "cfta_Walker-v0", "kde_Walker-v0", "radar_best", "radar_average"):
        assert (report / "figures" / f"{fig}.png").stat().st_size > 0

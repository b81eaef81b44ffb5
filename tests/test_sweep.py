"""Sweeps: every algorithm batched in one sweep split over 2 host devices, against one device, and the report."""
import json
import os
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _sweep(out, algos, devices, cli_env, extra=()):
    """A tiny sweep on Walker-v0, seed 0: split over `devices` host devices, or (devices=1) on one device
    of the process."""
    env = dict(cli_env)
    if devices > 1:  # the count the command line makes on a 2-core CPU (one per core), on any machine
        env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + f" --xla_force_host_platform_device_count={devices}").strip()
    args = [sys.executable, "-m", "experiments.sweep", "--algos", ",".join(algos), "--groups", "Walker-v0",
            "--seeds", "0", "--preset", "tiny", "--out", str(out), "--no-progress", *extra]
    if devices == 1:
        args += ["--devices", "1"]
    proc = subprocess.run(args, cwd=ROOT, env=env, capture_output=True, text=True, timeout=1800)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return proc.stderr


def _evaluations(path):
    with open(path / "evaluations.jsonl") as fh:
        return [(r["task"], r["generation"], r["body"], r["fitness"]) for r in map(json.loads, fh)]


RUN = "misco-a-Walker-v0-seed0"


@pytest.fixture(scope="module")
def sweeps(tmp_path_factory, cli_env):
    """Every --algo (MISCO, its ablations, the five baselines) in one sweep split over 2 host devices,
    and MISCO-A alone on one device."""
    from misco_jax.algorithms.registry import ALGORITHMS
    base = tmp_path_factory.mktemp("sweep")
    every, one = base / "all", base / "one"
    log_every = _sweep(every, ALGORITHMS, 2, cli_env)
    log_one = _sweep(one, ["misco-a"], 1, cli_env)
    return every, one, log_every, log_one


# The 45 bodies of a generation (15 runs x 3) train as one population over 2 devices (23 per device, one
# a padding copy); MISCO-A's 3 alone on one device. The same bodies then differ only by float32
# rounding of differently vectorised network maths (tests/test_make_train.py bounds the parameters),
# but a fitness is one deterministic 500-step episode, which amplifies that: after the tiny preset's
# 2 updates one body scored 0.029 against 0.087 in an earlier layout (6 bodies, 4 devices; measured,
# 2-core AMD EPYC). Later generations then propose other bodies. This test checks the plumbing (same
# bodies, fitness of the same size, every artefact written).
FITNESS_SPREAD = 0.15


def test_sharded_sweep_matches_single_device(sweeps):
    every, one, log_every, log_one = sweeps
    assert "15 runs on 2 device(s)" in log_every and "1 runs on 1 device(s)" in log_one
    a, b = _evaluations(one / RUN), _evaluations(every / RUN)
    assert len(a) == len(b) == 6
    first_a, first_b = [r for r in a if r[1] == 0], [r for r in b if r[1] == 0]
    assert [r[:3] for r in first_a] == [r[:3] for r in first_b]  # generation 0: the same bodies
    for ra, rb in zip(first_a, first_b):
        assert abs(ra[3] - rb[3]) <= FITNESS_SPREAD, (ra, rb)
    for f in ("config.json", "pool.npz", "plots/kde.png", "best/Walker-v0.npz"):
        assert (every / RUN / f).exists(), f


def test_sweep_resume_of_a_finished_sweep_changes_nothing(sweeps, cli_env):
    one = sweeps[1]
    before = (one / RUN / "evaluations.jsonl").read_bytes()
    log = _sweep(one, ["misco-a"], 1, cli_env, extra=("--resume",))
    assert "sweep done" in log and "generation" not in log
    assert (one / RUN / "evaluations.jsonl").read_bytes() == before


def test_sweep_refuses_an_existing_sweep_without_resume(sweeps):
    env = dict(os.environ)
    proc = subprocess.run([sys.executable, "-m", "experiments.sweep", "--algos", "misco-a", "--groups", "Walker-v0",
                           "--seeds", "0", "--preset", "tiny", "--out", str(sweeps[1])], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 2 and "already holds a run" in proc.stderr


def test_every_algorithm_runs_end_to_end_and_the_report_reads_them(sweeps, tmp_path):
    """The sweep over every --algo, then the report."""
    from misco_jax.algorithms.registry import ALGORITHMS
    out = sweeps[0]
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

"""Sweeps: every algorithm batched in one sweep split over 2 host devices, resume, and the report."""

import json
import os
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _sweep(out, algos, cli_env, extra=()):
    """A tiny sweep on Walker-v0, seed 0, split over 2 host devices: the count the command line makes on
    a 2-core CPU (one per core), on any machine."""
    env = dict(cli_env)
    env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2").strip()
    args = [
        sys.executable,
        "-m",
        "experiments.sweep",
        "--algos",
        ",".join(algos),
        "--groups",
        "Walker-v0",
        "--seeds",
        "0",
        "--preset",
        "tiny",
        "--out",
        str(out),
        "--no-progress",
        *extra,
    ]
    proc = subprocess.run(args, cwd=ROOT, env=env, capture_output=True, text=True, timeout=1800)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return proc.stderr


def _evaluations(path):
    with open(path / "evaluations.jsonl") as fh:
        return [(r["task"], r["generation"], r["body"], r["fitness"]) for r in map(json.loads, fh)]


@pytest.fixture(scope="module")
def sweep(tmp_path_factory, cli_env):
    """Every --algo (MISCO, its ablations, the five baselines) in one sweep, its 45 bodies a generation
    split over 2 host devices (23 per device, one a padding copy). That a member's training does not
    depend on the split beyond float32 rounding is tests/test_make_train.py's business."""
    from misco_jax.algorithms.registry import ALGORITHMS

    out = tmp_path_factory.mktemp("sweep") / "all"
    log = _sweep(out, ALGORITHMS, cli_env)
    assert f"{len(ALGORITHMS)} runs on 2 device(s)" in log
    return out


def test_sweep_resume_of_a_finished_sweep_changes_nothing(sweep, cli_env):
    from misco_jax.algorithms.registry import ALGORITHMS

    runs = [f"{algo}-Walker-v0-seed0" for algo in ALGORITHMS]
    before = {n: (sweep / n / "evaluations.jsonl").read_bytes() for n in runs}
    log = _sweep(sweep, ALGORITHMS, cli_env, extra=("--resume",))
    assert "sweep done" in log and "generation" not in log
    assert {n: (sweep / n / "evaluations.jsonl").read_bytes() for n in runs} == before


def test_sweep_refuses_an_existing_sweep_without_resume(sweep, capsys):
    from experiments.sweep import main as sweep_main
    from fakes import refused

    args = ["--algos", "misco-a", "--groups", "Walker-v0", "--seeds", "0", "--preset", "tiny", "--out", str(sweep)]
    code, err = refused(sweep_main, args, capsys)
    assert code == 2 and "already holds a run" in err, err[-2000:]


def test_every_algorithm_runs_end_to_end_and_the_report_reads_them(sweep, tmp_path):
    """The sweep over every --algo, then the report."""
    from misco_jax.algorithms.registry import ALGORITHMS

    out = sweep
    for algo in ALGORITHMS:
        run = out / f"{algo}-Walker-v0-seed0"
        rows = _evaluations(run)
        assert len(rows) == 6, algo  # the budget: 3 bodies x 2 generations
        for f in ("config.json", "pool.npz", "plots/best_fitness.png", "best/Walker-v0.png"):
            assert (run / f).exists(), (algo, f)
    report = tmp_path / "report"
    proc = subprocess.run(
        [sys.executable, "-m", "experiments.report", str(out), "--out", str(report)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    for name in ("best_fitness", "average_fitness", "mds", "ablation", "acr"):
        assert (report / f"{name}.md").stat().st_size > 0 and (report / f"{name}.csv").stat().st_size > 0
    for fig in ("best_fitness_Walker-v0", "cfta_Walker-v0", "kde_Walker-v0", "radar_best", "radar_average"):
        assert (report / "figures" / f"{fig}.png").stat().st_size > 0

"""Wall time of the end-to-end jobs: the README's main command (a smoke run) and a smoke sweep.

    python benchmarks/job_time.py run                # python -m experiments.run (smoke: MISCO-A, Walker-v0)
    python benchmarks/job_time.py sweep              # the five baselines + MISCO-A/B, g1, seed 0, smoke

Each job runs as a subprocess with an empty compilation cache (as on a fresh clone) into a temporary
folder, or into --out. The row written to benchmarks/results/job_time.json holds the wall time, the
CPU time of the job, and each run's evaluation count and best fitness per task, read back from its
run directory (so a job that did not write its artefacts fails here), the best fitness of each
generation, and the output lines that contain "warning" (any case) or "Failed to import"."""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from benchmarks.common import machine_name, write_result  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SWEEP_ALGOS = "misco-a,misco-b,ga,bo,cppn-neat,robogan,morphvae"
ARTEFACTS = (
    "config.json",
    "evaluations.jsonl",
    "pool.npz",
    "plots/best_fitness.png",
    "plots/cfta.png",
    "plots/kde.png",
)


def command(job: str, out: str) -> list[str]:
    if job == "run":
        return [sys.executable, "-m", "experiments.run", "--out", os.path.join(out, "smoke")]
    return [
        sys.executable,
        "-m",
        "experiments.sweep",
        "--algos",
        SWEEP_ALGOS,
        "--groups",
        "g1",
        "--seeds",
        "0",
        "--preset",
        "smoke",
        "--out",
        out,
    ]


def summarise(run_dir: str) -> dict:
    """Evaluations and best fitness per task of one run directory; raises if an artefact is missing."""
    missing = [f for f in ARTEFACTS if not os.path.exists(os.path.join(run_dir, f))]
    with open(os.path.join(run_dir, "config.json")) as fh:
        tasks = json.load(fh)["config"]["tasks"]
    missing += [
        f"best/{t}.{ext}"
        for t in tasks
        for ext in ("png", "gif")
        if not os.path.exists(os.path.join(run_dir, "best", f"{t}.{ext}"))
    ]
    if missing:
        raise RuntimeError(f"{run_dir}: missing {missing}")
    best: dict[str, float] = {}
    count: dict[str, int] = {}
    per_generation: dict[str, dict[int, float]] = {}
    with open(os.path.join(run_dir, "evaluations.jsonl")) as fh:
        for row in map(json.loads, fh):
            best[row["task"]] = max(best.get(row["task"], -float("inf")), row["fitness"])
            count[row["task"]] = count.get(row["task"], 0) + 1
            gens = per_generation.setdefault(row["task"], {})
            gens[row["generation"]] = max(gens.get(row["generation"], -float("inf")), row["fitness"])
    return {
        "evaluations": count,
        "best_fitness": best,
        "best_per_generation": {t: [round(g[k], 4) for k in sorted(g)] for t, g in per_generation.items()},
        "last_beats_first": {t: g[max(g)] > g[min(g)] for t, g in per_generation.items()},
    }


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("job", choices=("run", "sweep"))
    ap.add_argument("--out", default=None, help="where the run directories go (default: a temporary folder)")
    ap.add_argument("--json", action="store_true")
    ap.add_argument(
        "--timed",
        nargs=2,
        type=float,
        metavar=("WALL_S", "CPU_S"),
        default=None,
        help="record a job already run by hand into --out (same command, empty cache), timed "
        "outside this script (e.g. by /usr/bin/time), instead of running it",
    )
    ap.add_argument("--code", default=None, help="with --timed: the commit the job ran (default: HEAD)")
    a = ap.parse_args(argv)
    if a.timed:
        if not a.out:
            ap.error("--timed needs --out, the folder the job wrote")
        return record(a, command(a.job, a.out), *a.timed, timed_by="outside this script (/usr/bin/time)")
    out = a.out or tempfile.mkdtemp(prefix=f"job-{a.job}-")
    cache = tempfile.mkdtemp(prefix="job-cache-")
    env = dict(os.environ, MISCO_JAX_CACHE=cache)
    cmd = command(a.job, out)
    print("running:", " ".join(cmd[1:]), file=sys.stderr, flush=True)
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    if proc.returncode != 0:
        print(proc.stderr[-4000:], file=sys.stderr)
        raise SystemExit(f"{a.job} failed with exit code {proc.returncode}")
    lines = (proc.stdout + proc.stderr).replace("\r", "\n").splitlines()
    noisy = [line for line in lines if "warning" in line.lower() or "Failed to import" in line]
    return record(a, cmd, wall, usage.ru_utime + usage.ru_stime, timed_by="this script", out=out, noisy=noisy)


def git_commit() -> str:
    try:
        rev = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True).stdout
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"], cwd=ROOT, capture_output=True, text=True
        ).stdout
        return rev.strip() + ("+changes" if dirty.strip() else "")
    except OSError:
        return "unknown"


def record(a, cmd, wall: float, cpu: float, timed_by: str, out: str | None = None, noisy=None) -> dict:
    out = out or a.out
    runs = {
        name: summarise(os.path.join(out, name))
        for name in sorted(os.listdir(out))
        if os.path.exists(os.path.join(out, name, "config.json"))
    }
    row = {
        "job": a.job,
        "command": " ".join(["python"] + cmd[1:]).replace(out, "OUT"),
        "machine": machine_name(),
        "wall_s": round(wall, 1),
        "cpu_s": round(cpu, 1),
        "cpu_percent": round(100 * cpu / wall),
        "compile_cache": "empty",
        "timed_by": timed_by,
        "code": a.code or git_commit(),
        "runs": runs,
    }
    if noisy is not None:
        row["warning_lines"] = noisy
    write_result("job_time", row, key=("machine", "job", "code"))
    print(f"{a.job}: {wall / 60:.1f} min wall, {row['cpu_percent']} % CPU, {len(runs)} run(s)", file=sys.stderr)
    if a.json:
        print(json.dumps(row))
    return row


if __name__ == "__main__":
    main()

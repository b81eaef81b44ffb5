"""A named study: algorithms x a group x seeds at one equal budget, then the report, a re-scoring of each
arm's best bodies, and study.md with the statistics. `python -m experiments.study --help`.

    python -m experiments.study --preset tiny --out runs/study-tiny          # seconds per stage, for tests
    python -m experiments.study --preset cpu                                 # MISCO-A against GA on g1, 5 seeds
    python -m experiments.study --preset cpu --resume                        # after a kill: continues

Stages, each resumable: (1) the sweep (`experiments.sweep`: every run in lockstep, one PPO population per
task and generation, checkpointed every generation); (2) `experiments.report` over the runs; (3) the
re-score: each arm's best bodies per task, pooled over its seeds, trained again for longer in the fast
physics and scored by one deterministic episode in the exact physics (one file per task, written when
done); (4) the analysis: per task, best fitness against evaluations (mean and a 95 % t interval over
seeds), each arm's final best, MISCO-A against each other arm as Vargha-Delaney A12 with a bootstrap
interval and a two-sided Mann-Whitney U test, Holm-corrected over tasks, and the paper's number where it
has one. It writes OUT/study.md, OUT/study.json and OUT/figures/. `--record NAME` also writes
benchmarks/results/NAME.json; `--docs DIR` copies study.md and its figures there.
"""

from __future__ import annotations

import argparse
import dataclasses
import io
import json
import os
import shutil
import sys
import time

import numpy as np

from misco_jax import metrics, viz
from misco_jax.io import atomic_write_bytes, atomic_write_json
from misco_jax.runs import build_config, parse_tasks
from misco_jax.sim.numerics import with_x64

# The paper's best fitness after 1,000 evaluations (its first group; EvoGym units).
PAPER = {"DownStepper-v0": {"misco-a": 9.09, "misco-b": 9.08}, "Climber-v0": {"misco-a": 8.25, "misco-b": 7.50}}
REFERENCE_ARM = "misco-a"


@dataclasses.dataclass(frozen=True)
class Study:
    algos: tuple  # the arms; the first is the reference of the comparisons
    group: str  # a group name or comma-separated tasks
    seeds: tuple
    preset: str  # the runs' preset (misco_jax.runs.PRESETS): pop size, generations, PPO updates per evaluation
    rescore_top: int  # bodies per arm and task trained again
    rescore_updates: int  # their PPO updates
    rescore_tiny: bool = False  # the re-score uses the tiny PPO shapes (the suite's preset)
    note: str = ""


STUDIES = {
    "tiny": Study(
        ("misco-a", "ga"),
        "Walker-v0",
        (0, 1),
        "tiny",
        2,
        2,
        rescore_tiny=True,
        note="for the suite: seconds per stage, no result",
    ),
    "cpu": Study(
        ("misco-a", "ga"),
        "g1",
        (0, 1, 2, 3, 4),
        "study-cpu",
        5,
        200,
        note="100 evaluations per task of 20 PPO updates each, 5 seeds, this 2-core CPU",
    ),
    "full": Study(
        ("misco-a", "misco-b", "ga", "bo", "cppn-neat", "robogan", "morphvae"),
        "g1,g2,g3,g4",
        (0, 1, 2),
        "paper",
        5,
        1001,
        note="the paper's budget: 1,000 evaluations of 1,001 updates, every algorithm, four groups, "
        "3 seeds; g4 is the authors' code's most frequent list, RoboGAN this project's reading",
    ),
}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m experiments.study", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--preset", choices=sorted(STUDIES), default="tiny")
    p.add_argument("--out", default=None, help="the study's folder (default runs/study-<preset>)")
    p.add_argument("--resume", action="store_true", help="continue the study in --out")
    p.add_argument("--record", default=None, help="also write benchmarks/results/<RECORD>.json")
    p.add_argument("--docs", default=None, help="also copy study.md and its figures into this folder")
    p.add_argument("--no-progress", action="store_true")
    return p


def _groups(study: Study) -> list[str]:
    return [g.strip() for g in study.group.split(",") if g.strip()]


# ------------------------------------------------------------------------------------------- stages
def run_sweep(study: Study, out: str, resume: bool) -> None:
    from experiments.sweep import main as sweep_main

    args = [
        "--algos",
        ",".join(study.algos),
        "--groups",
        study.group,
        "--seeds",
        *map(str, study.seeds),
        "--preset",
        study.preset,
        "--out",
        os.path.join(out, "runs"),
        "--no-progress",
    ]
    code = sweep_main(args + (["--resume"] if resume else []))
    if code:
        raise SystemExit(code)


def load_study_runs(out: str) -> dict:
    """{task: {arm: [fitness in evaluation order, one array per seed]}} and the bodies alike."""
    from experiments.report import find_run_dirs, load_run

    fitness, bodies = {}, {}
    for path in find_run_dirs([os.path.join(out, "runs")]):
        run = load_run(path, warn=lambda m: print(f"warning: {m}", file=sys.stderr))
        for task, tr in run.tasks.items():
            fitness.setdefault(task, {}).setdefault(run.algo, []).append((run.seed, tr.fitness))
            bodies.setdefault(task, {}).setdefault(run.algo, []).append((run.seed, tr.bodies))
    for d in (fitness, bodies):
        for task in d:
            for arm in d[task]:
                d[task][arm] = [x for _, x in sorted(d[task][arm], key=lambda t: t[0])]
    return fitness, bodies


def rescore(study: Study, out: str, fitness: dict, bodies: dict) -> dict:
    """Each arm's `rescore_top` best distinct bodies per task (pooled over seeds), trained again in fast
    for `rescore_updates` updates, then one deterministic episode of each controller in exact."""
    from misco_jax.algorithms.base import ppo_evaluate
    from misco_jax.bodies import body_hash
    from misco_jax.rl.config import PPOConfig
    from misco_jax.rl.controller import LoadedController
    from misco_jax.runs import PRESETS, rollout_frames
    from misco_jax.sharding import population_mesh

    results = {}
    for task in sorted(bodies):
        path = os.path.join(out, "rescore", f"{task}.json")
        if os.path.exists(path):
            with open(path) as fh:
                results[task] = json.load(fh)
            continue
        chosen, owner = [], []
        for arm in study.algos:
            if arm not in bodies[task]:
                continue
            fits = np.concatenate(fitness[task][arm])
            pool = np.concatenate(bodies[task][arm])
            seen = set()
            for i in np.argsort(-fits, kind="stable"):
                h = body_hash(pool[i])
                if h in seen:
                    continue
                seen.add(h)
                chosen.append(pool[i])
                owner.append((arm, float(fits[i])))
                if len(seen) == study.rescore_top:
                    break
        base = PRESETS[study.preset]["ppo"] if study.rescore_tiny else PPOConfig()
        ppo = dataclasses.replace(base, num_updates=study.rescore_updates, physics="fast")
        t0 = time.perf_counter()
        ev = ppo_evaluate(task, np.stack(chosen), ppo, 0, mesh=population_mesh())
        rows = []
        for i, ((arm, search_fit), body) in enumerate(zip(owner, chosen)):
            exact = None
            if not ev.failed[i]:
                ctrl = LoadedController(ev.export(i))
                exact = float(rollout_frames(task, ctrl, physics="exact")[-1])
            rows.append(
                {
                    "arm": arm,
                    "body": np.asarray(body).tolist(),
                    "search_fitness": search_fit,
                    "retrained_fitness_fast": None if ev.failed[i] else float(ev.fitness[i]),
                    "exact_return": exact,
                }
            )
        results[task] = {
            "task": task,
            "updates": study.rescore_updates,
            "rows": rows,
            "seconds": time.perf_counter() - t0,
        }
        atomic_write_json(path, results[task])
    return results


def analyse(study: Study, fitness: dict, rescored: dict) -> dict:
    """The numbers of study.md: curves, final bests, effect sizes and tests per task."""
    tasks = [t for g in _groups(study) for t in parse_tasks(g)]
    out = {"tasks": {}, "comparisons": {}}
    for task in tasks:
        arms = {}
        for arm in study.algos:
            runs = fitness.get(task, {}).get(arm, [])
            if not runs:
                continue
            n = min(len(r) for r in runs)
            curves = np.stack([metrics.best_so_far(r[:n]) for r in runs])
            mean, lo, hi = metrics.mean_interval(curves)
            final = curves[:, -1]
            fm, flo, fhi = metrics.mean_interval(final)
            arms[arm] = {
                "seeds": len(runs),
                "evaluations": n,
                "curve_mean": mean.tolist(),
                "curve_low": lo.tolist(),
                "curve_high": hi.tolist(),
                "final_best": final.tolist(),
                "final_mean": float(fm),
                "final_ci95": [float(flo), float(fhi)],
            }
            rs = [r for r in rescored.get(task, {}).get("rows", []) if r["arm"] == arm]
            vals = [r["exact_return"] for r in rs if r["exact_return"] is not None]
            arms[arm]["rescore_exact_mean"] = float(np.mean(vals)) if vals else None
            arms[arm]["rescore_exact_best"] = float(np.max(vals)) if vals else None
            arms[arm]["rescore_exact"] = vals
        ranked = sorted(arms, key=lambda a: -arms[a]["final_mean"])
        out["tasks"][task] = {"arms": arms, "ranking": ranked, "paper": PAPER.get(task, {})}
    for other in study.algos[1:]:
        rows, ps = {}, []
        for task in tasks:
            arms = out["tasks"][task]["arms"]
            if REFERENCE_ARM not in arms or other not in arms:
                continue
            x, y = arms[REFERENCE_ARM]["final_best"], arms[other]["final_best"]
            a = metrics.a12(x, y)
            lo, hi = metrics.a12_interval(x, y, key_seed=len(rows))
            u, p = metrics.mann_whitney_u(x, y)
            rows[task] = {"a12": a, "a12_ci95": [lo, hi], "u": u, "p": p}
            ps.append(p)
        if ps:
            for (task, row), adj in zip(rows.items(), metrics.holm(ps)):
                row["p_holm"] = float(adj)
        out["comparisons"][f"{REFERENCE_ARM} vs {other}"] = rows
    return out


def _fmt(x, spec=".3f"):
    return "-" if x is None else format(x, spec)


def write_markdown(study: Study, name: str, numbers: dict, seconds: dict, figures: dict) -> str:
    lines = [
        f"# Study `{name}`",
        "",
        f"{study.note}.",
        "",
        f"Arms: {', '.join(study.algos)}; tasks: {study.group}; seeds: {', '.join(map(str, study.seeds))}; "
        f"runs' preset `{study.preset}`. Wall time per stage (s, summed over resumes): "
        + ", ".join(f"{k} {v:.0f}" for k, v in seconds.items())
        + ".",
        "",
    ]
    for task, t in numbers["tasks"].items():
        lines += [
            f"## {task}",
            "",
            f"![best fitness]({figures.get(task, '')})",
            "",
            "| arm | seeds | evaluations | final best, mean [95 % CI] | final best per seed | "
            "re-scored in exact: mean / best | paper |",
            "| --- | --- | --- | --- | --- | --- | --- |",
        ]
        for arm in t["ranking"]:
            a = t["arms"][arm]
            per_seed = ", ".join(f"{v:.3f}" for v in a["final_best"])
            lines.append(
                f"| {arm} | {a['seeds']} | {a['evaluations']} | {a['final_mean']:.3f} "
                f"[{a['final_ci95'][0]:.3f}, {a['final_ci95'][1]:.3f}] | {per_seed} | "
                f"{_fmt(a['rescore_exact_mean'])} / {_fmt(a['rescore_exact_best'])} | "
                f"{_fmt(t['paper'].get(arm), '.2f')} |"
            )
        lines.append("")
    lines += [
        "## MISCO-A against each arm",
        "",
        "A12 > 0.5 favours MISCO-A (0.71 or more is a large effect). p: two-sided Mann-Whitney U on the "
        "final best per seed; Holm: corrected over the tasks.",
        "",
        "| comparison | task | A12 [95 % CI] | U | p | p (Holm) |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for comp, rows in numbers["comparisons"].items():
        for task, r in rows.items():
            lines.append(
                f"| {comp} | {task} | {r['a12']:.2f} [{r['a12_ci95'][0]:.2f}, {r['a12_ci95'][1]:.2f}] | "
                f"{r['u']:.1f} | {r['p']:.3f} | {r.get('p_holm', float('nan')):.3f} |"
            )
    lines.append("")
    return "\n".join(lines)


def figures_for(study: Study, numbers: dict, folder: str) -> dict:
    out = {}
    for task, t in numbers["tasks"].items():
        curves = {}
        for arm, a in t["arms"].items():
            x = np.arange(1, a["evaluations"] + 1)
            curves[arm] = (x, np.stack([a["curve_low"], a["curve_mean"], a["curve_high"]]))
        path = os.path.join(folder, f"{task}.png")
        _plot_mean_band(curves, path, task)
        out[task] = os.path.join("figures", f"{task}.png")
    return out


def _plot_mean_band(curves: dict, path: str, title: str) -> None:
    plt = viz._pyplot()
    fig, ax = plt.subplots(figsize=(5, 3.2))
    for label, (x, (lo, mean, hi)) in curves.items():
        ax.plot(x, mean, label=label)
        ax.fill_between(x, lo, hi, alpha=0.2)
    ax.set_xlabel("evaluations")
    ax.set_ylabel("best fitness (mean, 95 % CI over seeds)")
    ax.set_title(title)
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())


# ------------------------------------------------------------------------------------------- main
@with_x64  # host code in float64 for the call only: calling main() leaves the caller's process as it was
def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    study = STUDIES[args.preset]
    out = args.out or os.path.join("runs", f"study-{args.preset}")
    record_path = os.path.join(out, "study-config.json")
    record = {"preset": args.preset, "study": dataclasses.asdict(study), "format": 1}
    if os.path.exists(record_path):
        with open(record_path) as fh:
            saved = json.load(fh)
        if not args.resume:
            parser.error(f"{out} already holds a study; pass --resume to continue it, or another --out")
        if {k: saved.get(k) for k in record} != json.loads(json.dumps(record)):
            parser.error(f"{out} holds a study with different settings ({saved.get('preset')}); use another --out")
        seconds = saved.get("seconds", {})
    else:
        if args.resume and os.path.exists(out) and os.listdir(out):
            parser.error(f"{out} holds no study to resume")
        seconds = {}
        atomic_write_json(record_path, dict(record, seconds=seconds))

    def stage(name, fn):
        t0 = time.perf_counter()
        result = fn()
        seconds[name] = seconds.get(name, 0.0) + time.perf_counter() - t0
        atomic_write_json(record_path, dict(record, seconds=seconds))
        print(f"study: {name} done ({seconds[name]:.0f} s)", file=sys.stderr, flush=True)
        return result

    for g in _groups(study):
        for algo in study.algos:
            build_config(algo, g, study.preset)  # refuse a bad preset before any work
    stage("sweep", lambda: run_sweep(study, out, resume=True))

    def report():
        from experiments.report import make_report

        make_report([os.path.join(out, "runs")], os.path.join(out, "report"), band="std", log=io.StringIO())

    stage("report", report)
    fitness, bodies = load_study_runs(out)
    rescored = stage("rescore", lambda: rescore(study, out, fitness, bodies))
    numbers = analyse(study, fitness, rescored)
    figures = figures_for(study, numbers, os.path.join(out, "figures"))
    total = {"preset": args.preset, "study": dataclasses.asdict(study), "seconds": seconds, **numbers}
    atomic_write_json(os.path.join(out, "study.json"), total)
    text = write_markdown(study, args.preset, numbers, seconds, figures)
    atomic_write_bytes(os.path.join(out, "study.md"), text.encode())
    if args.record:
        from benchmarks.common import commit, machine_name

        path = os.path.join(
            os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "benchmarks", "results", f"{args.record}.json"
        )
        atomic_write_json(
            path,
            dict(
                total,
                machine=machine_name(),
                commit=commit(),
                command="python -m experiments.study " + " ".join(argv or sys.argv[1:]),
                recorded=time.strftime("%Y-%m-%dT%H:%M:%S"),
            ),
        )
    if args.docs:
        os.makedirs(os.path.join(args.docs, "figures"), exist_ok=True)
        for rel in figures.values():
            shutil.copyfile(os.path.join(out, rel), os.path.join(args.docs, rel))
        atomic_write_bytes(os.path.join(args.docs, "study.md"), text.encode())
    print(text)
    return 0


if __name__ == "__main__":
    from misco_jax.runtime import configure_command_line

    configure_command_line()  # the process options (cache, host devices, x64), only as a command
    sys.exit(main())

"""The paper's comparison tables and figures from finished run directories. `python -m experiments.report --help`."""

from __future__ import annotations

import argparse
import csv
import dataclasses
import io
import json
import math
import os
import re
import sys
import textwrap

import numpy as np

import misco_jax
from misco_jax import metrics, viz
from misco_jax.io import atomic_write_bytes
from misco_jax.runs import FAILURE_POLICY, FORMAT, method_label
from misco_jax.sim.numerics import with_x64

# Row order and display names of the paper's tables (Fig. boxplot, Table MDS, Supp. Table ablation).
MAIN_ALGOS = {
    "misco-a": "MISCO-A",
    "misco-b": "MISCO-B",
    "ga": "GA",
    "bo": "BO",
    "cppn-neat": "CPPN-NEAT",
    "robogan": "RoboGAN",
    "morphvae": "MorphVAE",
}
ABLATIONS = {"-no-nca": "w/o NCA", "-attention": "w-ATT", "-no-condition": "w/o C", "-no-vae": "w/o VAE"}
_ABLATION_RE = re.compile(r"^misco-([ab])(" + "|".join(map(re.escape, ABLATIONS)) + r")$")
MISSING = "—"  # a combination with no runs


class ReportError(Exception):
    """A run directory that cannot be reported on; the message names the path."""


def _split(method: str) -> tuple[str, str]:
    """A method label (misco_jax.runs.method_label) as (algorithm, " [flags]" or "")."""
    algo, sep, flags = method.partition(" [")
    return algo, sep + flags


def is_ablation(method: str) -> bool:
    algo, flags = _split(method)
    return not flags and _ABLATION_RE.match(algo) is not None


def display_name(method: str) -> str:
    algo, flags = _split(method)
    if algo in MAIN_ALGOS:
        return MAIN_ALGOS[algo] + flags
    m = _ABLATION_RE.match(algo)
    if m:
        return f"MISCO-{m.group(1).upper()} {ABLATIONS[m.group(2)]}" + flags
    return method


def algo_order(method: str):
    """Sort key: the paper's methods first, then each variant's ablations after it, then unknown names; a
    method with algorithm flags set follows its algorithm's default."""
    algo, flags = _split(method)
    if algo in MAIN_ALGOS:
        return (0, list(MAIN_ALGOS).index(algo), -1, flags)
    m = _ABLATION_RE.match(algo)
    if m:
        return (0, list(MAIN_ALGOS).index(f"misco-{m.group(1)}"), list(ABLATIONS).index(m.group(2)), flags)
    return (1, 0, 0, method)


def ablation_order(algo: str):
    """Sort key of the ablation table: MISCO-A and its ablations, then MISCO-B and its ablations."""
    if algo in ("misco-a", "misco-b"):
        return (algo, -1)
    m = _ABLATION_RE.match(algo)
    return (f"misco-{m.group(1)}", list(ABLATIONS).index(m.group(2)))


# ------------------------------------------------------------------------------------------- reading runs
@dataclasses.dataclass(frozen=True)
class TaskRun:
    """One run's evaluations on one task, in evaluation order."""

    fitness: np.ndarray  # (n,) float64
    bodies: np.ndarray  # (n, H, W) int64 material codes
    generation: np.ndarray  # (n,) int64


@dataclasses.dataclass(frozen=True)
class Run:
    path: str
    algo: str  # the method: the algorithm, plus the algorithm flags it set (misco_jax.runs.method_label)
    seed: int
    preset: str | None
    pop_size: int | None
    tasks: dict  # task -> TaskRun, in the order of the run's config
    # task -> generation -> (evaluations, failed trainings, bodies the random-sampler fallback filled)
    events: dict = dataclasses.field(default_factory=dict)


def find_run_dirs(paths) -> list[str]:
    """Run directories among `paths`: each is a run directory (holds config.json) or a folder whose
    children or grandchildren are; the search does not descend into a run directory."""
    found = []
    for p in paths:
        if not os.path.exists(p):
            raise ReportError(f"{p}: no such file or directory")
        if not os.path.isdir(p):
            raise ReportError(f"{p}: not a directory (pass a run directory or a folder of run directories)")
        if os.path.isfile(os.path.join(p, "config.json")):
            found.append(p)
            continue
        here = []
        for child in sorted(os.listdir(p)):
            c = os.path.join(p, child)
            if not os.path.isdir(c):
                continue
            if os.path.isfile(os.path.join(c, "config.json")):
                here.append(c)
                continue
            here.extend(
                os.path.join(c, g) for g in sorted(os.listdir(c)) if os.path.isfile(os.path.join(c, g, "config.json"))
            )
        if not here:
            raise ReportError(
                f"{p}: no config.json in it or one or two levels down; not a run directory "
                "(python -m experiments.run writes one) nor a folder of them"
            )
        found.extend(here)
    unique, seen = [], set()
    for p in found:
        key = os.path.realpath(p)
        if key not in seen:
            seen.add(key)
            unique.append(p)
    return unique


def _parse_row(line: str):
    """(task, fitness, body, generation, fallback) of one evaluations.jsonl line, or None if it is unusable.
    fitness is None for a failed training (logged as fitness null, failed true)."""
    try:
        row = json.loads(line)
        task, gen = row["task"], row["generation"]
        fit = None if row.get("failed") is True and row["fitness"] is None else float(row["fitness"])
        body = np.asarray(row["body"])
        fallback = int(row.get("fallback", 0))
    except (ValueError, KeyError, TypeError):
        return None
    if (
        not isinstance(task, str)
        or (fit is not None and not math.isfinite(fit))
        or isinstance(gen, bool)
        or not isinstance(gen, int)
    ):
        return None
    if body.ndim != 2 or body.size == 0 or not np.issubdtype(body.dtype, np.integer):
        return None
    if body.min() < 0 or body.max() >= metrics.N_MATERIALS:
        return None
    return task, fit, body.astype(np.int64), gen, fallback


def load_run(path: str, warn=None) -> Run:
    """Read a run directory; lines of evaluations.jsonl that do not parse (a killed run) are skipped with
    a warning through `warn`."""
    warn = warn or (lambda msg: print(f"warning: {msg}", file=sys.stderr))
    cfg_path = os.path.join(path, "config.json")
    if not os.path.isfile(cfg_path):
        raise ReportError(f"{path}: no config.json; not a run directory")
    try:
        with open(cfg_path) as fh:
            record = json.load(fh)
    except (OSError, ValueError) as e:
        raise ReportError(f"{cfg_path}: cannot be read as JSON ({e})") from None
    config = record.get("config") if isinstance(record, dict) else None
    if not isinstance(config, dict) or not isinstance(config.get("algo"), str):
        raise ReportError(f"{cfg_path}: has no config.algo; not written by python -m experiments.run")
    if record.get("format") != FORMAT:
        raise ReportError(
            f"{cfg_path}: run-directory format {record.get('format')!r}, this report reads format {FORMAT}"
        )
    eval_path = os.path.join(path, "evaluations.jsonl")
    if not os.path.isfile(eval_path):
        raise ReportError(f"{path}: no evaluations.jsonl; the run has not finished a generation")
    rows, bad, events = {}, [], {}
    with open(eval_path) as fh:
        for i, line in enumerate(fh, 1):
            if not line.strip():
                continue
            parsed = _parse_row(line)
            if parsed is None:
                bad.append(i)
                continue
            task, fit, body, gen, fallback = parsed
            n, failed, fb = events.setdefault(task, {}).get(gen, (0, 0, 0))
            events[task][gen] = (n + 1, failed + (fit is None), max(fb, fallback))
            if fit is not None:  # a failed training counts in `events`, never in the metrics
                rows.setdefault(task, []).append((fit, body, gen))
    if bad:
        shown = ", ".join(map(str, bad[:5])) + (", ..." if len(bad) > 5 else "")
        warn(
            f"{eval_path}: skipped {len(bad)} line(s) that do not parse as an evaluation (line {shown}); "
            "a run killed while writing leaves one"
        )
    if not rows:
        raise ReportError(f"{eval_path}: no evaluations")
    listed = [t for t in config.get("tasks", []) if isinstance(t, str)]
    for t in listed:
        if t not in rows:
            warn(f"{path}: task {t} is in config.json but has no evaluations")
    tasks = {}
    for t in [t for t in listed if t in rows] + [t for t in rows if t not in listed]:
        fit, bodies, gens = zip(*rows[t])
        shapes = {b.shape for b in bodies}
        if len(shapes) > 1:
            raise ReportError(f"{eval_path}: task {t} mixes body shapes {sorted(shapes)}")
        tasks[t] = TaskRun(np.asarray(fit, dtype=np.float64), np.stack(bodies), np.asarray(gens, dtype=np.int64))
    seed = record.get("seed")
    pop = config.get("pop_size")
    return Run(
        path=path,
        algo=method_label(config["algo"], config),
        seed=seed if isinstance(seed, int) else -1,
        preset=record.get("preset"),
        pop_size=pop if isinstance(pop, int) and pop > 0 else None,
        tasks=tasks,
        events=events,
    )


@dataclasses.dataclass
class Results:
    """Every run's evaluations grouped by (algorithm, task); one TaskRun per seed."""

    algos: list  # in table order
    tasks: list  # in order of first appearance (a MISCO run lists its group in the paper's order)
    cells: dict  # (algo, task) -> list[TaskRun]
    runs: dict  # (algo, task) -> list[Run], parallel to cells

    def has(self, algo, task) -> bool:
        return bool(self.cells.get((algo, task)))


def collect(runs: list[Run], warn=None) -> Results:
    warn = warn or (lambda msg: print(f"warning: {msg}", file=sys.stderr))
    runs = sorted(runs, key=lambda r: (algo_order(r.algo), r.seed, r.path))
    cells, by_run, tasks, seen = {}, {}, [], {}
    for r in runs:
        if (r.algo, r.seed) in seen:
            warn(f"{r.path} and {seen[(r.algo, r.seed)]} are both {r.algo} seed {r.seed}; both are counted")
        seen.setdefault((r.algo, r.seed), r.path)
        for t, tr in r.tasks.items():
            if t not in tasks:
                tasks.append(t)
            cells.setdefault((r.algo, t), []).append(tr)
            by_run.setdefault((r.algo, t), []).append(r)
    for (a, t), rs in by_run.items():
        presets = sorted({str(r.preset) for r in rs})
        if len(presets) > 1:
            warn(f"{a} on {t} mixes presets {', '.join(presets)}")
    algos = sorted({r.algo for r in runs}, key=algo_order)
    return Results(algos=algos, tasks=tasks, cells=cells, runs=by_run)


# ------------------------------------------------------------------------------------------- statistics
def final_best(tr: TaskRun) -> float:
    """Best fitness at the run's last evaluation."""
    return float(metrics.best_so_far(tr.fitness)[-1])


def final_cfta(tr: TaskRun) -> float:
    """CFTA at the run's last evaluation: the mean fitness of all its evaluations."""
    return float(metrics.cfta(tr.fitness)[-1])


def mean_std(values) -> tuple[float, float]:
    """Mean and sample standard deviation (ddof 1; NaN for a single seed)."""
    v = np.asarray(values, dtype=np.float64)
    return float(v.mean()), float(v.std(ddof=1)) if v.size > 1 else float("nan")


def ranks(values: dict, higher_is_better: bool = True) -> dict:
    """Rank 1 = best among the finite values; ties share the mean of the ranks they span."""
    finite = {k: v for k, v in values.items() if v is not None and math.isfinite(v)}
    out = {}
    for k, v in finite.items():
        better = sum(1 for w in finite.values() if (w > v if higher_is_better else w < v))
        equal = sum(1 for w in finite.values() if w == v)
        out[k] = 1.0 + better + (equal - 1) / 2.0
    return out


def average_ranks(rank_by_task: dict, algos) -> dict:
    """Mean rank of each algorithm over the tasks where it has one (NaN where it has none)."""
    out = {}
    for a in algos:
        rs = [r[a] for r in rank_by_task.values() if a in r]
        out[a] = float(np.mean(rs)) if rs else float("nan")
    return out


def seeds_note(res: Results, algos, what: str = "averages") -> str:
    counts = {(a, t): len(res.cells[(a, t)]) for a in algos for t in res.tasks if res.has(a, t)}
    if not counts:
        return "No runs."
    values = sorted(set(counts.values()))
    if len(values) == 1:
        n = values[0]
        return f"Each cell {what} {n} seed{'s' if n != 1 else ''} (runs)."
    common = max(values, key=lambda n: sum(1 for c in counts.values() if c == n))
    odd = ", ".join(f"{display_name(a)} on {t}: {n}" for (a, t), n in counts.items() if n != common)
    return f"Each cell {what} {common} seeds (runs), except {odd}."


def _fmt(v: float, digits: int = 3) -> str:
    return f"{v:.{digits}f}"


def _num(v) -> str:
    """A CSV number at full precision; empty for a missing one."""
    if v is None:
        return ""
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    return repr(float(v)) if math.isfinite(v) else "NA"


# ------------------------------------------------------------------------------------------- tables
@dataclasses.dataclass
class Table:
    name: str
    title: str
    md_header: list
    md_rows: list
    csv_header: list
    csv_rows: list
    notes: list

    def markdown(self) -> str:
        lines = [
            f"# {self.title}",
            "",
            "| " + " | ".join(self.md_header) + " |",
            "| " + " | ".join(["---"] + ["---:"] * (len(self.md_header) - 1)) + " |",
        ]
        lines += ["| " + " | ".join(r) + " |" for r in self.md_rows]
        if not self.md_rows:
            lines.append("| (no runs) |" + " |" * (len(self.md_header) - 1))
        return "\n".join(lines + [""] + self.notes) + "\n"

    def csv(self) -> str:
        buf = io.StringIO()
        w = csv.writer(buf, lineterminator="\n")
        w.writerow(self.csv_header)
        w.writerows(self.csv_rows)
        return buf.getvalue()


def _ranked_table(res: Results, algos, name: str, title: str, metric, value_notes) -> Table:
    """Mean +- std over seeds of a per-run scalar `metric`, ranked within each task (higher = better)."""
    stats = {
        (a, t): mean_std([metric(tr) for tr in res.cells[(a, t)]]) for a in algos for t in res.tasks if res.has(a, t)
    }
    rank_by_task = {t: ranks({a: stats[(a, t)][0] for a in algos if (a, t) in stats}) for t in res.tasks}
    # the paper marks the best overall in bold and the best baseline (not a MISCO variant) underlined
    best_baseline = {
        t: max([stats[(a, t)][0] for a in algos if (a, t) in stats and not a.startswith("misco-")], default=None)
        for t in res.tasks
    }
    avg = average_ranks(rank_by_task, algos)
    md_rows, csv_rows = [], []
    for a in algos:
        md, row = [display_name(a)], [a, display_name(a)]
        for t in res.tasks:
            if (a, t) not in stats:
                md.append(MISSING)
                row += ["", "", "", ""]
                continue
            m, s = stats[(a, t)]
            r = rank_by_task[t][a]
            cell = _fmt(m) + (f" ± {_fmt(s)}" if math.isfinite(s) else "")
            if r == 1.0:
                cell = f"**{cell}**"
            elif not a.startswith("misco-") and m == best_baseline[t]:
                cell = f"_{cell}_"
            md.append(f"{cell} ({r:g})")
            row += [_num(m), _num(s) if math.isfinite(s) else "", _num(r), str(len(res.cells[(a, t)]))]
        md.append(f"{avg[a]:.2f}" if math.isfinite(avg[a]) else MISSING)
        row.append(_num(avg[a]) if math.isfinite(avg[a]) else "")
        md_rows.append(md)
        csv_rows.append(row)
    header = ["algo", "name"] + [f"{t}_{c}" for t in res.tasks for c in ("mean", "std", "rank", "seeds")]
    notes = value_notes + [
        "Cells: mean ± sample standard deviation (ddof 1) over seeds, (rank within the task: 1 = best, ties "
        "share the mean rank); bold = best on the task, italic = best baseline when a MISCO variant is best; "
        f"average rank over the tasks the algorithm ran; {MISSING} = no runs.",
        seeds_note(res, algos),
    ]
    return Table(
        name,
        title,
        ["Algorithm"] + list(res.tasks) + ["Average rank"],
        md_rows,
        header + ["average_rank"],
        csv_rows,
        notes,
    )


def best_fitness_table(res: Results, algos) -> Table:
    return _ranked_table(
        res,
        algos,
        "best_fitness",
        "Best fitness (at the last evaluation)",
        final_best,
        ["Best fitness found by the run's last evaluation (paper Fig. boxplot a)."],
    )


def average_fitness_table(res: Results, algos) -> Table:
    return _ranked_table(
        res,
        algos,
        "average_fitness",
        "Average fitness (CFTA at the last evaluation)",
        final_cfta,
        ["CFTA at the last evaluation, i.e. the mean fitness of all the run's evaluations (paper Fig. boxplot b)."],
    )


def _pooled(res: Results, algos, task) -> list:
    return [tr.fitness for a in algos for tr in res.cells.get((a, task), [])]


def mds_table(res: Results, algos, q: float = 0.95) -> Table:
    """MDS of each algorithm's high performers (all its seeds' robots pooled) above the q-quantile of every
    fitness of `algos` pooled on the task; NA with fewer than two high performers."""
    thresholds = {
        t: metrics.high_performer_threshold(_pooled(res, algos, t), q)
        for t in res.tasks
        if any(res.has(a, t) for a in algos)
    }
    values, counts = {}, {}
    for a in algos:
        for t in res.tasks:
            if not res.has(a, t):
                continue
            trs = res.cells[(a, t)]
            fit = np.concatenate([tr.fitness for tr in trs])
            bodies = np.concatenate([tr.bodies for tr in trs])
            values[(a, t)] = metrics.mds(bodies, fit, thresholds[t])
            counts[(a, t)] = int((fit > thresholds[t]).sum())
    rank_by_task = {t: ranks({a: values[(a, t)] for a in algos if (a, t) in values}) for t in res.tasks}
    avg = average_ranks(rank_by_task, algos)
    md_rows, csv_rows = [], []
    for a in algos:
        md, row = [display_name(a)], [a, display_name(a)]
        for t in res.tasks:
            if (a, t) not in values:
                md.append(MISSING)
                row += ["", "", ""]
            elif not math.isfinite(values[(a, t)]):
                md.append(f"NA [{counts[(a, t)]}]")
                row += ["NA", "", str(counts[(a, t)])]
            else:
                r = rank_by_task[t][a]
                cell = _fmt(values[(a, t)], 2)
                md.append(f"{'**' + cell + '**' if r == 1.0 else cell} ({r:g}) [{counts[(a, t)]}]")
                row += [_num(values[(a, t)]), _num(r), str(counts[(a, t)])]
        md.append(f"{avg[a]:.2f}" if math.isfinite(avg[a]) else MISSING)
        row.append(_num(avg[a]) if math.isfinite(avg[a]) else "")
        md_rows.append(md)
        csv_rows.append(row)
    header = ["algo", "name"] + [f"{t}_{c}" for t in res.tasks for c in ("mds", "rank", "high_performers")]
    notes = [
        "MDS = 0.5 MV + 0.5 MHD of the algorithm's high performers (all its seeds' robots pooled): robots with "
        f"fitness strictly above the {q:.0%} quantile of the fitnesses of all algorithms in this table and all "
        "seeds pooled on the task (paper Table MDS; misco_jax.metrics.mds, variance with ddof 0).",
        "Thresholds: " + ", ".join(f"{t} {v:.4g}" for t, v in thresholds.items()) + ".",
        "Cells: MDS (rank within the task, 1 = most diverse) [number of high performers]; NA = fewer than two "
        f"high performers; {MISSING} = no runs.",
        seeds_note(res, algos, what="pools"),
    ]
    return Table(
        "mds",
        "Morphological diversity score (MDS) of high performers",
        ["Algorithm"] + list(res.tasks) + ["Average rank"],
        md_rows,
        header + ["average_rank"],
        csv_rows,
        notes,
    )


def best_per_generation(tr: TaskRun) -> np.ndarray:
    """Best fitness within each generation, generations in increasing order (entry 0 = generation 0)."""
    gens = np.unique(tr.generation)
    return np.asarray([tr.fitness[tr.generation == g].max() for g in gens])


def acr_table(res: Results, algos) -> Table:
    """ACR_K (metrics.acr) over each cell's seeds at the last generation K they all completed."""
    f_star = {
        t: metrics.estimate_f_star(_pooled(res, algos, t)) for t in res.tasks if any(res.has(a, t) for a in algos)
    }
    values, ks = {}, {}
    for a in algos:
        for t in res.tasks:
            if not res.has(a, t):
                continue
            per_seed = [best_per_generation(tr) for tr in res.cells[(a, t)]]
            g = min(len(b) for b in per_seed)
            ks[(a, t)] = g - 1
            values[(a, t)] = metrics.acr(np.stack([b[:g] for b in per_seed]), f_star[t]) if g >= 2 else float("nan")
    rank_by_task = {t: ranks({a: values[(a, t)] for a in algos if (a, t) in values}) for t in res.tasks}
    avg = average_ranks(rank_by_task, algos)
    md_rows, csv_rows = [], []
    for a in algos:
        md, row = [display_name(a)], [a, display_name(a)]
        for t in res.tasks:
            if (a, t) not in values:
                md.append(MISSING)
                row += ["", "", ""]
            elif not math.isfinite(values[(a, t)]):
                md.append(f"NA (K={ks[(a, t)]})")
                row += ["NA", "", str(ks[(a, t)])]
            else:
                r = rank_by_task[t][a]
                md.append(f"{_fmt(values[(a, t)], 4)} ({r:g})")
                row += [_num(values[(a, t)]), _num(r), str(ks[(a, t)])]
        md.append(f"{avg[a]:.2f}" if math.isfinite(avg[a]) else MISSING)
        row.append(_num(avg[a]) if math.isfinite(avg[a]) else "")
        md_rows.append(md)
        csv_rows.append(row)
    header = ["algo", "name"] + [f"{t}_{c}" for t in res.tasks for c in ("acr", "rank", "K")]
    notes = [
        "Note: f* is estimated as the best fitness found by any algorithm in this table and any seed on the task "
        "(the true optimum is unknown), so ACR is relative to the best known design: "
        + ", ".join(f"{t} f* = {v:.4g}" for t, v in f_star.items())
        + ".",
        "ACR_K = 1 - (e_K / e_0)^(1/K), e_k = mean over seeds of f* - (best fitness up to generation k), at the "
        "last generation K that all the cell's seeds completed (paper Definition 1; misco_jax.metrics.acr). "
        "Cells: ACR (rank within the task, 1 = fastest); NA = undefined (fewer than two generations, or f* "
        f"found in generation 0); {MISSING} = no runs.",
        seeds_note(res, algos, what="takes the expectation over"),
    ]
    return Table(
        "acr",
        "Average convergence rate (ACR)",
        ["Algorithm"] + list(res.tasks) + ["Average rank"],
        md_rows,
        header + ["average_rank"],
        csv_rows,
        notes,
    )


def failures_table(res: Results, algos) -> Table:
    """Failed trainings and bodies filled by EvoGym's random sampler (the proposal fallback), summed over
    seeds, per method, task and generation. Markdown lists the generations where either happened."""
    header = ["method", "task", "generation", "evaluations", "failed", "fallback"]
    csv_rows, md_rows = [], []
    for a in algos:
        for t in res.tasks:
            per_gen = {}
            for r in res.runs.get((a, t), []):
                for g, (n, failed, fb) in r.events.get(t, {}).items():
                    tot = per_gen.get(g, (0, 0, 0))
                    per_gen[g] = (tot[0] + n, tot[1] + failed, tot[2] + fb)
            for g in sorted(per_gen):
                n, failed, fb = per_gen[g]
                csv_rows.append([a, t, g, n, failed, fb])
                if failed or fb:
                    md_rows.append([display_name(a), t, str(g), str(n), str(failed), str(fb)])
    total_failed = sum(r[4] for r in csv_rows)
    total_fb = sum(r[5] for r in csv_rows)
    notes = [
        f"Failed trainings: {total_failed}; bodies from the random-sampler fallback: {total_fb}, of "
        f"{sum(r[3] for r in csv_rows)} evaluations. Policy: {FAILURE_POLICY}. The fallback fills a "
        "generation when the model's draws hold too few new valid bodies; it changes CFTA and MDS."
    ]
    return Table("failures", "Failed trainings and proposal fallback", header, md_rows, header, csv_rows, notes)


def ablation_table(res: Results) -> Table:
    algos = sorted([a for a in res.algos if a in ("misco-a", "misco-b") or is_ablation(a)], key=ablation_order)
    md_rows, csv_rows = [], []
    for a in algos:
        md, row = [display_name(a)], [a, display_name(a)]
        for t in res.tasks:
            if not res.has(a, t):
                md += [MISSING, MISSING]
                row += ["", "", "", "", ""]
                continue
            trs = res.cells[(a, t)]
            for metric in (final_best, final_cfta):
                m, s = mean_std([metric(tr) for tr in trs])
                md.append(_fmt(m) + (f" ± {_fmt(s)}" if math.isfinite(s) else ""))
                row += [_num(m), _num(s) if math.isfinite(s) else ""]
            row.append(str(len(trs)))
        md_rows.append(md)
        csv_rows.append(row)
    header = ["algo", "name"] + [
        f"{t}_{c}" for t in res.tasks for c in ("best_mean", "best_std", "average_mean", "average_std", "seeds")
    ]
    notes = [
        "Best = best fitness at the last evaluation, average = CFTA at the last evaluation (mean fitness of "
        "all evaluations); mean ± sample standard deviation (ddof 1) over seeds (paper Supp. Table "
        f"ablation). {MISSING} = no runs.",
        seeds_note(res, algos) if algos else "No MISCO runs given.",
    ]
    md_header = ["Algorithm"] + [f"{t} {c}" for t in res.tasks for c in ("best", "average")]
    return Table("ablation", "Ablations of MISCO-A and MISCO-B", md_header, md_rows, header, csv_rows, notes)


# ------------------------------------------------------------------------------------------- figures
def algo_colours(algos) -> dict:
    """A fixed colour per display name, so an algorithm looks the same in every figure."""
    import matplotlib

    cmap = matplotlib.colormaps["tab10" if len(algos) <= 10 else "tab20"]
    return {display_name(a): cmap(i % cmap.N) for i, a in enumerate(algos)}


def curves(res: Results, algos, task, warn) -> tuple[dict, dict]:
    """Best-fitness and CFTA curves per algorithm: label -> (evaluations, (seeds, points)), sampled every
    pop_size evaluations (metrics.best_fitness_curve) over the evaluations all seeds have."""
    best, avg = {}, {}
    for a in algos:
        if not res.has(a, task):
            continue
        trs, rs = res.cells[(a, task)], res.runs[(a, task)]
        n = min(tr.fitness.size for tr in trs)
        if any(tr.fitness.size != n for tr in trs):
            warn(f"{a} on {task}: seeds have {sorted({tr.fitness.size for tr in trs})} evaluations; curves stop at {n}")
        per = min([r.pop_size for r in rs if r.pop_size] or [1])
        f = np.stack([tr.fitness[:n] for tr in trs])
        x, b = metrics.best_fitness_curve(f, per=per)
        best[display_name(a)] = (x, b)
        avg[display_name(a)] = (x, metrics.cfta(f)[:, x - 1])
    return best, avg


def radar_values(res: Results, algos, metric) -> tuple[dict, list, str]:
    """Per algorithm, each task's mean `metric` divided by MISCO-A's (or the best algorithm's when MISCO-A is
    absent); tasks without a positive reference are left out. Returns (values, tasks, title suffix)."""
    means = {
        (a, t): float(np.mean([metric(tr) for tr in res.cells[(a, t)]]))
        for a in algos
        for t in res.tasks
        if res.has(a, t)
    }
    if "misco-a" in algos:
        ref = {t: means.get(("misco-a", t)) for t in res.tasks}
        how = "each task divided by MISCO-A's (= 1)"
    else:
        ref = {t: max([means[(a, t)] for a in algos if (a, t) in means], default=None) for t in res.tasks}
        how = "divided by the best algorithm's on each task (MISCO-A absent)"
    tasks = [t for t in res.tasks if ref[t] is not None and ref[t] > 0]
    dropped = [t for t in res.tasks if t not in tasks]
    if dropped:
        how += f"; left out, no positive reference: {', '.join(dropped)}"
    values = {
        display_name(a): np.asarray([means.get((a, t), np.nan) / ref[t] for t in tasks])
        for a in algos
        if any((a, t) in means for t in tasks)
    }
    return values, tasks, how


# ------------------------------------------------------------------------------------------- the report
@dataclasses.dataclass
class Report:
    paths: dict  # output name (e.g. "best_fitness.csv", "kde_Walker-v0.png") -> path written
    tables: dict  # table name -> Table
    results: Results


def make_report(paths, out: str, band: str = "minmax", include_ablations: bool = False, log=None) -> Report:
    """Tables and figures for the runs under `paths`, written atomically into `out` (paths printed to `log`,
    default stderr)."""

    def say(msg):
        print(msg, file=log or sys.stderr)

    def warn(msg):
        say(f"warning: {msg}")

    runs = [load_run(p, warn) for p in find_run_dirs(paths)]
    res = collect(runs, warn)
    main = [a for a in res.algos if include_ablations or not is_ablation(a)]
    if not main:
        warn("only ablation runs given; the comparison tables and figures show them")
        main = list(res.algos)
    written = {}

    def write(name, rel, data: bytes):
        path = os.path.join(out, rel)
        atomic_write_bytes(path, data)
        written[name] = path
        say(path)

    tables = [
        best_fitness_table(res, main),
        average_fitness_table(res, main),
        mds_table(res, main),
        acr_table(res, main),
        ablation_table(res),
        failures_table(res, res.algos),
    ]
    for tb in tables:
        write(f"{tb.name}.md", f"{tb.name}.md", tb.markdown().encode())
        write(f"{tb.name}.csv", f"{tb.name}.csv", tb.csv().encode())

    colours = algo_colours(main)
    band_text = {"minmax": "band: min–max over seeds", "std": "band: ±1 std over seeds", "none": "no band"}[band]
    fig = os.path.join(out, "figures")
    for t in res.tasks:
        algos_t = [a for a in main if res.has(a, t)]
        if not algos_t:
            continue
        best, avg = curves(res, algos_t, t, warn)
        for key, data, ylabel in (
            ("best_fitness", best, "best fitness so far"),
            ("cfta", avg, "CFTA (mean fitness so far)"),
        ):
            path = os.path.join(fig, f"{key}_{t}.png")
            viz.plot_band_curves(
                data,
                path,
                ylabel,
                xlabel="evaluations",
                integer_x=True,
                title=f"{t}: {ylabel}, mean over seeds ({band_text})",
                band=band,
                colours=colours,
            )
            written[f"{key}_{t}.png"] = path
            say(path)
        kdes = {
            display_name(a): metrics.fitness_kde(np.concatenate([tr.fitness for tr in res.cells[(a, t)]]))
            for a in algos_t
        }
        path = os.path.join(fig, f"kde_{t}.png")
        viz.plot_band_curves(
            kdes,
            path,
            "density",
            xlabel="fitness",
            band="none",
            colours=colours,
            title=f"{t}: fitness KDE, all evaluations of all seeds pooled",
        )
        written[f"kde_{t}.png"] = path
        say(path)
    for key, metric, what in (
        ("radar_best", final_best, "best fitness"),
        ("radar_average", final_cfta, "average fitness (CFTA)"),
    ):
        values, tasks, how = radar_values(res, main, metric)
        if not tasks:
            warn(f"{key}.png is empty: no task has a positive reference value to divide by")
        path = os.path.join(fig, f"{key}.png")
        viz.plot_radar(values, tasks, path, title=textwrap.fill(f"{what}, mean over seeds, {how}", 70), colours=colours)
        written[f"{key}.png"] = path
        say(path)
    return Report(written, {tb.name: tb for tb in tables}, res)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m experiments.report", description=__doc__)
    p.add_argument(
        "runs",
        nargs="+",
        metavar="RUN_DIR",
        help="run directories of python -m experiments.run, or folders holding them (searched one or two levels down)",
    )
    p.add_argument("--out", required=True, metavar="DIR", help="folder for the tables (md, csv) and figures/")
    p.add_argument(
        "--band",
        choices=["minmax", "std", "none"],
        default="minmax",
        help="band over seeds around the mean curves (default min-max)",
    )
    p.add_argument(
        "--include-ablations",
        action="store_true",
        help="also put the MISCO ablations in the comparison tables and figures (they are always in ablation.md)",
    )
    return p


@with_x64  # host code in float64 for the call only: calling main() leaves the caller's process as it was
def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        report = make_report(args.runs, args.out, band=args.band, include_ablations=args.include_ablations)
    except ReportError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(report.tables["best_fitness"].markdown(), end="")
    return 0


if __name__ == "__main__":
    misco_jax.configure(x64=True)  # the process option, only as a command
    sys.exit(main())

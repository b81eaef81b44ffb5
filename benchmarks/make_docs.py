"""Generate the tables of numbers in the docs from benchmarks/results/*.json.

    python benchmarks/make_docs.py            # rewrite README.md's results table and docs/benchmarks.md
    python benchmarks/make_docs.py --check    # exit 1 if either is out of date (CI runs this)

README.md's table sits between the markers `<!-- results:start -->` and `<!-- results:end -->`: per
task, parity with EvoGym in both physics and speed against EvoGym in both physics, with one footnote
naming the machines, commits and commands of its sources. docs/benchmarks.md lists every row of every
results file with its machine, commit, command and date ("not recorded" where an old row lacks one).
Nothing here measures anything; it only reads the files the benchmarks wrote.
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import sys

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
sys.path.insert(0, ROOT)

from misco_jax.parity import LEVELS, summarize, task_targets  # noqa: E402  (numpy only: no JAX starts)

RESULTS = os.path.join(HERE, "results")
START, END = "<!-- results:start -->", "<!-- results:end -->"
NOT_RECORDED = "not recorded"


def load(name: str):
    path = os.path.join(RESULTS, name)
    if not os.path.exists(path):
        return None
    with open(path) as fh:
        return json.load(fh)


def _rows(data) -> list[dict]:
    if data is None:
        return []
    return data if isinstance(data, list) else [data]


def _task_of(case: str) -> str:
    return os.path.basename(str(case)).split("__")[0]


def _left_out(summary: dict) -> dict:
    """{task: {stat}} from a parity summary's 'left_out_as_tie_sensitive' lines ('Task stat k/n')."""
    out: dict = {}
    for line in summary.get("left_out_as_tie_sensitive", []):
        task, stat = line.split()[:2]
        out.setdefault(task, set()).add(stat)
    return out


def parity_by_task(files: list[str], level: str) -> dict:
    """{task: (missed list, median pos_short over 50 steps, cases)} pooled over the named files."""
    cases: dict = {}
    skip: dict = {}
    for name in files:
        for data in _rows(load(name)):
            summary = data.get("summary", {})
            summary = summary.get("summary", summary)
            for task, stats in _left_out(summary).items():
                skip.setdefault(task, set()).update(stats)
            for key, stats in (data.get("left_out") or {}).items():
                for case in stats:
                    skip.setdefault(_task_of(case), set()).add(key)
            for row in data.get("cases", data.get("rows", [])):
                stats = {
                    k: v
                    for k, v in row.items()
                    if k in ("case", "task") or (isinstance(v, (int, float)) and not isinstance(v, bool))
                }
                cases.setdefault(row.get("task") or _task_of(row["case"]), []).append(stats)
    out = {}
    for task, rows in cases.items():
        s = summarize(rows, task_targets(LEVELS[level]))
        missed = [m for m in s["missed"] if m.split()[0].rsplit("_", 1)[0] not in skip.get(task, ())]
        out[task] = (missed, s.get("pos_short_median"), len(rows))
    return out


def speed_by_task(physics: str) -> dict:
    """{task: row}: the latest B = 100 float64 one-device row of sim_throughput.json for `physics`
    (rows from before the field existed are the exact physics)."""
    best = {}
    for r in _rows(load("sim_throughput.json")):
        if (r.get("batch"), r.get("precision"), r.get("devices"), r.get("processes", 1)) != (100, "float64", 1, 1):
            continue
        if r.get("physics", "exact") != physics or "ratio" not in r:
            continue
        if r["task"] not in best or r.get("recorded", "") >= best[r["task"]].get("recorded", ""):
            best[r["task"]] = r
    return best


def episodes_by_task() -> dict:
    return {r["task"]: r for r in _rows(load("fast_episodes.json"))}


def _fmt(x) -> str:
    return "-" if x is None else f"{x:.1e}"


def results_table(tasks: list[str]) -> str:
    exact = parity_by_task(["parity_float64.json", "parity_suite_float64.json"], "strict")
    fast = parity_by_task(["parity_fast_float64.json", "parity_suite_fast_float64.json"], "fast")
    episodes = episodes_by_task()
    speed = {p: speed_by_task(p) for p in ("exact", "fast")}
    lines = [
        "| task | exact: parity (strict) | fast: parity (fast level) | fast: episodes (5c) "
        "| exact / EvoGym | fast / EvoGym |",
        "| --- | --- | --- | --- | --- | --- |",
    ]

    def verdict(entry):
        if entry is None:
            return NOT_RECORDED
        missed, pos, n = entry
        head = "met" if not missed else "missed " + "; ".join(m.split(" (")[0] for m in missed)
        return f"{head} ({n} cases, pos {_fmt(pos)})"

    def ep(row):
        if row is None:
            return NOT_RECORDED
        return ("met" if row["ratio_ok"] and row["mean_ok"] else "missed") + f" ({row['episodes']} episodes)"

    def ratio(row):
        return NOT_RECORDED if row is None else f"{row['ratio']:.2f}x"

    for t in tasks:
        lines.append(
            f"| {t} | {verdict(exact.get(t))} | {verdict(fast.get(t))} | {ep(episodes.get(t))} "
            f"| {ratio(speed['exact'].get(t))} | {ratio(speed['fast'].get(t))} |"
        )
    kinds = {
        "exact parity": [r for n in ("parity_float64.json", "parity_suite_float64.json") for r in _rows(load(n))],
        "fast parity": [
            r for n in ("parity_fast_float64.json", "parity_suite_fast_float64.json") for r in _rows(load(n))
        ],
        "episodes": list(episodes.values()),
        "exact speed": list(speed["exact"].values()),
        "fast speed": list(speed["fast"].values()),
    }
    machines = sorted(
        {
            r.get("machine") or r.get("summary", {}).get("machine") or NOT_RECORDED
            for rows in kinds.values()
            for r in rows
        }
    )
    speed_rows = [r for p in speed.values() for r in p.values()]
    speed_commands = sorted({r.get("command", NOT_RECORDED) for r in speed_rows}) or [NOT_RECORDED]
    pinned = bool(speed_rows) and all(r.get("affinity_cores") == 1 for r in speed_rows)
    commits = "; ".join(
        f"{kind} {', '.join(sorted({str(r.get('commit', NOT_RECORDED)) for r in rows}))}"
        for kind, rows in kinds.items()
        if rows
    )
    medians = {p: np.median([r["ratio"] for r in speed[p].values()]) for p in speed if speed[p]}
    lines += [
        "",
        "Median speed over the tasks measured: "
        + ", ".join(f"{p} {m:.2f}x EvoGym ({len(speed[p])} tasks)" for p, m in sorted(medians.items()))
        + ".",
        "",
        f"Generated by `python benchmarks/make_docs.py` from `benchmarks/results/` ([benchmarks](docs/benchmarks.md) "
        f"lists every row). Machine: {', '.join(machines)}. Commits: {commits}. Parity: recorded EvoGym 2.0.0 "
        "runs replayed by `python -m misco_jax.parity DIR --physics P` (strict for exact, the fast level for "
        "fast; each task's medians held; pos: the median over cases of the largest point error over the first "
        "50 steps, sim units). Episodes: `python benchmarks/fast_episodes.py` (64 paired episodes per task, "
        "fast against exact and a 1e-12 chaos null). Speed: batch 100, float64, one device, the ratio to EvoGym "
        "timed in the same run"
        + (" (one pinned core: `taskset -c 0`)" if pinned else "")
        + ", by "
        + "; ".join(f"`{c}`" for c in speed_commands)
        + ".",
    ]
    return "\n".join(lines)


def _provenance(r: dict) -> str:
    parts = []
    for key, label in (("machine", "machine"), ("commit", "commit"), ("command", "command"), ("recorded", "date")):
        v = r.get(key)
        if v is None and isinstance(r.get("summary"), dict):
            v = r["summary"].get(key)
        if key == "command" and v:  # the development-only reference folders, which users do not have
            v = str(v).replace("../shared/reference/", "REFERENCE/").replace("../shared/tools/", "DEV_TOOLS/")
        parts.append(f"{label}: {('`' + str(v) + '`') if key == 'command' and v else (v or NOT_RECORDED)}")
    return "; ".join(parts)


HEADLINE = {  # the fields worth a column, per results file (the rest stay in the JSON)
    "sim_throughput.json": (
        "task",
        "physics",
        "batch",
        "precision",
        "devices",
        "env_steps_per_s",
        "evogym_env_steps_per_s",
        "ratio",
        "compile_s",
    ),
    "ppo_population.json": ("task", "population", "updates", "devices", "env_steps_per_s", "ratio_to_sb3", "compile_s"),
    "fast_episodes.json": ("task", "episodes", "ratio", "d_F", "d_N", "ks_FE", "ks_NE", "aborts_E", "aborts_F"),
    "fast_training.json": (
        "task",
        "controllers_fast",
        "updates",
        "ratio",
        "spearman_FE",
        "spearman_NE",
        "paired_diff_mean",
    ),
    "job_time.json": ("job", "wall_s", "cpu_percent", "compile_cache"),
    "sim_profile.json": ("task", "batch", "devices"),
    "transfer.json": ("task", "seed", "updates", "misco_final_return", "evogym_return"),
    "ppo_learning.json": ("trainer", "task", "seed", "updates", "max_eval"),
}


def _cell(v) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    if isinstance(v, (list, dict)):
        return "..."
    return "-" if v is None else str(v)


def benchmarks_md() -> str:
    out = [
        "# Benchmark results",
        "",
        "Generated by `python benchmarks/make_docs.py` from `benchmarks/results/*.json`; do not edit by hand. "
        'Each row names its machine, commit, command and date, or says "not recorded" where an old row lacks '
        "one. In commands, REFERENCE is the full set of recorded EvoGym runs and DEV_TOOLS the development "
        "tools used before the project had its own parity command (neither is shipped; docs/parity.md). "
        "The machines are shared and noisy: compare ratios measured in the same run, not rates across "
        "rows. What each file holds: `benchmarks/results/README.md`.",
        "",
    ]
    for path in sorted(glob.glob(os.path.join(RESULTS, "*.json"))):
        name = os.path.basename(path)
        rows = _rows(load(name))
        out += [f"## {name}", ""]
        cols = HEADLINE.get(name)
        if cols:
            out.append("| " + " | ".join(cols) + " | provenance |")
            out.append("| " + " | ".join("---" for _ in cols) + " | --- |")
            for r in rows:
                out.append("| " + " | ".join(_cell(r.get(c)) for c in cols) + f" | {_provenance(r)} |")
        else:
            for r in rows:
                summary = r.get("summary", r)
                summary = summary.get("summary", summary) if isinstance(summary, dict) else {}
                keys = [k for k, v in summary.items() if isinstance(v, (int, float, bool))][:8]
                facts = ", ".join(f"{k} {_cell(summary[k])}" for k in keys)
                out.append(f"- {facts or 'see the file'} ({_provenance(r)})")
        out.append("")
    return "\n".join(out)


def render() -> dict:
    import misco_jax  # the task list (importing changes no JAX setting)

    readme_path = os.path.join(ROOT, "README.md")
    with open(readme_path) as fh:
        readme = fh.read()
    if START not in readme or END not in readme:
        raise SystemExit(f"README.md lacks the markers {START} ... {END}")
    head, rest = readme.split(START, 1)
    _, tail = rest.split(END, 1)
    table = results_table(list(misco_jax.TASKS))
    return {
        readme_path: f"{head}{START}\n{table}\n{END}{tail}",
        os.path.join(ROOT, "docs", "benchmarks.md"): benchmarks_md(),
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--check", action="store_true", help="exit 1 if a generated file is out of date")
    args = ap.parse_args(argv)
    stale = []
    for path, text in render().items():
        old = open(path).read() if os.path.exists(path) else None
        if old != text:
            stale.append(os.path.relpath(path, ROOT))
            if not args.check:
                os.makedirs(os.path.dirname(path), exist_ok=True)
                with open(path + ".tmp", "w") as fh:
                    fh.write(text)
                os.replace(path + ".tmp", path)
    if args.check and stale:
        print("out of date (run python benchmarks/make_docs.py):", ", ".join(stale))
        return 1
    print(("updated: " + ", ".join(stale)) if stale else "up to date")
    return 0


if __name__ == "__main__":
    sys.exit(main())

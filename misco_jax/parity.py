"""Replay recorded EvoGym runs and measure how far misco-jax drifts from them.

    python -m misco_jax.parity CASE_DIR [CASE_DIR ...] [--physics exact|fast] [--level strict|check|fast]
        [--only TEXT] [--limit N] [--null EPS] [--json OUT]

A case is an .npz recorded from EvoGym 2.0.0 (tests/data/parity and tests/data/parity_suite ship a
few): the task, the body, an open-loop action sequence and what EvoGym reported (robot positions and
velocities after reset and after every step, observations, rewards, and the moving objects'
positions where the task has them). Each case is replayed with `misco_jax.replay` and compared:

- pos_short, vel_short, obs_short, pkg_short, obj_short: the largest error over the first 50 steps
  (robot points, their velocities, observations, the package, every moving object);
- obs_reset: the reset observation alone;
- com_end and reward: the centre-of-mass error at, and the reward-sum error up to, the last snapshot
  before any recorded point falls below y = 0 (EvoGym's ground plane is ill-conditioned there, and two
  correct simulators part within tens of steps);
- length_match: the episode ended at EvoGym's step.

The medians and 90th percentiles over cases, pooled and per task, are held to a level: `strict` (an
exact float64 port: about the float32 resolution of the stored references), `check` (a faithful
but inexact simulator), or `fast` (the strict level over the first 50 steps, `check` over whole
episodes, which chaos amplifies from any last-bit difference). With --null EPS every case is also
replayed in exact physics with each action scaled by (1 + EPS u), u uniform in [-1, 1] and seeded by
the case's name: a case whose null drifts past 1e-4 in a first-50-step statistic is decided by an
exact tie there, and --level fast leaves it out of that statistic. Exit status 1 when a target is
missed. Units are sim units (a voxel is 0.1)."""

from __future__ import annotations

import argparse
import glob
import os
import sys
import zlib

import numpy as np

SHORT = 50
CHECK = {
    "pos_short_median": 1e-3,
    "pos_short_p90": 2e-2,
    "com_end_median": 0.10,
    "com_end_p90": 0.50,
    "reward_median": 0.05,
    "reward_p90": 1.00,
    "length_match": 0.90,
    "obs_short_median": 1e-2,
    "obs_reset_p90": 5e-3,
}
STRICT = {
    "pos_short_median": 1e-6,
    "pos_short_p90": 1e-4,
    "com_end_median": 1e-4,
    "com_end_p90": 1e-2,
    "reward_median": 1e-4,
    "reward_p90": 1e-2,
    "length_match": 0.97,
    "vel_short_median": 1e-5,
    "obs_short_median": 1e-5,
    "obs_short_p90": 1e-4,
    "obs_reset_p90": 5e-3,
    "pkg_short_median": 1e-5,
    "obj_short_median": 1e-5,
}
SHORT_STATS = ("pos_short", "vel_short", "obs_short", "pkg_short", "obj_short")
FAST = {
    **{k: v for k, v in CHECK.items() if not k.startswith(SHORT_STATS)},
    **{k: v for k, v in STRICT.items() if k.startswith(SHORT_STATS)},
}
LEVELS = {"strict": STRICT, "check": CHECK, "fast": FAST}
TIE_DRIFT = 1e-4  # a null drift past this over the first 50 steps: the case is decided by an exact tie


def _objects(ref) -> list[str]:
    return [str(x) for x in ref["object_names"]] if "object_names" in ref.files else []


def _horizon(ref) -> int:
    """The first snapshot with a recorded point below y = 0, else the number of snapshots."""
    lows = [ref["robot_pos"][:, 1, :].min(axis=1)]
    lows += [ref[f"object_pos__{k}"][:, 1, :].min(axis=1) for k in _objects(ref)]
    if "package_pos" in ref.files:
        lows.append(ref["package_pos"][:, 1, :].min(axis=1))
    below = np.flatnonzero(np.min(lows, axis=0) < 0.0)
    return int(below[0]) if below.size else len(ref["robot_pos"])


def _max_err(a, b, steps: int) -> float:
    a, b = np.asarray(a), np.asarray(b)
    if a.shape[1:] != b.shape[1:]:
        return float("inf")
    k = min(len(a), len(b), steps)
    return float(np.abs(a[:k] - b[:k]).max())


def compare(ref, got: dict) -> dict:
    """The statistics of one replay against its recorded case (see the module's docstring)."""
    rp, gp = ref["robot_pos"], np.asarray(got["robot_pos"])
    n = min(len(rp), len(gp))
    h = min(n, _horizon(ref))
    out = {
        "pos_short": _max_err(gp, rp, SHORT + 1),
        "com_end": float(np.linalg.norm(gp[h - 1].mean(axis=-1) - rp[h - 1].mean(axis=-1))),
        "below_plane": float(h < len(rp)),
    }
    if "robot_vel" in ref.files:
        out["vel_short"] = _max_err(got["robot_vel"], ref["robot_vel"], SHORT + 1)
    if "reward" in ref.files:  # some cases (free falls) record positions only
        out["reward"] = float(abs(np.sum(got["reward"][: h - 1]) - np.sum(ref["reward"][: h - 1])))
        out["length_match"] = float(len(got["reward"]) == len(ref["reward"]))
    if "obs" in ref.files:
        out["obs_reset"] = _max_err(got["obs"][:1], ref["obs"][:1], 1)
        out["obs_short"] = _max_err(got["obs"][1:], ref["obs"][1:], SHORT)
    if "package_pos" in ref.files:
        out["pkg_short"] = _max_err(got.get("package_pos", np.zeros((0, 2, 0))), ref["package_pos"], SHORT + 1)
    names = _objects(ref)
    if names:
        objs = got.get("objects", {})
        out["obj_short"] = max(
            _max_err(objs[k], ref[f"object_pos__{k}"], SHORT + 1) if k in objs else float("inf") for k in names
        )
    return out


def replay_case(ref, physics: str | None = None, jitter: float = 0.0, seed: int = 0) -> dict:
    """`misco_jax.replay` of a case (its actions scaled by 1 + jitter * u where jitter > 0)."""
    from misco_jax.envs.replay import replay

    actions = np.asarray(ref["actions"], np.float64)
    if jitter:
        actions = actions * (1.0 + jitter * np.random.default_rng(seed).uniform(-1, 1, actions.shape))
    kw = {k: tuple(int(x) for x in ref[k]) for k in ("start", "package_offset", "goals") if k in ref.files}
    if physics is not None:
        kw["physics"] = physics
    return replay(str(ref["task"]), ref["body"], actions, **kw)


def task_targets(targets: dict) -> dict:
    """The targets held per task: the medians. A 90th percentile of a task's few cases is their
    maximum, and a share of matching lengths needs the pooled count (one case in 8 is 12.5 %)."""
    return {k: v for k, v in targets.items() if k.endswith("_median")}


def summarize(rows: list[dict], targets: dict, excluded: dict | None = None) -> dict:
    """Medians, 90th percentiles and shares over rows (one dict of statistics per case), the targets
    they miss, and what was left out: `excluded[stat]` holds the case names left out of that statistic."""
    excluded = excluded or {}
    out, missed = {}, []
    stats = sorted({k for r in rows for k in r if k not in ("case", "task", "error")})
    for k in stats:
        vals = np.array([r[k] for r in rows if k in r and r["case"] not in excluded.get(k, ())], float)
        if not vals.size:
            continue
        if k in ("length_match", "below_plane"):
            out[k] = float(vals.mean())
        else:
            out[k + "_median"], out[k + "_p90"] = float(np.median(vals)), float(np.percentile(vals, 90))
    for k, limit in targets.items():
        v = out.get(k)
        if v is not None and (v < limit if k == "length_match" else v > limit):
            missed.append(f"{k} {v:.3g} (target {'>=' if k == 'length_match' else '<='} {limit:g})")
    return {**out, "missed": missed}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m misco_jax.parity", description=__doc__.split("\n\n")[0])
    ap.add_argument("dirs", nargs="+", help="folders of recorded cases (.npz), or case files")
    from misco_jax.sim import PHYSICS

    ap.add_argument("--physics", choices=PHYSICS, default="exact")
    ap.add_argument(
        "--level",
        choices=sorted(LEVELS),
        default=None,
        help="targets to hold (default: strict for exact physics, fast for fast)",
    )
    ap.add_argument("--only", default=None, help="only cases whose file name contains this text")
    ap.add_argument("--limit", type=int, default=None, help="at most this many cases")
    ap.add_argument(
        "--null",
        type=float,
        default=None,
        help="the chaos null's action jitter (default 1e-12 at --level fast, else none)",
    )
    ap.add_argument("--json", default=None, help="write the per-case rows and the summaries here")
    a = ap.parse_args(argv)
    level = a.level or ("strict" if a.physics == "exact" else "fast")
    null = a.null if a.null is not None else (1e-12 if level == "fast" else 0.0)
    files = sorted(f for d in a.dirs for f in ([d] if d.endswith(".npz") else glob.glob(os.path.join(d, "*.npz"))))
    files = [f for f in files if a.only is None or a.only in os.path.basename(f)][: a.limit]
    if not files:
        ap.error(f"no .npz cases in {a.dirs}")
    import misco_jax

    misco_jax.configure(x64=True)
    rows, excluded = [], {}
    for f in files:
        name = os.path.basename(f)
        ref = np.load(f, allow_pickle=True)
        row = {"case": name, "task": str(ref["task"])}
        try:
            row.update(compare(ref, replay_case(ref, a.physics)))
            if null:
                drift = compare(ref, replay_case(ref, "exact", null, zlib.crc32(name.encode())))
                exact = compare(ref, replay_case(ref, "exact"))
                for k in SHORT_STATS:
                    if k in drift and abs(drift[k] - exact[k]) > TIE_DRIFT:
                        excluded.setdefault(k, set()).add(name)
        except Exception as e:  # a case that cannot be replayed is reported and counts as missed
            row["error"] = f"{type(e).__name__}: {e}"
        rows.append(row)
        print(name.ljust(44) + "  ".join(f"{k}={v:.3g}" for k, v in row.items() if isinstance(v, float)), flush=True)
    targets = LEVELS[level]
    pooled = summarize([r for r in rows if "error" not in r], targets, excluded)
    per_task = {}
    for task in sorted({r["task"] for r in rows}):
        task_rows = [r for r in rows if r["task"] == task and "error" not in r]
        per_task[task] = summarize(task_rows, task_targets(targets), excluded)
        print(
            f"{task:24s} "
            + ("met" if not per_task[task]["missed"] else "missed: " + "; ".join(per_task[task]["missed"]))
        )
    errors = [r for r in rows if "error" in r]
    for r in errors:
        print(f"error: {r['case']}: {r['error']}")
    left_out = {k: sorted(v) for k, v in excluded.items()}
    if left_out:
        print("left out as tie-sensitive: " + "; ".join(f"{k} {len(v)}" for k, v in left_out.items()))
    ok = not errors and not pooled["missed"] and not any(t["missed"] for t in per_task.values())
    print(
        f"{len(rows)} cases, {a.physics} physics, {level} targets: "
        + (
            "met"
            if ok
            else "missed: " + "; ".join(pooled["missed"] + [f"{t}" for t, s in per_task.items() if s["missed"]])
        )
    )
    if a.json:
        from misco_jax.io import atomic_write_json

        atomic_write_json(
            a.json,
            {
                "physics": a.physics,
                "level": level,
                "null": null,
                "rows": rows,
                "pooled": pooled,
                "per_task": per_task,
                "left_out": left_out,
                "met": ok,
            },
        )
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())

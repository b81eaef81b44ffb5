"""The fast physics against the exact one over whole episodes (issue "A fast simulator", check 5c).

    python benchmarks/fast_episodes.py [--tasks T ...] [--bodies 8] [--programs 8] [--seed 0]

Per task, `bodies` sampled bodies (EvoGym's sample_robot rules, seeded) times `programs` open-loop
action programs (uniform draws in [0.6, 1.6], each held for 5 steps, and a reset key per program:
Catcher's layout, BidirectionalWalker's goals) give the paired episodes. Each runs to the task's
termination or time limit four ways: exact (E), fast float64 (F), exact with every action jittered
by a uniform draw in +-1e-12 (N, the chaos null) and fast float32 (F32, reported only).

A task passes when
- ratio: the lower end of the 99 % paired-bootstrap interval of
  median|R_F - R_E| / max(median|R_N - R_E|, 1e-6 mean|R_E|) is at most 1.5, and
- mean: the 99 % paired-bootstrap interval of d_F = (mean R_F - mean R_E) / mean|R_E| overlaps
  +-max(2 %, |d_N|).
Pooled over tasks, F's instability-abort rate must be within 1 percentage point of E's. The
two-sample KS statistics D(F, E) and D(N, E) are reported. Rows go to
benchmarks/results/fast_episodes.json, one per task, as each task ends.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import misco_jax  # noqa: E402
from benchmarks.common import commit, machine_name, write_result  # noqa: E402
from benchmarks.contact_hunt import held_actions  # noqa: E402
from misco_jax.bodies import sample_robot  # noqa: E402

JITTER = 1e-12
RATIO_LIMIT, MEAN_FLOOR, ABORT_PP = 1.5, 0.02, 1.0
BOOT, LEVEL = 2000, 0.99


def episode_program(env):
    """(return, aborted, steps) of one open-loop episode per batch row, stopped at termination."""

    def one(params, actions, key):
        _, state = env.reset(key, params)

        def step(carry, action):
            st, ret, done, aborted, n = carry
            _, st2, r, term, info = env.step_no_reset(st, action, params)
            live = ~done
            ret = ret + jnp.where(live, r.astype(jnp.float64), 0.0)
            aborted = aborted | (live & info["unstable"])
            n = n + live
            st = jax.tree.map(lambda a, b: jnp.where(live, b, a), st, st2)
            return (st, ret, done | term, aborted, n), None

        init = (state, jnp.float64(0.0), jnp.array(False), jnp.array(False), jnp.int32(0))
        _, ret, _, aborted, n = jax.lax.scan(step, init, actions)[0]
        return ret, aborted, n

    return jax.jit(jax.vmap(one, in_axes=(env.batch_axes(), 0, 0)))


def run_way(task, physics, precision, bodies, actions, keys):
    env = misco_jax.make(task, physics=physics, precision=precision)
    params = env.make_batch_params(bodies)
    t0 = time.perf_counter()
    with jax.enable_x64(True):
        out = episode_program(env)(params, jnp.asarray(actions, env.dtype), keys)
        ret, aborted, n = (np.asarray(x) for x in out)
    return ret.astype(np.float64), aborted, n, time.perf_counter() - t0


def ks(a, b) -> float:
    """Two-sample Kolmogorov-Smirnov statistic."""
    grid = np.sort(np.concatenate([a, b]))
    fa = np.searchsorted(np.sort(a), grid, side="right") / a.size
    fb = np.searchsorted(np.sort(b), grid, side="right") / b.size
    return float(np.max(np.abs(fa - fb)))


def task_stats(e, f, nl, rng) -> dict:
    """The 5c statistics of one task's paired returns (E, F, N), with paired-bootstrap intervals."""

    def ratio(idx):
        scale = max(np.median(np.abs(nl[idx] - e[idx])), 1e-6 * np.mean(np.abs(e[idx])))
        return np.median(np.abs(f[idx] - e[idx])) / scale if scale > 0 else 0.0

    def rel(x, idx):
        denom = np.mean(np.abs(e[idx]))
        return (np.mean(x[idx]) - np.mean(e[idx])) / denom if denom > 0 else 0.0

    n = e.size
    idx = rng.integers(0, n, size=(BOOT, n))
    all_ = np.arange(n)
    ratios = np.array([ratio(i) for i in idx])
    d_f = np.array([rel(f, i) for i in idx])
    q = ((1 - LEVEL) / 2, 1 - (1 - LEVEL) / 2)
    r_lo, r_hi = np.quantile(ratios, q)
    f_lo, f_hi = np.quantile(d_f, q)
    d_n = rel(nl, all_)
    band = max(MEAN_FLOOR, abs(d_n))
    return {
        "ratio": float(ratio(all_)),
        "ratio_ci99": [float(r_lo), float(r_hi)],
        "ratio_ok": bool(r_lo <= RATIO_LIMIT),
        "d_F": float(rel(f, all_)),
        "d_F_ci99": [float(f_lo), float(f_hi)],
        "d_N": float(d_n),
        "band": band,
        "mean_ok": bool(f_lo <= band and f_hi >= -band),
        "median_abs_FE": float(np.median(np.abs(f - e))),
        "median_abs_NE": float(np.median(np.abs(nl - e))),
        "ks_FE": ks(f, e),
        "ks_NE": ks(nl, e),
        "mean_R_E": float(np.mean(e)),
    }


def main(argv=None) -> dict:
    misco_jax.configure(x64=True)
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--tasks", nargs="*", default=list(misco_jax.TASKS))
    ap.add_argument("--bodies", type=int, default=8)
    ap.add_argument("--programs", type=int, default=8)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-float32", action="store_true", help="skip the reported-only float32 way")
    ap.add_argument("--no-record", action="store_true")
    args = ap.parse_args(argv)
    rows = []
    for ti, task in enumerate(args.tasks):
        t0 = time.perf_counter()
        rng = np.random.default_rng([args.seed, ti])
        steps = misco_jax.make(task).max_steps
        bodies = [sample_robot(rng) for _ in range(args.bodies)]
        width = misco_jax.make(task).action_size
        progs = [held_actions(rng, steps, width) for _ in range(args.programs)]
        keys = jax.random.split(jax.random.PRNGKey(args.seed), args.programs)
        # episode k = body k // programs under program k % programs; actions beyond a body's actuators are padding
        ep_bodies = [b for b in bodies for _ in progs]
        ep_actions = np.stack([p for _ in bodies for p in progs])
        ep_keys = jnp.concatenate([keys] * len(bodies))
        jitter = ep_actions + rng.uniform(-JITTER, JITTER, size=ep_actions.shape)
        n_ep = len(ep_bodies)
        # E and N share one exact program of twice the batch
        r_en, a_en, s_en, t_exact = run_way(
            task,
            "exact",
            "float64",
            ep_bodies * 2,
            np.concatenate([ep_actions, jitter]),
            jnp.concatenate([ep_keys, ep_keys]),
        )
        e, nl = r_en[:n_ep], r_en[n_ep:]
        f, a_f, _, t_fast = run_way(task, "fast", "float64", ep_bodies, ep_actions, ep_keys)
        row = {
            "task": task,
            "episodes": n_ep,
            "bodies": args.bodies,
            "programs": args.programs,
            "seed": args.seed,
            "max_steps": steps,
            "mean_steps_E": float(s_en[:n_ep].mean()),
            "aborts_E": int(a_en[:n_ep].sum()),
            "aborts_N": int(a_en[n_ep:].sum()),
            "aborts_F": int(a_f.sum()),
        }
        row.update(task_stats(e, f, nl, np.random.default_rng([args.seed, ti, 1])))
        if not args.no_float32:
            f32, a_32, _, _ = run_way(task, "fast", "float32", ep_bodies, ep_actions, ep_keys)
            s32 = task_stats(e, f32, nl, np.random.default_rng([args.seed, ti, 2]))
            row["float32"] = {
                k: s32[k] for k in ("ratio", "ratio_ci99", "ratio_ok", "d_F", "d_F_ci99", "mean_ok", "ks_FE")
            } | {"aborts": int(a_32.sum())}
        row.update(
            seconds=round(time.perf_counter() - t0, 1),
            seconds_exact=round(t_exact, 1),
            seconds_fast=round(t_fast, 1),
            machine=machine_name(),
            commit=commit(),
            command="python benchmarks/fast_episodes.py " + " ".join(argv if argv is not None else sys.argv[1:]),
        )
        rows.append(row)
        ok = row["ratio_ok"] and row["mean_ok"]
        print(
            f"{task:22s} {'ok  ' if ok else 'FAIL'} ratio {row['ratio']:.3g} ci [{row['ratio_ci99'][0]:.3g}, "
            f"{row['ratio_ci99'][1]:.3g}]  d_F {row['d_F']:+.2e} ci [{row['d_F_ci99'][0]:+.2e}, "
            f"{row['d_F_ci99'][1]:+.2e}] band {row['band']:.3g}  KS F {row['ks_FE']:.3f} N {row['ks_NE']:.3f}  "
            f"aborts E/N/F {row['aborts_E']}/{row['aborts_N']}/{row['aborts_F']}"
            + (f"  f32 ratio {row['float32']['ratio']:.3g} d {row['float32']['d_F']:+.2e}" if "float32" in row else "")
            + f"  {row['seconds']:.0f}s",
            flush=True,
        )
        if not args.no_record:
            write_result("fast_episodes", row, ("task", "seed", "bodies", "programs"))
    total = sum(r["episodes"] for r in rows)
    abort_pp = 100 * (sum(r["aborts_F"] for r in rows) - sum(r["aborts_E"] for r in rows)) / max(total, 1)
    summary = {
        "tasks": len(rows),
        "episodes": total,
        "abort_rate_diff_pp": abort_pp,
        "abort_ok": abs(abort_pp) <= ABORT_PP,
        "tasks_failed": [r["task"] for r in rows if not (r["ratio_ok"] and r["mean_ok"])],
    }
    print(summary)
    return summary


if __name__ == "__main__":
    main()

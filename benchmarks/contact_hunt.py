"""Hunt for contact-buffer overflows: sampled bodies, full episodes of held random actions, every substep.

    python benchmarks/contact_hunt.py                      # 108 bodies: 36 on Jumper-v0, 9 on each other task
    python benchmarks/contact_hunt.py --bodies 6 --steps 40 --no-record    # a quick sample (the suite's)

Bodies come from EvoGym's `sample_robot` rules (seeded). Each body gets uniform random actions in
[0.6, 1.6], each held for 5 steps (the reference runs' `hold` mode), for the task's whole episode
length (max_steps; no early termination here, so every substep a body could reach is visited).

For every substep the script records what contact needed (`misco_jax.sim.physics.contact_demand`:
directed cell pairs, corner hits and the widest cell box in voxels) against what the contact narrow
phase holds: one chunk of `Capacity.pairs` pairs and `contacts` hits (a substep past it runs more
chunks, with the same results), and the terrain window (a cell box spanning more than `window - 2`
voxels would raise `info["contact_overflow"]`; nothing else can). It also replays every body with
`misco_jax.replay` (which stops at
EvoGym's termination) and counts the replays that raise: there must be none. With --json the last
line is one JSON object; rows are merged into benchmarks/results/contact_hunt.json."""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import misco_jax  # noqa: E402
from benchmarks.common import commit, machine_name, write_result  # noqa: E402
from misco_jax.sim import physics  # noqa: E402
from misco_jax.bodies import sample_robot  # noqa: E402

HOLD = 5


def held_actions(rng: np.random.Generator, steps: int, n_act: int) -> np.ndarray:
    draws = rng.uniform(0.6, 1.6, size=(-(-steps // HOLD), n_act))
    return np.repeat(draws, HOLD, axis=0)[:steps]


def demand_program(env):
    """Per body: the maximum over every substep of (pairs, hits, span), and whether any substep
    needed more than one contact chunk, or spanned more voxels than the terrain window holds."""
    cap = env.capacity

    def one_body(params, actions):
        _, state = env.reset_to_layout(0, params)
        body, terrain = params.body, params.terrain

        def env_step(carry, action):
            sim, stats = carry
            targets = physics.actuation_targets(action, body)

            def sub(c, _):
                st, aborted, stats = c
                pairs, hits, span = physics.contact_demand(st.pos, st.fd_vel, body, terrain, 0, cap)
                new, unstable, overflow = physics.substep(st, targets, body, terrain, 0, cap)
                live = ~aborted
                stats = dict(
                    pairs=jnp.maximum(stats["pairs"], jnp.where(live, pairs, 0)),
                    hits=jnp.maximum(stats["hits"], jnp.where(live, hits, 0)),
                    span=jnp.maximum(stats["span"], jnp.where(live, span, 0)),
                    past_chunk=stats["past_chunk"] + (live & ((pairs > cap.pairs) | (hits > cap.contacts))),
                    past_window=stats["past_window"] + (live & (span > cap.window - 2)),
                    overflow=stats["overflow"] | (live & overflow),
                    substeps=stats["substeps"] + live,
                )
                keep = aborted | unstable
                st = jax.tree.map(lambda o, n: jnp.where(keep, o, n), st, new)
                return (st, keep, stats), None

            (sim2, aborted, stats), _ = jax.lax.scan(sub, (sim, jnp.array(False), stats), None, length=physics.SUBSTEPS)
            sim2 = jax.tree.map(lambda o, n: jnp.where(aborted, o, n), sim, sim2)
            return (sim2, stats), None

        zero = jnp.int32(0)
        stats = dict(
            pairs=zero,
            hits=zero,
            span=zero,
            past_chunk=zero,
            past_window=zero,
            overflow=jnp.array(False),
            substeps=zero,
        )
        (_, stats), _ = jax.lax.scan(env_step, (state.sim, stats), actions)
        return stats

    return jax.jit(jax.vmap(one_body, in_axes=(env.batch_axes(), 0)))


def fast_program(env):
    """Per body, in the fast physics: whether any env step raised the window flag or aborted, and
    whether every state stayed finite (its contact has no buffer: the chunks loop until done)."""

    def one_body(params, actions):
        _, state = env.reset_to_layout(0, params)

        def step(carry, action):
            st, flags = carry
            _, st, _, _, info = env.step_no_reset(st, action, params)
            flags = dict(
                overflow=flags["overflow"] | info["contact_overflow"],
                unstable=flags["unstable"] + info["unstable"],
                finite=flags["finite"] & jnp.all(jnp.isfinite(st.sim.pos)),
            )
            return (st, flags), None

        flags = dict(overflow=jnp.array(False), unstable=jnp.int32(0), finite=jnp.array(True))
        return jax.lax.scan(step, (state, flags), actions)[0][1]

    return jax.jit(jax.vmap(one_body, in_axes=(env.batch_axes(), 0)))


def hunt(task: str, bodies, actions, physics_name: str = "exact") -> dict:
    env = misco_jax.make(task, physics=physics_name)
    params = env.make_batch_params(bodies)
    padded = np.ones((len(bodies), actions[0].shape[0], env.action_size))
    for i, a in enumerate(actions):
        padded[i, :, : a.shape[1]] = a
    raised = []
    for i, (b, a) in enumerate(zip(bodies, actions)):
        try:
            misco_jax.replay(task, b, a, physics=physics_name)
        except Exception as e:  # any failure counts, and is shown
            raised.append(f"{i}: {type(e).__name__}: {e}")
    if physics_name == "fast":
        with jax.enable_x64(True):
            flags = jax.tree.map(np.asarray, fast_program(env)(params, jnp.asarray(padded)))
        return {
            "task": task,
            "physics": "fast",
            "bodies": len(bodies),
            "steps": int(actions[0].shape[0]),
            "overflow": int(flags["overflow"].sum()),
            "unstable_steps": int(flags["unstable"].sum()),
            "non_finite": int((~flags["finite"]).sum()),
            "replay_raised": len(raised),
            "raised": raised[:5],
        }
    with jax.enable_x64(True):
        stats = jax.tree.map(np.asarray, demand_program(env)(params, jnp.asarray(padded)))
    cap = env.capacity
    return {
        "task": task,
        "physics": "exact",
        "bodies": len(bodies),
        "steps": int(actions[0].shape[0]),
        "substeps": int(stats["substeps"].sum()),
        "max_pairs": int(stats["pairs"].max()),
        "max_hits": int(stats["hits"].max()),
        "max_span": int(stats["span"].max()),
        "substeps_past_one_chunk": int(stats["past_chunk"].sum()),
        "substeps_past_window": int(stats["past_window"].sum()),
        "overflow": int(stats["overflow"].sum()),
        "replay_raised": len(raised),
        "raised": raised[:5],
        "capacity": {"pairs": cap.pairs, "contacts": cap.contacts, "window": cap.window},
    }


def main(argv=None) -> dict:
    misco_jax.configure(x64=True)  # the command line's options (here, not at import: tests import this module)
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--bodies", type=int, default=108, help="bodies in all; a third on Jumper-v0")
    ap.add_argument("--tasks", nargs="*", default=list(misco_jax.TASKS))
    ap.add_argument("--steps", type=int, default=None, help="env steps per body (default: the task's max_steps)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--physics",
        choices=("exact", "fast"),
        default="exact",
        help="exact: every substep's contact demand too; fast: the fast physics' flags and replays",
    )
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--no-record", action="store_true")
    args = ap.parse_args(argv)
    if args.bodies < 1:
        ap.error("--bodies must be at least 1")
    others = [t for t in args.tasks if t != "Jumper-v0"]
    jumper = 0 if "Jumper-v0" not in args.tasks else (args.bodies // 3 if others else args.bodies)
    counts = {"Jumper-v0": jumper} if jumper else {}
    rest = args.bodies - jumper
    for i, t in enumerate(others):
        counts[t] = rest // len(others) + (i < rest % len(others))
    rng = np.random.default_rng(args.seed)
    rows, t0 = [], time.perf_counter()
    for task, n in counts.items():
        if n == 0:
            continue
        steps = args.steps or misco_jax.make(task).max_steps
        bodies = [sample_robot(rng) for _ in range(n)]
        actions = [held_actions(rng, steps, int(np.isin(b, (3, 4)).sum())) for b in bodies]
        row = hunt(task, bodies, actions, args.physics)
        rows.append(row)
        if args.physics == "fast":
            print(
                f"{task:18s} bodies {row['bodies']:3d}  overflow {row['overflow']}  unstable steps "
                f"{row['unstable_steps']}  non-finite {row['non_finite']}  replay raised {row['replay_raised']}",
                flush=True,
            )
            for msg in row["raised"]:
                print("   ", msg)
            continue
        print(
            f"{task:18s} bodies {row['bodies']:3d}  substeps {row['substeps']:9d}  max pairs {row['max_pairs']:4d}  "
            f"hits {row['max_hits']:4d}  span {row['max_span']}  past one chunk {row['substeps_past_one_chunk']:6d}  "
            f"past window {row['substeps_past_window']}  overflow {row['overflow']}  "
            f"replay raised {row['replay_raised']}",
            flush=True,
        )
        for msg in row["raised"]:
            print("   ", msg)
    if args.physics == "fast":
        summary = {
            "physics": "fast",
            "bodies": sum(r["bodies"] for r in rows),
            "tasks": len(rows),
            "seed": args.seed,
            "overflow": sum(r["overflow"] for r in rows),
            "non_finite": sum(r["non_finite"] for r in rows),
            "unstable_steps": sum(r["unstable_steps"] for r in rows),
            "replay_raised": sum(r["replay_raised"] for r in rows),
            "seconds": round(time.perf_counter() - t0, 1),
            "machine": machine_name(),
            "commit": commit(),
            "rows": rows,
        }
        if not args.no_record:
            write_result("contact_hunt", summary, ("machine", "bodies", "seed", "physics"))
        if args.json:
            print(json.dumps(summary))
        return summary
    summary = {
        "bodies": sum(r["bodies"] for r in rows),
        "tasks": len(rows),
        "seed": args.seed,
        "substeps": sum(r["substeps"] for r in rows),
        "substeps_past_one_chunk": sum(r["substeps_past_one_chunk"] for r in rows),
        "substeps_past_window": sum(r["substeps_past_window"] for r in rows),
        "overflow": sum(r["overflow"] for r in rows),
        "replay_raised": sum(r["replay_raised"] for r in rows),
        "max_pairs": max(r["max_pairs"] for r in rows),
        "max_hits": max(r["max_hits"] for r in rows),
        "max_span": max(r["max_span"] for r in rows),
        "seconds": round(time.perf_counter() - t0, 1),
        "machine": machine_name(),
        "rows": rows,
    }
    if not args.no_record:
        write_result("contact_hunt", summary, ("machine", "bodies", "seed"))
    if args.json:
        print(json.dumps(summary))
    return summary


if __name__ == "__main__":
    main()

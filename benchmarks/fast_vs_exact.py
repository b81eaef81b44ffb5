"""The fast physics against the exact one, one substep from identical states (issue "A fast
simulator", check 5a).

    python benchmarks/fast_vs_exact.py CASE_DIR [CASE_DIR ...] [--states-per-case 6] [--seed 0]

For every recorded case (.npz: task, body, actions; tests/data/parity holds a few), the exact env is
run open loop over the recorded actions, and states are taken at steps drawn uniformly from 1..T-1
with a fixed seed. From each state both physics take one 1e-4 s substep under the next action; the
report gives max |dx| and max |dv| per task and over all states. A state is a tie when the margin of
some predicate that decides a contact pair or a clamp, divided by the voxel size (0.1), is below
1e-12: a box-overlap test between moving cells or against the terrain cells of their window, the
ground plane y < 0, or the global and rigid clamps' strain thresholds (times the rest length); cells
that share a point (also a mixed object's fixed and moving cells) overlap by construction and are
not ties. Ties
are reported as a share and left out of the maxima. Outside ties, a missed or extra contact pair or
another chosen edge moves a point by about 1e-4 in one substep (a 1e4 penalty force), so
dx <= 1e-12 also says the hit sets and edges agree. Results go to benchmarks/results/fast_vs_exact.json.
"""

from __future__ import annotations

import argparse
import functools
import glob
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import misco_jax  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from benchmarks.common import commit, machine_name, write_result  # noqa: E402
from misco_jax.sim import fast, physics  # noqa: E402
from misco_jax.sim.physics import GLOBAL_MAX, GLOBAL_MIN, RIGID_MAX, RIGID_MIN  # noqa: E402

TIE = 1e-12  # a predicate margin below TIE * 0.1 sim units decides nothing reproducible
DX, DV = 1e-12, 1e-8  # the targets for non-tie states


def exact_states(env, params, actions, layout):
    """Every exact env state of an open-loop run from reset (the state after each step)."""
    _, state = env.reset_to_layout(layout, params)

    def keep(st, a):
        st = env.step_no_reset(st, a, params)[1]
        return st, st

    return jax.lax.scan(keep, state, actions)[1]


def substep_pair(env, state, action, params):
    """One substep from `state` in each physics: (exact's SimState, fast's SimState)."""
    targets = physics.actuation_targets(action, params.body)
    ex, _, _ = physics.substep(state.sim, targets, params.body, params.terrain, state.layout, env.capacity)
    fa, _, _ = fast.env_substeps(
        state.sim, action, params.body, params.terrain, state.layout, env.lattice, env.capacity, substeps=1
    )
    return ex, fa


def _programs(task: str):
    exact = misco_jax.make(task, physics="exact")
    states = functools.partial(exact_states, exact)
    one_substep = functools.partial(substep_pair, exact)

    def margin(state, action, params):
        """The smallest predicate margin of the state (sim units)."""
        body, terrain = params.body, params.terrain
        pos = state.sim.pos
        corners = pos[body.cell_points]
        lo, hi = corners.min(axis=1), corners.max(axis=1)
        surf = body.cell_surface
        gaps = jnp.minimum(jnp.abs(lo[:, None] - hi[None]), jnp.abs(hi[:, None] - lo[None]))  # (Cd, Cd, 2)
        # cells sharing a point overlap by construction (the same coordinates in both physics)
        shares = jnp.any(body.cell_shared, axis=1)
        pair = surf[:, None] & surf[None] & ~(shares | shares.T) & ~jnp.eye(surf.shape[0], dtype=bool)
        m_dd = jnp.min(jnp.where(pair[..., None], gaps, jnp.inf))
        t_lo, t_hi = terrain.cell_lo[state.layout], terrain.cell_hi[state.layout]
        tg = jnp.minimum(jnp.abs(lo[:, None] - t_hi[None]), jnp.abs(hi[:, None] - t_lo[None]))  # (Cd, Ct, 2)
        near = jnp.all((lo[:, None] <= t_hi[None] + 0.2) & (hi[:, None] >= t_lo[None] - 0.2), axis=-1)
        # a mixed object's fixed cells share corners with its moving cells (BridgeWalker-v0's bridge)
        joined = jnp.any(body.cell_points[:, :, None, None] == terrain.cell_ids[None, None], axis=(1, 3))
        m_ds = jnp.min(jnp.where((near & surf[:, None] & ~joined)[..., None], tg, jnp.inf))
        m_ground = jnp.min(jnp.where(body.point_mobile, jnp.abs(pos[:, 1]), jnp.inf))
        a, b = body.edge_points[:, 0], body.edge_points[:, 1]
        length = jnp.sqrt(jnp.sum((pos[a] - pos[b]) ** 2, axis=-1))
        rest = body.edge_rest
        clamp = jnp.minimum(jnp.abs(length - GLOBAL_MAX * rest), jnp.abs(length - GLOBAL_MIN * rest))
        rigid = jnp.minimum(jnp.abs(length - RIGID_MAX * 0.1), jnp.abs(length - RIGID_MIN * 0.1))
        m_clamp = jnp.min(jnp.where(body.edge_mask, jnp.minimum(clamp, rigid), jnp.inf))
        return jnp.min(jnp.stack([m_dd, m_ds, m_ground, m_clamp]))

    batched = jax.vmap(lambda s, a, p: (one_substep(s, a, p), margin(s, a, p)), in_axes=(0, 0, None))
    return exact, jax.jit(states), jax.jit(batched)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("dirs", nargs="+", help="folders of recorded cases (.npz)")
    ap.add_argument("--states-per-case", type=int, default=6)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-record", action="store_true")
    a = ap.parse_args(argv)
    misco_jax.configure(x64=True)  # before any JAX computation: float64 host code, XLA-CPU flags
    if a.states_per_case <= 0:
        ap.error("--states-per-case must be positive")
    files = sorted(f for d in a.dirs for f in glob.glob(os.path.join(d, "*.npz")))
    if not files:
        ap.error(f"no .npz cases in {a.dirs}")
    rng = np.random.default_rng(a.seed)
    by_task: dict = {}
    for f in files:
        ref = np.load(f, allow_pickle=True)
        by_task.setdefault(str(ref["task"]), []).append((os.path.basename(f), ref))
    t0 = time.time()
    per_task, all_dx, all_dv, n_states, n_ties = {}, [], [], 0, 0
    for task, cases in sorted(by_task.items()):
        env, states, one = _programs(task)
        dxs, dvs, ties = [], [], 0
        for name, ref in cases:
            kw = {}
            if "goals" in ref.files:
                kw["goals"] = ref["goals"]
            params = env.make_params(ref["body"])
            acts = np.asarray(ref["actions"], np.float64)
            T = acts.shape[0]
            n = int(params.body.n_actuators)
            padded = np.ones((T, env.action_size))
            padded[:, :n] = acts
            layout = int(env.draw_layout(jax.random.PRNGKey(0)))
            if "package_offset" in ref.files:
                from misco_jax.envs.env import layout_for_offset

                layout = layout_for_offset(env, ref["package_offset"])
            with jax.enable_x64(True):
                traj = states(params, jnp.asarray(padded), layout)
                steps = np.sort(rng.integers(1, T, size=a.states_per_case))  # the state after step k
                sub = jax.tree.map(lambda x: x[steps - 1], traj)
                nxt = jnp.asarray(padded[np.minimum(steps, T - 1)])
                (ex, fa), margin = one(sub, nxt, params)
            dx = np.abs(np.asarray(ex.pos) - np.asarray(fa.pos)).max(axis=(1, 2))
            dv = np.abs(np.asarray(ex.vel) - np.asarray(fa.vel)).max(axis=(1, 2))
            tie = np.asarray(margin) / 0.1 < TIE
            ties += int(tie.sum())
            dxs += list(dx[~tie])
            dvs += list(dv[~tie])
        n_states += len(cases) * a.states_per_case
        n_ties += ties
        per_task[task] = {
            "states": len(cases) * a.states_per_case,
            "ties": ties,
            "max_dx": float(max(dxs, default=0.0)),
            "max_dv": float(max(dvs, default=0.0)),
            "met": bool(max(dxs, default=0.0) <= DX and max(dvs, default=0.0) <= DV),
        }
        all_dx += dxs
        all_dv += dvs
        r = per_task[task]
        print(
            f"{task:24s} states {r['states']:4d} ties {ties:3d} max dx {r['max_dx']:.2e} max dv {r['max_dv']:.2e}"
            f" {'met' if r['met'] else 'MISSED'}",
            flush=True,
        )
    row = {
        "check": "5a one substep",
        "dirs": a.dirs,
        "states": n_states,
        "tie_share": n_ties / max(n_states, 1),
        "max_dx": float(max(all_dx, default=0.0)),
        "max_dv": float(max(all_dv, default=0.0)),
        "targets": {"dx": DX, "dv": DV},
        "per_task": per_task,
        "met": all(r["met"] for r in per_task.values()),
        "seconds": time.time() - t0,
        "machine": machine_name(),
        "commit": commit(),
        "command": " ".join(["python", "benchmarks/fast_vs_exact.py"] + list(argv or sys.argv[1:])),
    }
    print(
        f"{n_states} states, {n_ties} ties ({100 * row['tie_share']:.1f} %), max dx {row['max_dx']:.2e}, "
        f"max dv {row['max_dv']:.2e}: {'met' if row['met'] else 'MISSED'}"
    )
    if not a.no_record:
        write_result("fast_vs_exact", row, key=("check", "machine"))
    return row


if __name__ == "__main__":
    main()

"""Where the simulator's time goes: env steps/s with parts of the substep switched off (ablation).

    python benchmarks/sim_profile.py --task Walker-v0 --batch 100

Each variant replaces one piece of `misco_jax.sim.physics` by a no-op, recompiles and times the
same batched rollout as sim_throughput.py, on one device. The variants are not physics; they only
show what each piece costs: "no narrow phase" keeps the contact candidates (boxes, reach filter,
terrain window) and drops the chunk loop, so the two contact variants split contact into its stages.
Results are merged into benchmarks/results/sim_profile.json.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import misco_jax  # noqa: E402

misco_jax.configure(x64=True)  # before any JAX computation: float64 host code, XLA-CPU flags
import jax.numpy as jnp  # noqa: E402

from benchmarks.common import machine_name, write_result  # noqa: E402
from benchmarks.sim_throughput import DEFAULT_BODY, prepare_misco  # noqa: E402
from misco_jax.sim import physics  # noqa: E402


def _no_contact(pos, fd_vel, body, terrain, layout, capacity):
    cd = body.cell_points.shape[0]
    return jnp.zeros_like(pos), jnp.zeros((cd, cd), bool), jnp.array(False)


def _no_narrow_phase(pos, fd_vel, body, terrain, layout, capacity):
    """The candidates (boxes, reach filter, terrain window) without the narrow phase: kept alive by a
    zero-weighted sum so that XLA cannot drop them."""
    c = physics._contact_inputs(pos, body, terrain, layout)
    ds, _, spill = physics.window_candidates(
        c["lo"], c["hi"], c["surf"], c["occ"], c["t_lo"], c["t_hi"], capacity.window
    )
    alive = jnp.sum(ds) + jnp.sum(c["dd_mask"]) + jnp.sum(c["cell_corners"])
    return jnp.zeros_like(pos) + 0 * alive, c["overlap"], spill


_SAME = {"_global_clamp": lambda p, b: p, "_rigid_clamp": lambda p, b: p}
VARIANTS = {
    "full": {},
    "no narrow phase": {"contact_forces": _no_narrow_phase},
    "no object contact": {"contact_forces": _no_contact},
    "no length clamps": dict(_SAME),
    "no rigid clamp": {"_rigid_clamp": _SAME["_rigid_clamp"]},
    "no contact, no clamps": {"contact_forces": _no_contact, **_SAME},
}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--task", default="Walker-v0")
    ap.add_argument("--batch", type=int, default=100)
    ap.add_argument("--steps", type=int, default=50)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument(
        "--sampled",
        type=int,
        default=0,
        help="use N bodies from EvoGym's sampler (seed 0), cycled over the batch, instead of the default Walker body",
    )
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    bodies = [DEFAULT_BODY]
    if a.sampled:
        import numpy as np
        from misco_jax.bodies import sample_robot

        rng = np.random.default_rng(0)
        bodies = [sample_robot(rng).tolist() for _ in range(a.sampled)]
    rows, us = {}, {}
    for name, patch in VARIANTS.items():
        saved = {k: getattr(physics, k) for k in patch}
        for k, v in patch.items():
            setattr(physics, k, v)
        try:
            _, measure = prepare_misco(a.task, a.batch, "float64", bodies, a.steps, 0, physics="exact")
            rows[name] = statistics.median(n / t for t, n in (measure() for _ in range(a.repeats)))
        finally:
            for k, v in saved.items():
                setattr(physics, k, v)
        us[name] = 1e6 / rows[name] / physics.SUBSTEPS
        print(
            f"{name:22s} {rows[name]:8.0f} env steps/s  {us[name]:6.2f} us per env substep", file=sys.stderr, flush=True
        )
    full = rows["full"]
    share = {f"share_{k.replace(' ', '_').replace(',', '')}": 1 - full / v for k, v in rows.items() if k != "full"}
    row = {
        "task": a.task,
        "batch": a.batch,
        "bodies": f"sampled {a.sampled}" if a.sampled else "default",
        "machine": machine_name(),
        "devices": 1,
        "env_steps_per_s": rows,
        "us_per_env_substep": us,
        **share,
    }
    write_result("sim_profile", row, key=("machine", "task", "batch", "bodies"))
    if a.json:
        print(json.dumps(row))
    return row


if __name__ == "__main__":
    main()

"""Wall time and env steps per second of population PPO training (simulation included).

    python benchmarks/ppo_population.py --task Walker-v0 --population 1 5 25 --updates 50 --json

The population is N bodies drawn with EvoGym's sampler rules from seed 0, trained with MISCO's PPO
settings (4 envs x 128 steps per update) for --updates updates. Compile time is measured ahead of
time and not counted in `seconds`. From the measured seconds per update, the paper's budget (1,001
updates per body) and a MISCO generation (3 tasks x 25 bodies x 1,001 updates) are extrapolated and
labelled so. --baseline sb3 also trains bodies of the same population with the real EvoGym and
stable-baselines3 (development only) in this process, and reports the ratio. With --json the last
line on stdout is one JSON object for the last population: env_steps_per_s, seconds, compile_s, and
(in this process) cpu_percent, the process's CPU time over the timed wall time ((user + system) / wall).
Results merge into benchmarks/results/ppo_population.json (keyed by machine, task, population, updates,
devices).

By default the population is split over every device (on a CPU, one XLA host device per core, in this
one process: misco_jax.sharding, `shard_map` over a 'bodies' axis); --devices N uses the first N. A
population that does not split evenly is padded with a copy of its first body, trained but not counted.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import misco_jax  # noqa: E402
from misco_jax.runtime import available_cores  # noqa: E402

# before any JAX computation: one host device per core, float64 host code, XLA-CPU flags
misco_jax.configure(host_devices=available_cores(), x64=True)
import jax  # noqa: E402
import numpy as np  # noqa: E402

from benchmarks.common import machine_name, write_result  # noqa: E402
from misco_jax.rl.config import PPOConfig  # noqa: E402
from misco_jax.rl.ppo import prepare  # noqa: E402
from misco_jax.bodies import sample_robot  # noqa: E402

PAPER_UPDATES = 1001


def population(n: int, seed: int = 0) -> list:
    rng = np.random.default_rng(seed)
    return [sample_robot(rng) for _ in range(n)]


def time_misco(task: str, bodies: list, updates: int, devices: int) -> dict:
    from misco_jax.sharding import body_mesh

    env = misco_jax.make(task)
    config = PPOConfig(num_updates=updates)
    mesh = body_mesh(jax.devices()[:devices]) if devices > 1 else None
    trainer, args = prepare(jax.random.PRNGKey(0), env, bodies, config, mesh=mesh)
    compile_s = trainer.compile(*args)
    cpu0, t0 = os.times(), time.perf_counter()
    result = trainer.run(*args)
    jax.block_until_ready(result.fitness)
    seconds, cpu1 = time.perf_counter() - t0, os.times()
    steps = config.env_steps * len(bodies)
    # this process's CPU time (every thread) over the timed wall time: 200 % keeps both cores of a 2-core CPU busy
    cpu_percent = 100.0 * ((cpu1.user - cpu0.user) + (cpu1.system - cpu0.system)) / seconds
    return {
        "seconds": seconds,
        "compile_s": compile_s,
        "env_steps": steps,
        "env_steps_per_s": steps / seconds,
        "cpu_percent": cpu_percent,
        "devices": devices,
        "fitness_median": float(np.median(result.fitness)),
        "contact_overflow": int(np.sum(result.metrics["contact_overflow"])),
    }


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", default="Walker-v0")
    p.add_argument("--population", type=int, nargs="+", default=[1, 5, 25])
    p.add_argument("--updates", type=int, default=50)
    p.add_argument("--baseline", choices=["none", "sb3"], default="none")
    p.add_argument("--baseline-bodies", type=int, default=2, help="bodies of the population timed with SB3")
    p.add_argument("--baseline-updates", type=int, default=10)
    p.add_argument(
        "--devices",
        type=int,
        default=None,
        help="split the population over the first N devices (default: every device; on a CPU one host device per core)",
    )
    p.add_argument("--json", action="store_true")
    p.add_argument("--no-record", action="store_true")
    args = p.parse_args(argv)
    devices = len(jax.devices()) if args.devices is None else args.devices
    if any(n <= 0 for n in args.population) or args.updates <= 0 or not 1 <= devices <= len(jax.devices()):
        p.error(f"--population and --updates must be positive, --devices between 1 and {len(jax.devices())}")
    machine = machine_name()
    row = {}
    for n in args.population:
        bodies = population(n)
        m = time_misco(args.task, bodies, args.updates, devices)
        per_update = m["seconds"] / args.updates
        row = {
            "machine": machine,
            "device": jax.devices()[0].platform,
            "task": args.task,
            "population": n,
            "updates": args.updates,
            **m,
            "extrapolated_paper_budget_s": per_update * PAPER_UPDATES,
            "extrapolated_generation_3x25_s": (per_update * PAPER_UPDATES * 3 * 25 / n),
            "extrapolation_note": "linear in updates from the measured run; the generation figure scales "
            "this population to 3 tasks x 25 bodies assuming the same per-body cost",
        }
        if args.baseline == "sb3":
            from benchmarks.sb3_baseline import train_sb3

            runs = [train_sb3(args.task, b, args.baseline_updates) for b in bodies[: args.baseline_bodies]]
            rate = sum(r["env_steps"] for r in runs) / sum(r["seconds"] for r in runs)
            row.update(
                sb3_env_steps_per_s=rate,
                sb3_bodies=len(runs),
                sb3_updates=args.baseline_updates,
                ratio_to_sb3=m["env_steps_per_s"] / rate,
            )
        print(
            f"{args.task} population {n}: {m['env_steps_per_s']:.0f} env steps/s, {m['seconds']:.1f} s for "
            f"{args.updates} updates (compile {m['compile_s']:.1f} s)"
            + (
                f"; EvoGym+SB3 {row['sb3_env_steps_per_s']:.0f}/s, ratio {row['ratio_to_sb3']:.2f}"
                if "sb3_env_steps_per_s" in row
                else ""
            ),
            file=sys.stderr,
        )
        if not args.no_record:
            write_result("ppo_population", row, ("machine", "task", "population", "updates", "devices"))
    if args.json:
        print(json.dumps({k: row[k] for k in ("env_steps_per_s", "seconds", "compile_s")} | row))
    return row


if __name__ == "__main__":
    main()

"""The main job: a MISCO run with checkpoints, logs, pictures and plots. `python -m experiments.run --help`."""

from __future__ import annotations

import argparse
import sys
import time

from misco_jax.algorithms import registry
from misco_jax.algorithms.base import run_generation
from misco_jax.algorithms.eda import GROUPS
from misco_jax.runs import (
    PRESET_TASKS,
    PRESETS,
    Run,
    RunError,
    add_algorithm_flags,
    add_physics_flag,
    algorithm_flags,
    build_config,
    default_out,
    print_summary,
    recorded_physics,
)
from misco_jax.runtime import configure_command_line
from misco_jax.sharding import population_mesh
from misco_jax.sim.numerics import with_x64


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m experiments.run", description=__doc__)
    p.add_argument(
        "--algo",
        default="misco-a",
        choices=registry.ALGORITHMS,
        metavar="ALGO",
        help="one of: " + ", ".join(registry.ALGORITHMS),
    )
    p.add_argument(
        "--tasks",
        default=None,
        help=f"a group ({', '.join(GROUPS)}) or comma-separated task names "
        "(default: the preset's: " + ", ".join(f"{k} {v}" for k, v in PRESET_TASKS.items()) + ")",
    )
    p.add_argument(
        "--preset",
        default="smoke",
        choices=sorted(PRESETS),
        help="paper: the full budget (group g1 by default); smoke (default): Walker-v0, 6 bodies, 4 "
        "generations, 10 PPO updates per body, a few minutes on a 2-core CPU; tiny: seconds, for tests",
    )
    p.add_argument("--generations", type=int, default=None, help="override the preset's generations")
    p.add_argument("--seed", type=int, default=0)
    add_algorithm_flags(p)
    add_physics_flag(p)
    p.add_argument("--out", default=None, help="run directory (default runs/<algo>-<tasks>-seed<seed>)")
    p.add_argument("--resume", action="store_true", help="continue the run in --out from its last checkpoint")
    p.add_argument("--no-progress", action="store_true")
    return p


def make_config(args, physics: str = "fast"):
    return build_config(args.algo, args.tasks, args.preset, args.generations, physics=physics, **algorithm_flags(args))


@with_x64  # host code in float64 for the call only: calling main() leaves the caller's process as it was
def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.tasks is None:
        args.tasks = PRESET_TASKS[args.preset]
    try:
        config = make_config(args, args.physics or "fast")
        out = args.out or default_out(args.algo, args.tasks, config, args.seed)
        physics = recorded_physics(out, args.physics) if args.resume else (args.physics or "fast")
        if physics != config.ppo.physics:
            config = make_config(args, physics)
    except ValueError as e:
        parser.error(str(e))
    try:
        run = Run(out, config, args.preset, args.seed, args.resume)
    except RunError as e:
        parser.error(str(e))
    except RuntimeError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2

    from tqdm import tqdm

    t_start = time.perf_counter()
    total = config.budget * len(config.tasks)
    bar = tqdm(
        total=total,
        initial=run.evaluations(),
        desc=f"{args.algo} evaluations",
        unit="eval",
        file=sys.stderr,
        disable=args.no_progress,
    )
    mesh = population_mesh()
    while not run.done:
        train_bar = tqdm(
            total=config.ppo.num_updates * len(config.tasks),
            desc=f"gen {int(run.state.generation)} PPO",
            unit="update",
            file=sys.stderr,
            leave=False,
            disable=args.no_progress,
        )
        [(state, report)] = run_generation([(run.algo, run.state)], mesh=mesh, progress=train_bar.update)
        train_bar.close()
        message = run.record_generation(state, report)
        bar.update(run.evaluations() - bar.n)
        bar.write(message, file=sys.stderr)
    bar.close()
    summary = run.finish()
    print_summary(summary, time.perf_counter() - t_start)
    print(f"run directory: {out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    configure_command_line()  # the process options (cache, host devices, x64), only as a command
    sys.exit(main())

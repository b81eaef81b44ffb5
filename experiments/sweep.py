"""Many runs (algorithms x groups x seeds) on one or many devices, batched: `python -m experiments.sweep --help`.

Every run gets the same run directory as `python -m experiments.run` would write (so the report reads
both), under `--out`. The runs advance in lockstep, one generation at a time: the bodies every active run
proposes for a task are concatenated into one population-PPO batch (runs that differ only in seed or
algorithm share shapes, so their seeds are vmapped together), and that batch is split into one slice per
device of a 'bodies' mesh (`shard_map`), each device training its slice; a body's result equals a
single-device run's up to float32 rounding of the network maths (tested with 4 host devices). Across
hosts, start one process per host with --coordinator,
--num-processes and --process-id (`jax.distributed.initialize`): the mesh then spans every host's devices,
each process proposes the same bodies (every run is deterministic), trains its shard, and process 0
writes the files. A killed sweep continues with --resume; runs that had finished are left as they are."""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
import os
import sys
import time

import misco_jax  # noqa: F401
import jax
import numpy as np

from misco_jax.algorithms import registry
from misco_jax.algorithms.base import run_generation
from misco_jax.algorithms.eda import GROUPS
from misco_jax.runs import (
    PRESETS,
    Run,
    RunError,
    add_algorithm_flags,
    add_physics_flag,
    algorithm_flags,
    build_config,
    changed_flags,
    print_summary,
    recorded_physics,
)
from misco_jax.runtime import configure_command_line
from misco_jax.sharding import population_mesh
from misco_jax.sim.numerics import with_x64


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m experiments.sweep", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--algos", required=True, help="comma-separated: " + ", ".join(registry.ALGORITHMS))
    p.add_argument("--groups", default="g1", help=f"comma-separated groups ({', '.join(GROUPS)}) or single tasks")
    p.add_argument("--seeds", type=int, nargs="+", default=[0])
    p.add_argument("--preset", default="smoke", choices=sorted(PRESETS))
    p.add_argument("--generations", type=int, default=None, help="override the preset's generations")
    add_algorithm_flags(p)  # applied to every run; run names then carry them (method_label)
    add_physics_flag(p)
    p.add_argument("--out", default=os.path.join("runs", "sweep"), help="folder holding one run directory per run")
    p.add_argument("--resume", action="store_true", help="continue the sweep in --out")
    p.add_argument(
        "--devices",
        type=int,
        default=None,
        help="use the first N devices of this host (default: every device of every process)",
    )
    p.add_argument("--coordinator", default=None, help="HOST:PORT of process 0, for a multi-host sweep")
    p.add_argument("--num-processes", type=int, default=None)
    p.add_argument("--process-id", type=int, default=None)
    p.add_argument(
        "--heartbeat-timeout",
        type=int,
        default=30,
        help="seconds without a heartbeat before jax.distributed declares a process lost and stops the rest",
    )
    p.add_argument(
        "--init-timeout", type=int, default=60, help="seconds to wait for every process to join the coordinator"
    )
    p.add_argument("--no-progress", action="store_true")
    return p


def run_name(config, group: str, seed: int) -> str:
    """The run directory's name: algorithm, then the algorithm flags it set away from their defaults (only
    flags its config has), group, seed; e.g. misco-a-selection-paper-g1-seed0."""
    suffix = "".join(f"-{k}-{v}" for k, v in changed_flags(dataclasses.asdict(config)).items())
    return f"{config.algo}{suffix}-{group}-seed{seed}"


def job_fingerprint(argv) -> str:
    """A hash of the sweep's flags (less --process-id) and of the package's source: every process of a
    distributed sweep must run the same code with the same flags."""
    import hashlib

    args = list(sys.argv[1:] if argv is None else argv)
    if "--process-id" in args:
        i = args.index("--process-id")
        del args[i : i + 2]
    args = [a for a in args if not a.startswith("--process-id=")]
    h = hashlib.sha256(json.dumps(args).encode())
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    for folder in ("misco_jax", "experiments"):
        for dirpath, _, files in sorted(os.walk(os.path.join(root, folder))):
            for f in sorted(files):
                if f.endswith(".py"):
                    path = os.path.join(dirpath, f)
                    h.update(os.path.relpath(path, root).encode())
                    with open(path, "rb") as fh:
                        h.update(fh.read())
    return h.hexdigest()


def start_distributed(args, argv) -> None:
    """jax.distributed over CPU collectives (gloo on a CPU; GPUs use their own), with a heartbeat that
    stops every process soon after one is lost; then every process checks that all run the same code
    with the same flags (a mismatch exits every process with status 2, naming the odd ones)."""
    from jax.experimental import multihost_utils

    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    if args.process_id == 0:  # a taken port makes the coordinator fail (or crash) inside XLA: say so first
        import socket

        host, _, port = args.coordinator.rpartition(":")
        try:
            with socket.socket(socket.AF_INET6 if ":" in host.strip("[]") else socket.AF_INET) as s:
                s.bind(("::" if ":" in host.strip("[]") else "", int(port)))
        except (OSError, ValueError) as e:
            print(
                f"error: the coordinator cannot listen on {args.coordinator} (is the port taken?): {e}", file=sys.stderr
            )
            raise SystemExit(2) from None
    try:
        jax.distributed.initialize(
            args.coordinator,
            args.num_processes,
            args.process_id,
            initialization_timeout=args.init_timeout,
            heartbeat_timeout_seconds=args.heartbeat_timeout,
            # at the end process 0 still writes every run's artefacts (pictures, GIFs, the exact re-score)
            # while the others wait in JAX's shutdown barrier: give it time
            shutdown_timeout_seconds=3600,
        )
    except Exception as e:  # JAX raises its runtime error types; the message says which case this is
        if args.process_id == 0 and "rpc server" in str(e).lower():
            print(
                f"error: the coordinator cannot listen on {args.coordinator} (is the port taken?): {e}", file=sys.stderr
            )
        else:
            print(
                f"error: process {args.process_id} could not join the job at {args.coordinator} within "
                f"{args.init_timeout} s: {e}",
                file=sys.stderr,
            )
        raise SystemExit(2) from None
    mine = np.frombuffer(bytes.fromhex(job_fingerprint(argv))[:16], np.uint8)
    every = np.asarray(multihost_utils.process_allgather(mine)).reshape(args.num_processes, -1)
    odd = [i for i in range(args.num_processes) if not np.array_equal(every[i], every[0])]
    if odd:
        print(
            f"error: process(es) {odd} run other code or other flags than process 0 (the hash of the "
            "flags and of the misco_jax and experiments sources differs); start every process from the "
            "same checkout with the same command",
            file=sys.stderr,
        )
        raise SystemExit(2)


@with_x64  # host code in float64 for the call only: calling main() leaves the caller's process as it was
def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.coordinator is not None:
        if args.num_processes is None or args.process_id is None:
            parser.error("--coordinator needs --num-processes and --process-id")
        start_distributed(args, argv)
    algos = [a.strip() for a in args.algos.split(",") if a.strip()]
    groups = [g.strip() for g in args.groups.split(",") if g.strip()]
    bad = [a for a in algos if a not in registry.ALGORITHMS]
    if bad or not algos:
        parser.error(f"unknown algo(s) {bad or args.algos!r}; choose from {', '.join(registry.ALGORITHMS)}")
    if len(set(args.seeds)) != len(args.seeds):
        parser.error(f"seeds repeat: {args.seeds}")
    primary = jax.process_index() == 0
    runs = []
    try:
        specs = list(itertools.product(algos, groups, args.seeds))
        found = {
            (a, g, s): os.path.exists(
                os.path.join(
                    args.out,
                    run_name(build_config(a, g, args.preset, args.generations, **algorithm_flags(args)), g, s),
                    "config.json",
                )
            )
            for a, g, s in specs
        }
        if jax.process_count() > 1:  # every process has looked before process 0 writes anything
            from jax.experimental import multihost_utils

            multihost_utils.sync_global_devices("sweep: run directories checked")
        for algo, group, seed in specs:
            config = build_config(
                algo, group, args.preset, args.generations, physics=args.physics or "fast", **algorithm_flags(args)
            )
            out = os.path.join(args.out, run_name(config, group, seed))
            resume = args.resume and found[(algo, group, seed)]
            physics = recorded_physics(out, args.physics) if resume else (args.physics or "fast")
            if physics != config.ppo.physics:
                config = build_config(
                    algo, group, args.preset, args.generations, physics=physics, **algorithm_flags(args)
                )
            runs.append(Run(out, config, args.preset, seed, resume, write=primary))
        if len({r.config.ppo.physics for r in runs}) > 1:
            raise ValueError(
                "the sweep's runs train in different physics (runs from before --physics resume in "
                "exact); pass --physics, or sweep them apart"
            )
    except ValueError as e:
        parser.error(str(e))
    except RunError as e:
        parser.error(f"{e} (a sweep continues with --resume)")
    except RuntimeError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2

    devices = jax.devices() if args.devices is None else jax.local_devices()[: args.devices]
    if args.devices is not None and len(devices) < args.devices:
        parser.error(f"--devices {args.devices}: only {len(devices)} local devices")
    mesh = population_mesh(devices)
    log = (lambda m: print(m, file=sys.stderr)) if primary else (lambda m: None)
    log(f"sweep: {len(runs)} runs on {len(devices)} device(s) ({devices[0].platform})")
    t0 = time.perf_counter()
    while True:
        active = [r for r in runs if not r.done]
        if not active:
            break
        try:
            results = run_generation([(r.algo, r.state) for r in active], mesh=mesh)
        except Exception as e:  # a lost process shows up as a failed collective in the others
            if jax.process_count() > 1:
                print(
                    f"error: process {jax.process_index()} lost contact with the distributed sweep ({e}); "
                    "JAX's coordinator names the lost process below. Every finished generation is "
                    "checkpointed: start every process again with --resume",
                    file=sys.stderr,
                    flush=True,
                )
                return 3
            raise
        for run, (state, report) in zip(active, results):
            log(run.record_generation(state, report))
    for run in runs:
        if primary and not os.path.exists(run.dir.file("plots", "kde.png")):
            print_summary(run.finish(), time.perf_counter() - t0)
    log(f"sweep done in {time.perf_counter() - t0:.0f} s: {args.out}")
    return 0


if __name__ == "__main__":
    configure_command_line()  # the process options (cache, host devices, x64), only as a command
    sys.exit(main())

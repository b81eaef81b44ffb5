"""Env steps per second of the batched simulator (and of EvoGym's C++ build, when it imports).

    python benchmarks/sim_throughput.py --task Walker-v0 --batch 100 --precision float64 --json

    python benchmarks/sim_throughput.py --task all --devices 1        # every task, one device
    python benchmarks/sim_throughput.py --sweep --devices 1 --task Walker-v0   # B = 1 ... 4096, both precisions

One env step is 30 substeps. Every env in the batch runs the same body (or --bodies), with uniform
random actions in [0.6, 1.6] drawn from a fixed seed inside the compiled loop. Compile time is
measured separately and not counted in the rate. After a warm-up call, each row is timed for at least
--seconds of wall time (default 10), split over --repeats measurements of at least one compiled call
each (and at least --steps env steps per env where given; without it the wall time alone decides, so
a batch of 4,096 takes about as long as a batch of 1). They alternate with EvoGym's (one env, the same
body, in this process); the medians are reported. With --json the last line on stdout is one JSON
object. Results are also merged into benchmarks/results/sim_throughput.json (keyed by machine, task,
batch, precision, devices and processes).

--devices N (default: one per core) splits the batch over N XLA host devices of this one process
(`misco_jax.sharding.split_over_devices`): one compiled program, a slice of the batch per device, run
side by side with no exchange between devices, each env's result the same as on one device. The
script asks XLA for one host device per core before JAX starts, unless XLA_FLAGS already sets
--xla_force_host_platform_device_count. Each env draws its actions from its own key.

--processes N splits the batch over N spawned processes (one XLA-CPU program each; on a CPU one
program keeps about one core busy), timed side by side: the rate is every process's env steps over
the slowest one's time. EvoGym is timed in this process between those measurements, never alongside.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
if "xla_force_host_platform_device_count" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (
        os.environ.get("XLA_FLAGS", "") + f" --xla_force_host_platform_device_count={os.cpu_count() or 1}"
    ).strip()

import misco_jax  # noqa: E402

misco_jax.configure(x64=True)  # before any JAX computation: float64 host code, XLA-CPU flags
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from benchmarks.common import commit, machine_name, write_result  # noqa: E402
from misco_jax.sharding import shard_batch, split_over_devices  # noqa: E402

SWEEP_BATCHES = (1, 25, 100, 400, 1000, 4096)
DEFAULT_BODY = [[3, 3, 3, 3, 3], [3, 3, 3, 3, 3], [3, 3, 0, 3, 3], [3, 3, 0, 3, 3], [3, 3, 0, 3, 3]]


def make_runner(env, steps_per_call: int, devices: int = 1):
    """One compiled program: `steps_per_call` vmapped env steps with auto-reset, each env drawing its
    actions from its own key and summing its reward in-scan; split over `devices` with
    `split_over_devices` (each device steps its slice, the same bits as on one device)."""
    step = jax.vmap(env.step, in_axes=(0, 0, 0, env.batch_axes()))
    mask_fn = jax.vmap(env.action_mask, in_axes=(env.batch_axes(),))
    uniform = jax.vmap(lambda k, m: jax.random.uniform(k, m.shape, env.dtype, 0.6, 1.6))

    def run(keys, states, params):
        mask = mask_fn(params)

        def one(carry, _):
            keys, states, total = carry
            split = jax.vmap(lambda k: jax.random.split(k, 3))(keys)
            actions = jnp.where(mask, uniform(split[:, 1], mask), 1.0)
            _, states, reward, _, _, _ = step(split[:, 2], states, actions, params)
            return (split[:, 0], states, total + reward), None

        total = jnp.zeros(mask.shape[0], env.dtype)
        (keys, states, total), _ = jax.lax.scan(one, (keys, states, total), None, length=steps_per_call)
        return keys, states, total

    if devices > 1:
        run = split_over_devices(run, (0, 0, env.batch_axes()), jax.local_devices()[:devices])
    return jax.jit(run, donate_argnums=(1,))


def default_per_call(batch: int) -> int:
    """Env steps per compiled call: 50, or fewer so that a call stays ~20k env steps."""
    return max(1, min(50, 20_000 // batch))


def prepare_misco(
    task: str,
    batch: int,
    precision: str,
    bodies,
    steps: int | None,
    seed: int,
    devices: int = 1,
    per_call: int | None = None,
    physics: str = "fast",
):
    """Compile the batched rollout, split over `devices` host devices; returns (compile seconds, a
    function timing one measurement: (seconds, env steps)). `per_call` env steps per compiled call
    (default: `default_per_call`)."""
    env = misco_jax.make(task, precision=precision, physics=physics)
    body_list = [bodies[i % len(bodies)] for i in range(batch)]
    params = env.make_batch_params(body_list)
    keys = jax.random.split(jax.random.PRNGKey(seed), batch)
    reset = jax.jit(jax.vmap(env.reset, in_axes=(0, env.batch_axes())))
    _, states = reset(keys, params)
    if devices > 1:
        local = jax.local_devices()[:devices]
        keys, states, params = (
            shard_batch(keys, 0, local),
            shard_batch(states, 0, local),
            shard_batch(params, env.batch_axes(), local),
        )
    per_call = per_call or default_per_call(batch)
    calls = 1 if steps is None else max(1, -(-steps // per_call))
    runner = make_runner(env, per_call, devices)
    t0 = time.perf_counter()
    compiled = runner.lower(keys, states, params).compile()
    compile_s = time.perf_counter() - t0
    carry = list(compiled(keys, states, params))  # warm-up
    jax.block_until_ready(carry[2])

    def measure(seconds: float = 0.0) -> tuple[float, int]:
        """(seconds, env steps) of at least `calls` calls of `per_call` steps for every env of the batch,
        and of more calls until at least `seconds` of wall time have passed."""
        t0 = time.perf_counter()
        done = 0
        while done < calls or time.perf_counter() - t0 < seconds:
            carry[0], carry[1], total = compiled(carry[0], carry[1], params)
            done += 1
            if done >= calls:  # past the minimum, wait for each call, so the clock sees finished work
                jax.block_until_ready(total)
        jax.block_until_ready(total)
        return time.perf_counter() - t0, batch * per_call * done

    return compile_s, measure


def _process_main(conn, task, batch, precision, bodies, steps, seed, per_call, physics):
    """One process of a --processes run: compile, then time a measurement whenever the parent asks."""
    compile_s, measure = prepare_misco(task, batch, precision, bodies, steps, seed, per_call=per_call, physics=physics)
    conn.send(compile_s)
    while True:
        msg = conn.recv()
        if msg == "stop":
            break
        conn.send(measure(msg))


def prepare_processes(
    task: str,
    batch: int,
    precision: str,
    bodies,
    steps: int | None,
    seed: int,
    processes: int,
    per_call: int | None = None,
    physics: str = "fast",
):
    """The batch split over `processes` spawned processes; returns (compile s, measure -> (seconds, steps)).

    Each process gets its own seed offset, so the processes do not replay identical random actions."""
    import multiprocessing

    context = multiprocessing.get_context("spawn")
    shares = [batch // processes + (i < batch % processes) for i in range(processes)]
    pipes, procs = [], []
    for i, share in enumerate(shares):
        parent, child = context.Pipe()
        proc = context.Process(
            target=_process_main,
            args=(child, task, share, precision, bodies, steps, seed + i, per_call, physics),
            daemon=True,
        )
        proc.start()
        pipes.append(parent)
        procs.append(proc)
    ready = [p.recv() for p in pipes]

    def measure(seconds: float = 0.0) -> tuple[float, int]:
        for p in pipes:
            p.send(seconds)
        out = [p.recv() for p in pipes]
        return max(t for t, _ in out), sum(n for _, n in out)

    def close():
        for p in pipes:
            p.send("stop")
        for proc in procs:
            proc.join(timeout=30)

    measure.close = close
    return max(ready), measure


def prepare_evogym(task: str, body, steps: int, seed: int):
    """EvoGym's own env in this process: a function timing `steps` env steps, or None without EvoGym."""
    try:
        import warnings
        import gymnasium as gym
        import evogym.envs  # noqa: F401
    except Exception:
        return None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env = gym.make(task, body=np.asarray(body))
    rng = np.random.default_rng(seed)
    env.reset(seed=seed)
    n = env.action_space.shape[0]
    actions = rng.uniform(0.6, 1.6, size=(steps, n))

    def measure(seconds: float = 0.0) -> float:
        """Env steps/s over at least `steps` steps and at least `seconds` of wall time."""
        t0 = time.perf_counter()
        t = 0
        while t < steps or time.perf_counter() - t0 < seconds:
            _, _, terminated, truncated, _ = env.step(actions[t % steps])
            t += 1
            if terminated or truncated:
                env.reset()
        return t / (time.perf_counter() - t0)

    return measure


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument(
        "--task", nargs="+", default=["Walker-v0"], help="task names, or 'all' for every task (misco_jax.TASKS)"
    )
    ap.add_argument("--batch", type=int, nargs="+", default=[100])
    ap.add_argument("--precision", default="float64", choices=["float64", "float32"])
    ap.add_argument(
        "--physics",
        nargs="+",
        default=["fast"],
        choices=["fast", "exact"],
        help="simulator kernel(s) to time, each against EvoGym in the same run (default fast)",
    )
    ap.add_argument("--bodies", default=None, help="JSON list of bodies, or a .json file holding one")
    ap.add_argument(
        "--steps",
        type=int,
        default=None,
        help="env steps timed per env and repeat, at least (default: one compiled call; --seconds decides)",
    )
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--steps-per-call",
        type=int,
        default=None,
        help="env steps per compiled call (default 50, fewer above batch 400); the slow large scenes "
        "(BridgeWalker, CaveCrawler, Traverser, Climber-v1) need fewer for a row to fit its --seconds",
    )
    ap.add_argument(
        "--repeats", type=int, default=3, help="alternating measurements of misco-jax and EvoGym; medians are reported"
    )
    ap.add_argument(
        "--seconds",
        type=float,
        default=10.0,
        help="wall time each row of misco-jax is timed for, in all, split over the repeats (EvoGym "
        "gets a third of it per repeat)",
    )
    ap.add_argument(
        "--sweep",
        action="store_true",
        help="batches 1, 25, 100, 400, 1000 and 4096 in float64 and float32 (overrides --batch and --precision)",
    )
    ap.add_argument(
        "--processes",
        type=int,
        default=1,
        help="split each batch over this many processes, timed side by side (default 1)",
    )
    ap.add_argument(
        "--devices",
        type=int,
        default=None,
        help="split each batch over this many devices of this process (default: every local device, "
        "one per core on a CPU; 1 with --processes)",
    )
    ap.add_argument("--no-evogym", action="store_true", help="skip the EvoGym comparison")
    ap.add_argument("--no-record", action="store_true", help="do not write benchmarks/results/")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    if a.steps_per_call is not None and a.steps_per_call <= 0:
        ap.error("--steps-per-call must be positive")
    bad_steps = a.steps is not None and a.steps <= 0
    if bad_steps or a.repeats <= 0 or a.processes <= 0 or a.seconds < 0 or any(b <= 0 for b in a.batch):
        ap.error("--steps, --repeats, --processes and --batch must be positive, --seconds not negative")
    if any(b < a.processes for b in a.batch):
        ap.error("every --batch must hold at least one env per process")
    if a.devices is None:
        a.devices = len(jax.local_devices()) if a.processes == 1 else 1
    if a.devices <= 0 or a.devices > len(jax.local_devices()):
        ap.error(f"--devices must be between 1 and {len(jax.local_devices())} (the local devices)")
    if a.devices > 1 and a.processes > 1:
        ap.error("--devices and --processes cannot both be above 1")
    bodies = [DEFAULT_BODY]
    if a.bodies:
        text = open(a.bodies).read() if os.path.isfile(a.bodies) else a.bodies
        bodies = json.loads(text)
    tasks = list(misco_jax.TASKS) if a.task == ["all"] else a.task
    unknown = [t for t in tasks if t not in misco_jax.TASKS]
    if unknown:
        ap.error(f"unknown task(s) {unknown}; see misco_jax.TASKS")
    runs = (
        [(b, p) for p in ("float64", "float32") for b in SWEEP_BATCHES]
        if a.sweep
        else [(b, a.precision) for b in a.batch]
    )
    if any(b % a.devices for b, _ in runs):
        ap.error(
            f"every batch must be a multiple of --devices ({a.devices})"
            + ("; the sweep's batches 1 and 25 need --devices 1" if a.sweep else "")
        )
    rows = []
    fma = "xla_cpu_max_isa" not in os.environ.get("XLA_FLAGS", "")  # XLA may emit FMAs (same results)
    per_repeat = a.seconds / a.repeats
    for task in tasks:
        evogym = None if a.no_evogym else prepare_evogym(task, bodies[0], 500, a.seed)
        for (batch, precision), physics in ((r, p) for r in runs for p in a.physics):
            if a.processes == 1:
                compile_s, measure = prepare_misco(
                    task, batch, precision, bodies, a.steps, a.seed, a.devices, a.steps_per_call, physics
                )
            else:
                compile_s, measure = prepare_processes(
                    task, batch, precision, bodies, a.steps, a.seed, a.processes, a.steps_per_call, physics
                )
            ours, theirs, wall, counted = [], [], 0.0, 0
            for _ in range(a.repeats):  # alternate, so that load on the shared machine hits both alike
                seconds, steps = measure(per_repeat)
                ours.append(steps / seconds)
                wall, counted = wall + seconds, counted + steps
                if evogym is not None:
                    theirs.append(evogym(per_repeat / 3))
            if hasattr(measure, "close"):
                measure.close()
            row = {
                "task": task,
                "batch": batch,
                "precision": precision,
                "physics": physics,
                "commit": commit(),
                "command": " ".join(["python", "benchmarks/sim_throughput.py"] + list(argv or sys.argv[1:])),
                "device": jax.devices()[0].platform,
                "machine": machine_name(),
                "fma": fma,
                "affinity_cores": len(
                    os.sched_getaffinity(0)
                ),  # 1 under taskset -c N: one core, whatever XLA's threads
                "devices": a.devices,
                "processes": a.processes,
                "env_steps_per_s": statistics.median(ours),
                "compile_s": compile_s,
                "timed_s": wall,
                "timed_env_steps": counted,
                "repeats": a.repeats,
                "steps_per_call": a.steps_per_call or default_per_call(batch // a.processes),
                "env_steps_per_s_all": ours,
            }
            if theirs:
                row["evogym_env_steps_per_s"] = statistics.median(theirs)
                row["evogym_env_steps_per_s_all"] = theirs
                row["ratio"] = row["env_steps_per_s"] / row["evogym_env_steps_per_s"]
            rows.append(row)
            print(
                f"{task:18s} {physics:5s} batch {batch:6d} {precision} {a.devices} device(s) "
                f"x{a.processes} process(es): {row['env_steps_per_s']:10.0f} env steps/s "
                f"(compile {compile_s:.1f} s)"
                + (f", EvoGym {row['evogym_env_steps_per_s']:.0f}/s, ratio {row['ratio']:.2f}" if theirs else ""),
                file=sys.stderr,
                flush=True,
            )
            if not a.no_record:
                write_result(
                    "sim_throughput",
                    row,
                    key=(
                        "machine",
                        "task",
                        "batch",
                        "precision",
                        "physics",
                        "device",
                        "fma",
                        "devices",
                        "processes",
                        "affinity_cores",
                    ),
                )
    out = rows[0] if len(rows) == 1 else {"rows": rows, **rows[-1]}
    if a.json:
        print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()

"""Train PPO controllers for a list of bodies in one task: `python -m experiments.train --help`."""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import misco_jax
import jax
import numpy as np

from misco_jax.envs.tasks import TASKS
from misco_jax.sim import PHYSICS
from misco_jax.io import atomic_write_json
from misco_jax.rl.config import PROTOCOLS, PPOConfig, PPOHyperparams
from misco_jax.rl.controller import LoadedController, closed_loop_returns, export_controller, save_controller
from misco_jax.rl.ppo import train
from misco_jax.runtime import configure_command_line
from misco_jax.sim.body import as_body_grid
from misco_jax.sim.scene import Capacity
from misco_jax.sharding import population_mesh
from misco_jax.sim.numerics import with_x64


def parse_bodies(text: str) -> list[np.ndarray]:
    """A JSON list of bodies (each a list of rows), or the path of a .json file holding one."""
    source = text
    if not text.lstrip().startswith("["):
        if not os.path.exists(text):
            raise ValueError(f"--bodies: {text!r} is neither a JSON list nor an existing .json file")
        with open(text) as fh:
            text = fh.read()
    try:
        data = json.loads(text)
    except ValueError as e:
        raise ValueError(f"--bodies: {source!r} is not valid JSON ({e})") from e
    if not isinstance(data, list) or not data:
        raise ValueError("--bodies must be a non-empty JSON list of bodies")
    if all(isinstance(row, list) and row and all(isinstance(v, (int, float)) for v in row) for row in data):
        data = [data]  # a single body given as a list of rows
    return [as_body_grid(b, capacity=(64, 64)) for b in data]


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m experiments.train", description=__doc__)
    p.add_argument(
        "--task", required=True, choices=sorted(TASKS), metavar="TASK", help="EvoGym task: " + ", ".join(sorted(TASKS))
    )
    p.add_argument("--bodies", required=True, help="JSON list of bodies (lists of rows), or a .json file")
    p.add_argument("--updates", type=int, default=1001, help="PPO updates per body (MISCO: 1001)")
    p.add_argument("--seeds", type=int, nargs="+", default=[1], help="one trainer per body and seed")
    p.add_argument("--out", required=True, help="output folder: results.json and controllers/")
    p.add_argument("--protocol", choices=PROTOCOLS, default="max_eval")
    p.add_argument("--final-episodes", type=int, default=1, help="episodes averaged by --protocol final")
    p.add_argument("--eval-interval", type=int, default=50)
    p.add_argument(
        "--bootstrap-truncation",
        action="store_true",
        help="bootstrap from the value at time limits instead of treating them as terminal",
    )
    p.add_argument(
        "--physics",
        choices=PHYSICS,
        default="fast",
        help="the simulator: fast (default) or exact (EvoGym's float64 bits, slower)",
    )
    p.add_argument("--json", action="store_true", help="print the results list as the last line of stdout")
    p.add_argument("--no-progress", action="store_true")
    return p


@with_x64  # host code in float64 for the call only: calling main() leaves the caller's process as it was
def main(argv=None) -> list[dict]:
    args = build_parser().parse_args(argv)
    try:
        bodies = parse_bodies(args.bodies)
        config = PPOConfig(
            num_updates=args.updates,
            eval_interval=args.eval_interval,
            protocol=args.protocol,
            final_episodes=args.final_episodes,
            hyper=PPOHyperparams(bootstrap_truncation=float(args.bootstrap_truncation)),
            physics=args.physics,
        )
    except ValueError as e:
        build_parser().error(str(e))
    height = max(5, *(b.shape[0] for b in bodies))
    width = max(5, *(b.shape[1] for b in bodies))
    env = misco_jax.make(args.task, Capacity(height=height, width=width), physics=config.physics)
    members = [(bi, seed) for bi in range(len(bodies)) for seed in args.seeds]
    try:
        env_params = env.make_batch_params([bodies[bi] for bi, _ in members])
    except ValueError as e:
        build_parser().error(f"--bodies: {e}")
    keys = jax.numpy.stack([jax.random.PRNGKey(seed) for _, seed in members])

    bar = None
    if not args.no_progress:
        from tqdm import tqdm

        bar = tqdm(total=config.num_updates, desc=f"PPO {args.task} x{len(members)}", unit="update", file=sys.stderr)
    t0 = time.perf_counter()
    # the members split over every device (on a CPU, one host device per core): one process, every core
    controllers, fitness, metrics = train(
        keys, env, env_params, config, mesh=population_mesh(), progress=bar.update if bar else None
    )
    seconds = time.perf_counter() - t0
    if bar:
        bar.close()

    exported, paths = [], []
    for i, (bi, seed) in enumerate(members):
        one = jax.tree.map(lambda x: x[i], controllers)
        params_i = jax.tree.map(lambda x: x[i], env_params.body)
        rel = os.path.join("controllers", f"body{bi}_seed{seed}.npz")
        arrays = export_controller(
            env,
            env_params.replace(body=params_i),
            one,
            bodies[bi],
            obs_clip=config.hyper.obs_clip,
            obs_eps=config.hyper.norm_eps,
        )
        save_controller(os.path.join(args.out, rel), arrays)
        exported.append(LoadedController(arrays, rel))
        paths.append(rel)
    # final_return: the saved file's own deterministic episode (eval reset key as in training)
    eval_keys = jax.vmap(lambda k: jax.random.fold_in(k, 2))(keys)
    final_returns = closed_loop_returns(env, env_params, exported, eval_keys)
    results = []
    for i, (bi, seed) in enumerate(members):
        rel = paths[i]
        results.append(
            {
                "task": args.task,
                "body": bodies[bi].tolist(),
                "seed": seed,
                "fitness": float(fitness[i]),
                "final_return": float(final_returns[i]),
                "final_return_in_graph": float(metrics["final_return"][i]),
                "controller": rel,
                "protocol": args.protocol,
                "updates": config.num_updates,
                "env_steps": config.env_steps,
                "eval_updates": metrics["eval_updates"].tolist(),
                "eval_returns": [None if np.isnan(v) else float(v) for v in metrics["eval_return"][i]],
                "contact_overflow": bool(metrics["contact_overflow"][i]),
                "train_seconds": seconds,
            }
        )
        if results[-1]["contact_overflow"]:
            print(
                f"warning: body {bi} seed {seed}: a contact buffer overflowed during training; raise "
                "Capacity(contacts=...) for exact physics",
                file=sys.stderr,
            )
    atomic_write_json(os.path.join(args.out, "results.json"), results)
    for r in results:
        print(
            f"body {r['controller']}: fitness {r['fitness']:.4f}, final_return {r['final_return']:.4f}", file=sys.stderr
        )
    print(f"{len(results)} controllers, {seconds:.1f} s, written to {args.out}/results.json", file=sys.stderr)
    if args.json:
        print(json.dumps(results))
    return results


if __name__ == "__main__":
    configure_command_line()  # before any JAX computation: the cache, one host device per core, float64 host code
    main()

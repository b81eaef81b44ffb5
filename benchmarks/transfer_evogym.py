"""Development-only check: run controllers trained by `python -m experiments.train` in the real EvoGym.

    python benchmarks/transfer_evogym.py RUN_DIR [RUN_DIR ...]

For each entry of RUN_DIR/results.json, the controller is loaded with misco_jax.load_controller and
drives EvoGym's own environment for one episode (deterministic, to termination or the time limit).
Its return is compared with the entry's final_return (misco-jax's own deterministic episode).
Results merge into benchmarks/results/transfer.json. Needs the `evogym` package (DEVELOPERS.md)."""

from __future__ import annotations

import json
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import numpy as np  # noqa: E402

import misco_jax  # noqa: E402

misco_jax.configure(x64=True)  # before any JAX computation: float64 host code, XLA-CPU flags
from benchmarks.common import machine_name, write_result  # noqa: E402


def run_in_evogym(task: str, body, controller) -> float:
    import gymnasium as gym
    import evogym.envs  # noqa: F401

    env = gym.make(task, body=np.asarray(body))
    obs, _ = env.reset(seed=2)
    total, done = 0.0, False
    while not done:
        obs, reward, terminated, truncated, _ = env.step(controller(obs))
        total += float(reward)
        done = terminated or truncated
    env.close()
    return total


def main(argv=None) -> list:
    dirs = sys.argv[1:] if argv is None else argv
    if not dirs:
        raise SystemExit("usage: python benchmarks/transfer_evogym.py RUN_DIR [RUN_DIR ...]")
    rows = []
    for d in dirs:
        with open(os.path.join(d, "results.json")) as fh:
            entries = json.load(fh)
        for e in entries:
            ctrl = misco_jax.load_controller(os.path.join(d, e["controller"]))
            evogym_return = run_in_evogym(e["task"], e["body"], ctrl)
            gap = abs(evogym_return - e["final_return"])
            ok = gap <= max(0.3, 0.1 * abs(e["final_return"]))
            row = {
                "machine": machine_name(),
                "task": e["task"],
                "body": e["body"],
                "seed": e["seed"],
                "updates": e["updates"],
                "misco_final_return": e["final_return"],
                "evogym_return": evogym_return,
                "abs_gap": gap,
                "within_10pct_or_0.3": ok,
            }
            rows.append(row)
            print(
                f"{e['task']} seed {e['seed']}: misco-jax {e['final_return']:.4f}, EvoGym {evogym_return:.4f}, "
                f"gap {gap:.4f} {'ok' if ok else 'TOO LARGE'}",
                file=sys.stderr,
            )
            write_result("transfer", row, ("task", "seed", "updates", "body"))
    return rows


if __name__ == "__main__":
    main()

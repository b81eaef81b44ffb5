"""Learning check: summarise `python -m experiments.train` runs into benchmarks/results/ppo_learning.json.

    python benchmarks/ppo_learning.py RUN_DIR [RUN_DIR ...]

One row per body and seed: max_eval fitness, the evaluation curve and final_return. EvoGym + SB3 rows
for comparison come from `benchmarks/sb3_baseline.py` (development only), into the same file."""

from __future__ import annotations

import json
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from benchmarks.common import machine_name, write_result  # noqa: E402


def main(argv=None) -> list:
    dirs = sys.argv[1:] if argv is None else argv
    rows = []
    for d in dirs:
        with open(os.path.join(d, "results.json")) as fh:
            for e in json.load(fh):
                row = {
                    "machine": machine_name(),
                    "trainer": "misco-jax",
                    "task": e["task"],
                    "body": e["body"],
                    "seed": e["seed"],
                    "updates": e["updates"],
                    "max_eval": e["fitness"],
                    "eval_returns": list(zip(e["eval_updates"], e["eval_returns"])),
                    "final_return": e["final_return"],
                }
                write_result("ppo_learning", row, ("trainer", "task", "body", "seed", "updates"))
                rows.append(row)
                print(
                    f"{e['task']} seed {e['seed']}: max_eval {e['fitness']:.3f} after {e['updates']} updates",
                    file=sys.stderr,
                )
    return rows


if __name__ == "__main__":
    main()

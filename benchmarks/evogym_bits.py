"""Bit-for-bit comparison with the real EvoGym 2.0.0 (development only: needs EvoGym, DEVELOPERS.md).

    python benchmarks/evogym_bits.py FOLDER [FOLDER ...]
        [--steps 200] [--json benchmarks/results/evogym_bits.json]

A FOLDER holds recorded cases (*.npz): tests/data/parity and tests/data/parity_suite ship trimmed ones,
the full recorded sets are not shipped (see CONTRIBUTING.md).

For every case (a recorded run: task, body, actions, and the package offset or goals EvoGym drew) it runs
EvoGym in a fresh interpreter and reads its own float64 positions after every step (the C++
`pos_at_time`; the Python one divides by the voxel size), then replays the same actions through
`misco_jax.replay` and reports the first step at which any coordinate of the robot or of a moving
object differs in any bit. `first_difference` is null where every step agrees. The `drop` cases are
left out: their start is not a task's."""

from __future__ import annotations

import argparse
import glob
import json
import os
import subprocess
import sys
import tempfile

import numpy as np


def evogym_positions(case: str, steps: int) -> tuple[np.ndarray, list, np.ndarray, dict]:
    """EvoGym's own float64 positions of every object for a case's first steps (up to its termination),
    in this interpreter: (pos (T+1, 2, n), object names in EvoGym's order, their point counts, and what
    EvoGym drew at reset from Python's random, for the replay)."""
    import warnings

    import gymnasium as gym
    import evogym.envs  # noqa: F401
    from evogym.sim import EvoSim

    ref = np.load(case)
    task = str(ref["task"])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env = gym.make(task, body=np.asarray(ref["body"]))
    env.reset()
    u = env.unwrapped
    sim = u.sim
    cpp = super(EvoSim, sim)
    frames = [np.array(cpp.pos_at_time(0))]
    for t in range(min(steps, len(ref["actions"]))):
        _, _, terminated, _, _ = env.step(ref["actions"][t])
        frames.append(np.array(cpp.pos_at_time(sim.get_time())))
        if terminated:
            break
    names = ["robot"] + sorted(n for n in u.world.objects if n != "robot")  # EvoGym's order
    extra = {}  # what EvoGym drew at reset (from Python's random), for the replay
    if task == "Catcher-v0":
        extra["package_offset"] = np.array([u.offsetx, u.offsety])
    if task == "BidirectionalWalker-v0":
        extra["goals"] = np.array([g.x_goal for g in u.goals])
    counts = np.array([sim.object_pos_at_time(0, n).shape[1] for n in names])
    return np.stack(frames), names, counts, extra


def record(case: str, steps: int, out: str) -> None:
    """`evogym_positions` of a case, saved for `compare` (run in a fresh interpreter per case)."""
    pos, names, counts, extra = evogym_positions(case, steps)
    np.savez(out, pos=pos, names=np.array(names), counts=counts, **extra)


def compare(case: str, evo: str) -> dict:
    import misco_jax

    ref, r = np.load(case), np.load(evo)
    pos = r["pos"]
    steps = pos.shape[0] - 1
    kw = {k: tuple(int(x) for x in r[k]) for k in ("package_offset", "goals") if k in r.files}
    got = misco_jax.replay(str(ref["task"]), ref["body"], ref["actions"][:steps], **kw)
    mine = {"robot": got["robot_pos"], **got.get("objects", {})}
    starts = np.concatenate([[0], np.cumsum(r["counts"])])
    first = None
    for i, name in enumerate(r["names"]):
        theirs = pos[:, :, starts[i] : starts[i + 1]]
        if str(name) not in mine:
            if np.any(theirs != theirs[:1]):
                return {"error": f"object {name} moves in EvoGym but replay does not return it"}
            continue
        ours = np.asarray(mine[str(name)])
        if ours.shape != theirs.shape:
            return {"error": f"{name}: shape {ours.shape} against EvoGym's {theirs.shape}"}
        differs = np.nonzero(np.any(ours != theirs, axis=(1, 2)))[0]
        if len(differs):
            first = int(differs[0]) if first is None else min(first, int(differs[0]))
    return {"steps": steps, "first_difference": first}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("folders", nargs="+", help="folders of recorded cases (*.npz)")
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--json", help="write the per-case results and the summary here")
    ap.add_argument("--record", nargs=3, metavar=("CASE", "STEPS", "OUT"), help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.record:
        record(a.record[0], int(a.record[1]), a.record[2])
        return
    cases = sorted(
        f
        for d in a.folders
        for f in glob.glob(os.path.join(d, "*.npz"))
        if not os.path.basename(f).startswith("drop__")
    )
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for f in cases:
            evo = os.path.join(tmp, "evo.npz")
            subprocess.run(
                [sys.executable, __file__, "x", "--record", f, str(a.steps), evo], check=True, stdout=subprocess.DEVNULL
            )
            row = {"case": os.path.basename(f)[:-4], **compare(f, evo)}
            rows.append(row)
            print(json.dumps(row), flush=True)
    ok = [r for r in rows if "error" not in r]
    summary = {
        "cases": len(rows),
        "errors": len(rows) - len(ok),
        "bit_identical": sum(r["first_difference"] is None for r in ok),
        "steps_compared": sum(r["steps"] for r in ok),
    }
    print(json.dumps(summary))
    if a.json:
        tmp = a.json + ".tmp"
        with open(tmp, "w") as fh:
            json.dump({"summary": summary, "cases": rows}, fh, indent=1)
        os.replace(tmp, a.json)


if __name__ == "__main__":
    main()

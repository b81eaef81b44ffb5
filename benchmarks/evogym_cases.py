"""Record new EvoGym reference runs, with bodies the recorded cases do not have, for an independent
parity check (development only: needs the real EvoGym, CONTRIBUTING.md has the build recipe).

    python benchmarks/evogym_cases.py OUT_DIR --seed 7 --per-task 2
    python -m misco_jax.parity OUT_DIR --level strict

Writes OUT_DIR/TASK__rSEED_K__MODE.npz in the format of the recorded EvoGym runs (trimmed ones in
tests/data/parity*; the full recorded sets are not shipped, see CONTRIBUTING.md): the body, the
actions, the robot's positions after reset and after every step and its velocities and observations
over the first 50 steps, every step's reward and termination flag, every non-robot object whose points
moved (`object_names`, `object_pos__NAME`, `package_pos`), Catcher-v0's drawn `package_offset` and
BidirectionalWalker-v0's drawn `goals`. Bodies come from EvoGym's own
`sample_robot` under seed `1000 * --seed + k` (Python's and numpy's) for the k-th body (the same k-th
body in every task;
a seed the recorded cases did not use gives bodies you do not have); actions are `sine` (1.1 + 0.5 sin(2
pi t / P + phase), P drawn in [10, 40] steps) or `hold` (uniform in [0.6, 1.6], each held for 5 steps),
clipped to [0.6, 1.6]. Each case runs in a fresh interpreter, as the recorded ones did (EvoGym's tasks
draw from Python's global `random` at reset).
`--check CASE.npz` instead re-records a case from its own body and actions and reports the largest
difference (0 for a faithful recorder).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile

import numpy as np

SHORT = 50  # velocities and observations are kept for the first 50 steps, as in the shared cases


def _actions(mode: str, n_act: int, steps: int, rng: np.random.Generator) -> np.ndarray:
    if mode == "sine":
        period = rng.uniform(10, 40, n_act)
        phase = rng.uniform(0, 2 * np.pi, n_act)
        t = np.arange(steps)[:, None]
        a = 1.1 + 0.5 * np.sin(2 * np.pi * t / period + phase)
    else:
        held = rng.uniform(0.6, 1.6, (-(-steps // 5), n_act))
        a = np.repeat(held, 5, axis=0)[:steps]
    return np.clip(a, 0.6, 1.6)


def record(task: str, body: np.ndarray, actions: np.ndarray | None, seed: int, mode: str, out: str) -> None:
    """One run of the real EvoGym, in this interpreter, written to `out` (atomically)."""
    import random
    import warnings

    import gymnasium as gym
    import evogym.envs  # noqa: F401
    from evogym.sim import EvoSim

    random.seed(seed)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env = gym.make(task, body=body)
    obs, _ = env.reset(seed=seed)
    u = env.unwrapped
    sim = u.sim
    n_act = env.action_space.shape[0]
    steps = env.spec.max_episode_steps
    if actions is None:
        actions = _actions(mode, n_act, steps, np.random.default_rng(seed))
    names = [n for n in u.world.objects if n != "robot"]

    cpp = super(EvoSim, sim)  # the C++ methods: simulator units (the Python wrappers divide by 0.1)

    def pos(name):
        return np.array(cpp.object_pos_at_time(sim.get_time(), name))

    def vel(name):
        return np.array(cpp.object_vel_at_time(sim.get_time(), name))

    robot_pos, robot_vel, obs_list = [pos("robot")], [vel("robot")], [obs]
    objects = {n: [pos(n)] for n in names}
    rewards, terminated = [], []
    for t in range(len(actions)):
        obs, reward, term, trunc, _ = env.step(actions[t])
        robot_pos.append(pos("robot"))
        for n in names:
            objects[n].append(pos(n))
        if t < SHORT:
            robot_vel.append(vel("robot"))
            obs_list.append(obs)
        rewards.append(reward)
        terminated.append(term)
        if term or trunc:
            break
    case = dict(
        task=np.array(task),
        body=np.asarray(body, np.int8),
        mode=np.array(mode),
        seed=np.array(seed),
        actions=np.asarray(actions[: len(rewards)], np.float64),
        actuator_indices=np.asarray(sim.get_actuator_indices("robot"), np.int32),
        robot_pos=np.stack(robot_pos).astype(np.float32),
        robot_vel=np.stack(robot_vel).astype(np.float32),
        obs=np.stack(obs_list).astype(np.float32),
        reward=np.asarray(rewards, np.float64),
        terminated=np.asarray(terminated, bool),
    )
    moved = [n for n in sorted(names) if np.any(np.stack(objects[n]) != objects[n][0])]
    if moved:
        case["object_names"] = np.array(moved)
        for n in moved:
            case[f"object_pos__{n}"] = np.stack(objects[n]).astype(np.float32)
        if "package" in moved:
            case["package_pos"] = case["object_pos__package"]
    if task == "Catcher-v0":
        case["package_offset"] = np.array([u.offsetx, u.offsety], np.int32)
    if task == "BidirectionalWalker-v0":
        case["goals"] = np.array([g.x_goal for g in u.goals], np.int32)
    tmp = out + ".tmp.npz"
    np.savez(tmp, **case)
    os.replace(tmp, out)


def _sample_body(seed: int) -> np.ndarray:
    import random

    from evogym import sample_robot

    random.seed(seed)  # sample_robot draws from both Python's and numpy's global generators
    np.random.seed(seed)
    body, _ = sample_robot((5, 5))
    return body


def _child(argv: list[str]) -> None:
    task, seed, mode, out = argv[0], int(argv[1]), argv[2], argv[3]
    src = argv[4] if len(argv) > 4 else None
    if src:
        ref = np.load(src)
        record(str(ref["task"]), np.asarray(ref["body"]), np.asarray(ref["actions"]), seed, str(ref["mode"]), out)
    else:
        record(task, _sample_body(seed), None, seed, mode, out)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("out", nargs="?")
    ap.add_argument("--seed", type=int, default=7, help="base seed of the bodies and actions")
    ap.add_argument("--per-task", type=int, default=2, help="bodies per task (each run in both modes)")
    ap.add_argument("--tasks", default="all", help="comma-separated task ids, or 'all' (misco_jax.TASKS)")
    ap.add_argument("--check", help="re-record this shared case from its body and actions and compare")
    ap.add_argument("--child", nargs="+", help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.child:
        return _child(a.child)
    if a.check:
        ref = np.load(a.check)
        with tempfile.TemporaryDirectory() as tmp:
            out = os.path.join(tmp, "case.npz")
            _run([str(ref["task"]), str(int(ref["seed"])), str(ref["mode"]), out, a.check])
            got = dict(np.load(out))
        common = [k for k in ref.files if k in got]
        worst = {
            k: float(np.max(np.abs(got[k].astype(np.float64) - ref[k].astype(np.float64))))
            for k in common
            if ref[k].dtype.kind == "f" and got[k].shape == ref[k].shape
        }
        equal = {k: bool(np.array_equal(got[k], ref[k])) for k in common if ref[k].dtype.kind != "f"}
        shapes = {k: (got[k].shape, ref[k].shape) for k in common if got[k].shape != ref[k].shape}
        print(
            json.dumps(
                {
                    "max_abs_diff": worst,
                    "equal": equal,
                    "shape_mismatch": {k: str(v) for k, v in shapes.items()},
                    "missing": [k for k in ref.files if k not in got],
                },
                indent=1,
            )
        )
        return
    if not a.out:
        ap.error("give OUT_DIR (or --check CASE.npz)")
    if a.tasks == "all":
        import misco_jax

        tasks = sorted(misco_jax.TASKS)
    else:
        tasks = a.tasks.split(",")
    os.makedirs(a.out, exist_ok=True)
    for task in tasks:
        for k in range(a.per_task):
            seed = a.seed * 1000 + k
            for mode in ("sine", "hold"):
                out = os.path.join(a.out, f"{task}__r{a.seed}_{k}__{mode}.npz")
                if not os.path.exists(out):
                    _run([task, str(seed), mode, out])
                print(out, flush=True)


def _run(child_args: list[str]) -> None:
    """A case in a fresh interpreter (EvoGym's tasks draw from Python's global `random`)."""
    proc = subprocess.run(
        [sys.executable, os.path.abspath(__file__), "--child", *child_args], capture_output=True, text=True
    )
    if proc.returncode:
        raise SystemExit(f"recording {child_args[:3]} failed:\n{proc.stderr[-3000:]}")


if __name__ == "__main__":
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    main()

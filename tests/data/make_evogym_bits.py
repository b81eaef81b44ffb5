"""How tests/data/evogym_bits.npz was made: EvoGym 2.0.0's own float64 positions (not the float32 of the
recordings) for the first steps of a trimmed shared case, to test the contact arithmetic bit for bit.

    python tests/data/make_evogym_bits.py      # needs EvoGym (DEVELOPERS.md has the build recipe)

EvoGym's Python `pos_at_time` divides by the voxel size; the C++ method under it returns the simulator's
own values, which this reads. Stores the robot and Traverser-v0's block_5 (a 2x2 rigid block that starts
exactly on the pit floor with its corners on voxel boundaries, so several contact forces meet at each of
its bottom points in every substep of its first steps)."""
import os
import warnings

import gymnasium as gym
import numpy as np
import evogym.envs  # noqa: F401
from evogym.sim import EvoSim

HERE = os.path.dirname(os.path.abspath(__file__))
CASE = "Traverser-v0__s1__sine"
STEPS = 14  # at step 15 block_5 first differs from EvoGym in the last bit
OBJECTS = ("robot", "block_5")


def main() -> None:
    ref = np.load(os.path.join(HERE, "parity_suite", CASE + ".npz"))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env = gym.make(str(ref["task"]), body=np.asarray(ref["body"]))
    env.reset()
    sim = env.unwrapped.sim
    frames = [np.array(super(EvoSim, sim).pos_at_time(0))]
    for t in range(STEPS):
        env.step(ref["actions"][t])
        frames.append(np.array(super(EvoSim, sim).pos_at_time(sim.get_time())))
    pos = np.stack(frames)
    names = ["robot"] + sorted(n for n in env.unwrapped.world.objects if n != "robot")  # model §1.9
    counts = [sim.object_pos_at_time(0, n).shape[1] for n in names]
    starts = np.concatenate([[0], np.cumsum(counts)])
    out = {"case": CASE}
    for n in OBJECTS:
        i = names.index(n)
        out[n] = pos[:, :, starts[i]:starts[i + 1]]
    np.savez_compressed(os.path.join(HERE, "evogym_bits.npz"), **out)


if __name__ == "__main__":
    main()

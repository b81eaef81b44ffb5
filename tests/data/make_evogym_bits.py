"""How tests/data/evogym_bits.npz was made: EvoGym 2.0.0's own float64 positions (not the float32 of the
recordings) of every robot and moving object, for the first steps of trimmed cases in tests/data, to
test the simulator bit for bit (contact in EvoGym's tree-walk order, the clamps, RK4).

    python tests/data/make_evogym_bits.py      # needs EvoGym (DEVELOPERS.md has the build recipe)

EvoGym's Python `pos_at_time` divides by the voxel size; the C++ method under it returns the simulator's
own values, which this reads. Each case runs in a fresh EvoGym env; keys are CASE/OBJECT, (T+1, 2, n)."""
import os
import warnings

import gymnasium as gym
import numpy as np
import evogym.envs  # noqa: F401
from evogym.sim import EvoSim

HERE = os.path.dirname(os.path.abspath(__file__))
CASES = (  # (case, steps); the large scenes are kept short to keep the file small
    ("parity/Walker-v0__s0__sine", 60),  # ground contact, self-contact of the body
    ("parity/Carrier-v0__walker__hold", 60),  # the robot carries a package
    ("parity_suite/Traverser-v0__s1__sine", 30),  # 27 blocks in a pit, several forces per point
    ("parity_suite/BridgeWalker-v0__s0__sine", 20),  # a soft bridge with fixed cells
    ("parity_suite/CaveCrawler-v0__walker__sine", 20),  # soft terrain above and below
)


def main() -> None:
    out = {}
    for case, steps in CASES:
        ref = np.load(os.path.join(HERE, case + ".npz"))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            env = gym.make(str(ref["task"]), body=np.asarray(ref["body"]))
        env.reset()
        sim = env.unwrapped.sim
        frames = [np.array(super(EvoSim, sim).pos_at_time(0))]
        for t in range(steps):
            env.step(ref["actions"][t])
            frames.append(np.array(super(EvoSim, sim).pos_at_time(sim.get_time())))
        pos = np.stack(frames)
        names = ["robot"] + sorted(n for n in env.unwrapped.world.objects if n != "robot")  # model §1.9
        counts = [sim.object_pos_at_time(0, n).shape[1] for n in names]
        starts = np.concatenate([[0], np.cumsum(counts)])
        for i, n in enumerate(names):
            p = pos[:, :, starts[i]:starts[i + 1]]
            if n == "robot" or np.any(p != p[:1]):  # the robot and every object that moves
                out[f"{os.path.basename(case)}/{n}"] = p
    tmp = os.path.join(HERE, "evogym_bits.tmp.npz")
    np.savez_compressed(tmp, **out)
    os.replace(tmp, os.path.join(HERE, "evogym_bits.npz"))


if __name__ == "__main__":
    main()

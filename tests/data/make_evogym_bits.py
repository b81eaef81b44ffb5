"""How tests/data/evogym_bits.npz was made: EvoGym 2.0.0's own float64 positions (not the float32 of the
recordings) of every robot and moving object, for the first steps of trimmed cases in tests/data, to
test the simulator bit for bit (contact in EvoGym's tree-walk order, the clamps, RK4).

    python tests/data/make_evogym_bits.py      # needs EvoGym (CONTRIBUTING.md has the build recipe)

EvoGym's Python `pos_at_time` divides by the voxel size; the C++ method under it returns the simulator's
own values, which `benchmarks/evogym_bits.py:evogym_positions` reads. Each case runs in a fresh EvoGym env
(up to its termination); keys are CASE/OBJECT, (T+1, 2, n)."""

import os
import sys

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(os.path.dirname(HERE)))
from benchmarks.evogym_bits import evogym_positions  # noqa: E402

CASES = (  # (case, steps); the large scenes are kept short to keep the file small
    ("parity/Walker-v0__s0__sine", 60),  # ground contact, self-contact of the body
    ("parity/Carrier-v0__walker__hold", 60),  # the robot carries a package
    ("parity_suite/Traverser-v0__s1__sine", 30),  # 27 blocks in a pit, several forces per point
    ("parity_suite/BridgeWalker-v0__s0__sine", 20),  # a soft bridge with fixed cells
    ("parity_suite/CaveCrawler-v0__walker__sine", 20),  # soft terrain above and below
)


def main(out_file: str = os.path.join(HERE, "evogym_bits.npz")) -> None:
    out = {}
    for case, steps in CASES:
        pos, names, counts, _ = evogym_positions(os.path.join(HERE, case + ".npz"), steps)
        starts = np.concatenate([[0], np.cumsum(counts)])
        for i, n in enumerate(names):
            p = pos[:, :, starts[i] : starts[i + 1]]
            if n == "robot" or np.any(p != p[:1]):  # the robot and every object that moves
                out[f"{os.path.basename(case)}/{n}"] = p
    tmp = out_file[: -len(".npz")] + ".tmp.npz"
    np.savez_compressed(tmp, **out)
    os.replace(tmp, out_file)


if __name__ == "__main__":
    main(*sys.argv[1:])

"""How tests/data/parity/ was made: a trimmed subset of the EvoGym 2.0.0 reference runs.

    python tests/data/make_parity_subset.py ../shared/reference/evogym-trajectories

Keeps one or two cases per task plus two drops, cut to their first STEPS env steps, so the
project's own suite checks parity without ../shared. Arrays keep the reference format."""
import os
import sys

import numpy as np

STEPS = 100
CASES = ["Walker-v0__s0__sine", "Walker-v0__mixed__hold", "Climber-v0__s0__hold", "DownStepper-v0__s0__sine",
         "Carrier-v0__walker__hold", "Pusher-v0__s1__hold", "Catcher-v0__s0__sine", "DownStepper-v0__walker__sine", "PlatformJumper-v0__s0__sine",
         "Flipper-v0__s1__sine", "Jumper-v0__walker__sine", "drop__single_vact__h2", "drop__walker__h6"]


def main(src: str) -> None:
    out = os.path.join(os.path.dirname(os.path.abspath(__file__)), "parity")
    os.makedirs(out, exist_ok=True)
    for name in CASES:
        ref = np.load(os.path.join(src, name + ".npz"))
        keep = {}
        for k in ref.files:
            v = ref[k]
            if k in ("actions", "reward", "terminated"):
                v = v[:STEPS]
            elif k in ("robot_pos", "robot_vel", "obs", "package_pos"):
                v = v[: STEPS + 1]
            keep[k] = v
        np.savez_compressed(os.path.join(out, name + ".npz"), **keep)


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "../shared/reference/evogym-trajectories")

"""How tests/data/parity/ was made: a trimmed subset of the EvoGym 2.0.0 reference runs.

    python tests/data/make_parity_subset.py REFERENCE_DIR

Keeps one or two cases per task of the first nine plus two drops (evogym-trajectories/) and one case
per further task (evogym-trajectories-suite/, into parity_suite/), cut to their first STEPS env steps,
so the project's own suite checks parity without them. REFERENCE_DIR holds the full recorded sets (not
shipped; see CONTRIBUTING.md); the default below is a development layout. Arrays keep the recorded format."""

import os
import sys

import numpy as np

STEPS = 100
CASES = [
    "Walker-v0__s0__sine",
    "Walker-v0__mixed__hold",
    "Climber-v0__s0__hold",
    "DownStepper-v0__s0__sine",
    "Carrier-v0__walker__hold",
    "Pusher-v0__s1__hold",
    "Catcher-v0__s0__sine",
    "DownStepper-v0__walker__sine",
    "PlatformJumper-v0__s0__sine",
    "Flipper-v0__s1__sine",
    "Jumper-v0__walker__sine",
    "drop__single_vact__h2",
    "drop__walker__h6",
]
SUITE_CASES = [
    "Balancer-v0__mixed__sine",
    "Balancer-v1__s0__sine",
    "UpStepper-v0__s1__sine",
    "ObstacleTraverser-v0__walker__sine",
    "ObstacleTraverser-v1__s0__hold",
    "Hurdler-v0__s0__sine",
    "GapJumper-v0__mixed__sine",
    "Thrower-v0__s0__sine",
    "AreaMaximizer-v0__s1__sine",
    "AreaMinimizer-v0__walker__sine",
    "WingspanMazimizer-v0__s0__sine",
    "HeightMaximizer-v0__mixed__sine",
    "Climber-v2__s1__sine",
    "Lifter-v0__mixed__sine",
    "Carrier-v1__s0__sine",
    "Pusher-v1__walker__sine",
    "BeamToppler-v0__mixed__sine",
    "BeamSlider-v0__s1__sine",
    "BidirectionalWalker-v0__s1__sine",
    "BridgeWalker-v0__s0__sine",
    "CaveCrawler-v0__walker__sine",
    "Climber-v1__mixed__sine",
    "Traverser-v0__s1__sine",
]


def trim(src: str, name: str, out: str) -> None:
    ref = np.load(os.path.join(src, name + ".npz"))
    keep = {}
    for k in ref.files:
        v = ref[k]
        if k in ("actions", "reward", "terminated"):
            v = v[:STEPS]
        elif k in ("robot_pos", "robot_vel", "obs", "package_pos") or k.startswith("object_pos__"):
            v = v[: STEPS + 1]
        keep[k] = v
    os.makedirs(out, exist_ok=True)
    np.savez_compressed(os.path.join(out, name + ".npz"), **keep)


def main(reference: str) -> None:
    here = os.path.dirname(os.path.abspath(__file__))
    for name in CASES:
        trim(os.path.join(reference, "evogym-trajectories"), name, os.path.join(here, "parity"))
    for name in SUITE_CASES:
        trim(os.path.join(reference, "evogym-trajectories-suite"), name, os.path.join(here, "parity_suite"))


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "../shared/reference")

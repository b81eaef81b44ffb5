"""A small sample of benchmarks/contact_hunt.py: sampled bodies landing on Jumper-v0, every substep.

The full hunt (108 bodies, full episodes) is recorded in benchmarks/results/contact_hunt.json."""

import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from benchmarks import contact_hunt  # noqa: E402


def test_contact_hunt_sample_never_overflows():
    summary = contact_hunt.main(
        ["--bodies", "3", "--tasks", "Jumper-v0", "--steps", "12", "--seed", "5", "--no-record"]
    )
    assert summary["bodies"] == 3 and summary["substeps"] == 3 * 12 * 30
    assert summary["overflow"] == 0 and summary["replay_raised"] == 0
    assert summary["max_pairs"] > 0  # the bodies did touch the ground: the hunt measured something

"""`python -m misco_jax.parity`: the project's own replay of recorded EvoGym runs."""

import os

import numpy as np

from misco_jax import parity

DATA = os.path.join(os.path.dirname(__file__), "data", "parity")


def test_fast_physics_meets_the_fast_level_on_a_recorded_case(tmp_path, capsys):
    case = os.path.join(DATA, "Walker-v0__mixed__hold.npz")
    out = tmp_path / "parity.json"
    assert parity.main([case, "--physics", "fast", "--json", str(out)]) == 0
    assert "1 cases, fast physics, fast targets: met" in capsys.readouterr().out
    assert out.exists()


def test_a_drifting_replay_misses_the_targets():
    """The negative control: a replay shifted by 1e-3 misses the strict level."""
    ref = np.load(os.path.join(DATA, "Walker-v0__mixed__hold.npz"), allow_pickle=True)
    got = {k: ref[k] for k in ("robot_pos", "robot_vel", "obs", "reward")}
    good = parity.compare(ref, got)
    assert good["pos_short"] == 0 and good["length_match"] == 1.0
    got["robot_pos"] = got["robot_pos"] + 1e-3
    row = {"case": "x", "task": "Walker-v0", **parity.compare(ref, got)}
    assert any(m.startswith("pos_short_median") for m in parity.summarize([row], parity.STRICT)["missed"])

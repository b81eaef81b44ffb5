"""experiments.study at the tiny preset: the sweep, the report, the re-score and study.md, end to end."""

import json
import os

import numpy as np

from fakes import refused


def test_tiny_study_end_to_end_and_resume(tmp_path, capsys):
    from experiments.study import main

    out = tmp_path / "study"
    assert main(["--preset", "tiny", "--out", str(out)]) == 0
    numbers = json.loads((out / "study.json").read_text())
    arms = numbers["tasks"]["Walker-v0"]["arms"]
    assert set(arms) == {"misco-a", "ga"}
    for arm in arms.values():
        assert arm["seeds"] == 2 and arm["evaluations"] == 6  # 3 bodies x 2 generations per seed
        assert np.all(np.diff(arm["curve_mean"]) >= 0)  # best so far never falls
        assert arm["rescore_exact"] and np.all(np.isfinite(arm["rescore_exact"]))
    comp = numbers["comparisons"]["misco-a vs ga"]["Walker-v0"]
    assert 0 <= comp["a12"] <= 1 and 0 < comp["p"] <= 1 and comp["p_holm"] >= comp["p"]
    text = (out / "study.md").read_text()
    assert "## Walker-v0" in text and "misco-a vs ga" in text and (out / "figures" / "Walker-v0.png").stat().st_size
    assert (out / "report" / "best_fitness.md").exists()
    before = {p: (out / "runs" / p / "evaluations.jsonl").read_bytes() for p in os.listdir(out / "runs")}
    # a second start without --resume is refused; --resume of a finished study changes no evaluation
    code, err = refused(main, ["--preset", "tiny", "--out", str(out)], capsys)
    assert code == 2 and "--resume" in err
    assert main(["--preset", "tiny", "--out", str(out), "--resume"]) == 0
    assert {p: (out / "runs" / p / "evaluations.jsonl").read_bytes() for p in os.listdir(out / "runs")} == before
    code, err = refused(main, ["--preset", "cpu", "--out", str(out), "--resume"], capsys)
    assert code == 2 and "different settings" in err

"""experiments.report on synthetic run directories: hand-computed tables, every output written, clear errors."""

import csv
import io
import json
import math
import os

import numpy as np
import pytest

from experiments import report as R

POP = 2  # two generations of two evaluations per task
A_BODY = np.full((5, 5), 3)  # misco-a's two high performers on Walker-v0 differ in row 0 only
B_BODY = A_BODY.copy()
B_BODY[0] = 4

# algo -> seed -> task -> fitness in evaluation order (generation = index // POP)
FITNESS = {
    "misco-a": {
        0: {"Walker-v0": [1, 2, 3, 7], "Climber-v0": [3, 1, 1, 1]},
        1: {"Walker-v0": [2, 2, 2, 6], "Climber-v0": [1, 3, 1, 1]},
    },
    "misco-b": {0: {"Walker-v0": [1, 1, 1, 1]}, 1: {"Walker-v0": [0, 1, 2, 3]}},
    "ga": {
        0: {"Walker-v0": [5, 0, 0, 0], "Climber-v0": [1, 1, 1, 2]},
        1: {"Walker-v0": [5, 0, 0, 0], "Climber-v0": [2, 2, 2, 2]},
    },
    "misco-a-no-nca": {0: {"Walker-v0": [0, 0, 0, 0]}, 1: {"Walker-v0": [1, 1, 1, 1]}},
}
SPECIAL_BODIES = {("misco-a", 0, "Walker-v0", 3): A_BODY, ("misco-a", 1, "Walker-v0", 3): B_BODY}


def write_run(path, algo, seed, tasks: dict, extra: str = "", **config):
    """A run directory as experiments.run writes it; each generation evaluates every task in turn."""
    os.makedirs(path)
    record = {
        "format": 1,
        "preset": "tiny",
        "seed": seed,
        "config": {"algo": algo, "tasks": list(tasks), "pop_size": POP, "generations": 2, **config},
    }
    with open(os.path.join(path, "config.json"), "w") as fh:
        json.dump(record, fh)
    lines = []
    n = len(next(iter(tasks.values())))
    for gen in range(n // POP):
        for task, fits in tasks.items():
            for i in range(gen * POP, (gen + 1) * POP):
                body = SPECIAL_BODIES.get((algo, seed, task, i))
                if body is None:
                    body = np.full((5, 5), 1)
                    body[4, i % 5] = 2
                lines.append(
                    json.dumps(
                        {
                            "task": task,
                            "generation": gen,
                            "body": body.tolist(),
                            "fitness": float(fits[i]),
                            "seconds": 0.1,
                        }
                    )
                )
    with open(os.path.join(path, "evaluations.jsonl"), "w") as fh:
        fh.write("\n".join(lines) + "\n" + extra)


@pytest.fixture(scope="module")
def made(tmp_path_factory):
    root = tmp_path_factory.mktemp("runs")
    for algo, seeds in FITNESS.items():
        for seed, tasks in seeds.items():
            # two levels down for the baselines, one level for MISCO: both are found
            sub = root / "baselines" / f"{algo}-seed{seed}" if algo == "ga" else root / f"{algo}-seed{seed}"
            # a killed run leaves a half-written last line, which is skipped with a warning
            write_run(sub, algo, seed, tasks, extra='{"task": "Walker-v0", "gener' if algo == "misco-b" else "")
    out = root.parent / (root.name + "-report")
    log = io.StringIO()
    # the same run named twice (directly and through its folder) counts once
    rep = R.make_report([str(root), str(root / "misco-a-seed0")], str(out), log=log)
    return root, out, rep, log.getvalue()


def read_csv(out, name):
    with open(os.path.join(out, f"{name}.csv")) as fh:
        return {row["algo"]: row for row in csv.DictReader(fh)}


def close(text, value):
    assert text != "", f"expected {value}, got an empty cell"
    assert math.isclose(float(text), value, rel_tol=1e-12, abs_tol=1e-12), (text, value)


def test_best_fitness_table(made):
    _, out, _, _ = made
    t = read_csv(out, "best_fitness")
    assert list(t) == ["misco-a", "misco-b", "ga"]  # paper order; the ablation is not in the comparison
    # Walker: misco-a bests 7, 6; misco-b 1, 3; ga 5, 5
    close(t["misco-a"]["Walker-v0_mean"], 6.5)
    close(t["misco-a"]["Walker-v0_std"], math.sqrt(0.5))  # sample std of (7, 6)
    close(t["misco-b"]["Walker-v0_mean"], 2.0)
    close(t["misco-b"]["Walker-v0_std"], math.sqrt(2.0))
    close(t["ga"]["Walker-v0_mean"], 5.0)
    close(t["ga"]["Walker-v0_std"], 0.0)
    assert [t[a]["Walker-v0_rank"] for a in ("misco-a", "ga", "misco-b")] == ["1.0", "2.0", "3.0"]
    assert t["misco-a"]["Walker-v0_seeds"] == "2"
    # Climber: misco-a 3, 3; ga 2, 2; misco-b did not run it
    close(t["misco-a"]["Climber-v0_mean"], 3.0)
    close(t["ga"]["Climber-v0_mean"], 2.0)
    assert t["misco-b"]["Climber-v0_mean"] == t["misco-b"]["Climber-v0_rank"] == ""
    close(t["misco-a"]["average_rank"], 1.0)
    close(t["ga"]["average_rank"], 2.0)
    close(t["misco-b"]["average_rank"], 3.0)  # over the one task it ran


def test_average_fitness_table_with_tie(made):
    _, out, _, _ = made
    t = read_csv(out, "average_fitness")
    # Walker CFTA: misco-a 13/4, 12/4; misco-b 1, 6/4; ga 5/4, 5/4 -> misco-b and ga tie at 1.25
    close(t["misco-a"]["Walker-v0_mean"], 3.125)
    close(t["misco-b"]["Walker-v0_mean"], 1.25)
    close(t["ga"]["Walker-v0_mean"], 1.25)
    close(t["ga"]["Walker-v0_std"], 0.0)
    close(t["misco-a"]["Walker-v0_rank"], 1.0)
    close(t["misco-b"]["Walker-v0_rank"], 2.5)
    close(t["ga"]["Walker-v0_rank"], 2.5)
    # Climber CFTA: misco-a 1.5, 1.5; ga 1.25, 2 -> ga first
    close(t["misco-a"]["Climber-v0_mean"], 1.5)
    close(t["ga"]["Climber-v0_mean"], 1.625)
    close(t["ga"]["Climber-v0_rank"], 1.0)
    close(t["misco-a"]["average_rank"], 1.5)
    close(t["ga"]["average_rank"], 1.75)
    close(t["misco-b"]["average_rank"], 2.5)


def test_mds_table(made):
    _, out, _, _ = made
    t = read_csv(out, "mds")
    # Walker pool (24 values of misco-a, misco-b, ga; not the ablation): sorted[21] = 5, sorted[22] = 6, so the
    # 95% quantile is 5 + 0.85 * 1 = 5.85 and only misco-a's 7 and 6 are above it. Their bodies differ at the
    # 5 voxels of row 0 (3 vs 4): MV = 5 * Var{3, 4} = 5 * 0.25, MHD = 5, MDS = 0.5 * 1.25 + 0.5 * 5.
    close(t["misco-a"]["Walker-v0_mds"], 3.125)
    assert t["misco-a"]["Walker-v0_high_performers"] == "2"
    assert t["ga"]["Walker-v0_mds"] == "NA" and t["ga"]["Walker-v0_high_performers"] == "0"
    assert t["misco-b"]["Walker-v0_mds"] == "NA"
    # Climber pool (16 values): the quantile is 3 = the maximum, nobody is strictly above it
    assert t["misco-a"]["Climber-v0_mds"] == "NA" and t["ga"]["Climber-v0_mds"] == "NA"
    assert t["misco-b"]["Climber-v0_mds"] == ""  # no runs, not NA
    md = open(os.path.join(out, "mds.md")).read()
    assert "5.85" in md and "NA [0]" in md and R.MISSING in md


def test_acr_table(made):
    _, out, _, _ = made
    t = read_csv(out, "acr")
    # Walker f* = 7. misco-a best per generation (2, 7) and (2, 6): e0 = 5, e1 = 0.5 -> 1 - 0.1
    close(t["misco-a"]["Walker-v0_acr"], 0.9)
    close(t["misco-b"]["Walker-v0_acr"], 1 - 5 / 6)  # (1, 1), (1, 3): e0 = 6, e1 = 5
    close(t["ga"]["Walker-v0_acr"], 0.0)  # (5, 0) never improves
    assert t["misco-a"]["Walker-v0_K"] == "1"
    # Climber f* = 3: misco-a had it in generation 0 (e0 = 0, undefined); ga (1, 2), (2, 2): e0 = 1.5, e1 = 1
    assert t["misco-a"]["Climber-v0_acr"] == "NA"
    close(t["ga"]["Climber-v0_acr"], 1 / 3)
    close(t["ga"]["average_rank"], 2.0)
    md = open(os.path.join(out, "acr.md")).read()
    assert "f* is estimated as the best fitness found by any algorithm" in md and "Walker-v0 f* = 7" in md


def test_ablation_table(made):
    _, out, _, _ = made
    t = read_csv(out, "ablation")
    assert list(t) == ["misco-a", "misco-a-no-nca", "misco-b"]
    assert t["misco-a-no-nca"]["name"] == "MISCO-A w/o NCA"
    close(t["misco-a-no-nca"]["Walker-v0_best_mean"], 0.5)
    close(t["misco-a-no-nca"]["Walker-v0_best_std"], math.sqrt(0.5))
    close(t["misco-a-no-nca"]["Walker-v0_average_mean"], 0.5)
    close(t["misco-a"]["Walker-v0_best_mean"], 6.5)
    close(t["misco-a"]["Walker-v0_average_mean"], 3.125)
    close(t["misco-a"]["Climber-v0_best_mean"], 3.0)
    assert t["misco-a-no-nca"]["Climber-v0_best_mean"] == ""
    assert t["misco-b"]["Climber-v0_seeds"] == ""


def test_every_output_written(made):
    _, out, rep, log = made
    tables = ("best_fitness", "average_fitness", "mds", "acr", "ablation")
    names = [f"{t}.{ext}" for t in tables for ext in ("md", "csv")]
    names += [
        f"figures/{k}_{task}.png" for k in ("best_fitness", "cfta", "kde") for task in ("Walker-v0", "Climber-v0")
    ]
    names += ["figures/radar_best.png", "figures/radar_average.png"]
    for name in names:
        path = os.path.join(out, name)
        assert os.path.getsize(path) > 0, name
        assert path in log  # every path is reported
        if name.endswith(".png"):
            assert open(path, "rb").read(8) == b"\x89PNG\r\n\x1a\n"
    assert not [f for f in os.listdir(out) if f.startswith(".tmp")]
    for name in ("best_fitness", "mds", "acr", "ablation"):
        assert "Each cell" in open(os.path.join(out, f"{name}.md")).read()
    md = open(os.path.join(out, "best_fitness.md")).read()
    assert "Each cell averages 2 seeds" in md and "| **6.500 ± 0.707** (1) |" in md and R.MISSING in md
    assert "| _5.000 ± 0.000_ (2) |" in md  # GA is the best baseline
    assert "skipped 1 line(s)" in log and "misco-b-seed" in log  # the half-written line, twice (two seeds)
    assert len(rep.results.cells[("misco-a", "Walker-v0")]) == 2  # the run named twice counted once


def test_radar_normalisation(made):
    root, _, rep, _ = made
    values, tasks, how = R.radar_values(rep.results, ["misco-a", "misco-b", "ga"], R.final_best)
    assert tasks == ["Walker-v0", "Climber-v0"] and "MISCO-A" in how
    np.testing.assert_allclose(values["GA"], [5 / 6.5, 2 / 3])
    assert np.isnan(values["MISCO-B"][1])
    values, _, how = R.radar_values(rep.results, ["misco-b", "ga"], R.final_best)
    assert "best algorithm" in how
    np.testing.assert_allclose(values["GA"], [1.0, 1.0])
    np.testing.assert_allclose(values["MISCO-B"][0], 2 / 5)


def test_negative_reference_leaves_the_task_out(tmp_path):
    # EvoGym fitness can be negative; a ratio to a negative MISCO-A value means nothing
    write_run(tmp_path / "runs" / "a", "misco-a", 0, {"Walker-v0": [-1, -0.5], "Climber-v0": [1, 2]})
    write_run(tmp_path / "runs" / "g", "ga", 0, {"Walker-v0": [-2, -3], "Climber-v0": [0, 1]})
    res = R.collect([R.load_run(str(tmp_path / "runs" / d)) for d in "ag"])
    values, tasks, how = R.radar_values(res, ["misco-a", "ga"], R.final_best)
    assert tasks == ["Climber-v0"] and "left out, no positive reference: Walker-v0" in how
    np.testing.assert_allclose(values["GA"], [0.5])
    write_run(tmp_path / "neg" / "a", "misco-a", 0, {"Walker-v0": [-1, -0.5]})
    log = io.StringIO()
    rep = R.make_report([str(tmp_path / "neg")], str(tmp_path / "out"), log=log)
    assert os.path.getsize(rep.paths["radar_best.png"]) > 0 and "radar_best.png is empty" in log.getvalue()
    assert "Each cell averages 1 seed (runs)." in open(rep.paths["best_fitness.md"]).read()
    assert read_csv(tmp_path / "out", "best_fitness")["misco-a"]["Walker-v0_std"] == ""  # one seed: no std


def test_main_prints_best_fitness(made, tmp_path, capsys):
    root, _, _, _ = made
    assert R.main([str(root), "--out", str(tmp_path / "r"), "--band", "std", "--include-ablations"]) == 0
    captured = capsys.readouterr()
    assert captured.out.startswith("# Best fitness") and "| MISCO-A w/o NCA | 0.500 ± 0.707 (4) |" in captured.out
    assert list(read_csv(tmp_path / "r", "best_fitness")) == ["misco-a", "misco-a-no-nca", "misco-b", "ga"]
    assert str(tmp_path / "r" / "best_fitness.csv") in captured.err
    assert os.path.getsize(tmp_path / "r" / "figures" / "radar_best.png") > 0


def test_clear_errors(tmp_path, capsys):
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(R.ReportError, match=f"{empty}: no config.json"):
        R.find_run_dirs([str(empty)])
    assert R.main([str(empty), "--out", str(tmp_path / "r")]) == 2
    assert f"error: {empty}: no config.json" in capsys.readouterr().err
    with pytest.raises(R.ReportError, match="no such file"):
        R.find_run_dirs([str(tmp_path / "absent")])
    # a run directory whose evaluations.jsonl holds nothing usable, and one without the file
    write_run(tmp_path / "blank", "ga", 0, {"Walker-v0": []})
    with pytest.raises(R.ReportError, match=r"blank/evaluations.jsonl: no evaluations"):
        R.load_run(str(tmp_path / "blank"), warn=lambda m: None)
    write_run(tmp_path / "nofile", "ga", 0, {"Walker-v0": [1.0, 2.0]})
    os.remove(tmp_path / "nofile" / "evaluations.jsonl")
    with pytest.raises(R.ReportError, match="nofile: no evaluations.jsonl"):
        R.load_run(str(tmp_path / "nofile"))
    (tmp_path / "broken").mkdir()
    (tmp_path / "broken" / "config.json").write_text("{")
    with pytest.raises(R.ReportError, match="broken/config.json: cannot be read as JSON"):
        R.load_run(str(tmp_path / "broken"))
    assert not (tmp_path / "r").exists()  # nothing written before the inputs are checked


def test_runs_with_algorithm_flags_are_reported_as_their_own_method(tmp_path):
    tasks = {"Walker-v0": [1, 2, 3, 4]}
    write_run(tmp_path / "a", "misco-a", 0, tasks, selection="code", nca_update="residual")
    write_run(tmp_path / "b", "misco-a", 0, {"Walker-v0": [5, 6, 7, 8]}, selection="paper", nca_update="residual")
    write_run(tmp_path / "c", "misco-a-no-nca", 0, tasks, selection="paper")
    res = R.collect([R.load_run(str(tmp_path / n)) for n in "abc"])
    assert res.algos == ["misco-a", "misco-a [selection=paper]", "misco-a-no-nca [selection=paper]"]
    table = R.best_fitness_table(res, res.algos)
    names = [row[0] for row in table.md_rows]
    assert names == ["MISCO-A", "MISCO-A [selection=paper]", "MISCO-A w/o NCA [selection=paper]"]
    assert not R.is_ablation("misco-a-no-nca [selection=paper]")  # not pooled with the default ablation

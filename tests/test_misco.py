"""The MISCO loop: schedule, A-B balancing, bounded proposals, recompiles, the CLI, and kill-and-resume."""

import json
import os
import signal
import subprocess
import sys
import time

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import misco_jax  # noqa: F401
from misco_jax.algorithms import misco
from misco_jax.algorithms.base import run_generation
from misco_jax.algorithms.eda import EDAPrograms
from misco_jax.algorithms.pool import ab_select, add_to_pool, empty_pool
from misco_jax.algorithms.propose import propose
from misco_jax.bodies import is_valid
from experiments.run import main as run_main
from fakes import TINY_PPO, refused, fake_evaluate as _fake_evaluate

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_vae_update_schedule_matches_the_code():
    config = misco.MiscoConfig()
    counts = [config.vae_updates(g) for g in range(40)]
    assert (counts[0], counts[10], counts[20], counts[39]) == (50, 101, 152, 250)
    assert sum(counts) == 5981  # the reference: 5,981 updates per run


def test_ab_select_elites_then_softmax_draws():
    fitness = jnp.array(
        [0.0, 5.0, 1.0, 9.0, 3.0, 0.0, 0.0, 0.0, 0.0, 0.0, 7.0, 2.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 4.0, 0.0]
    )
    count = 21  # the last entry is padding and must never be drawn
    idx, mask = ab_select(
        jax.random.PRNGKey(0), fitness, count, max_batch=50, max_elites=35, elites=True, tau=1.5, paper_alpha=False
    )
    n, n_elite = 10, 2  # floor(21 / 2), floor(21 / 10)
    assert int(mask.sum()) == n and bool(mask[:n].all())
    assert idx[:n_elite].tolist() == [3, 10]  # the two fittest, best first
    assert int(jnp.max(idx[:n])) < count
    # MISCO-B has no elite quota; draws with tau = 1.5 concentrate on the fittest body
    idx_b, _ = ab_select(
        jax.random.PRNGKey(1), fitness, count, max_batch=2000, max_elites=35, elites=False, tau=1.5, paper_alpha=False
    )
    share = float(jnp.mean(idx_b == 3))
    p = np.exp(1.5 * np.asarray(fitness[:count]))
    assert share == pytest.approx(p[3] / p.sum(), abs=0.03)


def test_batch_slots_hold_every_batch_the_pool_can_reach():
    from misco_jax.algorithms.pool import batch_slots

    assert batch_slots(50, 1000) == 50 and batch_slots(50, 16) == 8 and batch_slots(50, 1) == 1
    capacity = 16  # a pool of 8 bodies x 2 generations
    fitness = jnp.linspace(0.0, 1.0, capacity)
    for count in range(capacity + 1):
        idx, mask = ab_select(
            jax.random.PRNGKey(count),
            fitness,
            count,
            max_batch=50,
            max_elites=35,
            elites=True,
            tau=1.5,
            paper_alpha=False,
            slots=batch_slots(50, capacity),
        )
        assert idx.shape == (8,) and int(mask.sum()) == min(count // 2, 50)
        assert int(jnp.max(jnp.where(mask, idx, 0))) < max(count, 1)


def test_ab_select_paper_alpha():
    fitness = jnp.arange(40, dtype=jnp.float64)
    idx, mask = ab_select(
        jax.random.PRNGKey(0), fitness, 40, max_batch=50, max_elites=35, elites=True, tau=1.5, paper_alpha=True
    )
    assert int(mask.sum()) == 20
    assert idx[:14].tolist() == list(range(39, 25, -1))  # floor(0.7 * 20) elites


def test_propose_falls_back_and_never_hangs():
    def invalid_draw(i):
        return np.zeros((25, 5, 5), np.int64)  # empty bodies: never valid

    bodies, stats = propose(invalid_draw, 25, np.random.default_rng(0))
    assert stats == {"drawn": 400, "from_model": 0, "from_random": 25, "accepted_fraction": 0.0}
    assert len({b.tobytes() for b in bodies}) == 25 and all(is_valid(b) for b in bodies)

    def one_design(i):
        return np.tile(np.array([[3, 3, 0, 0, 0]] * 5), (25, 1, 1))

    bodies, stats = propose(one_design, 5, np.random.default_rng(0))
    assert stats["from_model"] == 1 and stats["from_random"] == 4


def test_bad_config_lists_choices():
    with pytest.raises(ValueError, match="misco-a-no-nca"):
        misco.MiscoConfig(algo="misco-c")
    with pytest.raises(ValueError, match="Walker-v0"):
        misco.MiscoConfig(tasks=("Walker-v9",))


# misco-a (one task, the VAE) also runs, with the same checks, in tests/test_optimisation.py
@pytest.mark.parametrize("algo", ["misco-b-no-vae", "misco-a-no-vae"])
def test_loop_keeps_valid_unique_generations_without_recompiling(algo):
    config = misco.MiscoConfig(
        tasks=("Walker-v0", "Climber-v0"),
        algo=algo,
        pop_size=10,
        generations=4,
        vae_updates_low=20,
        vae_updates_high=40,
        ppo=TINY_PPO,
    )
    state = misco.init(jax.random.PRNGKey(0), config)
    chex.clear_trace_counter()
    algo = misco.MiscoAlgorithm(config, programs=EDAPrograms(config, max_traces=1))
    for _ in range(config.generations):  # a second trace of sample or update raises
        [(state, report)] = run_generation([(algo, state)], _fake_evaluate)
        for rep in report["tasks"].values():
            assert len({b.tobytes() for b in rep["bodies"]}) == 10 and all(is_valid(b) for b in rep["bodies"])
    assert state.pool.count.tolist() == [40, 40]
    assert np.asarray(state.pool.generation[0, :40]).tolist() == sum([[g] * 10 for g in range(4)], [])


def test_pool_is_full_error():
    pool = empty_pool(1, 4)
    pool = add_to_pool(pool, 0, np.ones((3, 5, 5)), np.arange(3.0), 0)
    with pytest.raises(ValueError, match="full"):
        add_to_pool(pool, 0, np.ones((3, 5, 5)), np.arange(3.0), 1)


# ------------------------------------------------------------------------------------------- the CLI
def _run_cli(args, env, **kw):
    return subprocess.Popen(
        [sys.executable, "-m", "experiments.run", "--no-progress", *args],
        cwd=ROOT,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        **kw,
    )


def _evaluations(path):
    with open(os.path.join(path, "evaluations.jsonl")) as fh:
        return [{k: r[k] for k in ("task", "generation", "body", "fitness")} for r in map(json.loads, fh)]


def test_kill_and_resume_gives_the_same_run(tmp_path, cli_env, capsys):
    base = ["--preset", "tiny", "--tasks", "Walker-v0", "--generations", "3", "--seed", "4"]
    full = tmp_path / "full"
    proc = _run_cli(base + ["--out", str(full)], cli_env)
    out, err = proc.communicate(timeout=900)
    assert proc.returncode == 0, err[-3000:]
    for name in (
        "config.json",
        "evaluations.jsonl",
        "pool.npz",
        "best/Walker-v0.png",
        "best/Walker-v0.gif",
        "plots/best_fitness.png",
        "plots/cfta.png",
        "plots/kde.png",
    ):
        assert (full / name).exists(), name
    assert "| Walker-v0 | fast | 9 |" in err  # the closing summary table: task, physics, evaluations
    assert "same in exact" in err  # the best controller re-scored in exact

    # killed with SIGKILL just after a checkpoint, then resumed: the same run as the straight one
    killed = tmp_path / "killed"
    proc = _run_cli(base + ["--out", str(killed)], cli_env)
    deadline = time.time() + 900
    while time.time() < deadline and not (killed / "checkpoints" / "1").exists():
        time.sleep(0.2)
    time.sleep(1.0)
    proc.send_signal(signal.SIGKILL)
    proc.communicate()
    assert not (killed / "plots").exists(), "the run finished before it could be killed"
    proc = _run_cli(base + ["--out", str(killed), "--resume"], cli_env)
    out, err = proc.communicate(timeout=900)
    assert proc.returncode == 0, err[-3000:]
    assert _evaluations(killed) == _evaluations(full)
    a, b = np.load(full / "pool.npz"), np.load(killed / "pool.npz")
    for k in ("bodies", "fitness", "count"):
        np.testing.assert_array_equal(a[k], b[k])

    # a corrupt checkpoint is refused with a clear message and nothing is overwritten
    before = (killed / "evaluations.jsonl").read_bytes()
    latest = max((killed / "checkpoints").iterdir(), key=lambda p: int(p.name) if p.name.isdigit() else -1)
    for f in latest.rglob("*"):
        if f.is_file() and f.stat().st_size > 0 and "ocdbt" in str(f):
            f.write_bytes(b"garbage")
    # the refusals run in this process (main() configures nothing in its caller)
    code, err = refused(run_main, ["--no-progress"] + base + ["--out", str(killed), "--resume"], capsys)
    assert code == 2 and "corrupt" in err, err[-2000:]
    assert (killed / "evaluations.jsonl").read_bytes() == before

    # different flags on resume, an existing run without --resume, and unknown names are refused
    for args, message in [
        (base[:-1] + ["5", "--out", str(killed), "--resume"], "different settings"),
        (base + ["--out", str(full)], "already holds a run"),
        (["--tasks", "Walker-v9", "--out", str(tmp_path / "x")], "Climber-v0"),
        (["--algo", "misco-z", "--out", str(tmp_path / "y")], "misco-b-no-vae"),
    ]:
        code, err = refused(run_main, ["--no-progress"] + args, capsys)
        assert code == 2 and message in err, (args, err[-2000:])

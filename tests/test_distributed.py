"""A sweep as two jax.distributed processes on 127.0.0.1 (experiments.launch), against one process with
two host devices; and the refusals at start (other flags, a taken port)."""

import json
import os
import socket
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SWEEP = ["--algos", "ga", "--groups", "Walker-v0", "--seeds", "0", "--preset", "tiny", "--no-progress"]


def _env(devices=None):
    env = dict(os.environ)
    env.pop("XLA_FLAGS", None)
    if devices:
        env["XLA_FLAGS"] = f"--xla_force_host_platform_device_count={devices}"
    return env


def _evaluations(path):
    with open(os.path.join(path, "ga-Walker-v0-seed0", "evaluations.jsonl")) as fh:
        return [(r["task"], r["generation"], r["body"], r["fitness"]) for r in map(json.loads, fh)]


def test_two_processes_give_the_single_process_sweep(tmp_path, cli_env):
    """The same split of bodies over two devices (one per process, or two in one process) gives the same
    bodies and fitness bit for bit; only process 0 writes the run directory."""
    two, one = tmp_path / "two", tmp_path / "one"
    env = dict(cli_env)  # the suite's compilation cache; one host device per process (the launcher's default)
    env.pop("XLA_FLAGS", None)
    proc = subprocess.run(
        [sys.executable, "-m", "experiments.launch", "--processes", "2", "--", *SWEEP, "--out", str(two)],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert "[0] sweep: 1 runs on 2 device(s)" in proc.stdout and "[1] " in proc.stdout
    assert "sweep done" not in "".join(line for line in proc.stdout.splitlines(True) if line.startswith("[1]"))
    env1 = dict(env, XLA_FLAGS="--xla_force_host_platform_device_count=2")
    proc = subprocess.run(
        [sys.executable, "-m", "experiments.sweep", *SWEEP, "--out", str(one)],
        cwd=ROOT,
        env=env1,
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert _evaluations(two) == _evaluations(one) and len(_evaluations(one)) == 6
    assert sorted(os.listdir(two / "ga-Walker-v0-seed0")) == sorted(os.listdir(one / "ga-Walker-v0-seed0"))


def test_processes_with_other_flags_are_refused_at_start(tmp_path):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    procs = [
        subprocess.Popen(
            [
                sys.executable,
                "-m",
                "experiments.sweep",
                *SWEEP[:5],
                str(seed),
                *SWEEP[6:],
                "--out",
                str(tmp_path),
                "--coordinator",
                f"127.0.0.1:{port}",
                "--num-processes",
                "2",
                "--process-id",
                str(i),
            ],
            cwd=ROOT,
            env=_env(1),
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for i, seed in enumerate((0, 1))
    ]
    for p in procs:
        _, err = p.communicate(timeout=300)
        assert p.returncode == 2 and "process(es) [1] run other code or other flags" in err, err[-2000:]
    assert not os.listdir(tmp_path)  # nothing was written


def test_a_taken_port_is_a_clear_error(tmp_path):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        proc = subprocess.run(
            [
                sys.executable,
                "-m",
                "experiments.launch",
                "--processes",
                "2",
                "--port",
                str(port),
                "--",
                *SWEEP,
                "--out",
                str(tmp_path / "x"),
            ],
            cwd=ROOT,
            env=_env(),
            capture_output=True,
            text=True,
            timeout=300,
        )
    assert proc.returncode == 2 and f"port {port} is taken" in proc.stderr, proc.stdout[-2000:] + proc.stderr
    assert "cannot listen on" in proc.stdout

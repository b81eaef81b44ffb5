"""experiments.launch with a stand-in program: output, failures, signals, orphans and the port."""

import os
import signal
import subprocess
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _launch(mode, *extra, env_extra=None, **kw):
    env = dict(os.environ, LAUNCH_CHILD=mode, PYTHONPATH=os.path.join(ROOT, "tests"), **(env_extra or {}))
    env.pop("XLA_FLAGS", None)
    cmd = [
        sys.executable,
        "-m",
        "experiments.launch",
        "--module",
        "launch_child",
        "--grace",
        "2",
        *extra,
        "--",
        "--algos",
        "ga",
    ]
    return subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kw)


def test_every_process_runs_with_its_id_one_device_and_a_prefix():
    proc = _launch("ok", "--processes", "3")
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err
    for i in range(3):
        assert f"[{i}] child {i} of 3 port" in out and f"[{i}] child {i} done" in out
    assert "--xla_force_host_platform_device_count=1" in out


def test_one_failure_stops_the_others_and_fails_the_launch():
    t0 = time.monotonic()
    proc = _launch("fail", "--processes", "2")
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 3 and "process 1 exited with status 3" in err, (out, err)
    assert time.monotonic() - t0 < 30  # process 0 (sleeping 600 s) was stopped


def test_sigterm_is_forwarded_and_no_process_is_left(tmp_path):
    pids = tmp_path / "pids"
    proc = _launch("hang", "--processes", "2", env_extra={"LAUNCH_PIDS": str(pids)})
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline and (not pids.exists() or len(pids.read_text().split()) < 2):
        time.sleep(0.1)
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 128 + signal.SIGTERM and "child 0 got SIGTERM" in out and "child 1 got SIGTERM" in out
    for pid in map(int, pids.read_text().split()):
        assert not os.path.exists(f"/proc/{pid}") or "zombie" in open(f"/proc/{pid}/status").read().lower()


def test_children_die_with_a_killed_launcher(tmp_path):
    pids = tmp_path / "pids"
    proc = _launch("hang", "--processes", "2", env_extra={"LAUNCH_PIDS": str(pids)})
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline and (not pids.exists() or len(pids.read_text().split()) < 2):
        time.sleep(0.1)
    proc.kill()  # -9: no handler runs; the parent-death signal stops the children
    proc.communicate(timeout=30)
    time.sleep(1.0)
    alive = [
        pid
        for pid in map(int, pids.read_text().split())
        if os.path.exists(f"/proc/{pid}") and "zombie" not in open(f"/proc/{pid}/status").read().lower()
    ]
    assert not alive


def test_a_taken_port_starts_again_elsewhere_or_is_a_clear_error(tmp_path):
    proc = _launch("bind", "--processes", "2", env_extra={"LAUNCH_MARKER": str(tmp_path / "m")})
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 0 and "was taken, starting again" in err, (out, err)
    proc = _launch("bind", "--processes", "2", "--port", "45678", env_extra={"LAUNCH_MARKER": str(tmp_path / "n")})
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 2 and "port 45678 is taken" in err, (out, err)


def test_the_launcher_refuses_flags_it_sets():
    out = subprocess.run(
        [sys.executable, "-m", "experiments.launch", "--processes", "2", "--", "--process-id", "0"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 2 and "--process-id" in out.stderr

"""Shared helpers for the benchmarks: naming the machine and merging results into JSON files."""

from __future__ import annotations

import json
import os
import platform
import socket
import subprocess
import tempfile
import time

RESULTS_DIR = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results")


def machine_name() -> str:
    """A short description of this machine: CPU model and core count, or the accelerator."""
    try:
        import jax

        dev = jax.devices()[0]
        if dev.platform != "cpu":
            return f"{dev.device_kind} ({dev.platform})"
    except Exception:
        pass
    model = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    model = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return f"{model}, {os.cpu_count()} cores"


def commit() -> str:
    """The checked-out commit (with '+dirty' when the tree has uncommitted changes), or 'unknown'."""
    here = os.path.dirname(os.path.abspath(__file__))
    try:
        rev = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], cwd=here, capture_output=True, text=True, check=True
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"], cwd=here, capture_output=True, text=True
        ).stdout.strip()
        return rev + ("+dirty" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def write_result(name: str, row: dict, key: tuple) -> str:
    """Merge `row` into benchmarks/results/<name>.json, replacing a row with the same key; atomic."""
    os.makedirs(RESULTS_DIR, exist_ok=True)
    path = os.path.join(RESULTS_DIR, f"{name}.json")
    rows = []
    if os.path.exists(path):
        try:
            with open(path) as fh:
                rows = json.load(fh)
        except (OSError, ValueError):
            rows = []
    row = dict(row, recorded=time.strftime("%Y-%m-%dT%H:%M:%S"), host=socket.gethostname())
    rows = [r for r in rows if tuple(r.get(k) for k in key) != tuple(row.get(k) for k in key)] + [row]
    fd, tmp = tempfile.mkstemp(dir=RESULTS_DIR, suffix=".tmp")
    with os.fdopen(fd, "w") as fh:
        json.dump(rows, fh, indent=1)
    os.replace(tmp, path)
    return path

"""Start a sweep as N local processes of one jax.distributed job. `python -m experiments.launch --help`.

    python -m experiments.launch --processes 2 -- --algos misco-a,ga --groups g1 --seeds 0 1 --preset tiny

Everything after `--` goes to `python -m experiments.sweep` in every process, which the launcher gives
`--coordinator 127.0.0.1:PORT --num-processes N --process-id I`. Each process gets one XLA host device
(unless XLA_FLAGS already sets a count) and JAX's CPU collectives (gloo) talk over 127.0.0.1.

- The port: a free one from the OS unless --port is given. If the coordinator cannot bind it (another
  program took it in between), the launcher starts again on a new port, at most three times; a port
  given with --port that is taken is a clear error.
- Output: every line of every process, prefixed with `[I]`.
- Signals: SIGINT and SIGTERM go to every process; what is still running after --grace seconds is
  killed. A process also dies with the launcher (Linux's parent-death signal), so none is orphaned.
- Exit status: 0 when every process exits 0; otherwise the launcher stops the others and exits with
  the first failure's status (1 where that was a signal), or 128 + the signal it forwarded.
"""

from __future__ import annotations

import argparse
import ctypes
import os
import signal
import socket
import subprocess
import sys
import threading
import time

BIND_ERRORS = (
    "cannot listen on",
    "address already in use",
    "failed to bind",
    "failed to start rpc server",
    "failed to add port",
)
PORT_TRIES = 3


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m experiments.launch",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--processes", type=int, required=True, help="local processes (at least 1)")
    p.add_argument("--port", type=int, default=None, help="the coordinator's port (default: a free one)")
    p.add_argument("--grace", type=float, default=10.0, help="seconds between SIGTERM and SIGKILL")
    p.add_argument("--module", default="experiments.sweep", help=argparse.SUPPRESS)  # tests start other programs
    p.add_argument("sweep_args", nargs=argparse.REMAINDER, help="-- then the sweep's arguments")
    return p


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _die_with_parent() -> None:
    """In the child, before exec: get SIGTERM when the launcher dies (prctl PR_SET_PDEATHSIG)."""
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)
    except OSError:
        pass


class Job:
    """N processes of one program, their output streamed with a prefix."""

    def __init__(self, argvs: list[list[str]], env: dict):
        self.procs, self.lines, self._threads = [], [[] for _ in argvs], []
        for i, argv in enumerate(argvs):
            proc = subprocess.Popen(
                argv,
                env=env,
                stdout=subprocess.PIPE,
                stderr=subprocess.STDOUT,
                text=True,
                bufsize=1,
                preexec_fn=_die_with_parent,
            )
            self.procs.append(proc)
            t = threading.Thread(target=self._pump, args=(i, proc), daemon=True)
            t.start()
            self._threads.append(t)

    def _pump(self, i: int, proc) -> None:
        for line in proc.stdout:
            self.lines[i].append(line)
            sys.stdout.write(f"[{i}] {line}")
            sys.stdout.flush()

    def signal(self, sig) -> None:
        for p in self.procs:
            if p.poll() is None:
                try:
                    p.send_signal(sig)
                except ProcessLookupError:
                    pass

    def stop(self, grace: float) -> None:
        """SIGTERM to those still running, SIGKILL after `grace` seconds."""
        self.signal(signal.SIGTERM)
        deadline = time.monotonic() + grace
        while time.monotonic() < deadline and any(p.poll() is None for p in self.procs):
            time.sleep(0.05)
        self.signal(signal.SIGKILL)
        for p in self.procs:
            p.wait()

    def finish(self) -> None:
        for t in self._threads:
            t.join(timeout=5)


def run(args, env=None) -> int:
    n = args.processes
    sweep_args = list(args.sweep_args)
    if sweep_args[:1] == ["--"]:
        sweep_args = sweep_args[1:]
    taken = {"--coordinator", "--num-processes", "--process-id"} & {a.split("=")[0] for a in sweep_args}
    if taken:
        print(f"error: the launcher sets {', '.join(sorted(taken))} itself", file=sys.stderr)
        return 2
    env = dict(os.environ if env is None else env)
    if "xla_force_host_platform_device_count" not in env.get("XLA_FLAGS", ""):
        env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=1").strip()
    stopping = {"signal": None}
    job = None

    def forward(sig, _frame):
        stopping["signal"] = sig
        if job is not None:
            job.signal(sig)

    old = {s: signal.signal(s, forward) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        for _ in range(PORT_TRIES if args.port is None else 1):
            port = args.port or free_port()
            argvs = [
                [
                    sys.executable,
                    "-m",
                    args.module,
                    *sweep_args,
                    "--coordinator",
                    f"127.0.0.1:{port}",
                    "--num-processes",
                    str(n),
                    "--process-id",
                    str(i),
                ]
                for i in range(n)
            ]
            print(f"launch: {n} processes, coordinator 127.0.0.1:{port}", file=sys.stderr, flush=True)
            job = Job(argvs, env)
            status = _watch(job, args.grace, stopping)
            job.finish()
            text = "".join(job.lines[0]).lower()
            if status != 0 and stopping["signal"] is None and any(e in text for e in BIND_ERRORS):
                if args.port is not None:
                    print(f"error: port {port} is taken; choose another --port", file=sys.stderr)
                    return 2
                print(f"launch: port {port} was taken, starting again on another", file=sys.stderr)
                continue
            return status
        print(f"error: no free port after {PORT_TRIES} tries", file=sys.stderr)
        return 2
    finally:
        for s, h in old.items():
            signal.signal(s, h)


def _watch(job: Job, grace: float, stopping: dict) -> int:
    """Wait for the job; on the first failure stop the others. The first failure's status, else 0."""
    while True:
        if stopping["signal"] is not None:  # forwarded already: give them `grace` seconds, then kill
            deadline = time.monotonic() + grace
            while time.monotonic() < deadline and any(p.poll() is None for p in job.procs):
                time.sleep(0.05)
            job.stop(0)
            return 128 + int(stopping["signal"])
        codes = [p.poll() for p in job.procs]
        failed = [(i, c) for i, c in enumerate(codes) if c not in (None, 0)]
        if failed:
            i, c = failed[0]
            if any(c is None for c in codes):
                print(f"launch: process {i} exited with status {c}; stopping the others", file=sys.stderr, flush=True)
                job.stop(grace)
            return c if c > 0 else 1
        if all(c == 0 for c in codes):
            return 0
        time.sleep(0.05)


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.processes < 1:
        parser.error("--processes must be at least 1")
    if args.port is not None and not 0 < args.port < 65536:
        parser.error("--port must be between 1 and 65535")
    return run(args)


if __name__ == "__main__":
    sys.exit(main())

"""A stand-in for the sweep under experiments.launch (tests/test_launch.py): behaviour from LAUNCH_CHILD."""

import os
import signal
import sys
import time

args = sys.argv[1:]
pid = int(args[args.index("--process-id") + 1])
port = args[args.index("--coordinator") + 1].rsplit(":", 1)[1]
mode = os.environ.get("LAUNCH_CHILD", "ok")
print(
    f"child {pid} of {args[args.index('--num-processes') + 1]} port {port} flags {os.environ.get('XLA_FLAGS')}",
    flush=True,
)
if mode == "ok":
    print(f"child {pid} done", flush=True)
elif mode == "fail":
    if pid == 1:
        time.sleep(0.5)
        sys.exit(3)
    time.sleep(600)
elif mode == "hang":
    signal.signal(signal.SIGTERM, lambda *a: (print(f"child {pid} got SIGTERM", flush=True), sys.exit(0)))
    with open(os.environ["LAUNCH_PIDS"], "a") as fh:
        fh.write(f"{os.getpid()}\n")
    time.sleep(600)
elif mode == "bind":
    marker = os.environ["LAUNCH_MARKER"]
    if pid == 0 and not os.path.exists(marker):
        open(marker, "w").close()
        print("RuntimeError: Failed to bind: Address already in use", flush=True)
        sys.exit(1)
    print(f"child {pid} done", flush=True)

"""Population-PPO evaluations spread over worker processes, so that every CPU core trains bodies.

XLA-CPU runs one program on about one core: on the 2-core development CPU a population-PPO program
used ~1.3 cores, a second program on a second host device in the same process ran no faster, but two
processes each training a population ran side by side at nearly full speed (see DEVELOPERS.md). A
`WorkerPool` therefore starts `workers` spawned processes, each with its own JAX, and hands them
`(task, bodies)` jobs. A job runs `base.ppo_evaluate`, the very program the parent would run for the same
bodies, so a body's fitness and controller do not depend on the number of workers (a body's result does not
depend on its batch; see `base.bucket_size`).

Workers share the parent's persistent compilation cache, report training progress through a queue, and
exit on their own when the parent process dies (a run killed with SIGKILL leaves no orphans behind)."""
from __future__ import annotations

import concurrent.futures as futures
import multiprocessing
import os
import queue as queue_lib
import threading
import time

import numpy as np

from misco_jax.algorithms.base import bucket_size, ppo_evaluate

# Set once per worker process by _worker_init (the executor's initializer); never set in the parent.
_PROGRESS_QUEUE = None


def available_cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def default_workers() -> int:
    """One worker per CPU core on a CPU backend; none (in-process) on an accelerator or a 1-core CPU."""
    import jax
    if jax.default_backend() != "cpu":
        return 1
    return available_cores()


def _watch_parent(parent_pid: int) -> None:
    while True:
        if os.getppid() != parent_pid:
            os._exit(1)
        time.sleep(0.5)


def _worker_init(parent_pid: int, cache_dir: str | None, min_compile_secs: float, progress_queue) -> None:
    global _PROGRESS_QUEUE
    _PROGRESS_QUEUE = progress_queue
    threading.Thread(target=_watch_parent, args=(parent_pid,), daemon=True).start()
    import misco_jax
    # a process of our own, configured like the command line that spawned it (XLA_FLAGS is inherited)
    misco_jax.configure(compilation_cache=cache_dir or None, min_compile_secs=min_compile_secs, x64=True)


def _run_job(task: str, bodies: np.ndarray, ppo, ppo_seed: int, share: float, pad_multiple: int) -> dict:
    def progress(n, _state):
        if _PROGRESS_QUEUE is not None:
            _PROGRESS_QUEUE.put(n * share)

    t0 = time.perf_counter()
    ev = ppo_evaluate(task, bodies, ppo, ppo_seed, progress=progress, pad_multiple=pad_multiple)
    return {"fitness": ev.fitness, "contact_overflow": ev.contact_overflow,
            "controllers": [ev.export(i) for i in range(len(bodies))], "seconds": time.perf_counter() - t0}


def chunk_sizes(n: int, workers: int, multiple: int = 8) -> list[int]:
    """Split n bodies into jobs of a multiple of `multiple` bodies (the last one padded by ppo_evaluate),
    about one job per worker, so that a large population keeps every worker busy."""
    if n <= 0:
        return []
    per_worker = -(-n // max(workers, 1))  # ceil(n / workers)
    size = -(-per_worker // multiple) * multiple
    out = [size] * (n // size)
    return out + ([n % size] if n % size else [])


class WorkerPool:
    """`workers` spawned processes that train PPO populations; use as a context manager or call close()."""

    def __init__(self, workers: int):
        if not isinstance(workers, int) or workers < 1:
            raise ValueError(f"workers must be a positive integer, got {workers!r}")
        import jax
        self.workers = workers
        self._seconds_per_body: dict[str, float] = {}  # measured per task, to start the longest jobs first
        context = multiprocessing.get_context("spawn")  # JAX's threads do not survive fork
        self._progress = context.Queue()
        cache_dir = jax.config.jax_compilation_cache_dir
        min_secs = float(jax.config.jax_persistent_cache_min_compile_time_secs)
        self._executor = futures.ProcessPoolExecutor(
            max_workers=workers, mp_context=context, initializer=_worker_init,
            initargs=(os.getpid(), cache_dir, min_secs, self._progress))

    def evaluate(self, jobs, ppo, ppo_seed: int, progress=None, pad_multiple: int = 8) -> list[dict]:
        """Train every job, a list of (task, bodies, share) with share the fraction of the task's bodies it
        holds (for progress: a task's bar advances by num_updates in all); each job is padded to a multiple
        of `pad_multiple` bodies (base.ppo_evaluate). Jobs start longest first, by body
        count and each task's cost per body in earlier calls (results never depend on the order). Returns,
        in job order, dicts with fitness (n,), contact_overflow (n,), controllers (n npz dicts,
        rl.controller layout) and seconds."""
        order = sorted(range(len(jobs)), key=lambda j: -self._expected_seconds(jobs[j][0], len(jobs[j][1])))
        pending = {self._executor.submit(_run_job, jobs[j][0], np.asarray(jobs[j][1]), ppo, ppo_seed,
                                         jobs[j][2], pad_multiple): j for j in order}
        results: dict[int, dict] = {}
        try:
            while pending:
                done, _ = futures.wait(list(pending), timeout=0.25, return_when=futures.FIRST_COMPLETED)
                self._drain(progress)
                for f in done:
                    results[pending.pop(f)] = f.result()
        except futures.process.BrokenProcessPool as e:
            raise RuntimeError("a PPO worker process died (out of memory, or killed); the generation was not "
                               "recorded and the run can continue with --resume") from e
        finally:
            for f in pending:
                f.cancel()
        self._drain(progress)
        for j, r in results.items():
            self._seconds_per_body[jobs[j][0]] = r["seconds"] / bucket_size(len(jobs[j][1]))
        return [results[j] for j in range(len(jobs))]

    def _expected_seconds(self, task: str, n: int) -> float:
        """For scheduling only (longest job first): n bodies times the task's last measured cost per body."""
        known = list(self._seconds_per_body.values())
        return bucket_size(n) * self._seconds_per_body.get(task, max(known) if known else 1.0)

    def _drain(self, progress) -> None:
        while True:
            try:
                n = self._progress.get_nowait()
            except queue_lib.Empty:
                return
            if progress is not None:
                progress(n, None)

    def close(self) -> None:
        self._executor.shutdown(wait=True, cancel_futures=True)

    def __enter__(self) -> "WorkerPool":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

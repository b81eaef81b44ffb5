"""Worker processes for population PPO: how tasks are cut into jobs, and bad settings refused.

That a run trained in worker processes equals one trained in-process, and that workers die with a
killed parent, is tested end to end in tests/test_misco.py (kill-and-resume)."""
import pytest

from misco_jax.algorithms.base import bucket_size, run_generation
from misco_jax.algorithms.workers import WorkerPool, chunk_sizes


def test_chunks_are_multiples_of_eight_and_cover_every_body():
    assert chunk_sizes(0, 2) == []
    assert chunk_sizes(3, 2) == [3]
    assert chunk_sizes(8, 2) == [8]
    assert chunk_sizes(25, 2) == [16, 9]
    assert chunk_sizes(56, 2) == [32, 24]
    assert chunk_sizes(56, 1) == [56]
    for n in range(1, 100):
        for workers in (1, 2, 3, 4):
            sizes = chunk_sizes(n, workers)
            assert sum(sizes) == n
            assert all(s % 8 == 0 for s in sizes[:-1])
            assert len(sizes) <= max(workers, 1) + 1


def test_a_fixed_population_splits_evenly_and_no_batch_holds_two():
    assert chunk_sizes(25, 2, 1) == [13, 12]
    assert chunk_sizes(56, 2, 1) == [28, 28]
    assert chunk_sizes(3, 2, 1) == [2, 1]
    for n in range(1, 60):
        sizes = chunk_sizes(n, 2, 1)
        assert sum(sizes) == n and max(sizes) - min(sizes) <= 1
    # a 2-member batch compiles differently (base.bucket_size), so ppo_evaluate pads it to 3
    assert [bucket_size(n, 1) for n in (1, 2, 3, 13)] == [1, 3, 3, 13]
    assert [bucket_size(n) for n in (1, 2, 9, 25)] == [8, 8, 16, 32]


def test_bad_worker_counts_and_pool_with_mesh_are_refused():
    with pytest.raises(ValueError, match="positive"):
        WorkerPool(0)

    class Pool:
        workers = 2

    with pytest.raises(ValueError, match="pool or mesh"):
        run_generation([(object(), None)], pool=Pool(), mesh=object())
    with pytest.raises(ValueError, match="pool or mesh"):
        run_generation([(object(), None)], lambda *a, **k: None, pool=Pool())

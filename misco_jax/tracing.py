"""`jit` with an optional bound on how often the function may be traced, for tests of "a new body, seed or
hyperparameter is data and does not recompile" (chex.assert_max_traces). The library's own programs pass
max_traces=None: nothing is checked, and nothing is counted."""

from __future__ import annotations

import jax


def jit(fn, max_traces: int | None = None, **jit_kwargs):
    """jax.jit(fn, **jit_kwargs); with max_traces, tracing fn a (max_traces + 1)-th time raises AssertionError.

    chex keys its counters on the call stack at wrapping time and fn's source, so programs built the same
    way share a counter: a test that checks traces builds one set of programs (with
    `chex.clear_trace_counter()` first)."""
    if max_traces is not None:
        import chex  # a test-time dependency of the check only

        fn = chex.assert_max_traces(fn, n=max_traces)
    return jax.jit(fn, **jit_kwargs)

"""Test configuration: a persistent compilation cache so each program compiles once across runs."""
import os

import pytest

import misco_jax

_CACHE = os.environ.get("MISCO_JAX_TEST_CACHE", os.path.join(os.path.dirname(os.path.dirname(__file__)), ".jax_cache"))
# The cache and the XLA-CPU flags; x64 stays off, JAX's default, as a user has it: the library enables
# float64 where it needs it, and tests that compare internals at float64 enable it themselves.
misco_jax.configure(compilation_cache=_CACHE, min_compile_secs=0.5)

DATA = os.path.join(os.path.dirname(__file__), "data")


@pytest.fixture(autouse=True)
def _jax_defaults():
    """Tests that call a command line's main() in-process get its process options (x64 on, as
    misco_jax.configure sets it for command lines); the next test starts from JAX's default again."""
    yield
    import jax
    jax.config.update("jax_enable_x64", False)


@pytest.fixture(scope="session")
def cli_env():
    """Environment for tests that start `python -m experiments...`: the same persistent cache as this
    process, so a program one test's subprocess compiled is reused by the next (JAX keys the cache on the
    program, the XLA flags and the devices, so differently configured runs never share an entry)."""
    return dict(os.environ, MISCO_JAX_CACHE=_CACHE)

"""Test configuration: a persistent compilation cache so each program compiles once across runs."""

import os

import pytest

import misco_jax

_CACHE = os.environ.get("MISCO_JAX_TEST_CACHE", os.path.join(os.path.dirname(os.path.dirname(__file__)), ".jax_cache"))
# The cache (every program, the small ones too, as the command lines store them: a worker or subprocess
# then reuses the small programs another one built), the XLA-CPU flags and x64 on, as the command lines
# configure their processes: many tests drive internals (the algorithms' compiled programs, the physics)
# with numpy float64 inputs. The library under JAX's defaults (x64 off) is tested in fresh processes
# (test_import_purity.py) and by the tests that take the `x64_off` fixture.
misco_jax.configure(compilation_cache=_CACHE, x64=True)

DATA = os.path.join(os.path.dirname(__file__), "data")
# the tasks recorded in tests/data/parity (EvoGym's first nine); the others are in tests/data/parity_suite
FIRST_NINE = (
    "Walker-v0",
    "Climber-v0",
    "DownStepper-v0",
    "Carrier-v0",
    "Pusher-v0",
    "Catcher-v0",
    "PlatformJumper-v0",
    "Flipper-v0",
    "Jumper-v0",
)


@pytest.fixture(autouse=True)
def _suite_x64():
    """Every test starts with the suite's setting (x64 on), whatever the test before it set."""
    import jax

    jax.config.update("jax_enable_x64", True)
    yield


@pytest.fixture
def x64_off():
    """JAX's default configuration, as a user has it: x64 off for this test."""
    import jax

    jax.config.update("jax_enable_x64", False)
    yield
    jax.config.update("jax_enable_x64", True)


@pytest.fixture(scope="session")
def cli_env():
    """Environment for tests that start `python -m experiments...`: the same persistent cache as this
    process, so a program one test's subprocess compiled is reused by the next (JAX keys the cache on the
    program, the XLA flags and the devices, so differently configured runs never share an entry)."""
    return dict(os.environ, MISCO_JAX_CACHE=_CACHE)


# The heaviest files first: with `--dist loadfile` each file goes to a worker in collection order, so a
# long file collected last would run alone at the end (the order of the rest is kept).
HEAVY_FIRST = (
    "test_report.py",
    "test_parity_suite.py",
    "test_make_train.py",
    "test_misco.py",
    "test_sweep.py",
    "test_parity.py",
    "test_ppo.py",
    "test_fast.py",
    "test_failures.py",
)


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(HEAVY_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))

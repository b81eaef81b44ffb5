"""Names vulture (the dead-code check in .ci/run) cannot see used: framework hooks and public API."""

# ruff: noqa
setup  # flax.linen.Module.setup, called by flax
_  # custom_vmap rules registered by decorator (misco_jax/sim/fast.py)
make_train  # public API (docs/training.md), used by tests in child processes
_suite_x64, x64_off, _x64, pytest_collection_modifyitems  # pytest fixtures and hooks, used by name
time_constant  # neat-python gene attribute set by tests
mu, sd, returned, m_i, gymnax  # tests unpack or import for the side effect
backend  # brax.envs.Env.backend, read by brax

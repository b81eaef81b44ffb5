"""MISCO-A, MISCO-B and MorphVAE optimise: on a cheap stand-in objective their model update raises the
fitness within a few generations, and the same loop with an update that does nothing does not."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import misco_jax  # noqa: F401
from misco_jax.algorithms import misco, morphvae
from misco_jax.algorithms.base import run_generation
from misco_jax.bodies import is_valid
from fakes import TINY_PPO, evaluator

# the stand-in objective: actuator voxels where this walker has a voxel (at most 22)
TARGET = np.array([[3, 3, 3, 3, 3], [3, 3, 3, 3, 3], [3, 3, 0, 3, 3], [3, 3, 0, 3, 3], [3, 3, 0, 3, 3]])
# Measured (seed 0, mean fitness of the generation): MISCO-A 9.7 -> 16.7 in 5 generations, MISCO-B
# 9.7 -> 18.2, MorphVAE 9.5 -> 17.7 in 6; with the update disabled at most +1.2 (MorphVAE 9.5 -> 10.7).
MIN_GAIN = 3.0


_pattern_evaluate = evaluator(lambda b: np.sum(np.isin(b, (3, 4)) & (TARGET != 0)))


class _NoUpdate:
    """The algorithm's programs with a model update that takes no step: the deliberately broken control."""

    def __init__(self, progs):
        self._progs = progs
        self.update = lambda params, opt, key, pool, n, reset: progs.update(params, opt, key, pool, jnp.int32(0), reset)

    def __getattr__(self, name):  # sample, init_params, optimizer: the real ones
        return getattr(self._progs, name)


def _algorithm(name: str, broken: bool):
    common = dict(tasks=("Walker-v0",), pop_size=10, ppo=TINY_PPO)
    if name == "morphvae":
        config, cls = (
            morphvae.Config(generations=6, vae_updates_low=200, vae_updates_high=400, **common),
            morphvae.Algorithm,
        )
    else:
        config, cls = (
            misco.MiscoConfig(algo=name, generations=5, vae_updates_low=30, vae_updates_high=60, **common),
            misco.MiscoAlgorithm,
        )
    if broken:
        base = cls
        cls = type("Broken", (base,), {"programs": lambda self: _NoUpdate(base.programs(self))})
    return cls(config)


def _mean_fitness_per_generation(algo):
    state, means = algo.init(jax.random.PRNGKey(0)), []
    while not algo.done(state):
        [(state, report)] = run_generation([(algo, state)], _pattern_evaluate)
        rep = report["tasks"]["Walker-v0"]
        assert len({b.tobytes() for b in rep["bodies"]}) == 10 and all(is_valid(b) for b in rep["bodies"])
        means.append(float(np.mean(rep["fitness"])))
    return means


@pytest.mark.parametrize("name", ["misco-a", "misco-b", "morphvae"])
def test_the_model_update_raises_fitness_and_a_broken_one_does_not(name):
    means = _mean_fitness_per_generation(_algorithm(name, broken=False))
    assert means[-1] - means[0] >= MIN_GAIN, means
    control = _mean_fitness_per_generation(_algorithm(name, broken=True))
    assert control[0] == means[0]  # the same first generation: only the update differs
    assert control[-1] - control[0] < MIN_GAIN, control


def test_bounded_tracing_raises_on_a_retrace():
    """What the no-recompile tests rely on: misco_jax.tracing.jit(fn, n) raises at the (n + 1)-th trace."""
    import chex
    from misco_jax import tracing

    chex.clear_trace_counter()
    f = tracing.jit(lambda x: x * 2, max_traces=1)
    f(jnp.ones(3))
    f(jnp.zeros(3))  # same shape: cached, no trace
    with pytest.raises(AssertionError, match="traced > 1"):
        f(jnp.ones(4))
    assert tracing.jit(lambda x: x + 1)(jnp.ones(2)).shape == (2,)  # without a bound nothing is checked

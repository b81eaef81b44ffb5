"""Observation and action spaces: gymnax's `spaces.Box` when gymnax is installed, else a look-alike.

gymnax is not a dependency; `Env.observation_space` and `Env.action_space` return what `box` gives."""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp


@dataclasses.dataclass(frozen=True)
class Box:
    """gymnax's `spaces.Box` fields and methods, for when gymnax is not installed."""

    low: float
    high: float
    shape: tuple
    dtype: Any = jnp.float32

    def sample(self, key):
        return jax.random.uniform(key, self.shape, minval=self.low, maxval=self.high).astype(self.dtype)

    def contains(self, x) -> jnp.ndarray:
        x = jnp.asarray(x)
        return (x.shape == self.shape) & jnp.all(x >= self.low) & jnp.all(x <= self.high)


def box(low: float, high: float, shape: tuple, dtype) -> Any:
    """gymnax's `spaces.Box(low, high, shape, dtype)` if gymnax imports, else `Box`."""
    try:
        from gymnax.environments import spaces
    except ImportError:
        return Box(low, high, tuple(shape), dtype)
    return spaces.Box(low, high, tuple(shape), dtype)

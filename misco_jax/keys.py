"""PRNG keys at the API boundary: typed keys (`jax.random.key`) and legacy ones (`jax.random.PRNGKey`).

Every public function that takes a key accepts either kind. Inside, keys are kept as their raw uint32
data, so states, checkpoints and `jnp.where` over states hold plain arrays whichever kind came in, and
a run checkpointed after a typed key resumes like one started from a legacy key of the same seed."""

from __future__ import annotations

import jax
import jax.numpy as jnp


def raw_key(key):
    """The key's uint32 data: `jax.random.key_data` of a typed key, a legacy key as it is."""
    if jnp.issubdtype(getattr(key, "dtype", None), jax.dtypes.prng_key):
        return jax.random.key_data(key)
    return key

"""The devices a body population is split over (one mesh axis 'bodies', on one host or, with jax.distributed,
many), and fetching results that may live on other processes."""
from __future__ import annotations

import jax
import numpy as np
from jax.sharding import Mesh


def body_mesh(devices=None) -> Mesh:
    """A 1-D mesh named 'bodies' over `devices` (default: every device of every process)."""
    devices = jax.devices() if devices is None else list(devices)
    return Mesh(np.asarray(devices), ("bodies",))


def to_host(x) -> np.ndarray:
    """A (possibly multi-process) array as one numpy array on every process."""
    if isinstance(x, jax.Array) and not x.is_fully_addressable:
        from jax.experimental import multihost_utils
        return np.asarray(multihost_utils.process_allgather(x, tiled=True))
    return np.asarray(x)

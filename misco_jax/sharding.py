"""Spreading a body population over devices: one mesh axis 'bodies', on one host or (jax.distributed) many."""
from __future__ import annotations

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec


def body_mesh(devices=None) -> Mesh:
    """A 1-D mesh named 'bodies' over `devices` (default: every device of every process)."""
    devices = jax.devices() if devices is None else list(devices)
    return Mesh(np.asarray(devices), ("bodies",))


def _place(tree, sharding):
    def place(x):
        x = np.asarray(x)
        return jax.make_array_from_callback(x.shape, sharding, lambda idx: x[idx])
    return jax.tree.map(place, tree)


def shard_leading(tree, mesh: Mesh):
    """Every array leaf (all with the population as leading axis) split over the mesh's 'bodies' axis.
    Works across processes: each process supplies the shards its devices hold from its own (identical)
    host copy."""
    sizes = {int(np.shape(x)[0]) for x in jax.tree.leaves(tree)}
    if len(sizes) != 1:
        raise ValueError(f"leaves disagree on the population size: {sorted(sizes)}")
    n = sizes.pop()
    if n % mesh.devices.size:
        raise ValueError(f"population {n} does not split evenly over {mesh.devices.size} devices; pad it")
    return _place(tree, NamedSharding(mesh, PartitionSpec("bodies")))


def replicate(tree, mesh: Mesh):
    """Every array leaf copied whole to each device of the mesh."""
    return _place(tree, NamedSharding(mesh, PartitionSpec()))


def to_host(x) -> np.ndarray:
    """A (possibly multi-process) array as one numpy array on every process."""
    if isinstance(x, jax.Array) and not x.is_fully_addressable:
        from jax.experimental import multihost_utils
        return np.asarray(multihost_utils.process_allgather(x, tiled=True))
    return np.asarray(x)

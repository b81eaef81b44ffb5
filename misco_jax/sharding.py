"""The devices a body population or an env batch is split over (one mesh axis, on one host or, with
jax.distributed, many), and fetching results that may live on other processes."""
from __future__ import annotations

import jax
import numpy as np
from jax.sharding import Mesh


def body_mesh(devices=None) -> Mesh:
    """A 1-D mesh named 'bodies' over `devices` (default: every device of every process)."""
    return _mesh(jax.devices() if devices is None else devices, "bodies")


def _mesh(devices, axis: str) -> Mesh:
    return Mesh(np.asarray(list(devices)), (axis,))


def to_host(x) -> np.ndarray:
    """A (possibly multi-process) array as one numpy array on every process."""
    if isinstance(x, jax.Array) and not x.is_fully_addressable:
        from jax.experimental import multihost_utils
        return np.asarray(multihost_utils.process_allgather(x, tiled=True))
    return np.asarray(x)


def shard_batch(tree, axes=0, devices=None):
    """Place a batched pytree on `devices` (default: every local device), split along its batch axis.

    `axes` is 0 or None, or a prefix pytree of them (as `Env.batch_axes()` is for `EnvParams`): leaves
    under 0 are split along their leading axis, leaves under None are copied whole to every device. A
    program jitted over the result then runs one slice of the batch per device, side by side; on a
    CPU that is how one process uses more than one core (XLA_FLAGS=--xla_force_host_platform_device_count=N
    before JAX starts gives N host devices). Each env's result is the same as on one device. For the
    simulator, `split_over_devices` runs the slices faster than a plain jit does."""
    devices = jax.local_devices() if devices is None else list(devices)
    mesh = _mesh(devices, "batch")
    split = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("batch"))
    whole = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec())

    def place(axis, subtree):
        if axis not in (0, None):
            raise ValueError(f"shard_batch: batch axes must be 0 or None, got {axis!r}")

        def put(x):
            if axis == 0 and (np.ndim(x) == 0 or np.shape(x)[0] % len(devices)):
                raise ValueError(f"shard_batch: a batch of {np.shape(x)[:1] or 'a scalar'} does not split evenly "
                                 f"over {len(devices)} devices; use a batch that is a multiple of {len(devices)}")
            return jax.device_put(x, split if axis == 0 else whole)

        return jax.tree.map(put, subtree)

    return jax.tree.map(place, axes, tree, is_leaf=lambda x: x is None)


def split_over_devices(fn, in_axes, devices=None):
    """`fn` (a function of batched arguments, every output batched on axis 0) run as one independent
    slice of the batch per device: `jax.shard_map` over a 1-D mesh, no exchange between devices.

    `in_axes` is a tuple with one entry per argument, each 0, None or a prefix pytree of them (as for
    `shard_batch`). Unlike a jit over `shard_batch`ed inputs, where XLA's partitioner turns every
    batch-wide test (the contact tier's overflow check, the rigid clamp's loop bound) into a
    cross-device all-reduce each substep, each device here tests its own slice, so the devices never
    wait for each other. Each env's result is the same bits (tests/test_sharding.py). Jit the result;
    place the inputs with `shard_batch` first. The batch must split evenly over the devices."""
    mesh = _mesh(jax.local_devices() if devices is None else devices, "batch")
    spec = jax.sharding.PartitionSpec

    def specs(axes):
        return jax.tree.map(lambda a: spec("batch") if a == 0 else spec(), axes, is_leaf=lambda x: x is None)

    # the simulator's scans start from unbatched flags, which shard_map's replication check rejects
    return jax.shard_map(fn, mesh=mesh, in_specs=tuple(specs(a) for a in in_axes), out_specs=spec("batch"),
                         check_vma=False)

"""The one way misco-jax parallelises: a batch of bodies (an env batch or a PPO population) split over
the devices of a 1-D mesh whose axis is 'bodies', each device running the same program on its slice
with `jax.shard_map` and no exchange between devices. The same code serves XLA's host devices on a CPU
(one process using every core), several GPUs, and several hosts under `jax.distributed`."""

from __future__ import annotations

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

AXIS = "bodies"


def body_mesh(devices=None) -> Mesh:
    """A 1-D mesh named 'bodies' over `devices` (default: every device of every process)."""
    if isinstance(devices, Mesh):
        return devices
    return Mesh(np.asarray(list(jax.devices() if devices is None else devices)), (AXIS,))


def population_mesh(devices=None):
    """A 'bodies' mesh over `devices` (default: every device) when there are several, else None (one
    device: the population's programs run unsplit, with no shard_map)."""
    devices = list(jax.devices() if devices is None else devices)
    return body_mesh(devices) if len(devices) > 1 else None


def to_host(x) -> np.ndarray:
    """A (possibly multi-process) array as one numpy array on every process."""
    if isinstance(x, jax.Array) and not x.is_fully_addressable:
        from jax.experimental import multihost_utils

        return np.asarray(multihost_utils.process_allgather(x, tiled=True))
    return np.asarray(x)


def _specs(axes):
    """0 -> split along the leading axis, None -> whole on every device, for a prefix pytree of axes."""

    def spec(a):
        if a not in (0, None):
            raise ValueError(f"batch axes must be 0 or None, got {a!r}")
        return PartitionSpec(AXIS) if a == 0 else PartitionSpec()

    return jax.tree.map(spec, axes, is_leaf=lambda x: x is None)


def shard_batch(tree, axes=0, devices=None):
    """Place a batched pytree on a 'bodies' mesh (a Mesh, or devices; default: every local device).

    `axes` is 0 or None, or a prefix pytree of them (as `Env.batch_axes()` is for `EnvParams`): leaves
    under 0 are split along their leading axis, leaves under None are copied whole to every device.
    Under `jax.distributed` every process passes the same whole values. Raises ValueError when a batch
    does not split evenly: pad it to a multiple of the device count (and mask the padding)."""
    mesh = body_mesh(jax.local_devices() if devices is None else devices)
    size = int(mesh.devices.size)

    def place(spec, subtree):
        def put(x):
            if spec != PartitionSpec() and (np.ndim(x) == 0 or np.shape(x)[0] % size):
                raise ValueError(
                    f"shard_batch: a batch of {np.shape(x)[:1] or 'a scalar'} does not split evenly "
                    f"over {size} devices; use a batch that is a multiple of {size}"
                )
            return jax.device_put(x, NamedSharding(mesh, spec))

        return jax.tree.map(put, subtree)

    return jax.tree.map(place, _specs(axes), tree, is_leaf=lambda x: isinstance(x, PartitionSpec))


def split_over_devices(fn, in_axes, devices=None, out_axes=0):
    """`fn` (a function of batched arguments) run as one independent slice of the batch per device of a
    'bodies' mesh (a Mesh, or devices; default: every local device): `jax.shard_map`, no exchange
    between devices. Jit the result; place its inputs with `shard_batch` (or let jit move them).

    `in_axes` has one entry per argument and `out_axes` one for the output (default: every output
    batched), each 0, None or a prefix pytree of them (as for `shard_batch`). Each device runs `fn`
    on its slice as a single-device program would, so batch-wide tests inside `fn` (the contact
    tier's overflow check, the rigid clamp's loop bound, a `lax.cond` on any member) are decided per
    device and the devices never wait for each other (unlike a jit over sharded inputs, where XLA's
    partitioner turns each into a cross-device all-reduce per substep). A member's result does not
    depend on the split beyond float rounding of the vectorised maths (tests/test_sharding.py). Use
    `jax.lax.axis_index('bodies')` inside `fn` for the device's index. The batch must split evenly."""
    mesh = body_mesh(jax.local_devices() if devices is None else devices)
    # the simulator's scans start from unbatched flags, which shard_map's replication check rejects
    return jax.shard_map(
        fn, mesh=mesh, in_specs=tuple(_specs(a) for a in in_axes), out_specs=_specs(out_axes), check_vma=False
    )

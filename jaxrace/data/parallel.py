"""Data-parallel batches: one 1-D mesh over the devices of a job, each process feeding its own rows.

Training splits every global batch of B samples along its leading axis over
a 1-D mesh named ``"batch"`` (:func:`batch_mesh`): device j of the mesh holds
rows ``j * B / D .. (j + 1) * B / D - 1`` and the parameters and optimiser
state are replicated on every device. A jitted step on arrays laid out so is
partitioned by XLA: each device computes its rows' loss and gradient terms,
and the mean over the batch becomes an all-reduce, so the step computes what
it computes on one device (up to the order of float additions).

Several processes (``jax.distributed``): the mesh lists the devices process
by process, so the rows of process p are one contiguous block
(:func:`process_rows`). Each process computes only its block's features
and hands them to :func:`shard_rows`, which assembles the global array from
every process's block without moving data between hosts. A batch that
every process holds whole (the RCP's host samples) goes through
:func:`shard_global`, which takes this process's rows of it. So the sample
order is defined once, globally, and a run on N hosts trains on the same
batches as a run on one.

Parameters are placed with :func:`replicate` from a copy every process holds
(the same initial weights, or a checkpoint every process reads), and
:func:`local_copy` is the other direction: the replicated arrays as this
process's single-device arrays, for checkpoints and for code that runs on
one device.
"""

from __future__ import annotations

from typing import Any, Sequence

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from jaxrace.errors import JaxraceError

BATCH_AXIS = "batch"
PyTree = Any


def batch_mesh(devices_per_process: int | None = None, devices: Sequence[Any] | None = None) -> Mesh:
    """A 1-D mesh named ``"batch"``, its devices in process order.

    Args:
      devices_per_process: the first this many local devices of every
        process (None: all of them).
      devices: the devices themselves instead (e.g. ``jax.local_devices()``
        for a mesh of this process only).

    Raises:
      JaxraceError: a device count below 1 or above the local devices.
    """
    if devices is None:
        local = jax.local_device_count()
        n = local if devices_per_process is None else devices_per_process
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or not 1 <= n <= local:
            raise JaxraceError(f"--devices must be a whole number in 1..{local} (this process has {local} "
                               f"{jax.default_backend().upper()} devices), got {devices_per_process!r}")
        devices = [d for p in range(jax.process_count())
                   for d in sorted((d for d in jax.devices() if d.process_index == p), key=lambda d: d.id)[:n]]
    return Mesh(np.array(list(devices)), (BATCH_AXIS,))


def batch_sharding(mesh: Mesh, leading: int = 0) -> NamedSharding:
    """The layout of a batch: axis ``leading`` split over the mesh (1 for steps x batch stacks)."""
    return NamedSharding(mesh, PartitionSpec(*([None] * leading), BATCH_AXIS))


def replicated(mesh: Mesh) -> NamedSharding:
    """The layout of parameters and optimiser state: the whole array on every device."""
    return NamedSharding(mesh, PartitionSpec())


def check_divisible(size: int, mesh: Mesh, what: str = "the batch size") -> None:
    """Raises a JaxraceError naming ``what`` unless ``size`` rows split evenly over the mesh."""
    n = mesh.size
    if size % n:
        raise JaxraceError(f"{what} {size} does not split evenly over {n} devices; use a multiple of {n} "
                           f"(or --devices with a divisor of it)")


def process_rows(mesh: Mesh, size: int) -> slice:
    """The rows of a global batch of ``size`` that this process's devices hold (one contiguous block)."""
    check_divisible(size, mesh)
    per = size // mesh.size
    mine = [j for j, d in enumerate(mesh.devices.flat) if d.process_index == jax.process_index()]
    if not mine:
        raise JaxraceError("the mesh holds none of this process's devices")
    if mine != list(range(mine[0], mine[-1] + 1)):
        raise JaxraceError("the mesh does not list this process's devices next to each other (use batch_mesh)")
    return slice(mine[0] * per, (mine[-1] + 1) * per)


def is_batch_layout(x, mesh: Mesh) -> bool:
    """Whether ``x`` is already a global array laid out as :func:`shard_rows` lays it out."""
    return isinstance(x, jax.Array) and np.ndim(x) >= 1 and x.sharding == batch_sharding(mesh)


def shard_rows(tree: PyTree, mesh: Mesh) -> PyTree:
    """Global batch arrays from this process's rows (:func:`process_rows`) of every leaf.

    A leaf with no leading axis (a scalar) must be the same on every process
    and is replicated. One process: the leaves are placed as they are.
    """
    rows = batch_sharding(mesh)

    def put(x):
        if np.ndim(x) == 0:
            return jax.make_array_from_process_local_data(replicated(mesh), np.asarray(x))
        return jax.make_array_from_process_local_data(rows, x)

    return jax.tree_util.tree_map(put, tree)


def shard_global(tree: PyTree, mesh: Mesh) -> PyTree:
    """Global batch arrays from a batch every process holds whole (host NumPy or one device's arrays).

    Leaves already laid out over ``mesh`` are passed through, so a batch of
    a :class:`~jaxrace.data.loader.Loader` built with the mesh costs nothing.
    """
    def put(x):
        if is_batch_layout(x, mesh) or np.ndim(x) == 0:
            return x if is_batch_layout(x, mesh) else shard_rows(x, mesh)
        if jax.process_count() == 1:
            return jax.device_put(x, batch_sharding(mesh))
        return shard_rows(np.asarray(x)[process_rows(mesh, np.shape(x)[0])], mesh)

    return jax.tree_util.tree_map(put, tree)


def replicate(tree: PyTree, mesh: Mesh) -> PyTree:
    """Every leaf on every device of ``mesh``, from a copy that every process holds (the same values)."""
    return jax.tree_util.tree_map(lambda x: jax.make_array_from_process_local_data(replicated(mesh), x), tree)


def local_copy(tree: PyTree) -> PyTree:
    """This process's copy of replicated arrays, on its first device of each array (no transfer)."""
    def one(x):
        if isinstance(x, jax.Array) and len(x.sharding.device_set) > 1:
            if not x.is_fully_replicated:
                raise JaxraceError(f"local_copy: an array of shape {x.shape} is split over its devices, "
                                   "not replicated")
            return x.addressable_data(0)
        return x

    return jax.tree_util.tree_map(one, tree)


def host_value(x) -> np.ndarray:
    """The whole of a global array as host NumPy on every process (gathered from the others if needed)."""
    if not isinstance(x, jax.Array) or x.is_fully_addressable:
        return np.asarray(x)
    from jax.experimental import multihost_utils

    return np.asarray(multihost_utils.process_allgather(x, tiled=True))

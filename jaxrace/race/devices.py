"""Batches of races split over the local devices, one block of races per device.

Races never interact, so a batch can be cut into blocks along its race axis
and each block run by its own copy of the program, on its own device, with
no traffic between devices (``jax.shard_map`` over a 1-D mesh). The
program's batch-wide shortcuts (the collision kernel's body bound, its
slot layout and Gauss-Seidel pass count, the contact-free step that skips
the solver) then look at one block only; each is exact per race, so a race's
result does not depend on the block it is in, up to float rounding where
XLA compiles the smaller block's program differently.

On a CPU this is how the cores are best used. XLA:CPU runs one program's
operations on a thread pool, splitting each large loop between the threads
and running independent operations side by side, but a race step is a chain
of a few hundred loops of 45,056 cars (4,096 races x 11), too short to split
well: on a two-core CPU the simulator ran little faster on both cores than
on one (``taskset -c 0``). With the host's cores exposed as devices
(:func:`jaxrace._runtime.use_cpu_cores`) and the races split between them,
each core runs a program of its own, and the same races run much faster
(``benchmarks/sim_throughput.py --one-device`` times both in one process;
docs/performance.md).

Within a device, :func:`in_blocks` runs its races in consecutive blocks
(``lax.map``), each block through the whole function (all its steps), so
that the pair kernels' arrays of a block stay in the core's cache;
:func:`block_races` picks the block size (CPU devices split one per core
only).
"""

from __future__ import annotations

from typing import Any, Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

AXIS = "races"


def _spec(axis):
    """The PartitionSpec of a leaf whose race axis is ``axis`` (None: the same on every device)."""
    return PartitionSpec() if axis is None else PartitionSpec(*([None] * axis), AXIS)


def _is_axis(a):
    return a is None or isinstance(a, int)


def _specs(axes):
    return jax.tree_util.tree_map(_spec, axes, is_leaf=_is_axis)


def _over_leaves(f, axes, tree):
    """``f(axis, leaf)`` on every leaf of ``tree``, ``axes`` a pytree prefix of it."""
    return jax.tree_util.tree_map(lambda a, sub: jax.tree_util.tree_map(lambda x: f(a, x), sub),
                                  axes, tree, is_leaf=_is_axis)


def race_mesh(devices: Sequence[Any] | None = None) -> Mesh:
    """A 1-D mesh named ``"races"`` over ``devices`` (default: all local devices)."""
    return Mesh(np.array(list(jax.local_devices() if devices is None else devices)), (AXIS,))


def over_devices(fn: Callable, in_axes, out_axes=0, devices: Sequence[Any] | None = None) -> Callable:
    """``fn`` with its race axis split over ``devices`` (default: all local devices).

    Args:
      fn: a function of batched races (a leading race axis where ``in_axes``
        says 0) that treats races independently.
      in_axes: one entry per argument, a pytree prefix of it: the position of
        the race axis in each leaf (an int), or None for a leaf every block
        shares (the track).
      out_axes: the same for the outputs.
      devices: the devices; with one, ``fn`` is returned as it is.

    Returns a function of the same arguments (not jitted; jit it around the
    call). The race count must be a multiple of the device count
    (:func:`check_divisible`).
    """
    mesh = race_mesh(devices)
    if mesh.size == 1:
        return fn
    return jax.shard_map(fn, mesh=mesh, in_specs=tuple(_specs(a) for a in in_axes), out_specs=_specs(out_axes),
                         check_vma=False)


def put_races(tree, axes, devices: Sequence[Any] | None = None):
    """Places ``tree`` for :func:`over_devices`: leaves split along their race axis, None axes on all devices."""
    mesh = race_mesh(devices)
    if mesh.size == 1:
        return jax.device_put(tree, mesh.devices.flat[0])
    specs = _specs(axes)
    return jax.tree_util.tree_map(lambda s, x: jax.device_put(x, NamedSharding(mesh, s)), specs, tree,
                                  is_leaf=lambda s: isinstance(s, PartitionSpec))


def split_devices(num_races: int, devices: Sequence[Any] | None = None) -> tuple:
    """The most of ``devices`` (default all local devices), first ones first, that split ``num_races``
    evenly: every device gets the same number of races (one device at worst)."""
    devices = tuple(jax.local_devices() if devices is None else devices)
    count = min(len(devices), max(int(num_races), 1))
    while num_races % count:
        count -= 1
    return devices[:count]


def check_divisible(num_races: int, devices: Sequence[Any] | None = None) -> int:
    """The device count, after checking that ``num_races`` races split evenly over it."""
    n = race_mesh(devices).size
    if num_races % n:
        raise ValueError(f"{num_races} races do not split evenly over {n} devices; "
                         f"use a multiple of {n} (or fewer devices)")
    return n


# Pair slots (races x cars x cars // 2, the pair kernels' working set) per
# block of races on a CPU core: 256 races of 11 cars. Chosen by measurement,
# see :func:`block_races`.
PAIR_SLOTS_PER_BLOCK = 256 * 11 * 5


def block_races(num_races: int, num_cars: int, num_devices: int, platform: str | None = None) -> int | None:
    """Races per block for :func:`in_blocks` on each of ``num_devices`` devices, or None for no blocks.

    A race step's pair kernels (slipstream, collisions, ranks) hold about
    C * (C // 2) numbers per race and field; over a device's whole share of
    the races these arrays outgrow a core's cache, and every stage of the
    step streams them from memory. Run in blocks of
    :data:`PAIR_SLOTS_PER_BLOCK` pair slots (256 races of 11 cars), a
    block's arrays stay in the core's cache through each stage. Timed in
    one process against the unblocked run (``benchmarks/sim_throughput.py
    --unblocked``), 4,096 races of 11 cars split over two cores ran fastest
    in blocks of 256 races (smaller and larger blocks were slower), with the
    same results to the bit; on one device, whose every loop XLA splits
    between all cores' threads, blocks were no faster; with 4 cars (8 pair
    slots per race) larger blocks were no faster than a device's whole
    share, and with 1 car there are no pairs. So blocks are used only on
    CPUs split one device per core (``num_devices`` > 1), with at least two
    blocks of at least the target size per device. On a GPU (``platform``
    not ``"cpu"``) blocks would only serialise the work.

    Args:
      num_races: races on one device.
      num_cars: car slots per race.
      num_devices: the devices the races are split over.
      platform: their platform (default: JAX's default backend).
    Returns the block size (it divides ``num_races``) or None.
    """
    platform = jax.default_backend() if platform is None else platform
    if platform != "cpu" or num_devices < 2 or num_cars < 2:
        return None
    target = max(1, PAIR_SLOTS_PER_BLOCK // (num_cars * (num_cars // 2)))
    blocks = num_races // target
    while blocks >= 2 and num_races % blocks:
        blocks -= 1
    return num_races // blocks if blocks >= 2 else None


def in_blocks(fn: Callable, in_axes, out_axes=0, block: int | Callable[[int], int | None] | None = None) -> Callable:
    """``fn`` run on consecutive blocks of ``block`` races, one after the other (``lax.map``).

    Args:
      fn: a function of batched races that treats races independently (as
        for :func:`over_devices`).
      in_axes, out_axes: the race axis of every leaf (None: shared by all
        races), pytree prefixes of the arguments and outputs.
      block: races per block, or a function of the race count that gives
        it (called when the function is traced, e.g. :func:`block_races`
        with the car and device counts bound); None (or a function giving
        None) runs ``fn`` as it is.

    Returns a function of the same arguments with the same results (each
    block runs the same program; races do not see each other). The race
    count must be a multiple of ``block``. Outputs whose race axis is not
    the leading one are moved into place after the loop (one copy); shared
    outputs (out axis None) are not supported.
    """
    if block is None:
        return fn
    if not callable(block) and block < 1:
        raise ValueError(f"block must be >= 1 race, got {block}")

    def blocked(*args):
        leaves, treedef = jax.tree_util.tree_flatten(args)
        axes = []
        _over_leaves(lambda a, x: axes.append(a), tuple(in_axes), args)  # per leaf, in leaf order
        sizes = sorted({x.shape[a] for a, x in zip(axes, leaves) if a is not None})
        if len(sizes) != 1:
            raise ValueError(f"in_blocks: the arguments disagree on the number of races: {sizes}")
        num_races = sizes[0]
        size = block(num_races) if callable(block) else block
        if size is None:
            return fn(*args)
        if size < 1 or num_races % size:
            raise ValueError(f"{num_races} races do not split into blocks of {size}")
        n = num_races // size
        # race axis a -> leading block axis: (n, ..., block at a, ...)
        xs = [jnp.moveaxis(x.reshape(x.shape[:a] + (n, size) + x.shape[a + 1:]), a, 0)
              for a, x in zip(axes, leaves) if a is not None]

        def one(xs_block):
            it = iter(xs_block)
            return fn(*jax.tree_util.tree_unflatten(treedef, [x if a is None else next(it)
                                                              for a, x in zip(axes, leaves)]))

        out = jax.lax.map(one, xs)

        def merge(a, y):  # (n, ..., block at a + 1, ...) -> race axis a of n * block races
            if a is None:
                raise ValueError("in_blocks: outputs shared by all races (out axis None) are not supported")
            y = jnp.moveaxis(y, 0, a)
            return y.reshape(y.shape[:a] + (num_races,) + y.shape[a + 2:])

        return _over_leaves(merge, out_axes, out)

    return blocked

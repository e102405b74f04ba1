"""What a request needs against what the machine has: memory and disk, checked before allocating.

Importable from every layer (like :mod:`jaxrace.errors`). A command that
would allocate in proportion to a number the user typed (``generate
--hours``, ``race --races``) first estimates the bytes it needs and calls
:func:`check_memory` / :func:`check_disk`, which refuse what cannot fit with
a :class:`~jaxrace.errors.JaxraceError` saying how much it needs and how
much there is, instead of growing until the kernel kills the process.

Where the figures come from:

* device memory: ``device.memory_stats()`` (``bytes_limit - bytes_in_use``)
  where the backend reports it (GPUs, TPUs); a CPU device's memory is the
  host's;
* host memory: ``MemAvailable`` of ``/proc/meminfo`` (what can be allocated
  without swapping), else ``os.sysconf`` (available physical pages), lowered
  to what a cgroup limit (``/sys/fs/cgroup/memory.max``) leaves;
* disk: :func:`shutil.disk_usage` of the output folder or of its nearest
  existing ancestor.

The estimates the callers give are lower bounds (the arrays whose sizes
follow from the shapes, not every temporary of a compiled program), so a
refusal is certain to be right and a request that passes may still be
tight.
"""

from __future__ import annotations

import math
import os
import pathlib
import shutil

import jax
import numpy as np

from jaxrace.errors import JaxraceError

CGROUP_MEMORY_MAX = "/sys/fs/cgroup/memory.max"
CGROUP_MEMORY_CURRENT = "/sys/fs/cgroup/memory.current"


def format_bytes(n: float) -> str:
    """``n`` bytes as a short figure with a binary unit: ``1.5 GiB``."""
    n = float(n)
    for unit in ("B", "KiB", "MiB", "GiB", "TiB", "PiB", "EiB"):
        if abs(n) < 1024 or unit == "EiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.3g} {unit}"
        n /= 1024
    return f"{n:.3g} EiB"  # pragma: no cover


def _read_int(path: str) -> int | None:
    try:
        with open(path) as f:
            text = f.read().strip()
    except OSError:
        return None
    return int(text) if text.isdigit() else None


def host_memory_available() -> int | None:
    """Bytes of host memory a new allocation can use, None if the system does not say."""
    avail = None
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    avail = int(line.split()[1]) * 1024
                    break
    except (OSError, ValueError, IndexError):
        avail = None
    if avail is None:
        try:
            avail = os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
        except (ValueError, OSError, AttributeError):
            avail = None
    limit, used = _read_int(CGROUP_MEMORY_MAX), _read_int(CGROUP_MEMORY_CURRENT)
    if limit is not None and used is not None:
        left = max(limit - used, 0)
        avail = left if avail is None else min(avail, left)
    return avail


def device_memory_available(device=None) -> tuple[int | None, str]:
    """(bytes free on ``device``, where): a GPU's own memory where JAX reports it, else the host's.

    ``device`` defaults to JAX's first device.
    """
    if device is None:
        device = jax.devices()[0]
    stats = None
    if device.platform != "cpu":
        try:
            stats = device.memory_stats()
        except Exception:  # a backend without memory statistics  # noqa: BLE001
            stats = None
    if stats and "bytes_limit" in stats:
        return int(stats["bytes_limit"]) - int(stats.get("bytes_in_use", 0)), f"{device.platform} device"
    return host_memory_available(), "host"


def tree_bytes(tree) -> int:
    """Bytes of every array leaf of ``tree`` (arrays or ``jax.ShapeDtypeStruct`` from ``jax.eval_shape``)."""
    return sum(math.prod(x.shape) * np.dtype(x.dtype).itemsize
               for x in jax.tree_util.tree_leaves(tree) if hasattr(x, "shape") and hasattr(x, "dtype"))


def check_arrays_fit(what: str, setup) -> None:
    """Refuses ``what`` if the arrays ``setup()`` would make do not fit the memory of JAX's first device.

    ``setup`` is traced with :func:`jax.eval_shape`: its arrays are counted
    from their shapes, none is allocated.
    """
    have, where = device_memory_available()
    check_memory(what, tree_bytes(jax.eval_shape(setup)), have, where)


def check_memory(what: str, need: float, have: int | None, where: str = "host") -> None:
    """Refuses ``what`` if it needs more than ``have`` bytes of ``where`` memory (None: unknown, pass)."""
    if have is not None and need > have:
        raise JaxraceError(f"{what} needs at least {format_bytes(need)} of {where} memory, "
                           f"{format_bytes(have)} available")


def disk_free(path) -> int | None:
    """Free bytes on the file system that holds ``path`` (or its nearest existing ancestor)."""
    p = pathlib.Path(os.path.abspath(path))
    while not p.exists() and p.parent != p:
        p = p.parent
    try:
        return shutil.disk_usage(p).free
    except OSError:
        return None


def check_disk(what: str, need: float, path) -> None:
    """Refuses ``what`` if it needs more than the free bytes of the disk that holds ``path``."""
    free = disk_free(path)
    if free is not None and need > free:
        raise JaxraceError(f"{what} needs at least {format_bytes(need)} of disk, "
                           f"{format_bytes(free)} free at {path}")

"""Process set-up for long jaxrace jobs: huge pages for XLA's buffers, the CPU's cores as devices.

Huge pages.

XLA:CPU allocates an executable's temporary buffer with ``malloc`` each time
it runs and frees it afterwards. glibc serves blocks that large with
``mmap`` and returns them with ``munmap``, so every call faults its pages in
again, 4 KiB at a time. For the paper-size TPP train step at batch 512 the
buffer is hundreds of megabytes, and the page faults took a large share of
the step's CPU time in the kernel (``python benchmarks/train_throughput.py
--models tpp`` reports them per step: ``minflt_per_step``,
``sys_s_per_step``).

glibc 2.35 and later take the tunable ``glibc.malloc.hugetlb=1``: ``malloc``
then marks its ``mmap`` blocks for transparent huge pages, where the kernel
offers them on request (``/sys/kernel/mm/transparent_hugepage/enabled`` is
``madvise``), and the same buffer is faulted in 2 MiB pages: up to 512
times fewer faults. Training speeds up, and so does the simulator (its
kernel time was small, so probably by fewer TLB misses); generation does
not move (docs/performance.md).
Tunables are read when a process starts, so :func:`use_huge_pages` starts
the program again, once, with the tunable added to ``GLIBC_TUNABLES``; the
``jaxrace`` command, the ``train/`` scripts and the benchmarks call it
first thing.

``JAXRACE_HUGE_PAGES=0`` turns this off. Nothing happens where it would not
help: not on Linux, glibc older than 2.35 or none (musl), the kernel's mode
``always`` (huge pages already) or ``never``, or the tunable already set.

Cores as devices. JAX's CPU backend is one device that runs a program's
operations on a pool of threads; batches of races run faster when every
core is a device of its own and the races are split between them
(:mod:`jaxrace.race.devices`). :func:`use_cpu_cores` asks JAX for one CPU
device per core this process may run on, before JAX starts its backends;
``JAXRACE_CPU_DEVICES=N`` sets the count (1 turns it off), and a device count
already given in ``XLA_FLAGS`` (``--xla_force_host_platform_device_count``)
is left as it is. The simulator benchmark and ``jaxrace generate`` call it
(where a GPU is the default device it changes nothing they use). Generation
gains less from the split than the simulator, because the shard writer's
thread shares the cores with the simulation and a fixed split of the worlds
leaves one core waiting while the writer runs on the other: a shard's chunk
alone runs clearly faster on one device per core, the whole run only a
little (docs/performance.md).
"""

from __future__ import annotations

import os
import sys

TUNABLE = "glibc.malloc.hugetlb"
THP_MODE_FILE = "/sys/kernel/mm/transparent_hugepage/enabled"
OPT_OUT = "JAXRACE_HUGE_PAGES"
CPU_DEVICES = "JAXRACE_CPU_DEVICES"


def thp_mode(path: str = THP_MODE_FILE) -> str | None:
    """The kernel's transparent huge page mode (``always``, ``madvise``, ``never``), None if unknown."""
    try:
        with open(path) as f:
            text = f.read()
    except OSError:
        return None
    start, end = text.find("["), text.find("]")
    return text[start + 1:end] if 0 <= start < end else None


def glibc_version() -> tuple[int, int] | None:
    """(major, minor) of the C library if it is glibc, else None."""
    try:
        name, version = os.confstr("CS_GNU_LIBC_VERSION").split()
        major, minor = version.split(".")[:2]
        return (int(major), int(minor)) if name == "glibc" else None
    except (AttributeError, ValueError, OSError):
        return None


def huge_page_tunables(environ, *, platform: str, glibc: tuple[int, int] | None, mode: str | None) -> str | None:
    """The ``GLIBC_TUNABLES`` value to start again with, or None to go on as is (module docstring)."""
    current = environ.get("GLIBC_TUNABLES", "")
    if (environ.get(OPT_OUT, "1").lower() in ("0", "off", "no", "false") or not platform.startswith("linux")
            or glibc is None or glibc < (2, 35) or mode != "madvise"
            or any(item.split("=")[0] == TUNABLE for item in current.split(":"))):
        return None
    return f"{current}:{TUNABLE}=1" if current else f"{TUNABLE}=1"


def use_huge_pages() -> None:
    """Start this program again with glibc's huge page tunable where that helps (module docstring).

    Call it first thing in a program's entry point, never from a library
    function: on success it does not return (``os.execve`` keeps the process
    id, its open files and arguments).
    """
    if not sys.argv or sys.argv[0] in ("", "-"):  # (interactive, or a program read from stdin: nothing to restart)
        return
    tunables = huge_page_tunables(os.environ, platform=sys.platform, glibc=glibc_version(), mode=thp_mode())
    if tunables is None:
        return
    env = dict(os.environ, GLIBC_TUNABLES=tunables)
    sys.stdout.flush()
    sys.stderr.flush()
    try:
        os.execve(sys.executable, [sys.executable, *sys.orig_argv[1:]], env)
    except OSError:  # (no executable to start again: go on without)
        return


def cpu_device_count(environ, cores: int) -> int | None:
    """The CPU device count to ask JAX for, or None to leave JAX's default (module docstring)."""
    if "xla_force_host_platform_device_count" in environ.get("XLA_FLAGS", ""):
        return None
    value = environ.get(CPU_DEVICES, "").strip()
    if value:
        try:
            count = int(value)
        except ValueError:
            raise ValueError(f"{CPU_DEVICES} must be a whole number of devices, got {value!r}") from None
        if count < 1:
            raise ValueError(f"{CPU_DEVICES} must be at least 1, got {count}")
    else:
        count = cores
    return count if count > 1 else None


def usable_cores() -> int:
    """Cores this process may run on (its CPU affinity where the OS tells it)."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def use_cpu_cores() -> int | None:
    """One JAX CPU device per usable core (module docstring); returns the count set, or None.

    Call it before the first JAX computation: once the backends have started,
    the device count is fixed and this only returns None.
    """
    count = cpu_device_count(os.environ, usable_cores())
    if count is None:
        return None
    import jax

    try:
        jax.config.update("jax_num_cpu_devices", count)
    except RuntimeError:  # (JAX's backends have started: too late)
        return None
    return count

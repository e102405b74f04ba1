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

Several processes. :func:`start_distributed` starts ``jax.distributed`` the
way JAX documents it: every process is told the coordinator's address
(process 0's host and a free port), the process count and its own id
(``--coordinator``, ``--num-processes``, ``--process-id``, or the
environment: ``JAX_COORDINATOR_ADDRESS``, ``JAXRACE_NUM_PROCESSES``,
``JAXRACE_PROCESS_ID``), or with ``--distributed`` alone JAX finds them
itself where it can (Slurm, Open MPI, Kubernetes, Cloud TPU).
:func:`add_process_options` adds those flags (and ``--devices``) to a
program's parser; the ``train/`` scripts use it.
"""

from __future__ import annotations

import os
import sys

from jaxrace.errors import JaxraceError

TUNABLE = "glibc.malloc.hugetlb"
COORDINATOR = "JAX_COORDINATOR_ADDRESS"  # (read by jax.distributed itself too)
NUM_PROCESSES = "JAXRACE_NUM_PROCESSES"
PROCESS_ID = "JAXRACE_PROCESS_ID"
# How long a finished process waits at exit for the others (jax.distributed's
# shutdown barrier): process 0 writes and evaluates after the others are done.
SHUTDOWN_TIMEOUT_S = 24 * 3600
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


def distributed_settings(environ, *, coordinator: str | None = None, num_processes: int | None = None,
                         process_id: int | None = None, auto: bool = False) -> dict | None:
    """The keyword arguments for ``jax.distributed.initialize``, or None for one process (module docstring).

    Flags win over the environment. With ``auto`` the values left unset are
    left to JAX's cluster detection.

    Raises:
      JaxraceError: a value that is not a count, an id outside the count, or
        an incomplete set without ``auto``.
    """
    def whole(flag, env, value):
        if value is None and environ.get(env, "").strip():
            try:
                value = int(environ[env])
            except ValueError:
                raise JaxraceError(f"{env} must be a whole number, got {environ[env]!r}") from None
        if value is not None and (isinstance(value, bool) or not isinstance(value, int) or value < 0):
            raise JaxraceError(f"{flag} must be a whole number >= 0, got {value!r}")
        return value

    coordinator = coordinator or environ.get(COORDINATOR) or None
    num_processes = whole("--num-processes", NUM_PROCESSES, num_processes)
    process_id = whole("--process-id", PROCESS_ID, process_id)
    if not auto and coordinator is None and num_processes is None and process_id is None:
        return None
    if num_processes is not None and num_processes < 1:
        raise JaxraceError(f"--num-processes must be at least 1, got {num_processes}")
    if num_processes is not None and process_id is not None and process_id >= num_processes:
        raise JaxraceError(f"--process-id {process_id} is not one of the {num_processes} processes "
                           f"(0..{num_processes - 1})")
    if coordinator is not None and (":" not in coordinator or not coordinator.rsplit(":", 1)[1].isdigit()):
        raise JaxraceError(f"--coordinator must be HOST:PORT (process 0's host), got {coordinator!r}")
    if not auto:
        missing = [flag for flag, v in (("--coordinator", coordinator), ("--num-processes", num_processes),
                                        ("--process-id", process_id)) if v is None]
        if missing:
            raise JaxraceError(f"several processes need {', '.join(missing)} too (or --distributed to let JAX "
                               "find them on Slurm, Open MPI, Kubernetes or a TPU pod)")
    return {"coordinator_address": coordinator, "num_processes": num_processes, "process_id": process_id,
            "shutdown_timeout_seconds": SHUTDOWN_TIMEOUT_S}


def start_distributed(*, coordinator: str | None = None, num_processes: int | None = None,
                      process_id: int | None = None, auto: bool = False) -> bool:
    """Starts ``jax.distributed`` if the flags or the environment ask for it; whether it did.

    Call it before the first JAX computation.

    Raises:
      JaxraceError: bad settings (:func:`distributed_settings`), or JAX could not start.
    """
    settings = distributed_settings(os.environ, coordinator=coordinator, num_processes=num_processes,
                                    process_id=process_id, auto=auto)
    if settings is None or settings["num_processes"] == 1:
        return False
    import jax

    try:
        jax.distributed.initialize(**settings)
    except (ValueError, RuntimeError) as e:
        raise JaxraceError(f"jax.distributed could not start ({str(e).splitlines()[0]}); check --coordinator, "
                           "--num-processes and --process-id") from e
    return True


def add_process_options(parser) -> None:
    """``--devices`` and the ``jax.distributed`` flags (:func:`start_from_args` reads them)."""
    g = parser.add_argument_group("devices and processes")
    g.add_argument("--devices", type=int, default=None, metavar="N",
                   help="local devices each process trains on (default all)")
    g.add_argument("--coordinator", default=None, metavar="HOST:PORT",
                   help=f"process 0's address for jax.distributed (default ${COORDINATOR})")
    g.add_argument("--num-processes", type=int, default=None, metavar="P",
                   help=f"processes in the job (default ${NUM_PROCESSES}; 1: no jax.distributed)")
    g.add_argument("--process-id", type=int, default=None, metavar="K",
                   help=f"this process, 0..P-1 (default ${PROCESS_ID})")
    g.add_argument("--distributed", action="store_true",
                   help="start jax.distributed with what JAX finds (Slurm, Open MPI, Kubernetes, TPU pods)")


def start_from_args(args) -> bool:
    """:func:`start_distributed` from the flags of :func:`add_process_options`."""
    return start_distributed(coordinator=args.coordinator, num_processes=args.num_processes,
                             process_id=args.process_id, auto=args.distributed)

"""Results files: the JSON lines behind every published figure, with their conditions.

A benchmark or an evaluation command that a README or docs figure comes from
takes ``--save`` and appends its rows to ``benchmarks/results/<name>.jsonl``
through :func:`save`. Each line is one row as the program prints it, plus

* ``"bench"``: the results file's name (``sim_throughput``, ``race``, ...);
  a row that carries its own ``"bench"`` label (a program that prints several
  kinds of line, such as ``store_write`` and ``store_read``) keeps it as
  ``"row"``,
* ``"conditions"``: what the figure depends on besides the code's arguments:
  the command line, the package version and git commit (``dirty`` when the
  work tree had changes), the JAX version and backend, the device kind and
  count, the CPU model and the cores this process may use, the host's
  one-minute load average when the rows were saved (other work on a shared
  machine slows every timing), and the UTC date.

Programs use :func:`add_save_option` for the flag and a :class:`Rows` to
print their JSON lines and save the same rows; :func:`check_writable` runs
before the long work, so a broken folder fails in a second, not after an
hour of measuring.

``benchmarks/report.py`` reads these files and writes ``docs/results.md``
(and the README's headline block), so no measured number is typed by hand.

The folder is ``$JAXRACE_RESULTS_DIR`` if set, else ``benchmarks/results`` of
the checkout the package is imported from, else ``benchmarks/results`` under
the current directory (an installed package has no checkout).
"""

from __future__ import annotations

import argparse
import datetime
import errno
import functools
import json
import math
import os
import pathlib
import platform
import re
import shlex
import subprocess
import sys
import tempfile
from typing import Any, Callable, Iterable, Mapping, Sequence

import jaxrace
from jaxrace.errors import JaxraceError

RESULTS_ENV = "JAXRACE_RESULTS_DIR"
_NAME = re.compile(r"^[a-z][a-z0-9_]*$")


def checkout_root() -> pathlib.Path | None:
    """The repository the package is imported from, or None for an installed package."""
    root = pathlib.Path(__file__).resolve().parents[1]
    return root if (root / "pyproject.toml").is_file() and (root / "benchmarks").is_dir() else None


def results_dir() -> pathlib.Path:
    """Where :func:`save` writes (see the module docstring)."""
    if os.environ.get(RESULTS_ENV):
        return pathlib.Path(os.environ[RESULTS_ENV])
    root = checkout_root()
    return (root if root is not None else pathlib.Path.cwd()) / "benchmarks" / "results"


@functools.lru_cache(maxsize=1)
def _git() -> dict[str, Any]:
    root = checkout_root()
    if root is None or not (root / ".git").exists():
        return {"commit": None, "dirty": None}

    def git(*args: str) -> str:
        return subprocess.run(["git", "-C", str(root), *args], capture_output=True, text=True,
                              timeout=10, check=True).stdout.strip()

    try:
        commit = git("rev-parse", "HEAD")
        dirty = bool(git("status", "--porcelain", "--untracked-files=no"))
    except (OSError, subprocess.SubprocessError):
        return {"commit": None, "dirty": None}
    return {"commit": commit, "dirty": dirty}


def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo`` on Linux, ``platform.processor()`` elsewhere)."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.lower().startswith(("model name", "hardware", "cpu model")):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def usable_cores() -> int:
    """Cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def _load() -> float | None:
    try:
        return round(os.getloadavg()[0], 2)
    except (AttributeError, OSError):  # (no load average on this platform)
        return None


def conditions(argv: Sequence[str] | None = None) -> dict[str, Any]:
    """The conditions of a measurement made now in this process (see the module docstring)."""
    import jax

    argv = list(sys.argv if argv is None else argv)
    if argv:
        program = pathlib.Path(argv[0])
        root = checkout_root()
        try:
            argv[0] = str(program.resolve().relative_to(root)) if root else program.name
        except ValueError:
            argv[0] = program.name
        if argv[0].endswith(".py"):  # (a script: the command that runs it again)
            argv.insert(0, "python")
    devices = jax.devices()
    return {
        "command": shlex.join(argv),
        "version": jaxrace.__version__,
        **_git(),
        "jax": jax.__version__,
        "backend": jax.default_backend(),
        "device_kind": devices[0].device_kind,
        "device_count": len(devices),
        "cpu": cpu_model(),
        "cores": usable_cores(),
        "python": platform.python_version(),
        "loadavg_1min": _load(),
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
    }


def _folder(folder: str | os.PathLike | None) -> pathlib.Path:
    return pathlib.Path(folder) if folder is not None else results_dir()


def _cannot(path: pathlib.Path, error: OSError) -> JaxraceError:
    hint = (f"the folder {RESULTS_ENV} names" if os.environ.get(RESULTS_ENV)
            else f"set {RESULTS_ENV} to save elsewhere")
    return JaxraceError(f"--save: cannot write results to {path}: {error.strerror or error} ({hint})")


def check_writable(name: str, folder: str | os.PathLike | None = None) -> pathlib.Path:
    """Checks that :func:`save` can append to ``<folder>/<name>.jsonl``; returns that path.

    Creates the folder if needed and writes (and removes) a probe file in it,
    so a bad name, a folder that is a file or a read-only folder fail here,
    before a program spends its time measuring.
    """
    if not _NAME.match(name):
        raise JaxraceError(f"results name {name!r} must be lower case letters, digits and '_'")
    path = _folder(folder)
    target = path / f"{name}.jsonl"
    try:
        path.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=path, prefix=f".{name}.", suffix=".probe"):
            pass
        if target.exists() and (not target.is_file() or not os.access(target, os.W_OK)):
            raise PermissionError(errno.EACCES, f"{target.name} is not a writable file")
    except OSError as e:
        raise _cannot(path, e) from None
    return target


def save(name: str, rows: Iterable[Mapping[str, Any]], *, argv: Sequence[str] | None = None,
         folder: str | os.PathLike | None = None) -> pathlib.Path:
    """Appends ``rows`` to ``<folder>/<name>.jsonl``, each with ``bench`` and ``conditions``.

    Args:
      name: the results file's name, lower case letters, digits and ``_``.
      rows: JSON-serialisable mappings, one per line.
      argv: the command line to record (default ``sys.argv``).
      folder: default :func:`results_dir`.

    Returns:
      The file written. Non-finite numbers are written as null. All lines are written with one ``write`` call, so
      an interrupted save leaves the file as it was or with every new line.
    """
    target = check_writable(name, folder)
    cond = conditions(argv)
    lines = "".join(json.dumps(_finite(_labelled(name, row, cond)), sort_keys=True, allow_nan=False,
                               default=_plain) + "\n" for row in rows)
    try:
        with open(target, "a") as f:
            f.write(lines)
    except OSError as e:
        raise _cannot(target.parent, e) from None
    return target


def _labelled(name: str, row: Mapping[str, Any], cond: Mapping[str, Any]) -> dict[str, Any]:
    """The stored line: the row, its results name in ``bench`` (its own label in ``row``), its conditions."""
    row = dict(row)
    own = row.pop("bench", name)
    if own != name:
        row["row"] = own
    return {**row, "bench": name, "conditions": cond}


def add_save_option(parser: argparse.ArgumentParser, name: str) -> None:
    """Adds ``--save``: append the printed rows to the results file ``name``."""
    parser.add_argument("--save", action="store_true",
                        help=f"also append the rows to benchmarks/results/{name}.jsonl "
                             f"(${RESULTS_ENV} sets the folder; see jaxrace.results)")


class Rows:
    """Prints a program's rows as JSON lines and, when saving, appends the same rows to its results file.

    ``Rows(name, save)`` checks the folder at once (:func:`check_writable`).
    :meth:`emit` prints rows and saves them in one append, so a program
    stopped half way keeps every complete group it measured; :meth:`print`
    prints and holds rows that only make sense together, until :meth:`save`.
    """

    def __init__(self, name: str, save: bool, *, argv: Sequence[str] | None = None,
                 folder: str | os.PathLike | None = None):
        self.name, self.enabled, self.argv, self.folder = name, bool(save), argv, folder
        self.held: list[Mapping[str, Any]] = []
        if self.enabled:
            check_writable(name, folder)

    def print(self, *rows: Mapping[str, Any], **dumps: Any) -> None:
        """Prints each row as ``json.dumps(row, **dumps)`` and holds it for :meth:`save`."""
        for row in rows:
            print(json.dumps(row, **dumps), flush=True)
        self.held += rows

    def save(self) -> pathlib.Path | None:
        """Appends the held rows to the results file (when saving); returns it, or None."""
        rows, self.held = self.held, []
        if not (self.enabled and rows):
            return None
        return save(self.name, rows, argv=self.argv, folder=self.folder)

    def emit(self, *rows: Mapping[str, Any], **dumps: Any) -> pathlib.Path | None:
        """:meth:`print` then :meth:`save`."""
        self.print(*rows, **dumps)
        return self.save()


def run_program(main: Callable[[], Any], prog: str | None = None) -> int:
    """Runs a benchmark's ``main``: a :class:`JaxraceError` is one line ``PROG: error: ...`` and exit code 2."""
    try:
        code = main()
    except JaxraceError as e:
        print(f"{prog or pathlib.Path(sys.argv[0]).name}: error: {e}", file=sys.stderr)
        return 2
    return int(code or 0)


def load(path: str | os.PathLike) -> list[dict[str, Any]]:
    """The rows of one results file, in the order they were written."""
    rows = []
    with open(path) as f:
        for number, line in enumerate(f, 1):
            if line.strip():
                try:
                    rows.append(json.loads(line))
                except json.JSONDecodeError as e:
                    raise JaxraceError(f"{path}:{number}: not a JSON line ({e.msg})") from None
    return rows


def _finite(value: Any) -> Any:
    """``value`` with every non-finite float replaced by None (JSON has no NaN)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, Mapping):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_finite(v) for v in value]
    if hasattr(value, "tolist"):
        return _finite(value.tolist())
    return value


def _plain(value: Any) -> Any:
    """NumPy and JAX scalars and arrays as plain JSON values."""
    if hasattr(value, "tolist"):
        return value.tolist()
    if isinstance(value, pathlib.PurePath):
        return str(value)
    raise TypeError(f"{type(value).__name__} is not JSON serialisable")

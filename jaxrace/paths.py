"""Output paths: checked before any work starts, written so that nothing half-made is left.

Importable from every layer (like :mod:`jaxrace.errors`). A command that
writes checks each output path first (:func:`output_file`,
:func:`output_folder`), so a path it cannot write is a one-line
:class:`~jaxrace.errors.JaxraceError` naming the flag before a track is
built or a race is run, not a traceback at the end of the work. The check
asks the file system itself: it creates (and at once removes) a probe file
in the folder the output will go to, or in its nearest existing ancestor when
that folder is still to be made. Permission bits alone cannot tell: a process
running as root passes ``os.access`` for ``/proc`` and for read-only mounts.

The rules:

* an output *file* (``--png``, ``--out RACE.mcap``): not empty, the suffix
  the command writes, not an existing folder or a special file (a device, a
  pipe), and no regular file in place of one of its parent folders; missing
  parent folders are made when the file is written;
* an output *folder* (``generate --out``, ``--work``): not empty, not an
  existing file, no regular file in place of one of its parents; missing
  folders are made when the work starts (:func:`made_folder`).

Writes go through :func:`atomic_file`: a temporary name beside the target,
renamed over it when complete and removed on any failure (an interrupt
included), so a reader sees the old file, the new one, or none, and no
``.tmp`` is left behind.
"""

from __future__ import annotations

import contextlib
import os
import pathlib
import tempfile
from typing import Iterator

from jaxrace.errors import JaxraceError

PROBE_PREFIX = ".jaxrace-probe-"


def _label(flag: str | None, text) -> str:
    return f"{flag} {text}" if flag else f"{text}"


def _nearest_existing(path: pathlib.Path) -> pathlib.Path:
    """``path`` or its nearest ancestor that exists (the current folder for a relative path)."""
    here = path
    while not os.path.lexists(here):
        parent = here.parent
        if parent == here:
            break
        here = parent
    return here


def _probe(folder: pathlib.Path, flag: str | None, text) -> None:
    """Creates and removes a file in ``folder``; a failure is a JaxraceError naming the flag."""
    try:
        fd, name = tempfile.mkstemp(prefix=PROBE_PREFIX, dir=folder)
    except OSError as e:
        raise JaxraceError(f"{_label(flag, text)}: cannot write in {folder} ({e.strerror or e})") from None
    os.close(fd)
    os.unlink(name)


def _check_parents(path: pathlib.Path, flag: str | None, text) -> pathlib.Path:
    """The folder a new entry ``path`` goes into, or its nearest existing ancestor, checked writable."""
    base = _nearest_existing(path.parent)
    if not base.is_dir():
        raise JaxraceError(f"{_label(flag, text)}: {base} is a file, not a folder")
    _probe(base, flag, text)
    return base


def output_file(path, flag: str | None = None, *, suffix: str | None = None) -> pathlib.Path:
    """Checks that a command can write the file ``path`` (see the module docstring).

    Args:
      path: the path the user gave.
      flag: the option it came from (``--png``), for the message.
      suffix: the file type the command writes (``.png``), compared without case.

    Returns:
      ``path`` as a :class:`pathlib.Path`.

    Raises:
      JaxraceError: naming the flag, the path and what is wrong.
    """
    text = os.fspath(path) if path is not None else ""
    if not text:
        raise JaxraceError(f"{flag or 'the output path'} is empty; give a file name")
    if suffix and not text.lower().endswith(suffix):
        raise JaxraceError(f"{_label(flag, repr(text))}: must name a {suffix} file")
    p = pathlib.Path(text)
    if p.is_dir():
        raise JaxraceError(f"{_label(flag, text)}: is a folder; give a file name")
    if os.path.lexists(p) and not p.is_file():
        raise JaxraceError(f"{_label(flag, text)}: exists and is not a regular file")
    _check_parents(p, flag, text)
    return p


def output_folder(path, flag: str | None = None) -> pathlib.Path:
    """Checks that a command can make (or write into) the folder ``path`` (see the module docstring).

    Returns:
      ``path`` as a :class:`pathlib.Path`.

    Raises:
      JaxraceError: naming the flag, the path and what is wrong.
    """
    text = os.fspath(path) if path is not None else ""
    if not text:
        raise JaxraceError(f"{flag or 'the output folder'} is empty; give a folder")
    p = pathlib.Path(text)
    if p.is_dir():
        _probe(p, flag, text)
        return p
    if os.path.lexists(p):
        raise JaxraceError(f"{_label(flag, text)}: exists and is not a folder")
    _check_parents(p, flag, text)
    return p


def input_folder(path, flag: str | None = None) -> pathlib.Path:
    """``path`` if it is an existing folder, else a JaxraceError naming the flag."""
    text = os.fspath(path) if path is not None else ""
    if not text:
        raise JaxraceError(f"{flag or 'the folder'} is empty; give a folder")
    p = pathlib.Path(text)
    if not p.exists():
        raise JaxraceError(f"{_label(flag, text)}: no such folder")
    if not p.is_dir():
        raise JaxraceError(f"{_label(flag, text)}: not a folder")
    return p


@contextlib.contextmanager
def atomic_file(path, suffix: str = "") -> Iterator[pathlib.Path]:
    """Yields a temporary path beside ``path``; renamed over ``path`` when the block ends normally.

    Missing parent folders are made first. On any exception (KeyboardInterrupt
    included) the temporary file is removed and the exception goes on; the
    target is untouched. ``suffix`` is appended to the temporary name for
    writers that choose a format by it (``.png``).
    """
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{path.name}.tmp{suffix}")
    try:
        yield tmp
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise


@contextlib.contextmanager
def made_folder(path) -> Iterator[pathlib.Path]:
    """Makes the folder ``path`` (and missing parents); removes the ones it made if the block fails
    and leaves them empty.

    A run stopped before it wrote anything (an error, an interrupt during
    compilation) then leaves nothing behind; one stopped after it wrote some
    output keeps it (a resumable dataset, for example).
    """
    path = pathlib.Path(path)
    made = []
    here = path
    while not os.path.lexists(here) and here.parent != here:
        made.append(here)
        here = here.parent
    path.mkdir(parents=True, exist_ok=True)
    try:
        yield path
    except BaseException:
        for folder in made:  # deepest first
            try:
                folder.rmdir()
            except OSError:
                break
        raise

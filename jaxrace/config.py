"""Static settings: the field checks every config dataclass runs, and command-line options from the fields.

Importable from every layer (like :mod:`jaxrace.errors`). The checks run in
a config's ``__post_init__`` on the host, each on one value, and raise
:class:`~jaxrace.errors.JaxraceError` as ``"<label> must be <what>, got
<value!r>"``: the label names the field as the user wrote it (usually
``Class.field``), ``what`` says what is allowed (derived from the bounds
unless given). They return the value, so a config can store a normalised
one (an int, a float, a tuple).

* :func:`integer`: an integer (not a bool) within bounds, or None when allowed;
* :func:`number`: a finite real number within bounds (open or closed);
* :func:`one_of`: one of a set of choices;
* :func:`instance`, :func:`flag`, :func:`int_tuple`: a given type, True or
  False, a tuple of positive integers.

:func:`add_options` and :func:`apply_options` turn fields of a config
dataclass (nested ones by dotted path, ``optim.lr``) into ``argparse``
options and back, with the help text taken from the class docstring's
``Attributes:`` section, so a command line and the library share one
definition of every setting.

:func:`run_command` runs a program the way every jaxrace command runs: a
user mistake is one line ``jaxrace: error: ...`` and exit status 2, with the
configuration fields in it named by the flags the user typed
(:func:`flag_message`; :func:`add_options` records its options' labels, a
program adds its own in the parser's ``flags`` default); argparse's own
refusals are the same one line with :class:`ArgumentParser`; SIGTERM stops
the program as Ctrl-C does (exit 130) so that it can clean up; a warning
is one line ``jaxrace: warning: ...``.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import inspect
import math
import numbers
import re
import signal
import sys
import types
import typing
import warnings
from typing import Any, Callable, Iterable, Mapping

import numpy as np

from jaxrace.errors import JaxraceError


def _fail(label: str, what: str, value) -> None:
    raise JaxraceError(f"{label} must be {what}, got {value!r}")


def _is_int(value) -> bool:
    return isinstance(value, numbers.Integral) and not isinstance(value, (bool, np.bool_))


def integer(label: str, value, low: int | None = 1, high: int | None = None, *, none: bool = False,
            what: str | None = None) -> int | None:
    """An integer (NumPy ones too, bools not) in ``[low, high]``; None passes when ``none``.

    ``what`` defaults to "a positive integer" (low 1), "an integer >= low" or
    "an integer in low..high", plus " or None" when None is allowed.
    """
    if value is None and none:
        return None
    if not _is_int(value) or (low is not None and value < low) or (high is not None and value > high):
        if what is None:
            if high is not None:
                what = f"an integer in {low}..{high}"
            elif low == 1:
                what = "a positive integer"
            elif low is None:
                what = "an integer"
            else:
                what = f"an integer >= {low}"
            what += " or None" if none else ""
        _fail(label, what, value)
    return int(value)


def number(label: str, value, low: float | None = None, high: float | None = None, *, low_open: bool = False,
           high_open: bool = False, none: bool = False, what: str | None = None) -> float | None:
    """A finite real number (NumPy ones too, bools not) between ``low`` and ``high``.

    The bounds are inclusive unless ``low_open`` / ``high_open``. ``what``
    defaults to "> low" / ">= low" with one bound and "in [low, high)" (the
    brackets as the bounds) with two, plus " or None" when None is allowed.
    """
    if value is None and none:
        return None
    ok = isinstance(value, numbers.Real) and not isinstance(value, bool) and math.isfinite(value)
    if ok and low is not None:
        ok = value > low if low_open else value >= low
    if ok and high is not None:
        ok = value < high if high_open else value <= high
    if not ok:
        if what is None:
            if low is not None and high is not None:
                what = f"in {'(' if low_open else '['}{low:g}, {high:g}{')' if high_open else ']'}"
            elif low is not None:
                what = f"{'>' if low_open else '>='} {low:g}"
            elif high is not None:
                what = f"{'<' if high_open else '<='} {high:g}"
            else:
                what = "a finite number"
            what += " or None" if none else ""
        _fail(label, what, value)
    return float(value)


def one_of(label: str, value, choices: Iterable, *, what: str | None = None):
    """``value`` if it is one of ``choices`` (``what`` defaults to "one of a, b, c")."""
    choices = tuple(choices)
    try:
        ok = value in choices
    except TypeError:  # an unhashable or incomparable value
        ok = False
    if not ok:
        _fail(label, what or f"one of {', '.join(map(str, choices))}", value)
    return value


def instance(label: str, value, cls: type):
    """``value`` if it is a ``cls`` ("<label> must be a <cls>, got <its type>")."""
    if not isinstance(value, cls):
        article = "an" if cls.__name__[:1] in "AEIOU" else "a"
        raise JaxraceError(f"{label} must be {article} {cls.__name__}, got {type(value).__name__}")
    return value


def flag(label: str, value, *, what: str = "True or False") -> bool:
    """True or False (NumPy bools too), as a Python bool."""
    if not isinstance(value, (bool, np.bool_)):
        _fail(label, what, value)
    return bool(value)


def int_tuple(label: str, value, *, empty: bool = False, what: str | None = None) -> tuple[int, ...]:
    """A list or tuple of positive integers (empty only when ``empty``), as a tuple of ints.

    With ``what`` any failure names the whole value; without, a bad item is
    named by :func:`integer` and a bad container as "a tuple of positive integers".
    """
    if not isinstance(value, (list, tuple)) or (not value and not empty):
        _fail(label, what or "a tuple of positive integers", value)
    for v in value:
        if what is not None and not (_is_int(v) and v >= 1):
            _fail(label, what, value)
        integer(label, v)
    return tuple(int(v) for v in value)


# ---------------------------------------------------------------------------
# Command-line options from config fields.


def field_help(cls: type) -> dict[str, str]:
    """Field name -> its text in the ``Attributes:`` section of the class docstring ("a, b: text" gives both).

    Base classes are read too, for fields a class inherits.
    """
    out: dict[str, str] = {}
    for klass in reversed(cls.__mro__):
        doc = inspect.cleandoc(klass.__doc__ or "")
        if "Attributes:" not in doc:
            continue
        current: list[str] = []
        for line in doc.split("Attributes:", 1)[1].splitlines():
            m = re.match(r"^\s{2}([A-Za-z_][\w, ]*):\s*(.*)$", line)
            if m:
                current = [n.strip() for n in m.group(1).split(",")]
                for n in current:
                    out[n] = m.group(2).strip()
            elif line.startswith("    ") and current:
                for n in current:
                    out[n] = (out[n] + " " + line.strip()).strip()
            elif line.strip() and not line.startswith(" "):
                break
    return out


def _field(cls: type, path: str) -> tuple[type, dataclasses.Field]:
    """(owning class, field) of a dotted field path of ``cls`` (nested configs through their defaults)."""
    owner = cls
    parts = path.split(".")
    for k, name in enumerate(parts):
        fields = {f.name: f for f in dataclasses.fields(owner)}
        if name not in fields:
            raise JaxraceError(f"{owner.__name__} has no field {name!r} (option path {path!r})")
        f = fields[name]
        if k == len(parts) - 1:
            return owner, f
        owner = type(f.default if f.default is not dataclasses.MISSING else f.default_factory())


def _annotation(owner: type, f: dataclasses.Field):
    hints = typing.get_type_hints(owner)
    return hints.get(f.name, f.type)


def _parser_for(tp):
    """(argparse type callable, is-flag) for a field annotation."""
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        rest = [a for a in args if a is not type(None)]
        if len(rest) == 1:
            inner, is_flag = _parser_for(rest[0])

            def maybe(text, inner=inner):
                return None if text.lower() == "none" else inner(text)

            return maybe, is_flag
    if tp is bool:
        return None, True
    if tp in (int, float, str):
        return tp, False
    if origin is tuple and args and args[-1] is Ellipsis:
        item = args[0]
        return (lambda text: tuple(item(x) for x in text.split(",") if x.strip())), False
    raise JaxraceError(f"no command-line option for a field of type {tp!r}")


def add_options(parser: argparse.ArgumentParser, cls: type, options: Mapping[str, str] | Iterable[str],
                base=None, *, show_defaults: bool = True) -> None:
    """Adds one option per field of ``cls``.

    Args:
      parser: the parser (or argument group).
      cls: the config dataclass.
      options: option name -> dotted field path (``{"lr": "optim.lr"}``), or
        field paths, each its own option (``"batch_size"`` gives
        ``--batch-size``). A bool field gives ``--name`` and ``--no-name``,
        a tuple of ints a comma-separated list, an optional one also "none".
      base: the config whose values the help shows as defaults (default
        ``cls()``); an option left out keeps the value of the config it is
        applied to (:func:`apply_options`).
      show_defaults: show ``base``'s values in the help.
    """
    options = dict(options) if isinstance(options, Mapping) else {p.split(".")[-1]: p for p in options}
    base = cls() if base is None and show_defaults else base
    for option, path in options.items():
        owner, f = _field(cls, path)
        kind, is_flag = _parser_for(_annotation(owner, f))
        text = field_help(owner).get(f.name, "").split(". ")[0].rstrip(".")
        if show_defaults:
            value = base
            for name in path.split("."):
                value = getattr(value, name)
            shown = ",".join(map(str, value)) if isinstance(value, tuple) else value
            text = f"{text} (default {shown})" if text else f"default {shown}"
        help_text = text.replace("%", "%%")  # argparse formats help with %
        flag_name = "--" + option.replace("_", "-")
        dest = "opt_" + option
        # A config's check names the field as Class.field: the program's messages say the flag.
        parser.set_defaults(flags={**(parser.get_default("flags") or {}), f"{owner.__name__}.{f.name}": flag_name})
        if is_flag:
            parser.add_argument(flag_name, dest=dest, action=argparse.BooleanOptionalAction, default=None,
                                help=help_text)
        else:
            parser.add_argument(flag_name, dest=dest, type=kind, default=None, metavar=option.upper(), help=help_text)


def apply_options(config, args: argparse.Namespace, options: Mapping[str, str] | Iterable[str]):
    """``config`` with the options given on the command line (those left out keep its values).

    Raises:
      JaxraceError: a value the config refuses (its own message).
    """
    options = dict(options) if isinstance(options, Mapping) else {p.split(".")[-1]: p for p in options}
    for option, path in options.items():
        value = getattr(args, "opt_" + option)
        if value is not None:
            config = _replace(config, path.split("."), value)
    return config


def option_values(config, options: Mapping[str, str] | Iterable[str]) -> dict[str, Any]:
    """Option name -> the value ``config`` holds for it (what a run used, for its records)."""
    options = dict(options) if isinstance(options, Mapping) else {p.split(".")[-1]: p for p in options}
    out = {}
    for option, path in options.items():
        value = config
        for name in path.split("."):
            value = getattr(value, name)
        out[option] = value
    return out


def _replace(config, parts: list[str], value):
    if len(parts) == 1:
        return dataclasses.replace(config, **{parts[0]: value})
    inner = getattr(config, parts[0])
    return dataclasses.replace(config, **{parts[0]: _replace(inner, parts[1:], value)})


class ArgumentParser(argparse.ArgumentParser):
    """argparse whose refusals are a :class:`JaxraceError` (one line, exit 2 under :func:`run_command`).

    The message keeps argparse's words and adds where to look: ``argument
    --hours: must be a finite number, got 'inf' (see jaxrace generate --help)``.
    Sub-parsers made from it are of its class.
    """

    def error(self, message):
        raise JaxraceError(f"{message} (see {self.prog} --help)")


def flag_message(message: str, flags: Mapping[str, str]) -> str:
    """``message`` with the configuration fields of ``flags`` named by their flags.

    A qualified name (``ClosedLoopConfig.laps``) is replaced wherever it
    stands; a bare field name (``hours``) only where it starts the message,
    the place a configuration's check puts the name of what it refuses.
    """
    for name, flag_name in flags.items():
        if "." in name:
            message = re.sub(rf"(?<![\w.]){re.escape(name)}(?![\w])", flag_name, message)
        elif re.match(rf"{re.escape(name)}(?![\w.])", message):
            message = flag_name + message[len(name):]
    return message


@contextlib.contextmanager
def terminate_as_interrupt():
    """Within the block, SIGTERM raises KeyboardInterrupt in the main thread, as Ctrl-C does.

    A stopped program then cleans up as after Ctrl-C (a shard being written
    is finished or removed, folders made for nothing are removed) instead of
    dying with its temporary files in place. Outside the main thread (where
    signal handlers cannot be set) it does nothing.
    """
    try:
        old = signal.signal(signal.SIGTERM, signal.default_int_handler)
    except ValueError:  # not the main thread
        yield
        return
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old)


def _one_line(text) -> str:
    return " ".join(str(text).split())


def run_command(parser: argparse.ArgumentParser, run: Callable[[argparse.Namespace], Any], argv=None) -> int:
    """Parses ``argv`` and calls ``run(args)``, as every jaxrace program does (see the module docstring).

    Returns:
      ``run``'s exit code (0 when it returns None); 2 after a
      :class:`JaxraceError` (printed as one line ``jaxrace: error: ...`` on
      stderr, the fields of ``args.flags`` named by their flags); 130 after
      Ctrl-C or SIGTERM.
    """
    args = None

    def show(message, category, filename, lineno, file=None, line=None):
        print(f"jaxrace: warning: {_one_line(message)}", file=sys.stderr)

    with terminate_as_interrupt(), warnings.catch_warnings():
        warnings.showwarning = show
        try:
            args = parser.parse_args(argv)
            return int(run(args) or 0)
        except JaxraceError as exc:
            flags = getattr(args, "flags", None) or {}
            print(f"jaxrace: error: {flag_message(_one_line(exc), flags)}", file=sys.stderr)
            return 2
        except KeyboardInterrupt:
            print("jaxrace: interrupted", file=sys.stderr)
            return 130

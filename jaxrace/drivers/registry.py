"""The driver registry: every driver by name, built for a track.

A factory takes ``(track, vehicle=None, **options)`` and returns a
:class:`~jaxrace.race.rollout.Driver`. The race command, the dataset
generator and the evaluation harness take any registered driver by name.

The learned drivers (:mod:`jaxrace.policies`) sit above this layer: they
run models and read features. The registry names them by module and
factory (``"module:attribute"``, as a plugin entry point) and imports the
module the first time one is built, so the drivers layer imports nothing
above it and ``make_driver("rcp", ...)`` still works from any program.

Options. A driver declares the options a user can give it as text
(``--ego-option checkpoint=runs/rcp/policy``), each with its type
(:class:`Option`); :func:`parse_options` checks the keys against them and
parses each value by its declared type only, so ``checkpoint=2024`` stays
the folder name ``"2024"`` and ``plan_hz=abc`` is an error naming the option.
Python callers may pass further keywords (objects such as a ``policy`` or a
``config``) to :func:`make_driver`.
"""

from __future__ import annotations

import importlib
import math
from typing import Callable, NamedTuple

from jaxrace.control.forward import forward_driver
from jaxrace.drivers.expert import builtin_ai_personality, expert_driver
from jaxrace.errors import JaxraceError

class Option(NamedTuple):
    """A driver option that can be given as text.

    Attributes:
      type: ``str``, ``int``, ``float`` or ``bool``: how the text is parsed.
      help: what it is, in a few words.
      choices: the allowed values (after parsing), or None for any.
    """

    type: type
    help: str
    choices: tuple | None = None


_REGISTRY: dict[str, tuple[Callable | str, str]] = {}
_OPTIONS: dict[str, dict[str, Option]] = {}


def register(name: str, factory: Callable | str, description: str = "",
             options: dict[str, Option] | None = None) -> None:
    """Adds (or replaces) a driver factory under ``name``.

    Args:
      name: the registry key.
      factory: ``(track, vehicle=None, **options) -> Driver``, or its entry
        point ``"package.module:function"`` (imported on first use).
      description: one line for listings.
      options: the options it takes as text (:class:`Option`); None keeps
        the ones declared before for ``name``.
    """
    _REGISTRY[name] = (factory, description)
    if options is not None:
        _OPTIONS[name] = dict(options)


def options(name: str) -> dict[str, Option]:
    """The text options of driver ``name`` (empty if it declares none)."""
    if name not in _REGISTRY:
        raise JaxraceError(f"unknown driver {name!r}; available: {', '.join(names())}")
    return dict(_OPTIONS.get(name, {}))


_TRUE, _FALSE = ("true", "yes", "1", "on"), ("false", "no", "0", "off")


def _parse_value(option: Option, text: str):
    if option.type is str:
        value = text
    elif option.type is bool:
        if text.lower() not in _TRUE + _FALSE:
            raise ValueError("expected true or false")
        value = text.lower() in _TRUE
    elif option.type is int:
        try:
            value = int(text)
        except ValueError:
            raise ValueError("expected an integer") from None
    elif option.type is float:
        try:
            value = float(text)
        except ValueError:
            raise ValueError("expected a number") from None
        if not math.isfinite(value):
            raise ValueError("expected a finite number")
    else:  # pragma: no cover - a registration mistake
        raise TypeError(f"option type {option.type!r} cannot be parsed from text")
    if option.type is str and not value:
        raise ValueError("expected a value after '='")
    if option.choices is not None and value not in option.choices:
        raise ValueError(f"expected one of {', '.join(map(str, option.choices))}")
    return value


def parse_options(name: str, items, flag: str = "option") -> dict:
    """``KEY=VALUE`` texts -> keyword options of driver ``name``, each parsed by its declared type.

    Raises:
      JaxraceError: naming ``flag`` and the item: not KEY=VALUE, an unknown
        key (with the driver's options), a key given twice, a value its type
        does not parse.
    """
    declared = options(name)
    have = ", ".join(f"{k} ({o.type.__name__}: {o.help})" for k, o in sorted(declared.items())) or "none"
    out = {}
    for item in items:
        key, sep, text = str(item).partition("=")
        if not sep or not key:
            raise JaxraceError(f"{flag} {item!r}: expected KEY=VALUE")
        if key not in declared:
            raise JaxraceError(f"{flag} {item!r}: driver {name!r} has no option {key!r}; its options: {have}")
        if key in out:
            raise JaxraceError(f"{flag} {item!r}: option {key!r} given twice")
        try:
            out[key] = _parse_value(declared[key], text)
        except ValueError as e:
            raise JaxraceError(f"{flag} {item!r}: {key} is {declared[key].type.__name__} ({e})") from None
    return out


def names() -> list[str]:
    return sorted(_REGISTRY)


def describe(name: str) -> str:
    return _REGISTRY[name][1]


def _factory(name: str) -> Callable:
    factory, description = _REGISTRY[name]
    if isinstance(factory, str):
        module, _, attribute = factory.partition(":")
        factory = getattr(importlib.import_module(module), attribute)
        _REGISTRY[name] = (factory, description)
    return factory


def make_driver(name: str, track, vehicle=None, **options):
    """Builds the driver ``name`` for ``track``."""
    if name not in _REGISTRY:
        raise JaxraceError(f"unknown driver {name!r}; available: {', '.join(names())}")
    return _factory(name)(track, vehicle, **options)


def _expert(track, vehicle=None, **options):
    return expert_driver(track, vehicle, **options)


def _builtin_ai(track, vehicle=None, **options):
    return expert_driver(track, vehicle, personality=lambda key, n: builtin_ai_personality(n), **options)


def _forward(track, vehicle=None, **options):
    return forward_driver(track, vehicle, reference="raceline", **options)


def _forward_centerline(track, vehicle=None, **options):
    return forward_driver(track, vehicle, reference="centerline", **options)


register("expert", _expert, "expert heuristic drivers with random personalities (tactics + skilled control)")
register("builtin_ai", _builtin_ai, "expert drivers with the fixed 'built-in AI' personality")
register("forward", _forward, "the LQR forward controller alone on the race line")
register("forward_centerline", _forward_centerline, "the LQR forward controller alone on the centre line")
register("rcp", "jaxrace.policies.rcp:rcp_driver",
         "forward controller + learned residual (needs checkpoint=<policy folder>)", options={
             "checkpoint": Option(str, "policy folder"),
             "reference": Option(str, "the line tracked", ("raceline", "centerline")),
         })
register("learned", "jaxrace.policies.learned:learned_from_options",
         "a trajectory planner (planner=<folder>|'constant_velocity'; default the shipped TPP) tracked "
         "by the forward controller (+ rcp=<policy folder>|'forward'; default the shipped RCP with the "
         "shipped TPP), plan_every_steps / plan_hz", options={
             "planner": Option(str, "planner folder, TPP run folder, constant_velocity or pretrained (default)"),
             "rcp": Option(str, "RCP policy folder, pretrained or forward"),
             "plan_every_steps": Option(int, "steps between plans"),
             "plan_hz": Option(float, "planning rate, Hz (divides 100)"),
             "plan_method": Option(str, "a TPP's most-likely-path search", ("lattice", "ascent")),
             "plan_steps": Option(int, "Adam steps of that search (the ascent's, or the lattice's refinement)"),
             "consistency_weight": Option(float, "the lattice's pull towards the previous plan, nats per m^2"),
             "speed": Option(str, "the planner's timing or the race line's speed profile", ("plan", "profile")),
             "edge_margin_m": Option(float, "m kept inside the track edges"),
             "keep_distance": Option(bool, "cap the acceleration behind a car in the lane"),
             "one_move": Option(bool, "while defending, move the lateral reference only back toward the race line"),
         })

"""The driver registry: every driver by name, built for a track.

A factory takes ``(track, vehicle=None, **options)`` and returns a
:class:`~jaxrace.race.rollout.Driver`. The race command, the dataset
generator and the evaluation harness take any registered driver by name.

The learned drivers (:mod:`jaxrace.policies`) sit above this layer: they
run models and read features. The registry names them by module and
factory (``"module:attribute"``, as a plugin entry point) and imports the
module the first time one is built, so the drivers layer imports nothing
above it and ``make_driver("rcp", ...)`` still works from any program.
"""

from __future__ import annotations

import importlib
from typing import Callable

from jaxrace.control.forward import forward_driver
from jaxrace.drivers.expert import builtin_ai_personality, expert_driver
from jaxrace.errors import JaxraceError

_REGISTRY: dict[str, tuple[Callable | str, str]] = {}


def register(name: str, factory: Callable | str, description: str = "") -> None:
    """Adds (or replaces) a driver factory under ``name``.

    Args:
      name: the registry key.
      factory: ``(track, vehicle=None, **options) -> Driver``, or its entry
        point ``"package.module:function"`` (imported on first use).
      description: one line for listings.
    """
    _REGISTRY[name] = (factory, description)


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
         "forward controller + learned residual (needs checkpoint=<policy folder>)")
register("learned", "jaxrace.policies.learned:learned_from_options",
         "a trajectory planner (planner=<folder>|'constant_velocity') tracked by the forward "
         "controller (+ rcp=<policy folder>), plan_every_steps / plan_hz")

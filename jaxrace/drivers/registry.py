"""The driver registry: every driver by name, built for a track.

A factory takes ``(track, vehicle=None, **options)`` and returns a
:class:`~jaxrace.race.rollout.Driver`. Learned policies register here too
(:func:`register`), so the race command, the dataset generator and the
evaluation harness take any of them by name.
"""

from __future__ import annotations

from typing import Callable

from jaxrace.errors import JaxraceError

_REGISTRY: dict[str, tuple[Callable, str]] = {}


def register(name: str, factory: Callable, description: str = "") -> None:
    """Adds (or replaces) a driver factory under ``name``."""
    _REGISTRY[name] = (factory, description)


def names() -> list[str]:
    return sorted(_REGISTRY)


def describe(name: str) -> str:
    return _REGISTRY[name][1]


def make_driver(name: str, track, vehicle=None, **options):
    """Builds the driver ``name`` for ``track``."""
    if name not in _REGISTRY:
        raise JaxraceError(f"unknown driver {name!r}; available: {', '.join(names())}")
    return _REGISTRY[name][0](track, vehicle, **options)


def _expert(track, vehicle=None, **options):
    from jaxrace.drivers.expert import expert_driver

    return expert_driver(track, vehicle, **options)


def _builtin_ai(track, vehicle=None, **options):
    from jaxrace.drivers.expert import builtin_ai_personality, expert_driver

    return expert_driver(track, vehicle, personality=lambda key, n: builtin_ai_personality(n), **options)


def _forward(track, vehicle=None, **options):
    from jaxrace.control.forward import forward_driver

    return forward_driver(track, vehicle, reference="raceline", **options)


def _forward_centerline(track, vehicle=None, **options):
    from jaxrace.control.forward import forward_driver

    return forward_driver(track, vehicle, reference="centerline", **options)


def _rcp(track, vehicle=None, **options):
    from jaxrace.drivers.rcp import rcp_driver

    return rcp_driver(track, vehicle, **options)


def _learned(track, vehicle=None, **options):
    from jaxrace.drivers.learned import learned_from_options

    return learned_from_options(track, vehicle, **options)


register("expert", _expert, "expert heuristic drivers with random personalities (tactics + skilled control)")
register("builtin_ai", _builtin_ai, "expert drivers with the fixed 'built-in AI' personality")
register("forward", _forward, "the LQR forward controller alone on the race line")
register("forward_centerline", _forward_centerline, "the LQR forward controller alone on the centre line")
# learned drivers: their modules import lazily (and re-register the same factories when imported)
register("rcp", _rcp, "forward controller + learned residual (needs checkpoint=<policy folder>)")
register("learned", _learned, "a trajectory planner (planner=<folder>|'constant_velocity') tracked by the forward "
         "controller (+ rcp=<policy folder>), plan_every_steps / plan_hz")

"""Drivers: expert heuristics, the forward controller, and the registry of every driver by name."""

from jaxrace.drivers.expert import (
    TACTICS,
    ExpertConfig,
    Personality,
    builtin_ai_personality,
    expert_driver,
    sample_personality,
)
from jaxrace.drivers.registry import describe, make_driver, names, register

__all__ = ["TACTICS", "ExpertConfig", "Personality", "builtin_ai_personality", "describe", "expert_driver",
           "make_driver", "names", "register", "sample_personality"]

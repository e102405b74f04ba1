"""Vehicle model: AV-21 parameters and the dynamic single-track model.

`params` holds `VehicleParams` and what follows from them (g-g-v limits,
cornering stiffness, the powertrain's drive limit and drag); `dynamics` the
JAX model for one car (vmap for many); `reference` a slow NumPy float64 copy
of the same model for tests and benchmarks; `identified` the published
identified single-track model of the real car, the yardstick the validation
benchmark sets the model beside.
"""

from jaxrace.vehicle.dynamics import (
    DEFAULT_DT,
    DEFAULT_SCHEME,
    DEFAULT_SUBSTEPS,
    SCHEMES,
    CarState,
    Controls,
    Road,
    derivatives,
    flat_road,
    make_state,
    speed,
    step,
    world_velocity,
)
from jaxrace.vehicle.params import (
    RANDOMIZED_FIELDS,
    VehicleParams,
    av21,
    broadcast,
    check_params,
    cornering_stiffness,
    drive_force_limit,
    drivetrain_drag_force,
    engine_brake_force,
    ggv_limits,
    randomize,
    resistance_accel,
)

__all__ = [
    "DEFAULT_DT",
    "DEFAULT_SCHEME",
    "DEFAULT_SUBSTEPS",
    "RANDOMIZED_FIELDS",
    "SCHEMES",
    "CarState",
    "Controls",
    "Road",
    "VehicleParams",
    "av21",
    "broadcast",
    "check_params",
    "cornering_stiffness",
    "derivatives",
    "drive_force_limit",
    "drivetrain_drag_force",
    "engine_brake_force",
    "flat_road",
    "ggv_limits",
    "make_state",
    "randomize",
    "resistance_accel",
    "speed",
    "step",
    "world_velocity",
]

"""Race data types: static configuration, traced parameters, state and per-step records.

Every array has a leading car axis of size ``max_cars`` (C); a batch of races
adds one more leading axis by vmap. Cars beyond a race's field are inactive:
their state is frozen, and they neither collide nor give a slipstream.
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
from flax import struct

from jaxrace.race.collision import CollisionConfig, ContactRecord
from jaxrace.race.slipstream import SlipstreamConfig
from jaxrace.track.track import Track
from jaxrace.vehicle.dynamics import DEFAULT_SUBSTEPS, CarState
from jaxrace.vehicle.params import VehicleParams


@dataclasses.dataclass(frozen=True)
class WallConfig:
    """Track-edge walls.

    Attributes:
      enabled: clamp cars inside the edges (off: the track is unbounded).
      restitution: fraction of the speed into the wall that comes back out.
      friction: Coulomb friction of the scrape along the wall (removes
        ``friction * normal impulse`` of the speed along it).
    """

    enabled: bool = True
    restitution: float = 0.3
    friction: float = 0.4


@dataclasses.dataclass(frozen=True)
class RaceConfig:
    """Static settings of a race (hashable; a change recompiles).

    Attributes:
      dt: control and logging period, s (100 Hz).
      substeps: physics sub-steps per period.
      slipstream, collision, walls: interaction settings (each can be disabled).
      retire_spun: a car that has spun and stopped (|epsi| > 0.6 rad at under
        2 m/s) retires: it becomes inactive where it is, out of everyone's
        way, as a crashed car leaves a real race (no reverse gear: it could
        not turn round on the track anyway).
    """

    dt: float = 0.01
    substeps: int = DEFAULT_SUBSTEPS
    slipstream: SlipstreamConfig = SlipstreamConfig()
    collision: CollisionConfig = CollisionConfig()
    walls: WallConfig = WallConfig()
    retire_spun: bool = True


@struct.dataclass
class RaceParams:
    """Traced per-race parameters.

    Attributes:
      track: the track (shared by all cars of the race).
      vehicle: VehicleParams with leaves of shape (C,) (or (C, 6) for gears).
      mu_scale: (C,) road friction multiplier seen by each car.
      group: None (one race), or (C,) int32 group of each slot: several
        independent races share the slots, cars of different groups do not
        interact (no collision, no slipstream, ranked apart; the drivers do
        not see each other). ``jaxrace generate`` packs small races this way.
    """

    track: Track
    vehicle: VehicleParams
    mu_scale: jnp.ndarray
    group: jnp.ndarray | None = None


@struct.dataclass
class RaceState:
    """State of one race of C car slots.

    Attributes:
      cars: CarState with leaves (C,).
      active: (C,) bool, the car takes part.
      s: (C,) progress along the centre line since the start line, m; counts laps.
      ey: (C,) lateral offset from the centre line, m, left positive.
      epsi: (C,) heading error to the centre line, rad.
      s_start: (C,) progress at the start of the race, m.
      laps: (C,) int32 start/finish line crossings (completed laps).
      last_cross_t: (C,) time of the last line crossing (or race start), s.
      last_lap_s: (C,) last completed lap time, s (0 before the first lap).
      best_lap_s: (C,) best completed lap time, s (inf before the first lap).
      rank: (C,) int32 race position, 0 = leader, by progress among active cars.
      contact: ContactRecord of the last step (car-car).
      wall_contact: (C,) bool, touched a wall in the last step.
      wall_speed: (C,) speed into the wall at that contact, m/s.
      t: () race time, s.
    """

    cars: CarState
    active: jnp.ndarray
    s: jnp.ndarray
    ey: jnp.ndarray
    epsi: jnp.ndarray
    s_start: jnp.ndarray
    laps: jnp.ndarray
    last_cross_t: jnp.ndarray
    last_lap_s: jnp.ndarray
    best_lap_s: jnp.ndarray
    rank: jnp.ndarray
    contact: ContactRecord
    wall_contact: jnp.ndarray
    wall_speed: jnp.ndarray
    t: jnp.ndarray

    @property
    def num_cars(self) -> int:
        return int(self.active.shape[-1])


@struct.dataclass
class StepRecord:
    """What one race step logs per car (leaves (C,), or (T, C) stacked by a rollout).

    Attributes:
      x, y, yaw: pose, m and rad.
      vx, vy, r: body velocities m/s and yaw rate rad/s.
      steer: actual road-wheel angle, rad.
      ax: achieved longitudinal acceleration state, m/s^2.
      steer_cmd, accel_cmd: the commands applied this step.
      s, ey, epsi: Frenet coordinates after the step.
      laps: completed laps.
      rank: race position.
      contact: car-car contact this step; partner index or -1.
      contact_speed: closing speed of that contact, m/s.
      wall: wall contact this step.
      drag_scale: slipstream drag multiplier applied this step.
      active: the car takes part.
      tactic: the driver's tactic code after this step's decision (-1: none).
    """

    x: jnp.ndarray
    y: jnp.ndarray
    yaw: jnp.ndarray
    vx: jnp.ndarray
    vy: jnp.ndarray
    r: jnp.ndarray
    steer: jnp.ndarray
    ax: jnp.ndarray
    steer_cmd: jnp.ndarray
    accel_cmd: jnp.ndarray
    s: jnp.ndarray
    ey: jnp.ndarray
    epsi: jnp.ndarray
    laps: jnp.ndarray
    rank: jnp.ndarray
    contact: jnp.ndarray
    contact_speed: jnp.ndarray
    wall: jnp.ndarray
    drag_scale: jnp.ndarray
    active: jnp.ndarray
    tactic: jnp.ndarray

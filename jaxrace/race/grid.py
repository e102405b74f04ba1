"""Race starts: standing and rolling grids, and random spawns in packs.

All generators return a :class:`~jaxrace.race.state.RaceState` for C =
``max_cars`` slots of which the first ``num_cars`` are active (``num_cars``
may be a traced integer, so one compiled function serves every field size).
Positions are given in Frenet coordinates and placed with the track's exact
(s, ey) -> world map, heading along the centre line.

* Standing grid: two columns 3 m either side of the race line's offset,
  rows 8 m apart, the front row 6 m behind the start line, at rest.
* Rolling grid: the same layout 20 m apart at a given speed, the field
  behind the line so the first crossing starts every car's lap clock.
* Random pack: a pack centre uniform along the lap, gaps between successive
  cars drawn in [gap_min, gap_max] m, lateral offsets uniform inside the
  track (keeping half a car width and a margin from each edge), a pack
  speed drawn in [speed_min, speed_max] m/s with +-2 m/s per car (capped at
  90 % of the race line's speed there); this puts drafting, overtaking and
  side-by-side situations into short episodes.
* Lapping: car 0 at the back on the race line, the rest of the field a
  lap down (their progress one lap less) spread ahead of it, every car at
  the rolling speed, and the cars a lap down with ``LAPPED_POWER`` of the
  engine's power and torque: the leader comes up to lap each of them within
  a few laps, which puts the being-lapped rules (yielding) into a short race.
* :func:`place_ego` swaps car slot 0 (the ego of the closed-loop harness
  and the RL environment) with a given grid position.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import jax.random as jr

from jaxrace.errors import JaxraceError
from jaxrace.race.collision import ContactRecord
from jaxrace.race.state import RaceParams, RaceState
from jaxrace.race.step import _ranks
from jaxrace.track.frenet import from_frenet, interp_periodic
from jaxrace.track.track import Track
from jaxrace.vehicle.dynamics import CarState
from jaxrace.vehicle.params import av21, broadcast
from jaxrace.vehicle.params import randomize as jitter


def init_state(params: RaceParams, s, ey, speed, active, epsi=None) -> RaceState:
    """A race state from Frenet positions (C,), speeds (C,) m/s and an active mask (C,)."""
    track = params.track
    s = jnp.asarray(s, jnp.float32)
    ey = jnp.asarray(ey, jnp.float32)
    epsi = jnp.zeros_like(s) if epsi is None else jnp.asarray(epsi, jnp.float32)
    xy, heading = jax.vmap(from_frenet, in_axes=(None, 0, 0))(track, s, ey)
    c = s.shape[0]
    zeros = jnp.zeros(c, jnp.float32)
    cars = CarState(x=xy[:, 0], y=xy[:, 1], yaw=heading + epsi, vx=jnp.asarray(speed, jnp.float32),
                    vy=zeros, r=zeros, steer=zeros, ax=zeros)
    active = jnp.asarray(active, bool)
    return RaceState(
        cars=cars, active=active, s=s, ey=ey, epsi=epsi, s_start=s,
        laps=jnp.zeros(c, jnp.int32), last_cross_t=zeros, last_lap_s=zeros,
        best_lap_s=jnp.full(c, jnp.inf, jnp.float32), rank=_ranks(s, active),
        contact=ContactRecord(partner=jnp.full(c, -1, jnp.int32), rel_speed=zeros, impulse=zeros,
                              in_contact=jnp.zeros(c, bool)),
        wall_contact=jnp.zeros(c, bool), wall_speed=zeros, t=jnp.zeros((), jnp.float32),
    )


def _active(num_cars, max_cars):
    return jnp.arange(max_cars) < num_cars


def _parked(track: Track, active, s, ey):
    """Inactive slots are parked far behind the field at the centre line (never interact)."""
    park = -0.5 * track.length - 50.0 * jnp.arange(s.shape[0])
    return jnp.where(active, s, park), jnp.where(active, ey, 0.0)


def standing_grid(params: RaceParams, num_cars, max_cars: int) -> RaceState:
    """Standing start: two columns, rows 8 m apart, the front row 6 m behind the line."""
    i = jnp.arange(max_cars)
    base = interp_periodic(params.track, params.track.raceline_ey, jnp.zeros(()))
    s = -6.0 - 8.0 * (i // 2) - 4.0 * (i % 2)
    ey = base + jnp.where(i % 2 == 0, 3.0, -3.0)
    active = _active(num_cars, max_cars)
    s, ey = _parked(params.track, active, s, ey)
    return init_state(params, s, _clip_ey(params, s, ey), jnp.zeros(max_cars), active)


def rolling_grid(params: RaceParams, num_cars, max_cars: int, speed=40.0) -> RaceState:
    """Rolling start: two columns 20 m apart in the rows, every car at ``speed`` m/s."""
    i = jnp.arange(max_cars)
    s = -20.0 - 20.0 * (i // 2) - 10.0 * (i % 2)
    base = interp_periodic(params.track, params.track.raceline_ey, s)
    ey = base + jnp.where(i % 2 == 0, 2.5, -2.5)
    active = _active(num_cars, max_cars)
    s, ey = _parked(params.track, active, s, ey)
    return init_state(params, s, _clip_ey(params, s, ey), jnp.full(max_cars, speed, jnp.float32), active)


LAPPED_POWER = 0.8  # share of the engine's power and torque of the cars a lap down in a lapping start


def lapping_grid(params: RaceParams, num_cars, max_cars: int, speed=60.0, lead_m=80.0, spacing_m=35.0) -> RaceState:
    """Lapping start: car 0 on the race line, the others a lap down from ``lead_m`` m ahead of it.

    The cars a lap down run ``spacing_m`` apart, alternately 2.5 m either
    side of the race line; all start at ``speed`` m/s. Progress counts laps,
    so the cars ahead of car 0 on the road are a lap behind it in the race
    (the rules for being lapped apply, not those for a car ahead).
    """
    i = jnp.arange(max_cars)
    track = params.track
    road = jnp.where(i == 0, -20.0, lead_m - 20.0 + spacing_m * (i - 1))
    s = jnp.where(i == 0, road, road - track.length)
    base = interp_periodic(track, track.raceline_ey, s)
    ey = base + jnp.where(i == 0, 0.0, jnp.where(i % 2 == 1, 2.5, -2.5))
    active = _active(num_cars, max_cars)
    s, ey = _parked(track, active, s, ey)
    return init_state(params, s, _clip_ey(params, s, ey), jnp.full(max_cars, speed, jnp.float32), active)


def _clip_ey(params: RaceParams, s, ey, margin=0.5):
    track = params.track
    half = 0.5 * params.vehicle.width + margin
    hi = interp_periodic(track, track.w_left, s) - half
    lo = -(interp_periodic(track, track.w_right, s) - half)
    return jnp.clip(ey, lo, hi)


def random_pack(key, params: RaceParams, num_cars, max_cars: int, *, gap_min=8.0, gap_max=40.0,
                speed_min=45.0, speed_max=85.0) -> RaceState:
    """Random spawn: a pack at a random place on the lap with random gaps, offsets and speeds."""
    k_centre, k_gap, k_ey, k_v, k_base = jr.split(key, 5)
    track = params.track
    centre = jr.uniform(k_centre, (), minval=0.0, maxval=1.0) * track.length
    gaps = jr.uniform(k_gap, (max_cars,), minval=gap_min, maxval=gap_max)
    # Successive cars behind one another, the pack's first car at the centre;
    # pairs can be side by side when the gap is short (offsets below differ).
    s = centre - (jnp.cumsum(gaps) - gaps[0])
    active = _active(num_cars, max_cars)
    half = 0.5 * params.vehicle.width + 0.5
    hi = interp_periodic(track, track.w_left, s) - half
    lo = -(interp_periodic(track, track.w_right, s) - half)
    ey = lo + jr.uniform(k_ey, (max_cars,)) * (hi - lo)
    # One pack speed (never above 90 % of the race line's speed there) with a
    # small spread, so no car spawns on a collision course with the one ahead.
    base = jr.uniform(k_base, (), minval=speed_min, maxval=speed_max)
    speed = jnp.minimum(base + jr.uniform(k_v, (max_cars,), minval=-2.0, maxval=2.0),
                        0.9 * interp_periodic(track, track.raceline_v, s))
    s, ey = _parked(track, active, s, ey)
    return init_state(params, s, ey, jnp.where(active, speed, 0.0), active)


def race_params(track: Track, vehicle, max_cars: int, mu_scale=1.0) -> RaceParams:
    """RaceParams with the vehicle broadcast to ``max_cars`` slots unless it already has a car axis."""
    if jnp.ndim(vehicle.mass) == 0:
        vehicle = broadcast(vehicle, max_cars)
    return RaceParams(track=track, vehicle=vehicle,
                      mu_scale=jnp.broadcast_to(jnp.asarray(mu_scale, jnp.float32), (max_cars,)))


def place_ego(params: RaceParams, state: RaceState, slot):
    """Swaps car slot 0 with grid position ``slot`` (one race; the car axis of every leaf)."""
    c = state.active.shape[0]
    perm = jnp.arange(c).at[0].set(slot).at[slot].set(0)
    swap = lambda x: x[perm] if (jnp.ndim(x) >= 1 and x.shape[0] == c) else x  # noqa: E731
    veh = jax.tree_util.tree_map(swap, params.vehicle)
    state = jax.tree_util.tree_map(swap, state)
    return params.replace(vehicle=veh, mu_scale=swap(params.mu_scale)), state


START_KINDS = ("rolling", "standing", "pack", "solo", "lapping")


def race_batch(key, track: Track, num_races: int, num_cars, max_cars: int, start: str = "rolling", *,
               vehicle=None, randomize: float = 0.0, mu_range=(1.0, 1.0), rolling_speed=60.0):
    """A batch of races on one track: batched RaceParams and RaceState (leading axis num_races).

    Args:
      key: PRNG key.
      track: shared track.
      num_races: B.
      num_cars: active cars per race, an int or a (B,) array (the rest are inactive).
      max_cars: car slots C.
      start: "rolling", "standing", "pack" (random spawn in a pack), "solo"
        (one car at a random place on the race line at its profile speed)
        or "lapping" (:func:`lapping_grid`; the cars a lap down get
        ``LAPPED_POWER`` of the engine).
      vehicle: VehicleParams of one car (AV-21 default).
      randomize: relative jitter of the vehicle parameters (0 = identical cars).
      mu_range: road friction multiplier range, drawn per race.
      rolling_speed: m/s for rolling starts.
    """
    if start not in START_KINDS:
        raise JaxraceError(f"unknown start {start!r}; choose one of {', '.join(START_KINDS)}")
    vehicle = av21() if vehicle is None else vehicle
    k_veh, k_mu, k_start = jr.split(key, 3)
    n = jnp.broadcast_to(jnp.asarray(num_cars, jnp.int32), (num_races,))
    base = broadcast(vehicle, max_cars)
    veh = jax.vmap(lambda k: jitter(k, base, randomize))(jr.split(k_veh, num_races)) if randomize > 0 else \
        jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (num_races,) + x.shape), base)
    if start == "lapping":
        down = jnp.arange(max_cars) > 0
        veh = veh.replace(max_power_w=jnp.where(down, LAPPED_POWER, 1.0) * veh.max_power_w,
                          max_torque_nm=jnp.where(down, LAPPED_POWER, 1.0) * veh.max_torque_nm)
    mu = jr.uniform(k_mu, (num_races, 1), minval=mu_range[0], maxval=mu_range[1]) * jnp.ones((1, max_cars))
    params = RaceParams(track=track, vehicle=veh, mu_scale=mu)

    def one(k, p_veh, p_mu, nc):
        p = RaceParams(track=track, vehicle=p_veh, mu_scale=p_mu)
        if start == "rolling":
            return rolling_grid(p, nc, max_cars, rolling_speed)
        if start == "standing":
            return standing_grid(p, nc, max_cars)
        if start == "pack":
            return random_pack(k, p, nc, max_cars)
        if start == "lapping":
            return lapping_grid(p, nc, max_cars, rolling_speed)
        s0 = jr.uniform(k, ()) * track.length
        s = jnp.where(jnp.arange(max_cars) == 0, s0, 0.0)
        ey = interp_periodic(track, track.raceline_ey, s)
        v = 0.9 * interp_periodic(track, track.raceline_v, s)
        active = jnp.arange(max_cars) < 1
        s, ey = _parked(track, active, s, ey)
        return init_state(p, s, ey, jnp.where(active, v, 0.0), active)

    states = jax.vmap(one)(jr.split(k_start, num_races), veh, mu, n)
    return params, states

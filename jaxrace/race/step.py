"""The race step: one 0.01 s advance of every car of one race.

Reads top to bottom, one stage per line (vmap over races at the edge):

    road       banking and friction under each car, from its progress s
    slipstream drag and downforce multipliers from the cars ahead
    dynamics   each car's dynamic bicycle model, sub-stepped
    collisions car-car impulses and position correction
    frenet     progress, lateral offset and heading error (local search)
    walls      the track edges: clamp inside, bounce and scrape
    bookkeeping laps, lap times, ranks, contact records, race time

Walls. With heading error epsi the body's lateral half extent across the road
is h = (L |sin epsi| + W |cos epsi|) / 2. A car with ey + h > w_left (or
ey - h < -w_right) is put back on the limit at the same s, the velocity
component into the wall v_n is reversed with restitution e (v_n -> -e v_n)
and the component along the wall loses friction * (1 + e) * v_n (not past
zero), and its yaw rate is halved (a scrape straightens the car). The car can
never leave the track: the clamp is exact in Frenet coordinates.

Laps. A car completes a lap each time its progress crosses a multiple of the
lap length going forward; the crossing time is interpolated within the step.
Lap times are flying laps between consecutive crossings.

Batching. XLA:CPU vectorises along the minor axis, and a plain vmap over
races lays every per-car array out (B, C), the 11-car axis minor: elementwise
work then runs 2-3x slower than on a flat array, and the track lookups become
many scalar gathers. So every stage in which each car only needs its own
state and the shared track (road, dynamics, frenet, walls, laps) goes through
:func:`_per_car`, whose vmap rule runs the stage once on all B * C cars
flattened; collisions, slipstream and ranks run race-minor kernels. The Frenet
search and the track lookups read contiguous rows of padded point tables
(two gathers per car instead of about 40), the walls reuse the Frenet foot
(its normal and edge widths) instead of a second lookup, and the
trigonometry and ``mod`` use vectorised forms (XLA:CPU's ``sin``, ``cos`` and
``fmod`` are scalar calls of about 9 ns each). Stage outputs are computed
once (:func:`_materialise`): XLA:CPU would otherwise repeat the Frenet and
wall maths inside every consumer. The maths is that of
:func:`jaxrace.track.frenet.frenet_local`, ``interp_periodic`` and
``from_frenet``; results agree with them to float32 rounding. An unbatched
call (one race) runs the same code.
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxrace.race.collision import batched_over_races, resolve_collisions, sincos
from jaxrace.race.slipstream import slipstream_factors
from jaxrace.race.state import RaceConfig, RaceParams, RaceState, StepRecord, WallConfig
from jaxrace.track.frenet import WINDOW_AHEAD, WINDOW_BACK
from jaxrace.track.track import Track
from jaxrace.vehicle import dynamics
from jaxrace.vehicle.dynamics import CarState, Controls, Road

_WINDOW = WINDOW_BACK + WINDOW_AHEAD + 1  # points searched by the local Frenet search


# ---------------------------------------------------------------------------
# Batching: per-car stages on all cars of all races at once


def _materialise(tree, one):
    """``tree`` computed once, into memory.

    XLA:CPU fuses a cheap producer into every consumer and repeats it there:
    the Frenet and wall maths would run again for each output field and for
    each of the C x C pairs of the rank count (3-4x the cost of the step).
    It does not repeat a division, so every float leaf is divided by ``one``,
    exactly 1.0 but known only at run time (x / 1 = x exactly).
    ``optimization_barrier`` does not prevent this on CPU.
    """
    return jax.tree.map(lambda x: x / one if jnp.issubdtype(x.dtype, jnp.floating) else x, tree)


def materialised(tree, track: Track):
    """``tree`` computed once, into memory, for every consumer (:func:`_materialise`).

    For a driver's commands, which the race step and whatever logs them both
    read: XLA:CPU otherwise repeats the whole driver's maths inside each of
    its consumers. The run-time 1.0 is the track's point spacing over
    itself (a track captured as a constant folds it away, and then nothing
    changes).
    """
    return _materialise(tree, _runtime_one(track))


def _runtime_one(track: Track):
    """Exactly 1.0, known only at run time where the track is an argument (for :func:`_materialise`)."""
    return jax.lax.stop_gradient(track.ds / track.ds)


def _per_car(fn, shared, *cars):
    """Calls ``fn(shared, *cars)``; under vmap over races, once on the flattened cars.

    ``fn`` must treat cars independently: every leaf of ``cars`` has a leading
    car axis (C,), car i's outputs (leading axis C) depend only on car i's
    inputs and on ``shared`` (the track rows), which is the same for all
    races. The outputs are materialised (:func:`_materialise`).
    Vmapped over B races, ``fn`` runs once on B * C cars (a free reshape), so
    its arrays have no short minor axis. When ``shared`` itself is batched (a
    track per race), it falls back to a plain vmap. Reverse-mode gradients go
    through the per-race call.
    """
    leaves, treedef = jax.tree.flatten((shared, cars))
    num_shared = len(jax.tree.leaves(shared))

    def core(*xs):
        sh, cs = jax.tree.unflatten(treedef, xs)
        out = fn(sh, *cs)
        passed = set(map(id, xs))  # inputs handed through unchanged need no copy
        return jax.tree.map(lambda y: y if id(y) in passed else _materialise(y, sh.one), out)

    def rule(axis_size, in_batched, *xs):
        if any(in_batched[:num_shared]):
            out = jax.vmap(core, in_axes=[0 if b else None for b in in_batched])(*xs)
            return out, jax.tree.map(lambda _: True, out)
        flat = list(xs[:num_shared])
        for x, b in zip(xs[num_shared:], in_batched[num_shared:]):
            x = x if b else jnp.broadcast_to(x, (axis_size,) + x.shape)
            flat.append(x.reshape((-1,) + x.shape[2:]))
        out = core(*flat)
        out = jax.tree.map(lambda y: y.reshape((axis_size, -1) + y.shape[1:]), out)
        return out, jax.tree.map(lambda _: True, out)

    batched = jax.custom_batching.custom_vmap(core)
    batched.def_vmap(rule)
    f = jax.custom_vjp(batched)

    def fwd(*xs):
        return batched(*xs), xs

    def bwd(xs, cotangent):
        diff = [jnp.issubdtype(jnp.result_type(x), jnp.inexact) for x in xs]

        def of_inexact(*ys):
            it = iter(ys)
            return core(*[next(it) if d else x for x, d in zip(xs, diff)])

        _, pull = jax.vjp(of_inexact, *[x for x, d in zip(xs, diff) if d])
        grads = iter(pull(cotangent))
        return tuple(next(grads) if d else None for d in diff)

    f.defvjp(fwd, bwd)
    return f(*leaves)


# ---------------------------------------------------------------------------
# Vectorised helpers (same values as jnp.mod / frenet.wrap_angle to rounding)


def _mod(x, y):
    """x mod y in [0, y) for y > 0 (float32), like ``jnp.mod`` but vectorised.

    Equal to ``jnp.mod`` for x in [-y, 2y) (there x - k y with k in {-1, 0, 1}
    is the same single rounding as fmod's), except that a tiny negative x
    whose x + y rounds to y gives 0, not y; within an ulp of the exact
    remainder beyond: y is split as y_hi + y_lo with y_hi on 12 significant
    bits, so k y_hi is exact for |k| < 2^12 (4096 laps). The two selects fix
    a quotient x / y that rounded across an integer.
    """
    y = jnp.asarray(y, jnp.result_type(x))
    y_hi = jax.lax.bitcast_convert_type(
        jax.lax.bitcast_convert_type(y, jnp.int32) & jnp.int32(~0xFFF), y.dtype)
    y_lo = y - y_hi
    k = jnp.floor(x / y)
    r = jnp.where(jnp.abs(k) <= 1.0, x - k * y, (x - k * y_hi) - k * y_lo)
    r = jnp.where(r < 0.0, r + y, r)
    return jnp.where(r >= y, r - y, r)


def _wrap_angle(a):
    """Wraps angles to [-pi, pi) (as ``frenet.wrap_angle``)."""
    return _mod(a + math.pi, 2.0 * math.pi) - math.pi


def _world_velocity(cars: CarState):
    c, s = sincos(cars.yaw)
    return jnp.stack([cars.vx * c - cars.vy * s, cars.vx * s + cars.vy * c], axis=-1)


def _body_velocity(vel, yaw):
    c, s = sincos(yaw)
    return vel[..., 0] * c + vel[..., 1] * s, -vel[..., 0] * s + vel[..., 1] * c


# ---------------------------------------------------------------------------
# Track lookups from padded row tables


class _TrackRows(NamedTuple):
    """The track as padded tables, so a car's lookups are contiguous rows.

    window: (N + W - 1, 2) centre line points, row r = point (r - WINDOW_BACK) mod N.
    points: (N + 2, 8) [x, y, n_x, n_y, heading, w_left, w_right, bank], row r
      = point (r - 1) mod N (n the unit left normal).
    length, ds: () lap length and point spacing, m.
    one: () exactly 1.0, known only at run time (for :func:`_materialise`).
    """

    window: jnp.ndarray
    points: jnp.ndarray
    length: jnp.ndarray
    ds: jnp.ndarray
    one: jnp.ndarray


def _track_rows(track: Track) -> _TrackRows:
    n = track.xy.shape[0]
    normals = jnp.stack([-jnp.sin(track.heading), jnp.cos(track.heading)], axis=-1)
    window = jnp.concatenate([track.xy[n - WINDOW_BACK:], track.xy, track.xy[:WINDOW_AHEAD]], axis=0)
    pts = jnp.concatenate(
        [track.xy, normals, jnp.stack([track.heading, track.w_left, track.w_right, track.bank], axis=-1)],
        axis=1)
    points = jnp.concatenate([pts[n - 1:], pts, pts[:1]], axis=0)
    return _TrackRows(window=window, points=points, length=track.length, ds=track.ds, one=_runtime_one(track))


def _num_points(rows: _TrackRows) -> int:
    return rows.points.shape[0] - 2


def _rows(table, start, size):
    """Rows start .. start + size - 1 of ``table`` per car: (cars, size, F)."""
    return jax.vmap(lambda i: jax.lax.dynamic_slice(table, (i, jnp.zeros_like(i)), (size, table.shape[1])))(start)


def _segment_at(rows: _TrackRows, s):
    """Point index i, interpolation t and the point rows (cars, 2, 8) of i and i + 1 at progress s."""
    n = _num_points(rows)
    u = _mod(s, rows.length) / rows.ds
    i = jnp.floor(u).astype(jnp.int32) % n
    t = u - jnp.floor(u)
    return i, t, _rows(rows.points, i + 1, 2)


def _interp(pts, t, column):
    """Linear interpolation of a point column between the rows of :func:`_segment_at`."""
    return pts[:, 0, column] * (1.0 - t) + pts[:, 1, column] * t


def _cross(a, b):
    return a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]


def _on_segment(p, c_i, c_j, n_i, n_j):
    """Exact (t, ey, squared distance to the footprint) on a segment (``frenet._on_segment``)."""
    e = c_j - c_i
    dn = n_j - n_i
    w = p - c_i
    a = -_cross(e, dn)
    b = _cross(w, dn) - _cross(e, n_i)
    c = _cross(w, n_i)
    disc = jnp.maximum(b * b - 4.0 * a * c, 0.0)
    # b is close to -|e| (never 0 on a valid track), so the denominator is safe.
    den = b + jnp.where(b >= 0, 1.0, -1.0) * jnp.sqrt(disc)
    t = jnp.clip(-2.0 * c / den, 0.0, 1.0)
    n_t = n_i + t[:, None] * dn
    n_hat = n_t / jnp.sqrt(n_t[:, 0] ** 2 + n_t[:, 1] ** 2)[:, None]
    d = w - t[:, None] * e
    ey = d[:, 0] * n_hat[:, 0] + d[:, 1] * n_hat[:, 1]
    resid = d - ey[:, None] * n_hat
    return t, ey, resid[:, 0] ** 2 + resid[:, 1] ** 2, n_hat


# ---------------------------------------------------------------------------
# Per-car stages (leading car axis; see _per_car)


def _road(rows: _TrackRows, cars: CarState, s):
    """Banking under each car at progress s, and its world velocity (cars, 2)."""
    _, t, pts = _segment_at(rows, s)
    return _interp(pts, t, 7), _world_velocity(cars)


def _dynamics(dt, substeps, _, veh, cars, controls, road):
    """One vehicle-model step per car; returns the new state, its position and world velocity."""
    stepped = jax.vmap(dynamics.step, in_axes=(0, 0, 0, 0, None, None))(veh, cars, controls, road, dt, substeps)
    return stepped, jnp.stack([stepped.x, stepped.y], axis=-1), _world_velocity(stepped)


def _apply_contact(_, stepped: CarState, pos, vel, omega, in_contact):
    """The bodies after the collision solve (velocities back in the body frame)."""
    vx, vy = _body_velocity(vel, stepped.yaw)
    # Cars without contact keep their body velocity exactly (no frame round trip).
    vx = jnp.where(in_contact, vx, stepped.vx)
    vy = jnp.where(in_contact, vy, stepped.vy)
    return stepped.replace(x=pos[:, 0], y=pos[:, 1], vx=jnp.maximum(vx, 0.0), vy=vy, r=omega)


def _frenet(rows: _TrackRows, cars: CarState, s_hint):
    """World -> Frenet searching the window around ``s_hint``, as ``frenet.frenet_local``.

    Returns (s, ey, epsi, n_hat, w_left, w_right): also, at the foot, the
    unit normal (cars, 2) along which ey is measured (so the point at offset
    ey' on the same s is p + (ey' - ey) n_hat) and the edge distances.
    """
    n = _num_points(rows)
    p = jnp.stack([cars.x, cars.y], axis=-1)
    s_mod = _mod(s_hint, rows.length)
    i0 = jnp.floor(s_mod / rows.ds).astype(jnp.int32) % n
    win = _rows(rows.window, i0, _WINDOW)  # points i0 - WINDOW_BACK .. i0 + WINDOW_AHEAD
    d2 = (win[:, :, 0] - p[:, None, 0]) ** 2 + (win[:, :, 1] - p[:, None, 1]) ** 2
    # First nearest point (argmin), unrolled: a variadic reduce is slower on CPU.
    best, w = d2[:, 0], jnp.zeros(i0.shape, jnp.int32)
    for j in range(1, _WINDOW):
        closer = d2[:, j] < best
        best = jnp.where(closer, d2[:, j], best)
        w = jnp.where(closer, j, w)
    k = (i0 + w - WINDOW_BACK) % n
    pts = _rows(rows.points, k, 3)  # points k - 1, k, k + 1
    c_, n_, h_ = pts[:, :, 0:2], pts[:, :, 2:4], pts[:, :, 4]
    t0, ey0, r0, nh0 = _on_segment(p, c_[:, 0], c_[:, 1], n_[:, 0], n_[:, 1])
    t1, ey1, r1, nh1 = _on_segment(p, c_[:, 1], c_[:, 2], n_[:, 1], n_[:, 2])
    r0, r1 = _materialise((r0, r1), rows.one)  # every output depends on the choice
    first = r0 < r1
    seg = jnp.where(first, (k - 1) % n, k)
    t = jnp.where(first, t0, t1)
    ey = jnp.where(first, ey0, ey1)
    h_i = jnp.where(first, h_[:, 0], h_[:, 1])
    h_j = jnp.where(first, h_[:, 1], h_[:, 2])
    s_local = (seg.astype(jnp.float32) + t) * rows.ds
    heading = h_i + t * _wrap_angle(h_j - h_i)
    epsi = _wrap_angle(cars.yaw - heading)
    length = rows.length
    s = s_hint + (_mod(s_local - s_mod + 0.5 * length, length) - 0.5 * length)
    n_hat = jnp.where(first[:, None], nh0, nh1)
    edge = lambda col: (jnp.where(first, pts[:, 0, col], pts[:, 1, col]) * (1.0 - t)  # noqa: E731
                        + jnp.where(first, pts[:, 1, col], pts[:, 2, col]) * t)
    return s, ey, epsi, n_hat, edge(5), edge(6)


def _walls(config: WallConfig, one, length, width, cars: CarState, ey, epsi, n_hat, w_left, w_right):
    """Clamps cars inside the track edges; returns (cars, ey, hit, speed into the wall).

    ``n_hat``, ``w_left``, ``w_right``: the normal and edges at the car's
    Frenet foot (:func:`_frenet`); a clamped car moves along ``n_hat`` to the
    limit at the same s. The wall's normal and tangent in the body frame are
    (sin epsi, cos epsi) and (cos epsi, -sin epsi) (the road-left normal
    (-sin psi, cos psi) seen from a car at yaw psi + epsi), so the bounce
    needs no world-frame round trip.
    """
    # (materialised: every output below would repeat this)
    cos_e, sin_e = _materialise(sincos(epsi), one)
    extent = 0.5 * (length * jnp.abs(sin_e) + width * jnp.abs(cos_e))
    upper = w_left - extent
    lower = -(w_right - extent)
    ey_clamped = jnp.clip(ey, lower, upper)
    side = jnp.where(ey > upper, 1.0, -1.0)  # +1 at the left wall
    ey_clamped, side = _materialise((ey_clamped, side), one)
    hit = ey_clamped != ey
    v_n = cars.vx * sin_e + cars.vy * cos_e
    v_t = cars.vx * cos_e - cars.vy * sin_e
    into = jnp.maximum(side * v_n, 0.0)  # speed toward the wall
    e, mu = config.restitution, config.friction
    v_n_new = v_n - side * (1.0 + e) * into
    v_t_new = jnp.sign(v_t) * jnp.maximum(jnp.abs(v_t) - mu * (1.0 + e) * into, 0.0)
    vx = v_n_new * sin_e + v_t_new * cos_e
    vy = v_n_new * cos_e - v_t_new * sin_e
    shift = ey_clamped - ey
    cars = cars.replace(
        x=jnp.where(hit, cars.x + shift * n_hat[:, 0], cars.x),
        y=jnp.where(hit, cars.y + shift * n_hat[:, 1], cars.y),
        vx=jnp.where(hit, jnp.maximum(vx, 0.0), cars.vx),
        vy=jnp.where(hit, vy, cars.vy),
        r=jnp.where(hit, 0.5 * cars.r, cars.r),
    )
    return cars, ey_clamped, hit, jnp.where(hit, into, 0.0)


def _laps(dt, length, state: RaceState, s, t):
    """Lap count, crossing time and lap times after progress moves from state.s to s.

    ``t`` (cars,) is the race time at the start of the step.
    """
    crossings = (jnp.floor(s / length) - jnp.floor(state.s / length)).astype(jnp.int32)
    crossed = crossings > 0
    line = jnp.floor(s / length) * length
    frac = jnp.clip((line - state.s) / jnp.maximum(s - state.s, 1e-6), 0.0, 1.0)
    t_cross = t + frac * dt
    timed = crossed & (state.laps >= 1)
    lap_time = t_cross - state.last_cross_t
    return (
        state.laps + crossings,
        jnp.where(crossed, t_cross, state.last_cross_t),
        jnp.where(timed, lap_time, state.last_lap_s),
        jnp.where(timed, jnp.minimum(state.best_lap_s, lap_time), state.best_lap_s),
    )


def _track_update(config: RaceConfig, rows: _TrackRows, veh_length, veh_width, state: RaceState,
                  stepped: CarState, t):
    """Frenet, walls, inactive cars and laps, per car; ``state`` holds per-car leaves only."""
    # frenet
    s, ey, epsi, n_hat, w_left, w_right = _materialise(_frenet(rows, stepped, state.s), rows.one)
    # walls
    if config.walls.enabled:
        stepped, ey, wall_hit, wall_speed = _walls(
            config.walls, rows.one, veh_length, veh_width, stepped, ey, epsi, n_hat, w_left, w_right)
    else:
        wall_hit = jnp.zeros_like(state.active)
        wall_speed = jnp.zeros_like(s)
    # inactive cars stay where they are
    active = state.active
    keep = lambda new, old: jnp.where(active, new, old)  # noqa: E731
    stepped = jax.tree_util.tree_map(keep, stepped, state.cars)
    s, ey, epsi = keep(s, state.s), keep(ey, state.ey), keep(epsi, state.epsi)
    # bookkeeping: laps and lap times
    laps = _laps(config.dt, rows.length, state, s, t)
    return stepped, s, ey, epsi, wall_hit & active, wall_speed, laps


RETIRE_EPSI = 0.6  # rad: turned across the track ...
RETIRE_SPEED = 2.0  # m/s: ... and stopped


def _rank_kernel(s, active, group=None, batched=False):
    """Race positions for R races, (R, C) arrays.

    Computed race-minor, (C, R), with the sum over the other cars unrolled:
    a (C, C, R) reduction fused with the transpose back to (R, C) runs as a
    scalar loop on XLA:CPU (about 5 % of the whole step at 4096 x 11).
    """
    c = s.shape[1]
    s_t = s.T
    # An inactive car is never ahead of anyone: as the other car of a pair
    # its progress reads -inf (a finite s is never below or equal to it).
    other = jnp.where(active, s, -jnp.inf).T
    count = jnp.zeros(s_t.shape, jnp.int32)
    slot = jnp.arange(c)[:, None]
    g_t = None if group is None else group.T
    for j in range(c):
        s_j = other[j][None, :]
        ahead = (s_j > s_t) | ((s_j == s_t) & (j < slot))
        if g_t is not None:  # ranked within its own group
            ahead = ahead & (g_t[j][None, :] == g_t)
        count = count + ahead.astype(jnp.int32)
    return count.T


_ranks_batched = batched_over_races(_rank_kernel)


def _ranks(s, active, group=None):
    """Race position of every car, 0 = leader, by progress among active cars (ties: lower slot first).

    s, active: (C,); group: None or (C,), positions within each group; returns (C,) int32.
    """
    return _ranks_batched(s, active, *(() if group is None else (group,)))


# ---------------------------------------------------------------------------
# The race step


def race_step(params: RaceParams, state: RaceState, controls: Controls,
              config: RaceConfig = RaceConfig()) -> tuple[RaceState, StepRecord]:
    """Advances one race by ``config.dt``.

    Args:
      params: RaceParams of the race.
      state: RaceState with leaves (C,).
      controls: Controls with leaves (C,): road-wheel steer command, rad, and
        requested longitudinal acceleration, m/s^2.
      config: static settings.

    Returns:
      (new state, StepRecord of this step).
    """
    veh = params.vehicle
    cars = state.cars
    active = state.active
    rows = _track_rows(params.track)

    # road
    bank, vel = _per_car(_road, rows, cars, state.s)
    # slipstream
    pos = jnp.stack([cars.x, cars.y], axis=-1)
    drag_scale, downforce_scale = slipstream_factors(config.slipstream, pos, cars.yaw, vel, veh.length, active,
                                                     params.group)
    road = Road(bank=bank, epsi=state.epsi, mu_scale=params.mu_scale,
                drag_scale=drag_scale, downforce_scale=downforce_scale)
    # dynamics
    stepped, pos, vel = _per_car(functools.partial(_dynamics, config.dt, config.substeps), rows,
                                 veh, cars, controls, road)
    # collisions
    # On a track with a declared crossover, cars on its two levels are told
    # apart by their progress (a static branch: elsewhere no touching pair is
    # that far apart, and the broad phase skips the test).
    levels = {}
    if params.track.preparation.crossings:
        levels = dict(progress=state.s, lap_length=params.track.length)
    pos, vel, omega, contact = resolve_collisions(
        config.collision, pos, stepped.yaw, vel, stepped.r, veh.mass, veh.iz, veh.length, veh.width, active,
        params.group, **levels)
    stepped = _per_car(_apply_contact, rows, stepped, pos, vel, omega, contact.in_contact)
    # frenet, walls, laps (per car)
    per_car_state = state.replace(contact=None, t=None)
    t = jnp.broadcast_to(state.t, active.shape)
    stepped, s, ey, epsi, wall_hit, wall_speed, laps = _per_car(
        functools.partial(_track_update, config), rows, veh.length, veh.width, per_car_state, stepped, t)
    num_laps, last_cross_t, last_lap_s, best_lap_s = laps
    # retirements: spun and stopped cars leave the race
    new_active = active
    if config.retire_spun:
        new_active = active & ~((jnp.abs(epsi) > RETIRE_EPSI) & (stepped.vx < RETIRE_SPEED))

    new_state = state.replace(
        active=new_active,
        cars=stepped,
        s=s, ey=ey, epsi=epsi,
        laps=num_laps,
        last_cross_t=last_cross_t,
        last_lap_s=last_lap_s,
        best_lap_s=best_lap_s,
        rank=_ranks(s, new_active, params.group),
        contact=contact,
        wall_contact=wall_hit,
        wall_speed=wall_speed,
        t=state.t + config.dt,
    )
    record = StepRecord(
        x=stepped.x, y=stepped.y, yaw=stepped.yaw, vx=stepped.vx, vy=stepped.vy, r=stepped.r,
        steer=stepped.steer, ax=stepped.ax, steer_cmd=controls.steer, accel_cmd=controls.accel,
        s=s, ey=ey, epsi=epsi, laps=new_state.laps, rank=new_state.rank,
        contact=jnp.where(contact.in_contact, contact.partner, -1),
        contact_speed=contact.rel_speed, wall=wall_hit, drag_scale=drag_scale, active=active,
        tactic=jnp.full(active.shape, -1, jnp.int32),
    )
    return new_state, record

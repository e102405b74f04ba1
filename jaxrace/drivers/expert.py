"""Expert heuristic drivers: a tactical layer over a skilled low-level controller.

Every step each car perceives the cars around it in Frenet coordinates
(progress gap ds wrapped to the nearest lap, lateral offset dey, speeds) within
``perception_m`` and picks a tactic, which sets a target lateral offset from
the race line and a target speed:

=============== ===========================================================
FOLLOW          race line (and rejoin it smoothly after any manoeuvre)
DRAFT           leader within ``draft_m`` ahead: sit in its wake (its offset)
                and close up to a short draft gap, flat out
OVERTAKE_LEFT/  the slingshot: drafting with the passing lane clear, close in
OVERTAKE_RIGHT  to ``attack_gap_m`` + ``attack_gap_s`` * v and, closing at
                ``pass_closing_mps`` * (1 - aggression / 2) or more within
                ``overtake_gap_m`` + ``overtake_gap_aggression_m`` *
                aggression, pull out to the side with more room (the run
                builds the speed that carries the pass once out of the
                wake), one car width plus clearance beside
                the leader's line, and hold that side until 10 m clear of it;
                a pass that stops gaining while still behind is abandoned
DEFEND          an attacker closing in the wake: one move toward the side it
                would pass on, before it is alongside, then hold; re-armed
                only once the attack is over
YIELD           being lapped (a car a lap ahead just behind): move off the
                race line away from it and lift 2 %
AVOID           a stopped or much slower car in the lane ahead: go round it
=============== ===========================================================

Priorities: AVOID > YIELD > OVERTAKE (continuing) > DEFEND > DRAFT >
FOLLOW, and a tactic is held for at least ``hold_s`` unless AVOID or YIELD
take over (hysteresis, so decisions don't chatter). Two constraints apply to
every tactic: room for a car alongside (a lateral separation of a car width
plus ``1 + courtesy`` m is kept from any car overlapping longitudinally, or
about to: a car up to ``blind_spot_s`` of closing behind counts; as a
bound on the offset from the race line it also leaves that car its width to
the track edge, now and ``room_horizon_s`` on), and a
following-distance speed cap behind the nearest car in the intended or the
current lane, or in the lane the car's offset from the race line gives at
that car's place, v <= v_lead + k (gap - g_min), with g_min = 4 m + 0.15 s * v *
(1 - aggression / 2) and k = 0.6 /s in traffic, g_min = ``draft_gap_m`` +
``draft_gap_s`` * v * (1 - aggression / 2) behind the car being drafted (a
racing driver runs close in the slipstream), and the attack gap above
behind it while a pass is open and behind the car being passed. A pass
starts only when the passing lane is clear. The target offset is low-pass
filtered with the driver's reaction time and rate-limited to
``lateral_speed`` m/s. The room bounds hold places across the track: at
the look-ahead point they bound the offset from the race line there, and
the followed path runs from the offset here to the previewed one there, so
that a car beside one pinned at the edge holds its place instead of
drifting with its sweeping race line into it.

The skilled low-level controller tracks the race line shifted by the target
offset with LQR feedback on a tighter gain schedule than the forward
controller's, plus the steady-turn feed-forward evaluated at the curvature
one steering lag ahead (delay preview) and with the tyre demand corrected
for banking (a_t = v^2 kappa - g sin(bank)), and a speed loop on the
race line's grip-limited speed (cornering and braking limits only: on the
oval that is above top speed, so the experts run flat out, as the game AI
of the original experiments did), clipped to the friction ellipse. The
followed path is clipped inside the track edges, and an edge that the car
approaches at lateral speed v_lat moves in by v_lat^2 / (2 a) (a =
``edge_approach_accel``): the car plans to stop its drift at a before it
reaches the edge instead of at the clip, where the race line sweeping to the
edge at 5-7 m/s would leave the steering's lag and feedback bound to stop it
in the edge margin (it hit the wall and bounced off into the car alongside).
The moved edge stops at the race line: a car on the line follows the line
(whose own drift toward the edge slows before it gets there; a margin on
it made the experts leave the line and weave at every turn exit, which the
residual policy then learned), and a car held outside the line toward the
edge (by a car alongside or a pass) keeps the margin down to the line.

Personality (per car, traced arrays): aggression, courtesy, precision,
reaction_s, speed_margin, noise (steer noise std, rad; an AR(1) process with
a 0.3 s correlation time).

Batching. The driver is written for one race with per-car arrays (C,), but
under ``jax.vmap`` over races its step runs once on the whole batch laid out
car-major, race-minor: per-car arrays (C, R) and pair arrays (C, C, R), so
that XLA:CPU vectorises along the race axis instead of the 11-car axis (see
:func:`race_minor`). Every track lookup reads one row of a table holding all
the per-point columns the driver needs (:class:`TrackTable`), only the columns
it uses. A nearest-car selection is two min-reductions over the pair axis
(the least key, then the lowest j that has it) and one gather per selected
value (a sum of one-hot products becomes a slow library reduction on
XLA:CPU, and a max-reduction of selects per value repeats the pair maths
for every value). The steering noise is drawn from a per-car xorshift state carried
in the driver state: a threefry normal draw per car and step cost as much as
the whole tactical layer.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
from flax import struct

from jaxrace.constants import GRAVITY
from jaxrace.control.forward import (
    ForwardConfig,
    clip_correction,
    clip_to_grip,
    grip_budget_banked,
    make_forward_controller,
    raceline_reference,
    steady_turn,
)
from jaxrace.race.collision import sincos
from jaxrace.race.rollout import Driver
from jaxrace.race.step import materialised
from jaxrace.race.tracks import profile_limits
from jaxrace.track.frenet import interp_periodic
from jaxrace.track.raceline import closed_curvature
from jaxrace.track.speed import speed_profile
from jaxrace.track.track import Track
from jaxrace.vehicle.dynamics import Controls
from jaxrace.vehicle.params import VehicleParams, av21, drive_force_limit, resistance_accel

FOLLOW, DRAFT, OVERTAKE_LEFT, OVERTAKE_RIGHT, DEFEND, YIELD, AVOID = range(7)
TACTICS = ("follow", "draft", "overtake_left", "overtake_right", "defend", "yield", "avoid")


@struct.dataclass
class Personality:
    """Per-car personality, each leaf (C,).

    Attributes:
      aggression: 0..1, eagerness to overtake (pull-out gap and closing speed).
      courtesy: 0..1, extra lateral room (m) left to a car alongside.
      precision: 0..1, scales the steering noise down.
      reaction_s: s, time constant of the target-offset filter.
      speed_margin: fraction added to the target speed (negative = slower).
      noise: rad, steering noise std before ``precision``.
    """

    aggression: jnp.ndarray
    courtesy: jnp.ndarray
    precision: jnp.ndarray
    reaction_s: jnp.ndarray
    speed_margin: jnp.ndarray
    noise: jnp.ndarray


def builtin_ai_personality(num_cars: int) -> Personality:
    """The "built-in AI" opponents: mid aggression and courtesy, flat out on the oval."""
    f = lambda v: jnp.full((num_cars,), v, jnp.float32)  # noqa: E731
    return Personality(aggression=f(0.5), courtesy=f(0.5), precision=f(0.8), reaction_s=f(0.2),
                       speed_margin=f(0.0), noise=f(0.002))


PERSONALITY_RANGES = {
    "aggression": (0.2, 1.0),
    "courtesy": (0.0, 1.0),
    "precision": (0.5, 1.0),
    "reaction_s": (0.1, 0.35),
    "speed_margin": (-0.02, 0.01),
    "noise": (0.0, 0.004),
}


def sample_personality(key, num_cars: int, ranges=None) -> Personality:
    """Personalities drawn uniformly from ``ranges`` (default :data:`PERSONALITY_RANGES`)."""
    ranges = dict(PERSONALITY_RANGES, **(ranges or {}))
    keys = jr.split(key, len(ranges))
    lo, hi = (jnp.asarray([r[i] for r in ranges.values()], jnp.float32) for i in (0, 1))
    # One draw vmapped over the fields' keys and bounds: the same values as a
    # draw per field, in one compiled random-bits kernel instead of six.
    values = jax.vmap(lambda k, a, b: jr.uniform(k, (num_cars,), jnp.float32, a, b))(keys, lo, hi)
    return Personality(**dict(zip(ranges, values)))


@dataclasses.dataclass(frozen=True)
class ExpertConfig:
    """Static tuning shared by all experts."""

    perception_m: float = 120.0
    draft_m: float = 70.0
    overtake_gap_m: float = 10.0  # bumper gap below which a pass may start, plus ...
    overtake_gap_aggression_m: float = 4.0  # ... this times aggression
    pass_closing_mps: float = 1.75  # closing speed a pass needs, times (1 - aggression / 2)
    attack_gap_m: float = 5.0  # least bumper gap while attacking (drafting with a pass open, or passing), plus ...
    attack_gap_s: float = 0.05  # ... this many seconds of speed
    pass_clearance_m: float = 1.5  # lateral gap to the passed car
    draft_gap_m: float = 4.0  # least bumper gap behind the car drafted (no pass open), plus ...
    draft_gap_s: float = 0.15  # ... this many seconds of speed times (1 - aggression / 2)
    edge_margin_m: float = 1.2  # kept from the track edge by the target
    hold_s: float = 0.6
    defend_m: float = 30.0
    rearm_s: float = 3.0
    blind_spot_s: float = 1.0  # s of closing speed behind that counts as alongside
    room_horizon_s: float = 1.0  # the room left to a car alongside reaches the track edge now and this far on
    lateral_speed: float = 2.5  # m/s, most lateral speed of the target
    max_correction_accel: float | None = 15.0  # m/s^2, bound on the steering feedback
    edge_approach_accel: float | None = 6.0  # m/s^2, planned deceleration of a drift toward an edge (None: off)
    lookahead_m: float = 6.0
    q: tuple[float, float, float, float] = (2.0, 0.0, 6.0, 0.0)
    r: float = 12.0
    grip_usage: float = 0.98
    grip_fraction: float = 1.0  # of the car's friction used by the speed target (less PROFILE_GRIP_MARGIN)
    speed_gain: float = 3.0
    dt: float = 0.01


@struct.dataclass
class ExpertState:
    """Per-car driver memory, leaves (C,).

    Attributes:
      tactic: int32 current tactic.
      timer: s spent in the current tactic.
      offset: m, filtered target offset from the race line.
      target_car: int32 the car the tactic is about (-1 none).
      defended: bool, the one defensive move of this attack is used.
      calm: s since the last attack from behind.
      noise: rad, AR(1) steering noise state.
      rng: uint32 xorshift state of the noise (never 0).
      personality: Personality.
    """

    tactic: jnp.ndarray
    timer: jnp.ndarray
    offset: jnp.ndarray
    target_car: jnp.ndarray
    defended: jnp.ndarray
    calm: jnp.ndarray
    noise: jnp.ndarray
    rng: jnp.ndarray
    personality: Personality


# ---------------------------------------------------------------------------
# Track table and race-minor batching


TABLE_COLUMNS = ("rl", "slope", "kappa", "v", "ax", "kc", "w_left", "w_right", "bank", "grip_v", "grip_ax")
_COL = {name: k for k, name in enumerate(TABLE_COLUMNS)}
# The columns read at a car's own progress (tactical layer and skilled control).
HERE_COLUMNS = ("rl", "w_left", "w_right", "kappa", "kc", "bank", "grip_ax")


class TrackTable(NamedTuple):
    """Every per-point column a driver reads, in one table.

    rows: (N + 2, 2 F) float32; row r holds the F columns of
      :data:`TABLE_COLUMNS` at point (r - 1) mod N followed by those at point
      r mod N, so one lookup is one contiguous row and needs no ``mod`` of
      the point index (progress whose remainder rounds to just below 0 or to
      the lap length reads the first or the last row).
    length: () lap length, m.
    ds: () point spacing, m.
    """

    rows: jnp.ndarray
    length: jnp.ndarray
    ds: jnp.ndarray


def track_table(track: Track, ref, grip_v, grip_ax) -> TrackTable:
    """The table of a track, its reference path (race line) and the experts' grip profile."""
    cols = [ref.ey, ref.slope, ref.kappa, ref.v, ref.ax, track.curvature, track.w_left, track.w_right,
            track.bank, grip_v, grip_ax]
    # On the host: the same values (copies), and none of the half-dozen
    # op-by-op compiles the device's stack and slices cost a cold start.
    pts = np.stack([np.asarray(c, np.float32) for c in cols], axis=-1)
    pts = np.concatenate([pts[-1:], pts, pts[:2]], axis=0)  # points -1 .. N + 1
    rows = jnp.asarray(np.concatenate([pts[:-1], pts[1:]], axis=-1))
    return TrackTable(rows=rows, length=jnp.asarray(track.length, jnp.float32),
                      ds=jnp.asarray(track.ds, jnp.float32))


def lookup(table: TrackTable, s, columns=TABLE_COLUMNS) -> dict:
    """The named table columns linearly interpolated at progress ``s`` (any shape, any lap).

    Returns {column: array of s's shape}, the same values as
    :func:`jaxrace.track.frenet.interp_periodic` to float32 rounding. Only
    the named columns are read: XLA:CPU's gather costs about the same per
    element it copies, so a lookup of 2 of the 11 columns costs about a
    fifth of one of all of them.
    """
    f = len(TABLE_COLUMNS)
    cols = [_COL[name] for name in columns]
    rows = table.rows
    if cols != list(range(f)):
        rows = rows[:, np.asarray(cols + [f + k for k in cols])]
    u = (s - jnp.floor(s / table.length) * table.length) / table.ds
    fl = jnp.floor(u)
    t = (u - fl)[..., None]
    row = jnp.take(rows, fl.astype(jnp.int32) + 1, axis=0, mode="clip")
    k = len(cols)
    values = row[..., :k] * (1.0 - t) + row[..., k:] * t
    return {name: values[..., m] for m, name in enumerate(columns)}


def race_minor(fn):
    """Wraps ``fn(*trees)`` written for one race (leaves with a leading car axis C).

    Called on one race it is ``fn``. Under ``jax.vmap`` over races its
    leaves arrive as (R, C, ...); ``fn`` then runs once with leaves
    (C, R, ...), car-major and race-minor (elementwise per-car code works
    unchanged; pair arrays x[:, None] - x[None, :] become (C, C, R)), and the
    outputs (C, R, ...) are moved back to (R, C, ...). XLA:CPU vectorises
    along the minor axis, which is then the long race axis. Forward only
    (the drivers are not differentiated).
    """

    def wrapped(*trees):
        leaves, treedef = jax.tree.flatten(trees)

        def core(*xs):
            return fn(*jax.tree.unflatten(treedef, xs))

        batched = jax.custom_batching.custom_vmap(core)

        @batched.def_vmap
        def rule(axis_size, in_batched, *xs):
            moved = [jnp.moveaxis(x, 0, 1) if b else
                     jnp.broadcast_to(x[:, None], (x.shape[0], axis_size) + x.shape[1:])
                     for x, b in zip(xs, in_batched)]
            out = core(*moved)
            out = jax.tree.map(lambda y: jnp.moveaxis(y, 1, 0), out)
            return out, jax.tree.map(lambda _: True, out)

        return batched(*leaves)

    return wrapped


def _pair_j(shape):
    """Car index j broadcast along a pair array's j axis: (1, C, 1, ...)."""
    return jnp.arange(shape[1]).reshape((1, shape[1]) + (1,) * (len(shape) - 2))


def _pick(index, found, values):
    """Per car i, each value at j = ``index[i]`` where ``found[i]``, else 0 (False).

    ``values``: pair arrays (C, C, ...) (value of the pair (i, j)) or per-car
    arrays (C, ...) (a property of j). A gather of one element per car: the
    pair expression fused into it is evaluated only there. (A max over j of
    a select per value, as before, was one more reduction over all C x C
    pairs per value, each repeating the pair mask's maths.)
    """
    index = jnp.where(found, index, 0)
    out = []
    for v in values:
        if v.ndim == index.ndim + 1:  # a pair array
            x = jnp.take_along_axis(v, index[:, None], axis=1, mode="clip")[:, 0]
        else:
            x = jnp.take_along_axis(v, index, axis=0, mode="clip")
        out.append(jnp.where(found, x, jnp.zeros((), x.dtype)))
    return out


def _nearest(mask, key, *values):
    """For every car i, the j with the least ``key`` among ``mask`` (lowest j on ties).

    ``mask``, ``key``: pair arrays (C, C, ...); ``values``: pair arrays (C, C, ...) or
    per-car arrays (C, ...) (a property of j).

    Returns:
      (found (C, ...) bool, index (C, ...) int32 (-1 when none), the selected values
      (C, ...), 0 when none).
    """
    c = mask.shape[1]
    j = _pair_j(mask.shape)
    k = jnp.where(mask, key, jnp.inf)
    hit = mask & (k <= jnp.min(k, axis=1, keepdims=True))
    first = jnp.min(jnp.where(hit, j, c), axis=1)
    found = first < c
    return (found, jnp.where(found, first, -1).astype(jnp.int32), *_pick(first, found, values))


def _select(index, *values):
    """Per car i, the per-car ``values`` (C, ...) of car ``index[i]`` (0 where index is out of range)."""
    c = values[0].shape[0]
    return _pick(index, (index >= 0) & (index < c), values)


def _any_j(pair):
    """any over j of a pair array (C, C, ...)."""
    return jnp.any(pair, axis=1)


def _grip_profile(track: Track, vehicle: VehicleParams, grip_fraction: float):
    """Race line speed with cornering and braking limits only (no power limit), m/s.

    Computed with the friction scaled by ``grip_fraction`` and less the
    race line's ``PROFILE_GRIP_MARGIN`` (m/s^2): the experts drive inside
    the car's limit by the grip their corrections and the transients the
    point-mass envelope does not see need. Only the power limit separates
    it from the race line's own profile: on a power-limited oval it is
    above top speed, so the experts run flat out there.
    """
    limits = profile_limits(vehicle)
    limits = limits._replace(power_w=1e9, max_drive_accel=60.0, v_max=150.0, mu=limits.mu * grip_fraction,
                             max_brake_accel=limits.max_brake_accel * grip_fraction)
    kappa, ds = closed_curvature(np.asarray(track.raceline_xy(), np.float64))
    profile = speed_profile(kappa, ds, limits, bank=np.asarray(track.bank, np.float64))
    return jnp.asarray(profile.v, jnp.float32), jnp.asarray(profile.ax, jnp.float32)


def expert_controller(vehicle: VehicleParams | None = None, config: ExpertConfig = ExpertConfig()):
    """The experts' LQR forward controller (gain schedule) for ``vehicle`` (AV-21 defaults)."""
    vehicle = av21() if vehicle is None else vehicle
    return make_forward_controller(vehicle, ForwardConfig(lookahead_m=config.lookahead_m, q=config.q, r=config.r),
                                   dt=config.dt)


def expert_driver(track: Track, vehicle: VehicleParams | None = None, config: ExpertConfig = ExpertConfig(),
                  personality=None):
    """A :class:`~jaxrace.race.rollout.Driver` where every car is an expert.

    Args:
      track: the track (its race line must exist); the driver reads its
        geometry from here, so it must be the track raced on.
      vehicle: parameters the controller is designed for (AV-21 defaults).
      config: static tuning.
      personality: a function ``(key, num_cars) -> Personality`` used by
        ``init`` (default :func:`sample_personality`), or a Personality.
    """
    vehicle = av21() if vehicle is None else vehicle
    ref = raceline_reference(track)
    grip_v, grip_ax = _grip_profile(track, vehicle, config.grip_fraction)
    table = track_table(track, ref, grip_v, grip_ax)
    ctrl = expert_controller(vehicle, config)
    step = race_minor(lambda veh, cars, frenet, active, ds_, group: expert_step(
        config, table, ctrl, veh, cars, frenet, active, ds_, group))

    def init(key, params, state) -> ExpertState:
        c = state.active.shape[0]
        if personality is None:
            pers = sample_personality(key, c)
        elif isinstance(personality, Personality):
            pers = personality
        else:
            pers = personality(key, c)
        zeros = jnp.zeros(c, jnp.float32)
        rl = interp_periodic(track, ref.ey, state.s)
        rng = jr.bits(jr.fold_in(key, 1), (c,), jnp.uint32) | jnp.uint32(1)
        return ExpertState(tactic=jnp.zeros(c, jnp.int32), timer=zeros, offset=state.ey - rl,
                           target_car=jnp.full(c, -1, jnp.int32), defended=jnp.zeros(c, bool),
                           calm=jnp.full(c, 10.0, jnp.float32), noise=zeros, rng=rng, personality=pers)

    def act(ds_: ExpertState, params, state, key):
        # The steering noise comes from each car's xorshift state, not from
        # ``key``: a counter-based normal draw per car and step costs as much
        # as the whole tactical layer.
        del key
        steer, accel, new_ds = step(params.vehicle, state.cars, (state.s, state.ey, state.epsi), state.active,
                                    ds_, params.group)
        # Computed once: the race step's dynamics and a log of the commands
        # would each repeat the experts' maths (XLA:CPU fuses it into every
        # consumer; docs/performance.md).
        return materialised(Controls(steer=steer, accel=accel), params.track), new_ds

    return Driver(init, act, tactic=lambda ds_: ds_.tactic)


# ---------------------------------------------------------------------------
# One step of every expert of a race (car-major arrays (C, ...), see race_minor)


def _white_noise(rng):
    """Next xorshift32 state and a zero-mean, unit-variance draw from it (C, ...).

    The draw is the sum of the state's two 16-bit halves as uniforms,
    (u1 + u2 - 1) sqrt(6): triangular, not Gaussian, which is all a small
    steering noise needs.
    """
    rng = rng ^ (rng << 13)
    rng = rng ^ (rng >> 17)
    rng = rng ^ (rng << 5)
    u1 = (rng & jnp.uint32(0xFFFF)).astype(jnp.float32) * (1.0 / 65536.0)
    u2 = (rng >> 16).astype(jnp.float32) * (1.0 / 65536.0)
    return rng, (u1 + u2 - 1.0 + 1.0 / 65536.0) * float(np.sqrt(6.0))


def expert_step(config: ExpertConfig, table: TrackTable, ctrl, veh: VehicleParams, cars, frenet, active,
                ds_: ExpertState, group=None):
    """Tactics, then skilled control; returns (steer (C,), accel (C,), new ExpertState)."""
    s, ey, epsi = frenet
    here = lookup(table, s, HERE_COLUMNS)
    la = lookup(table, s + config.lookahead_m, ("rl", "w_left", "w_right"))
    (offset_ahead, v_cap), new_ds = tactical_layer(config, table, veh, s, ey, epsi, cars.vx, active, here, ds_,
                                                   group, la["rl"])
    steer, accel = skilled_control(config, table, ctrl, veh, cars, s, ey, epsi, here, offset_ahead, v_cap,
                                   new_ds.personality.speed_margin, la, new_ds.offset)
    pers = new_ds.personality
    rng, white = _white_noise(ds_.rng)
    a = float(np.exp(-config.dt / 0.3))
    noise = a * ds_.noise + float(np.sqrt(1 - a * a)) * white * pers.noise * (1.5 - pers.precision)
    return steer + noise, accel, new_ds.replace(noise=noise, rng=rng)


def tactical_layer(config: ExpertConfig, table: TrackTable, veh: VehicleParams, s, ey, epsi, v, active, here,
                   ds_: ExpertState, group, rl_ahead):
    """Chooses each car's tactic, target offset from the race line (m) and target speed cap (m/s).

    Args:
      config, table: static tuning and the track table.
      veh: VehicleParams with a leading car axis.
      s, ey, epsi, v, active: per-car progress, lateral offset, heading error, speed and
        mask (C, ...).
      here: :func:`lookup` at s of at least ``rl``, ``w_left`` and ``w_right``.
      ds_: ExpertState.
      group: None, or (C, ...) int32: a car sees only the cars of its own
        group (:attr:`jaxrace.race.state.RaceParams.group`).
      rl_ahead: the race line's ey at the look-ahead point (C, ...), where
        the controller applies the previewed offset.

    Returns:
      ((offset previewed at the look-ahead point, speed cap), new ExpertState);
      the state's ``offset`` is the offset here.
    """
    pers = ds_.personality
    c = s.shape[0]
    length = table.length
    idx = jnp.arange(c).reshape((c,) + (1,) * (s.ndim - 1))
    pi = lambda x: x[:, None]  # noqa: E731  the perceiving car i
    pj = lambda x: x[None, :]  # noqa: E731  the perceived car j
    eye = pi(idx) == pj(idx)
    valid = pi(active) & pj(active) & ~eye
    if group is not None:
        valid = valid & (pi(group) == pj(group))
    raw = pj(s) - pi(s)
    gap = raw - jnp.floor(raw / length + 0.5) * length  # (i, j): > 0 when j is ahead of i
    dey = pj(ey) - pi(ey)
    dv = pj(v) - pi(v)
    width = veh.width
    car_len = veh.length
    sep = width + 1.0 + pers.courtesy  # room left to a car alongside
    rl_here, w_left, w_right = here["rl"], here["w_left"], here["w_right"]
    off = ey - rl_here  # every car's offset from the race line
    lapping = valid & (raw > 0.5 * length)  # j is a lap or more ahead of i
    lapped = valid & (raw < -0.5 * length)  # i is a lap or more ahead of j
    same_lap = valid & ~lapping & ~lapped
    inf = jnp.float32(1e9)
    edge_l = w_left - 0.5 * width - config.edge_margin_m  # most ey of a car's centre, each car at its s
    edge_r = w_right - 0.5 * width - config.edge_margin_m

    # --- the nearest car ahead on the same lap (leader) ---
    ahead = same_lap & (gap > 0.0) & (gap < config.perception_m)
    has_lead, lead, gap_l, dv_l, ey_l, off_l, el_l, er_l = _nearest(ahead, gap, gap, dv, ey, off, edge_l, edge_r)
    bg_lead = gap_l - car_len  # bumper gap
    closing = -dv_l

    # --- stopped or much slower car in my lane ahead (any lap) ---
    slow = valid & (gap > 0) & (gap < config.perception_m) & ((pj(v) < 0.6 * pi(v)) | (pj(v) < 15.0))
    # (in my lane, or, while avoiding, as far as the avoiding offset puts it: a
    # car that goes round an obstacle keeps avoiding it until past, instead of
    # drafting it once out of its lane)
    lane_o = jnp.where(ds_.tactic == AVOID, 2.5, 1.0)
    obstacle = slow & (jnp.abs(dey) < pi(width) + pi(lane_o))
    has_obs, obs, gap_o, ey_o, el_o, er_o = _nearest(obstacle, gap, gap, ey, edge_l, edge_r)

    # --- being lapped: a car a lap ahead close behind ---
    lapper = lapping & (gap < 0) & (gap > -60.0)
    has_lapper, lapper_idx, ey_lapper = _nearest(lapper, -gap, ey)

    # --- attackers from behind on the same lap ---
    attack = same_lap & (gap < -pi(car_len)) & (gap > -config.defend_m) & (dv > 0.5)
    has_attacker, attacker, gap_a, dey_a = _nearest(attack, -gap, gap, dey)

    def room(side, ey_ref, el, er):
        """Lateral room beside a car at ey_ref (edges el, er there) on the left (+1) or right (-1)."""
        return jnp.where(side > 0, el, er) - (side * ey_ref + width + config.pass_clearance_m)

    # Candidate offsets from the race line for each tactic. A car's "lane" is
    # its offset from the race line, so a passing car runs parallel to the
    # passed car's path; the room to pass is the least of now and 1.5 s on.
    s_fut = s + gap_l + 1.5 * (v + dv_l)
    fut = lookup(table, s_fut, ("rl", "w_left", "w_right"))
    ey_l_fut = fut["rl"] + off_l
    el_fut = fut["w_left"] - 0.5 * width - config.edge_margin_m
    er_fut = fut["w_right"] - 0.5 * width - config.edge_margin_m
    room_l = jnp.minimum(room(1.0, ey_l, el_l, er_l), room(1.0, ey_l_fut, el_fut, er_fut))
    room_r = jnp.minimum(room(-1.0, ey_l, el_l, er_l), room(-1.0, ey_l_fut, el_fut, er_fut))
    pass_side = jnp.where(room_l >= room_r, 1.0, -1.0)
    pass_room = jnp.maximum(room_l, room_r)
    pass_off = off_l + pass_side * (width + config.pass_clearance_m)

    o_room_l = room(1.0, ey_o, el_o, er_o)
    o_room_r = room(-1.0, ey_o, el_o, er_o)
    avoid_side = jnp.where(o_room_l >= o_room_r, 1.0, -1.0)
    avoid_off = ey_o + avoid_side * (width + 1.5) - rl_here

    yield_side = jnp.where(ey_lapper > rl_here, -1.0, 1.0)
    yield_off = yield_side * 3.0

    # One defensive move toward the side the attacker would pass on (the
    # side it already leans to, else the side with more room), by its lean
    # but at least 1 m and at most 2 m.
    lean = jnp.where(jnp.abs(dey_a) > 0.3, jnp.sign(dey_a), jnp.where(edge_l - ey >= edge_r + ey, 1.0, -1.0))
    defend_off = off + lean * jnp.clip(jnp.abs(dey_a), 1.0, 2.0)

    # --- decisions ---
    # The passing lane must be clear: no other car beside, about to be beside
    # (closing from behind) or up to 30 m ahead within a car width plus a
    # metre of the lane (at my position).
    pass_ey = rl_here + pass_off
    near_behind = -(pi(car_len) + 2.0 + config.blind_spot_s * jnp.maximum(dv, 0.0))
    other = valid & (pj(idx) != pi(lead))
    in_pass_lane = other & (gap > near_behind) & (gap < 30.0) & (jnp.abs(pj(ey) - pi(pass_ey)) < pi(width) + 1.0)
    lane_clear = ~_any_j(in_pass_lane)
    trigger = config.overtake_gap_m + config.overtake_gap_aggression_m * pers.aggression
    g_draft = config.draft_gap_m + config.draft_gap_s * v * (1.0 - 0.5 * pers.aggression)
    # The slingshot: close behind in the wake and closing (the run, below).
    fast_enough = closing > config.pass_closing_mps * (1.0 - 0.5 * pers.aggression)
    pass_open = has_lead & (v > 30.0) & (pass_room > 0) & lane_clear
    want_pass = pass_open & (bg_lead < trigger) & (bg_lead > 0.0) & fast_enough
    want_draft = has_lead & (bg_lead < config.draft_m) & (bg_lead > 0.0)  # (not a car overlapping)
    passing_now = (ds_.tactic == OVERTAKE_LEFT) | (ds_.tactic == OVERTAKE_RIGHT)
    passed = ds_.target_car
    s_p, v_p, ey_p, off_p, el_p, er_p, passed_active = _select(passed, s, v, ey, off, edge_l, edge_r, active)
    rel_p = s_p - s
    rel_p = rel_p - jnp.floor(rel_p / length + 0.5) * length
    dv_p = v_p - v
    side_now = jnp.where(ds_.tactic == OVERTAKE_LEFT, 1.0, -1.0)
    room_now = room(side_now, ey_p, el_p, er_p)
    # A pass goes on while the passed car is near, the chosen side still has
    # room (the race line can close it, e.g. at a turn's apex) and it is still
    # gaining; otherwise it is abandoned and the car drops back into line.
    stalled = (rel_p > car_len) & (dv_p > 0.3) & (ds_.timer > 1.0)
    keep_pass = (passing_now & (passed >= 0) & passed_active & (rel_p > -10.0 - car_len) & (rel_p < 40.0)
                 & (room_now > -1.5) & ~stalled)
    calm = jnp.where(has_attacker, 0.0, ds_.calm + config.dt)
    defended = ds_.defended & (calm < config.rearm_s)
    # Defend only before the attacker is alongside, and not while racing a car ahead.
    uncommitted = (gap_a < -(car_len + 3.0)) & (jnp.abs(dey_a) < width)
    want_defend = has_attacker & ~defended & uncommitted & ~(has_lead & (bg_lead < 30.0))

    held = ds_.timer < config.hold_s
    tactic = jnp.full(s.shape, FOLLOW, jnp.int32)
    tactic = jnp.where(want_draft, DRAFT, tactic)
    tactic = jnp.where(want_defend | ((ds_.tactic == DEFEND) & has_attacker), DEFEND, tactic)
    new_pass = jnp.where(pass_side > 0, OVERTAKE_LEFT, OVERTAKE_RIGHT)
    tactic = jnp.where(want_pass & ~passing_now, new_pass, tactic)
    tactic = jnp.where(keep_pass, ds_.tactic, tactic)
    # Hysteresis: a non-urgent tactic is held for hold_s.
    tactic = jnp.where(held & (ds_.tactic != FOLLOW) & (tactic != FOLLOW) & ~keep_pass
                       & ((ds_.tactic == DRAFT) | (ds_.tactic == DEFEND)), ds_.tactic, tactic)
    tactic = jnp.where(has_lapper, YIELD, tactic)
    tactic = jnp.where(has_obs & (gap_o < 3.0 * v + 20.0), AVOID, tactic)
    overtaking = (tactic == OVERTAKE_LEFT) | (tactic == OVERTAKE_RIGHT)

    # (per tactic, as nested selects: jnp.select is a variadic reduction over
    # the stacked conditions, which XLA:CPU ran as scalar code with the whole
    # tactic chain fused into it, the largest kernel of the expert step)
    def by_tactic(avoid, yield_, overtake, defend, draft, follow):
        out = jnp.where(tactic == DRAFT, draft, follow)
        out = jnp.where(tactic == DEFEND, defend, out)
        out = jnp.where(overtaking, overtake, out)
        out = jnp.where(tactic == YIELD, yield_, out)
        return jnp.where(tactic == AVOID, avoid, out)

    target_car = by_tactic(obs, lapper_idx, jnp.where(keep_pass, passed, lead), attacker, lead,
                           -1).astype(jnp.int32)
    keep_side_off = jnp.where(keep_pass, off_p + side_now * (width + config.pass_clearance_m), pass_off)
    defend_hold = jnp.where(ds_.tactic == DEFEND, ds_.offset, defend_off)
    target_off = by_tactic(avoid_off, yield_off, keep_side_off, defend_hold, off_l, jnp.zeros_like(s))
    defended = defended | (tactic == DEFEND)

    # --- room for cars alongside: push the target away from any overlapping car ---
    # (or one about to overlap: closing from behind within blind_spot_s)
    alongside = valid & (gap < pi(car_len) + 1.0) & (gap > near_behind)
    target_ey = rl_here + target_off
    too_close = alongside & (jnp.abs(pj(ey) - pi(target_ey)) < pi(sep))
    away = jnp.where(pj(ey) > pi(ey), -1.0, 1.0)  # move away from j
    correction = jnp.where(too_close, pj(ey) + away * pi(sep) - pi(target_ey), 0.0)
    # the most constraining push (largest correction) wins
    big = jnp.abs(correction) >= jnp.max(jnp.abs(correction), axis=1, keepdims=True)
    corr = jnp.max(jnp.where(big, correction, -inf), axis=1)
    target_ey = target_ey + corr
    lo, hi = -edge_r, edge_l
    target_ey = jnp.clip(target_ey, lo, hi)
    target_off = target_ey - rl_here
    # The same room as bounds on the offset from the race line, and up to
    # the track edge now and room_horizon_s on: the race line sweeps across
    # the track faster than the offset's rate limit, so a car that keeps
    # the room only from where the other car is drifts with the line into
    # it, or squeezes it against the edge at the line's apex.
    fut_r = lookup(table, s + v * config.room_horizon_s, ("rl", "w_left", "w_right"))
    half = 0.5 * width + config.edge_margin_m
    el_off = jnp.minimum(edge_l - rl_here, fut_r["w_left"] - half - fut_r["rl"])  # most offset of a car, left ...
    er_off = jnp.minimum(edge_r + rl_here, fut_r["w_right"] - half + fut_r["rl"])  # ... and right
    on_left = pj(ey) > pi(ey)
    hi_off = jnp.min(jnp.where(alongside & on_left, jnp.minimum(pj(ey) - pi(rl_here), pi(el_off)) - pi(sep), inf),
                     axis=1)
    lo_off = jnp.max(jnp.where(alongside & ~on_left, jnp.maximum(pj(ey) - pi(rl_here), -pi(er_off)) + pi(sep),
                               -inf), axis=1)
    target_off = jnp.clip(target_off, lo_off, jnp.maximum(hi_off, lo_off))
    hi_now, lo_now = jnp.maximum(hi_off, off), jnp.minimum(lo_off, off)  # (a car inside a bound keeps its place)

    # --- filter and rate-limit the offset ---
    alpha = config.dt / (pers.reaction_s + config.dt)
    step = jnp.clip(alpha * (target_off - ds_.offset), -config.lateral_speed * config.dt,
                    config.lateral_speed * config.dt)
    offset = jnp.clip(ds_.offset + step, lo - rl_here, hi - rl_here)
    # Where the offset will be when the car reaches its look-ahead point
    # (the rate limit over the look-ahead time): previews lane changes.
    reach = config.lateral_speed * config.lookahead_m / jnp.maximum(v, 5.0)
    offset_ahead = offset + jnp.clip(target_off - offset, -reach, reach)
    offset = jnp.clip(offset, lo_now, hi_now)
    # The room bounds hold places across the track (a car's ey beside the
    # other's), so at the look-ahead point they are offsets from the race
    # line there: bounded by the offset here, a car beside one pinned at the
    # edge drifted with its sweeping line into it.
    shift = rl_ahead - rl_here
    offset_ahead = jnp.clip(offset_ahead, lo_now - shift, hi_now - shift)

    # --- speed: following distance behind the nearest car in my lane ---
    # In my lane: near where I am going, where I am, or where my offset from
    # the race line puts me when I reach the other car (the line sweeps
    # across the track at turn entries: a car slowed at the wall ahead is in
    # my way long before it is near my present ey).
    lane = ((jnp.abs(pj(ey) - pi(target_ey)) < pi(width) + 0.8) | (jnp.abs(dey) < pi(width) + 0.8)
            | (jnp.abs(pj(off) - pi(offset)) < pi(width) + 0.8))
    block = valid & (gap > 0) & (gap < config.perception_m) & lane
    has_block, blocker, b_gap, b_dv = _nearest(block, gap, gap, dv)
    b_gap = b_gap - car_len
    # Nose to tail behind the car being drafted or passed; traffic distance otherwise.
    racing = ((tactic == DRAFT) | overtaking) & (blocker == target_car)
    # The run: drafting with the pass open (or passing), close in to the
    # attack gap, so that the pass starts with speed in hand; a pass from
    # the draft gap with the tow's speed only is lost once out of the wake
    # (the car passed usually drafts a car ahead itself).
    attacking = overtaking | ((tactic == DRAFT) & pass_open)
    g_race = jnp.where(attacking, config.attack_gap_m + config.attack_gap_s * v, g_draft)
    g_min = jnp.where(racing, g_race, 4.0 + 0.15 * v * (1.0 - 0.5 * pers.aggression))
    v_cap = jnp.where(has_block, v + b_dv + 0.6 * (b_gap - g_min), inf)
    v_cap = jnp.where(tactic == YIELD, jnp.minimum(v_cap, 0.98 * v), v_cap)
    # A spun car (slow and turned across the track) stops where it is
    # instead of flailing back into traffic; the others avoid it.
    v_cap = jnp.where((v < 15.0) & (jnp.abs(epsi) > 0.6), 0.0, v_cap)
    timer = jnp.where(tactic == ds_.tactic, ds_.timer + config.dt, 0.0)
    new_ds = ds_.replace(tactic=tactic, timer=timer, offset=offset, target_car=target_car, defended=defended,
                         calm=calm)
    return (offset_ahead, v_cap), new_ds


def steer_at(ctrl, vx, steer, x, kappa, kappa_tyre, max_correction_accel=None):
    """:func:`jaxrace.control.forward.lqr_steer` on arrays of cars (any shape; x a list of 4 arrays).

    The same steer: the feed-forward and the correction bound are the
    forward controller's own functions; only the gain lookup differs (a
    compare-all search instead of a binary one, which XLA:CPU runs as
    scalar code on a batch).
    """
    sched = ctrl.schedule
    speeds, gains = sched.speeds, sched.gains
    # Linear between grid speeds, clamped at the ends (gain_at with a compare-all search).
    num = speeds.shape[0]
    idx = jnp.clip(jnp.sum(vx[..., None] >= speeds, axis=-1) - 1, 0, num - 2)
    s0 = jnp.take(speeds, idx)
    s1 = jnp.take(speeds, idx + 1)
    w = jnp.clip((vx - s0) / (s1 - s0), 0.0, 1.0)
    g0 = jnp.take(gains, idx, axis=0)
    g1 = jnp.take(gains, idx + 1, axis=0)
    k = [(1.0 - w) * g0[..., m] + w * g1[..., m] for m in range(gains.shape[-1])]
    delta_ss, epsi_ss, k_us = steady_turn(ctrl, vx, kappa, kappa_tyre)
    u = delta_ss - (k[0] * x[0] + k[1] * x[1] + k[2] * x[2] + k[3] * x[3]) + k[2] * epsi_ss
    if len(k) == 5:
        u = u - k[4] * (steer - delta_ss)
    if max_correction_accel is not None:
        u = delta_ss + clip_correction(ctrl, vx, k_us, u - delta_ss, max_correction_accel)
    return u


def skilled_control(config: ExpertConfig, table: TrackTable, ctrl, veh: VehicleParams, cars, s, ey, epsi, here,
                    offset, v_cap, margin, la, offset_here):
    """The experts' low-level controller; returns (steer, accel) for every car (C, ...).

    Tracks the race line shifted by ``offset`` (m, kept inside the track;
    the path runs from ``offset_here`` at the car to ``offset`` at the
    look-ahead point, where ``la`` is the :func:`lookup` of rl, w_left and
    w_right)
    and the grip profile capped at ``v_cap`` (m/s) and scaled by ``1 +
    margin``.
    """
    vx = cars.vx
    d = config.lookahead_m
    half = 0.5 * veh.width + config.edge_margin_m
    s_pre = s + vx * (veh.steer_tau + 0.02)  # one steering lag ahead
    pre = lookup(table, s_pre, ("kappa", "bank"))
    prof = lookup(table, s + vx * 0.1, ("grip_v",))

    cos_e, sin_e = sincos(epsi)
    if config.edge_approach_accel is None:
        m_l = m_r = 0.0
    else:
        ey_dot = vx * sin_e + cars.vy * cos_e
        m_l = jnp.square(jnp.maximum(ey_dot, 0.0)) * (0.5 / config.edge_approach_accel)
        m_r = jnp.square(jnp.minimum(ey_dot, 0.0)) * (0.5 / config.edge_approach_accel)

    def path_ey(at, off):  # the followed path: race line + offset, kept inside the track
        # The drift margin never moves the path inside the race line: the
        # line is a path the car can follow (its own sweep to the edge
        # slows down before it gets there), and a car on it that kept
        # v_lat^2 / (2 a) from the edge left the line at every turn exit.
        hi_edge, lo_edge = at["w_left"] - half, -(at["w_right"] - half)
        rl = at["rl"]
        hi = jnp.maximum(hi_edge - m_l, jnp.minimum(rl, hi_edge))
        lo = jnp.minimum(lo_edge + m_r, jnp.maximum(rl, lo_edge))
        return jnp.clip(rl + off, jnp.minimum(lo, hi), hi)

    ey_la, ey_here = path_ey(la, offset), path_ey(here, offset_here)
    # Heading of the followed path (the chord to the look-ahead point):
    # where the offset or the edge clip bends it, it is not the race line's.
    slope = jnp.arctan((ey_la - ey_here) / d)
    e_psi = epsi - slope
    cos_p, sin_p = sincos(e_psi)
    kappa_ref = here["kappa"]
    x = [ey + d * sin_e - 0.5 * here["kc"] * d * d - ey_la,
         vx * sin_p + cars.vy * cos_p,
         e_psi,
         cars.r - vx * kappa_ref]
    kappa_pre = pre["kappa"]
    cos_b, sin_b = sincos(pre["bank"])
    # Tyre demand corrected for the bank: a_t = v^2 kappa - g sin(bank).
    kappa_tyre = kappa_pre - GRAVITY * sin_b / jnp.maximum(vx * vx, 1.0)
    steer = steer_at(ctrl, vx, cars.steer, x, kappa_pre, kappa_tyre, config.max_correction_accel)
    scale = 1.0 + margin
    v_prof = prof["grip_v"] * scale
    v_t = jnp.minimum(v_prof, v_cap)
    # Feed-forward of the profile's acceleration while on the profile.
    # (braking only: the grip profile ignores the engine, so its
    # acceleration phases are not ones the car can follow).
    ax_ff = jnp.where(v_prof <= v_cap, jnp.minimum(here["grip_ax"], 0.0) * scale * scale, 0.0)
    accel = ax_ff + config.speed_gain * (v_t - vx) + resistance_accel(veh, vx)
    cos_h, sin_h = sincos(here["bank"])
    brake, drive = grip_budget_banked(veh, vx, vx * cars.r, cos_h, sin_h, config.grip_usage)
    # Flat out means what the engine can give, not more.
    return steer, jnp.minimum(clip_to_grip(veh, vx, accel, brake, drive), drive_force_limit(veh, vx) / veh.mass)

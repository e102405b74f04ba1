"""Expert heuristic drivers: a tactical layer over a skilled low-level controller.

Every step each car perceives the cars around it in Frenet coordinates
(progress gap ds wrapped to the nearest lap, lateral offset dey, speeds) within
``perception_m`` and picks a tactic, which sets a target lateral offset from
the race line and a target speed:

=============== ===========================================================
FOLLOW          race line (and rejoin it smoothly after any manoeuvre)
DRAFT           leader within ``draft_m`` ahead: sit in its wake (its offset)
OVERTAKE_LEFT/  closing on a leader within the trigger gap: pull out to the
OVERTAKE_RIGHT  side with more room, one car width plus clearance beside it,
                and hold that side until 10 m clear of it
DEFEND          an attacker closing from behind: one move toward its side,
                then hold; re-armed only once the attack is over
YIELD           being lapped (a car a lap ahead just behind): move off the
                race line away from it and lift 2 %
AVOID           a stopped or much slower car in the lane ahead: go round it
=============== ===========================================================

Priorities: AVOID > YIELD > OVERTAKE (continuing) > DEFEND > DRAFT >
FOLLOW, and a tactic is held for at least ``hold_s`` unless AVOID or YIELD
take over (hysteresis, so decisions don't chatter). Two constraints apply to
every tactic: room for a car alongside (a lateral separation of a car width
plus ``0.5 + courtesy`` m is kept from any car overlapping longitudinally),
and a following-distance speed cap behind the nearest car in the intended
lane (v <= v_lead + 0.6 (gap - g_min), g_min = 4 m + 0.15 s * v * (1 -
aggression / 2)). A pass starts only when the passing lane is clear. The target offset is low-pass filtered with the driver's
reaction time and rate-limited to ``lateral_speed`` m/s.

The skilled low-level controller tracks the race line shifted by the target
offset with LQR feedback on a tighter gain schedule than the forward
controller's, plus the steady-turn feed-forward evaluated at the curvature
one steering lag ahead (delay preview) and with the tyre demand corrected
for banking (a_t = v^2 kappa - g sin(bank)), and a speed loop on the
race line's grip-limited speed (cornering and braking limits only: on the
oval that is above top speed, so the experts run flat out, as the game AI
of the original experiments did), clipped to the friction ellipse.

Personality (per car, traced arrays): aggression, courtesy, precision,
reaction_s, speed_margin, noise (steer noise std, rad; an AR(1) process with
a 0.3 s correlation time).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
from flax import struct

from jaxrace.control.forward import (
    ForwardConfig,
    error_state,
    grip_budget,
    lqr_steer,
    make_forward_controller,
    raceline_reference,
)
from jaxrace.track.frenet import interp_periodic, wrap_progress
from jaxrace.track.track import Track
from jaxrace.vehicle.dynamics import Controls
from jaxrace.vehicle.params import VehicleParams, av21, drive_force_limit, resistance_accel

FOLLOW, DRAFT, OVERTAKE_LEFT, OVERTAKE_RIGHT, DEFEND, YIELD, AVOID = range(7)
TACTICS = ("follow", "draft", "overtake_left", "overtake_right", "defend", "yield", "avoid")


@struct.dataclass
class Personality:
    """Per-car personality, each leaf (C,).

    Attributes:
      aggression: 0..1, eagerness to overtake (trigger gap and closing speed).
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
    values = {name: jr.uniform(k, (num_cars,), jnp.float32, lo, hi)
              for k, (name, (lo, hi)) in zip(keys, ranges.items())}
    return Personality(**values)


@dataclasses.dataclass(frozen=True)
class ExpertConfig:
    """Static tuning shared by all experts."""

    perception_m: float = 120.0
    draft_m: float = 70.0
    overtake_gap_m: float = 14.0  # bumper gap that triggers a pass, plus 12 m * aggression
    pass_clearance_m: float = 1.5  # lateral gap to the passed car
    edge_margin_m: float = 1.2  # kept from the track edge by the target
    hold_s: float = 0.6
    defend_m: float = 30.0
    rearm_s: float = 3.0
    lateral_speed: float = 2.5  # m/s, most lateral speed of the target
    max_correction_accel: float | None = 15.0  # m/s^2, bound on the steering feedback
    lookahead_m: float = 6.0
    q: tuple[float, float, float, float] = (2.0, 0.0, 6.0, 0.0)
    r: float = 12.0
    grip_usage: float = 0.98
    grip_fraction: float = 0.95  # of the car's friction used by the speed target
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
      personality: Personality.
    """

    tactic: jnp.ndarray
    timer: jnp.ndarray
    offset: jnp.ndarray
    target_car: jnp.ndarray
    defended: jnp.ndarray
    calm: jnp.ndarray
    noise: jnp.ndarray
    personality: Personality


def _grip_profile(track: Track, vehicle: VehicleParams, grip_fraction: float):
    """Race line speed with cornering and braking limits only (no power limit), m/s.

    Computed with the friction scaled by ``grip_fraction``: the experts drive
    a few per cent inside the car's limit, which leaves the margin any real
    driver keeps for the transients the point-mass envelope does not see.
    """
    from jaxrace.track.lines import ggv_from_vehicle
    from jaxrace.track.raceline import closed_curvature
    from jaxrace.track.speed import speed_profile

    limits = ggv_from_vehicle(vehicle)
    limits = limits._replace(power_w=1e9, max_drive_accel=60.0, v_max=150.0, mu=limits.mu * grip_fraction,
                             max_brake_accel=limits.max_brake_accel * grip_fraction)
    kappa, ds = closed_curvature(np.asarray(track.raceline_xy(), np.float64))
    profile = speed_profile(kappa, ds, limits, bank=np.asarray(track.bank, np.float64))
    return jnp.asarray(profile.v, jnp.float32), jnp.asarray(profile.ax, jnp.float32)


def expert_driver(track: Track, vehicle: VehicleParams | None = None, config: ExpertConfig = ExpertConfig(),
                  personality=None):
    """A :class:`~jaxrace.race.rollout.Driver` where every car is an expert.

    Args:
      track: the track (its race line must exist).
      vehicle: parameters the controller is designed for (AV-21 defaults).
      config: static tuning.
      personality: a function ``(key, num_cars) -> Personality`` used by
        ``init`` (default :func:`sample_personality`), or a Personality.
    """
    from jaxrace.race.rollout import Driver

    vehicle = av21() if vehicle is None else vehicle
    ref = raceline_reference(track)
    grip_v, grip_ax = _grip_profile(track, vehicle, config.grip_fraction)
    fcfg = ForwardConfig(lookahead_m=config.lookahead_m, q=config.q, r=config.r)
    ctrl = make_forward_controller(vehicle, fcfg, dt=config.dt)

    def init(key, params, state) -> ExpertState:
        c = state.active.shape[0]
        if personality is None:
            pers = sample_personality(key, c)
        elif isinstance(personality, Personality):
            pers = personality
        else:
            pers = personality(key, c)
        zeros = jnp.zeros(c, jnp.float32)
        rl = interp_periodic(params.track, params.track.raceline_ey, state.s)
        return ExpertState(tactic=jnp.zeros(c, jnp.int32), timer=zeros, offset=state.ey - rl,
                           target_car=jnp.full(c, -1, jnp.int32), defended=jnp.zeros(c, bool),
                           calm=jnp.full(c, 10.0, jnp.float32), noise=zeros, personality=pers)

    def act(ds_: ExpertState, params, state, key):
        targets, new_ds = tactical_layer(config, params, state, ds_, ref)
        offset, v_target = targets
        k_noise = key
        steer, accel = skilled_control(config, ctrl, params, state, ref, (grip_v, grip_ax), offset, v_target,
                                       new_ds.personality)
        white = jr.normal(k_noise, steer.shape)
        a = jnp.exp(-config.dt / 0.3)
        noise = a * ds_.noise + jnp.sqrt(1 - a * a) * white * new_ds.personality.noise * (
            1.5 - new_ds.personality.precision)
        return Controls(steer=steer + noise, accel=accel), new_ds.replace(noise=noise)

    return Driver(init, act, tactic=lambda ds_: ds_.tactic)


def _speeds(state):
    return state.cars.vx


def tactical_layer(config: ExpertConfig, params, state, ds_: ExpertState, ref):
    """Chooses each car's tactic, target offset from the race line (m) and target speed cap (m/s)."""
    track: Track = params.track
    veh = params.vehicle
    pers = ds_.personality
    c = state.active.shape[0]
    s, ey, v = state.s, state.ey, _speeds(state)
    length = track.length
    idx = jnp.arange(c)
    eye = idx[:, None] == idx[None, :]
    valid = state.active[:, None] & state.active[None, :] & ~eye
    gap = wrap_progress(s[None, :] - s[:, None], length)  # (i, j): > 0 when j is ahead of i
    dey = ey[None, :] - ey[:, None]
    car_len = veh.length[:, None]
    width = veh.width
    sep = width[:, None] + 1.0 + pers.courtesy[:, None]  # room left to a car alongside
    rl_here = interp_periodic(track, track.raceline_ey, s)
    w_left = interp_periodic(track, track.w_left, s)
    w_right = interp_periodic(track, track.w_right, s)
    lapping = valid & ((s[None, :] - s[:, None]) > 0.5 * length)  # j is a lap or more ahead of i
    lapped = valid & ((s[:, None] - s[None, :]) > 0.5 * length)  # i is a lap or more ahead of j
    same_lap = valid & ~lapping & ~lapped
    inf = jnp.float32(1e9)

    # --- the nearest car ahead on the same lap (leader) ---
    ahead = same_lap & (gap > 0.0) & (gap < config.perception_m)
    lead_gap = jnp.where(ahead, gap, inf)
    lead = jnp.argmin(lead_gap, axis=1)
    has_lead = jnp.any(ahead, axis=1)
    gap_lead = jnp.take_along_axis(lead_gap, lead[:, None], 1)[:, 0] - veh.length  # bumper gap
    v_lead = v[lead]
    ey_lead = ey[lead]
    closing = v - v_lead

    # --- stopped or much slower car in my lane ahead (any lap) ---
    slow = valid & (gap > 0) & (gap < config.perception_m) & ((v[None, :] < 0.6 * v[:, None])
                                                              | (v[None, :] < 15.0))
    in_lane = jnp.abs(dey) < (width[:, None] + 1.0)
    obstacle = slow & in_lane
    obs_gap = jnp.where(obstacle, gap, inf)
    obs = jnp.argmin(obs_gap, axis=1)
    has_obs = jnp.any(obstacle, axis=1)

    # --- being lapped: a car a lap ahead close behind ---
    lapper = lapping & (gap < 0) & (gap > -60.0)
    lap_gap = jnp.where(lapper, -gap, inf)
    lapper_idx = jnp.argmin(lap_gap, axis=1)
    has_lapper = jnp.any(lapper, axis=1)

    # --- attackers from behind on the same lap ---
    attack = same_lap & (gap < -car_len) & (gap > -config.defend_m) & ((v[None, :] - v[:, None]) > 0.5)
    att_gap = jnp.where(attack, -gap, inf)
    attacker = jnp.argmin(att_gap, axis=1)
    has_attacker = jnp.any(attack, axis=1)

    def room(side, ey_ref, s_ref):
        """Lateral room beside a car at (s_ref, ey_ref) on the left (+1) or right (-1)."""
        wl = interp_periodic(track, track.w_left, s_ref)
        wr = interp_periodic(track, track.w_right, s_ref)
        edge = jnp.where(side > 0, wl, wr) - 0.5 * width - config.edge_margin_m
        return edge - (side * ey_ref + width + config.pass_clearance_m)

    # Candidate offsets from the race line for each tactic. A car's "lane" is
    # its offset from the race line, so a passing car runs parallel to the
    # passed car's path; the room to pass is the least of now and 1.5 s on.
    follow_off = jnp.zeros(c)
    s_lead = s[lead]
    lead_off = ey_lead - interp_periodic(track, track.raceline_ey, s_lead)
    draft_off = lead_off
    s_fut = s_lead + 1.5 * v_lead
    ey_lead_fut = interp_periodic(track, track.raceline_ey, s_fut) + lead_off
    room_l = jnp.minimum(room(1.0, ey_lead, s_lead), room(1.0, ey_lead_fut, s_fut))
    room_r = jnp.minimum(room(-1.0, ey_lead, s_lead), room(-1.0, ey_lead_fut, s_fut))
    pass_side = jnp.where(room_l >= room_r, 1.0, -1.0)
    pass_room = jnp.maximum(room_l, room_r)
    pass_off = lead_off + pass_side * (width + config.pass_clearance_m)

    obs_ey = ey[obs]
    o_room_l = room(1.0, obs_ey, s[obs])
    o_room_r = room(-1.0, obs_ey, s[obs])
    avoid_side = jnp.where(o_room_l >= o_room_r, 1.0, -1.0)
    avoid_off = obs_ey + avoid_side * (width + 1.5) - rl_here

    lapper_ey = ey[lapper_idx]
    yield_side = jnp.where(lapper_ey > rl_here, -1.0, 1.0)
    yield_off = yield_side * 3.0

    att_ey = ey[attacker]
    defend_off = jnp.clip(att_ey - ey, -2.5, 2.5) + ey - rl_here

    # --- decisions ---
    # The passing lane must be clear: no other car beside or up to 30 m
    # ahead within a car width plus a metre of the lane (at my position).
    pass_ey = rl_here + pass_off
    other = valid & (idx[None, :] != lead[:, None])
    in_pass_lane = other & (gap > -car_len - 2.0) & (gap < 30.0) & (
        jnp.abs(ey[None, :] - pass_ey[:, None]) < width[:, None] + 1.0)
    lane_clear = ~jnp.any(in_pass_lane, axis=1)
    trigger = config.overtake_gap_m + 12.0 * pers.aggression
    want_pass = (has_lead & (gap_lead < trigger) & (closing > 0.8 * (1.0 - pers.aggression) - 0.3)
                 & (pass_room > 0) & lane_clear)
    want_draft = has_lead & (gap_lead < config.draft_m)
    passing_now = (ds_.tactic == OVERTAKE_LEFT) | (ds_.tactic == OVERTAKE_RIGHT)
    passed = ds_.target_car
    passed_c = jnp.clip(passed, 0, c - 1)
    rel_passed = jnp.take_along_axis(gap, passed_c[:, None], 1)[:, 0]
    side_now = jnp.where(ds_.tactic == OVERTAKE_LEFT, 1.0, -1.0)
    room_now = room(side_now, ey[passed_c], s[passed_c])
    # A pass goes on while the passed car is near and the chosen side still
    # has room (the race line can close it, e.g. at a turn's apex); otherwise
    # it is abandoned and the car drops back into line.
    keep_pass = passing_now & (passed >= 0) & (rel_passed > -10.0 - veh.length) & (rel_passed < 40.0) & (
        state.active[passed_c]) & (room_now > -1.5)
    calm = jnp.where(has_attacker, 0.0, ds_.calm + config.dt)
    defended = ds_.defended & (calm < config.rearm_s)
    want_defend = has_attacker & ~defended & ~has_lead

    held = ds_.timer < config.hold_s
    tactic = jnp.full(c, FOLLOW, jnp.int32)
    tactic = jnp.where(want_draft, DRAFT, tactic)
    tactic = jnp.where(want_defend | ((ds_.tactic == DEFEND) & has_attacker), DEFEND, tactic)
    new_pass = jnp.where(pass_side > 0, OVERTAKE_LEFT, OVERTAKE_RIGHT)
    tactic = jnp.where(want_pass & ~passing_now, new_pass, tactic)
    tactic = jnp.where(keep_pass, ds_.tactic, tactic)
    # Hysteresis: a non-urgent tactic is held for hold_s.
    tactic = jnp.where(held & (ds_.tactic != FOLLOW) & (tactic != FOLLOW) & ~keep_pass
                       & ((ds_.tactic == DRAFT) | (ds_.tactic == DEFEND)), ds_.tactic, tactic)
    tactic = jnp.where(has_lapper, YIELD, tactic)
    tactic = jnp.where(has_obs & (obs_gap.min(axis=1) < 3.0 * v + 20.0), AVOID, tactic)

    target_car = jnp.select(
        [tactic == AVOID, tactic == YIELD, (tactic == OVERTAKE_LEFT) | (tactic == OVERTAKE_RIGHT),
         tactic == DEFEND, tactic == DRAFT],
        [obs, lapper_idx, jnp.where(keep_pass, passed, lead), attacker, lead], -1).astype(jnp.int32)
    passed_off = ey[passed_c] - interp_periodic(track, track.raceline_ey, s[passed_c])
    keep_side_off = jnp.where(keep_pass,
                              passed_off + jnp.where(ds_.tactic == OVERTAKE_LEFT, 1.0, -1.0)
                              * (width + config.pass_clearance_m), pass_off)
    defend_hold = jnp.where(ds_.tactic == DEFEND, ds_.offset, defend_off)
    target_off = jnp.select(
        [tactic == AVOID, tactic == YIELD, (tactic == OVERTAKE_LEFT) | (tactic == OVERTAKE_RIGHT),
         tactic == DEFEND, tactic == DRAFT],
        [avoid_off, yield_off, keep_side_off, defend_hold, draft_off], follow_off)
    defended = defended | (tactic == DEFEND)

    # --- room for cars alongside: push the target away from any overlapping car ---
    alongside = valid & (jnp.abs(gap) < car_len + 1.0)
    target_ey = rl_here + target_off
    too_close = alongside & (jnp.abs(ey[None, :] - target_ey[:, None]) < sep)
    away = jnp.where(ey[None, :] > ey[:, None], -1.0, 1.0)  # move away from j
    pushed = ey[None, :] + away * sep
    # the most constraining push (largest correction) wins
    correction = jnp.where(too_close, pushed - target_ey[:, None], 0.0)
    corr = jnp.take_along_axis(correction, jnp.argmax(jnp.abs(correction), axis=1)[:, None], 1)[:, 0]
    target_ey = target_ey + corr
    lo = -(w_right - 0.5 * width - config.edge_margin_m)
    hi = w_left - 0.5 * width - config.edge_margin_m
    target_ey = jnp.clip(target_ey, lo, hi)
    target_off = target_ey - rl_here

    # --- filter and rate-limit the offset ---
    alpha = config.dt / (pers.reaction_s + config.dt)
    step = jnp.clip(alpha * (target_off - ds_.offset), -config.lateral_speed * config.dt,
                    config.lateral_speed * config.dt)
    offset = jnp.clip(ds_.offset + step, lo - rl_here, hi - rl_here)
    # Where the offset will be when the car reaches its look-ahead point
    # (the rate limit over the look-ahead time): previews lane changes.
    reach = config.lateral_speed * config.lookahead_m / jnp.maximum(v, 5.0)
    offset_ahead = offset + jnp.clip(target_off - offset, -reach, reach)

    # --- speed: following distance behind the nearest car in my lane ---
    lane = ((jnp.abs(ey[None, :] - target_ey[:, None]) < width[:, None] + 0.8)
            | (jnp.abs(dey) < width[:, None] + 0.8))
    block = valid & (gap > 0) & (gap < config.perception_m) & lane
    block_gap = jnp.where(block, gap, inf)
    blocker = jnp.argmin(block_gap, axis=1)
    has_block = jnp.any(block, axis=1)
    b_gap = jnp.take_along_axis(block_gap, blocker[:, None], 1)[:, 0] - veh.length
    g_min = 4.0 + 0.15 * v * (1.0 - 0.5 * pers.aggression)
    v_cap = jnp.where(has_block, v[blocker] + 0.6 * (b_gap - g_min), inf)
    v_cap = jnp.where(tactic == YIELD, 0.98 * v, v_cap)
    # A spun car (slow and turned across the track) stops where it is
    # instead of flailing back into traffic; the others avoid it.
    spun = (v < 15.0) & (jnp.abs(state.epsi) > 0.6)
    v_cap = jnp.where(spun, 0.0, v_cap)
    timer = jnp.where(tactic == ds_.tactic, ds_.timer + config.dt, 0.0)
    new_ds = ds_.replace(tactic=tactic, timer=timer, offset=offset, target_car=target_car, defended=defended,
                         calm=calm)
    return (offset_ahead, v_cap), new_ds


def skilled_control(config: ExpertConfig, ctrl, params, state, ref, grip, offset, v_cap, pers):
    """The experts' low-level controller; returns (steer, accel) for every car (C,).

    ``grip`` is the (speed, acceleration) profile the speed loop tracks.
    """
    track: Track = params.track
    grip_v, grip_ax = grip

    def one(veh, car, s, ey, epsi, off, cap, margin):
        # Keep the shifted path inside the track at the look-ahead point too.
        half = 0.5 * veh.width + config.edge_margin_m

        def path_ey(s_at):  # the followed path: race line + offset, kept inside the track
            rl = interp_periodic(track, ref.ey, s_at)
            return rl, jnp.clip(rl + off, -(interp_periodic(track, track.w_right, s_at) - half),
                                interp_periodic(track, track.w_left, s_at) - half)

        d = config.lookahead_m
        rl_la, ey_la = path_ey(s + d)
        _, ey_here = path_ey(s)
        # Heading of the followed path (the chord to the look-ahead point):
        # where the offset or the edge clip bends it, it is not the race line's.
        slope = jnp.arctan((ey_la - ey_here) / d)
        x, _ = error_state(track, ref, car, s, ey, epsi, d, ey_la - rl_la, slope=slope)
        vx = car.vx
        s_pre = s + vx * (veh.steer_tau + 0.02)  # one steering lag ahead
        kappa_pre = interp_periodic(track, ref.kappa, s_pre)
        bank = interp_periodic(track, track.bank, s_pre)
        # Tyre demand corrected for the bank: a_t = v^2 kappa - g sin(bank).
        kappa_tyre = kappa_pre - 9.81 * jnp.sin(bank) / jnp.maximum(vx * vx, 1.0)
        steer = lqr_steer(ctrl, car, x, kappa_pre, kappa_tyre, config.max_correction_accel)
        scale = 1.0 + margin
        v_prof = interp_periodic(track, grip_v, s + vx * 0.1) * scale
        v_t = jnp.minimum(v_prof, cap)
        # Feed-forward of the profile's acceleration while on the profile.
        # (braking only: the grip profile ignores the engine, so its
        # acceleration phases are not ones the car can follow).
        ax_ff = jnp.where(v_prof <= cap, jnp.minimum(interp_periodic(track, grip_ax, s), 0.0) * scale * scale, 0.0)
        accel = ax_ff + config.speed_gain * (v_t - vx) + resistance_accel(veh, vx)
        brake, drive = grip_budget(veh, vx, vx * car.r, interp_periodic(track, track.bank, s),
                                   config.grip_usage)
        # Flat out means what the engine can give, not more.
        drive = jnp.minimum(drive, drive_force_limit(veh, vx) / veh.mass)
        return steer, jnp.clip(accel, -brake, drive)

    return jax.vmap(one)(params.vehicle, state.cars, state.s, state.ey, state.epsi, offset, v_cap,
                         pers.speed_margin)

"""The forward controller: LQR lateral feedback plus a speed controller.

It tracks a :class:`Reference`: a path given as a lateral offset from the
track's centre line with a speed profile, sampled at the track's points (the
race line, the centre line, or any planned path mapped onto the track).

Lateral. The error state at the car's progress s is (Rajamani's error model)

    e_y    = ey - ey_ref(s)                 (+ look-ahead term below)
    e_psi  = epsi - atan(d ey_ref / ds)
    de_y   = vx sin(e_psi) + vy cos(e_psi)
    de_psi = r - vx kappa_ref(s)

and the look-ahead distance d moves the lateral error to the point d metres
ahead along the car's heading, e_y(d) = ey + d sin(epsi) - kappa_c d^2 / 2 -
ey_ref(s + d), which adds damping at speed (the KAIST-style preview of
racing-facts.md 4.1). The command is

    steer = -K(vx) [e_y(d), de_y, e_psi, de_psi] + delta_ff(vx, kappa_ref(s))

with delta_ff = (L + K_us(vx) vx^2) kappa + K_2 e_psi_ss the steady-turn
feed-forward (kinematic, understeer and the heading-error offset), K from
the DARE of the discretised error model at the control period, scheduled
over speed (:mod:`jaxrace.control.lqr`). The gains are designed on the axle
stiffness at static load; the feed-forward's understeer gradient K_us(vx)
and heading-error offset use the stiffness at the loads of steady running
at the car's speed (downforce, and the rearward transfer of the drive force
that holds the speed; `jaxrace.vehicle.params.cornering_stiffness`),
interpolated on the same speed grid: the AV-21's tyres stiffen with load
and its downforce sits further back than its weight, so K_us grows from
about 2e-4 rad per m/s^2 standing to about 7e-4 at 70-80 m/s, and a
static-load feed-forward would leave the feedback nearly half the steer
of a fast turn. It has no bank compensation and no actuator-delay
preview; that is deliberate, since the expert's skilled controller has both,
and the difference is what a residual policy can learn.

Longitudinal. accel = ax_ref(s) + k_v (v_ref(s + v t_p) scale - vx) +
resistance(vx): feed-forward of the profile's acceleration, proportional
speed feedback toward the (scaled) profile a little ahead, and drag plus
rolling-resistance compensation.

:func:`forward_commands` evaluates the controller at several look-ahead
distances on the same state in one call (the residual policy's inputs use
4, 10, 15 and 24 m).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from jaxrace.constants import GRAVITY
from jaxrace.control.lqr import GainSchedule, build_gain_schedule, gain_at, understeer_gradient
from jaxrace.race.rollout import Driver
from jaxrace.race.tracks import profile_limits, require_raceline
from jaxrace.track.frenet import interp_periodic
from jaxrace.track.speed import speed_profile
from jaxrace.track.track import Track
from jaxrace.vehicle.dynamics import CarState, Controls
from jaxrace.vehicle.params import VehicleParams, av21, cornering_stiffness, drivetrain_drag_force, resistance_accel

RCP_LOOKAHEADS_M = (4.0, 10.0, 15.0, 24.0)


@struct.dataclass
class Reference:
    """A reference path on a track, sampled at the track's N points.

    Attributes:
      ey: (N,) lateral offset from the centre line, m, left positive.
      slope: (N,) heading of the path relative to the centre line, rad.
      kappa: (N,) curvature of the path, 1/m.
      v: (N,) target speed, m/s.
      ax: (N,) target longitudinal acceleration, m/s^2.
    """

    ey: jnp.ndarray
    slope: jnp.ndarray
    kappa: jnp.ndarray
    v: jnp.ndarray
    ax: jnp.ndarray


def make_reference(track: Track, ey, v, ax) -> Reference:
    """A Reference from offsets (N,) and a speed profile (N,) on ``track`` (host side)."""
    ey = np.asarray(ey, np.float64)
    ds = float(track.ds)
    dey = (np.roll(ey, -1) - np.roll(ey, 1)) / (2 * ds)
    slope = np.arctan(dey)
    kc = np.asarray(track.curvature, np.float64)
    # Curvature of the offset path: (kc + d slope / ds) / (cos(slope) (1 - kc ey)).
    dslope = (np.roll(slope, -1) - np.roll(slope, 1)) / (2 * ds)
    kappa = (kc + dslope) / (np.cos(slope) * (1 - kc * ey))
    f32 = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    return Reference(ey=f32(ey), slope=f32(slope), kappa=f32(kappa), v=f32(v), ax=f32(ax))


def raceline_reference(track: Track) -> Reference:
    """The track's race line with its speed profile."""
    require_raceline(track)
    return make_reference(track, track.raceline_ey, track.raceline_v, track.raceline_ax)


def centerline_reference(track: Track, vehicle: VehicleParams | None = None) -> Reference:
    """The centre line with its own forward-backward speed profile."""
    kappa = np.asarray(track.curvature, np.float64)
    ds = np.full(track.num_points, float(track.ds))
    profile = speed_profile(kappa, ds, profile_limits(vehicle), bank=np.asarray(track.bank, np.float64))
    return make_reference(track, np.zeros(track.num_points), profile.v, profile.ax)


@dataclasses.dataclass(frozen=True)
class ForwardConfig:
    """Tuning of the forward controller (static).

    Attributes:
      lookahead_m: default look-ahead distance d, m.
      q: diagonal of the LQR state weight on [e_y, de_y, e_psi, de_psi].
      r: LQR steer weight at ``r_ref_speed``; it grows as (v / r_ref_speed)^r_growth
        so the lateral loop keeps its bandwidth below what the steering lag
        allows at speed (the design model has no actuator lag).
      r_ref_speed: m/s.
      r_growth: exponent of the speed schedule of R.
      speeds: gain-schedule grid, m/s.
      speed_gain: k_v, 1/s.
      speed_scale: fraction of the reference speed targeted.
      preview_s: t_p, s.
      steer_lag: design the LQR on the model with the steering actuator's
        first-order lag as a fifth state (the gain then also feeds back the
        actual road-wheel angle).
    """

    lookahead_m: float = 10.0
    q: tuple[float, float, float, float] = (1.0, 0.0, 4.0, 0.0)
    r: float = 40.0
    r_ref_speed: float = 20.0
    r_growth: float = 1.0
    speeds: tuple[float, ...] = tuple(float(v) for v in range(5, 100, 5))
    speed_gain: float = 1.5
    speed_scale: float = 0.97
    preview_s: float = 0.2
    steer_lag: bool = True
    q_steer: float = 0.0


@struct.dataclass
class ForwardController:
    """Traced data of the forward controller: the gain schedule and its vehicle model.

    Attributes:
      schedule: LQR gains on the speed grid (S,), designed on the axle
        stiffness at static load.
      wheelbase: () L = lf + lr, m.
      understeer: () K_us at static load, rad per m/s^2.
      understeer_at_speed: (S,) K_us at the loads of steady running at each
        grid speed, rad per m/s^2: the feed-forward's.
      epsi_ss_gradient_at_speed: (S,) lf m / (cr L) at those loads, s^2/m.
    """

    schedule: GainSchedule
    wheelbase: jnp.ndarray
    understeer: jnp.ndarray
    understeer_at_speed: jnp.ndarray
    epsi_ss_gradient_at_speed: jnp.ndarray


def make_forward_controller(vehicle: VehicleParams | None = None, config: ForwardConfig = ForwardConfig(),
                            dt: float = 0.01, q=None, r=None) -> ForwardController:
    """Builds the gain schedule for one car's parameters (scalar leaves).

    ``q`` ((4,4) or (S,4,4)) and ``r`` (scalar or (S,)) override the config's
    weights; they may be traced (learning Q/R through the DARE).
    """
    vehicle = av21() if vehicle is None else vehicle
    cf, cr = cornering_stiffness(vehicle)
    diag = tuple(config.q) + ((config.q_steer,) if config.steer_lag else ())
    q = jnp.diag(jnp.asarray(diag, jnp.float32)) if q is None else q
    speeds = jnp.asarray(config.speeds, jnp.float32)
    if r is None:
        r = config.r * jnp.maximum(speeds / config.r_ref_speed, 1.0) ** config.r_growth
    schedule = build_gain_schedule(speeds, q, r, dt, vehicle.mass, vehicle.lf, vehicle.lr, vehicle.iz, cf, cr,
                                   steer_tau=vehicle.steer_tau if config.steer_lag else None)
    cf_v, cr_v = cornering_stiffness(vehicle, schedule.speeds)
    wheelbase = vehicle.lf + vehicle.lr
    return ForwardController(schedule=schedule, wheelbase=schedule.wheelbase,
                             understeer=schedule.understeer_gradient,
                             understeer_at_speed=understeer_gradient(vehicle.mass, vehicle.lf, vehicle.lr, cf_v, cr_v),
                             epsi_ss_gradient_at_speed=vehicle.lf * vehicle.mass / (cr_v * wheelbase))


def error_state(track: Track, ref: Reference, car: CarState, s, ey, epsi, lookahead, offset=0.0, slope=None):
    """LQR error state [e_y(d), de_y, e_psi, de_psi] of one car (scalars in, (4,) out).

    ``offset`` (m) shifts the reference sideways at the look-ahead point (a
    tactical lane change around the reference path); ``slope`` (rad,
    relative to the centre line) overrides the path's heading at the car
    when the followed path is not the reference itself.
    """
    slope = interp_periodic(track, ref.slope, s) if slope is None else slope
    e_psi = epsi - slope
    kappa_ref = interp_periodic(track, ref.kappa, s)
    kappa_c = interp_periodic(track, track.curvature, s)
    e_y = (ey + lookahead * jnp.sin(epsi) - 0.5 * kappa_c * lookahead * lookahead
           - interp_periodic(track, ref.ey, s + lookahead) - offset)
    de_y = car.vx * jnp.sin(e_psi) + car.vy * jnp.cos(e_psi)
    de_psi = car.r - car.vx * kappa_ref
    return jnp.stack([e_y, de_y, e_psi, de_psi]), kappa_ref


def forward_steer(ctrl: ForwardController, track: Track, ref: Reference, car: CarState, s, ey, epsi,
                  lookahead, offset=0.0):
    """Steer command of one car at look-ahead distance ``lookahead`` (m).

    ``offset`` (m) tracks the reference shifted sideways (the lane a car
    actually follows, e.g. an expert's tactical offset from the race line).
    """
    x, kappa_ref = error_state(track, ref, car, s, ey, epsi, lookahead, offset)
    return lqr_steer(ctrl, car, x, kappa_ref, kappa_ref)


def lqr_steer(ctrl: ForwardController, car: CarState, x, kappa, kappa_tyre, max_correction_accel=None):
    """LQR steer around the steady turn: ``delta* - K (x - x*)``.

    ``delta* = L kappa + K_us(vx) vx^2 kappa_tyre`` is the steady road-wheel
    angle (``kappa_tyre`` lets a caller correct the tyre demand for
    banking; ``K_us(vx)`` at the loads of the speed, see the module
    docstring) and x* its steady error state (e_psi = e_psi_ss; with the
    steering-lag design also delta = delta*).

    ``max_correction_accel`` (m/s^2), when given, bounds the feedback
    ``u - delta*`` to the steer that changes the lateral acceleration by that
    much, ``(L + K_us vx^2) a / vx^2``: a skilled driver corrects within the
    grip the turn leaves instead of yanking the wheel.
    """
    k = gain_at(ctrl.schedule, car.vx)
    delta_ss, epsi_ss, k_us = steady_turn(ctrl, car.vx, kappa, kappa_tyre)
    u = delta_ss - jnp.dot(k[:4], x) + k[2] * epsi_ss
    if k.shape[-1] == 5:
        u = u - k[4] * (car.steer - delta_ss)
    if max_correction_accel is not None:
        u = delta_ss + clip_correction(ctrl, car.vx, k_us, u - delta_ss, max_correction_accel)
    return u


def steady_turn(ctrl: ForwardController, vx, kappa, kappa_tyre):
    """The steady turn at speed ``vx`` (m/s, any shape): ``(delta*, e_psi*, K_us(vx))``.

    ``delta* = L kappa + K_us(vx) vx^2 kappa_tyre`` (rad) and ``e_psi* =
    -lr kappa + (lf m / (cr L))(vx) vx^2 kappa_tyre`` (rad), with the
    understeer gradient and the heading-error gradient at the loads of
    steady running at that speed, linear between the grid speeds and
    clamped at the ends. The one feed-forward of every LQR steer (the
    forward controller's and the experts').
    """
    sched = ctrl.schedule
    vx2 = vx * vx
    k_us = jnp.interp(vx, sched.speeds, ctrl.understeer_at_speed)
    delta_ss = sched.wheelbase * kappa + k_us * vx2 * kappa_tyre
    epsi_ss = -sched.lr * kappa + jnp.interp(vx, sched.speeds, ctrl.epsi_ss_gradient_at_speed) * vx2 * kappa_tyre
    return delta_ss, epsi_ss, k_us


def clip_correction(ctrl: ForwardController, vx, k_us, correction, max_correction_accel):
    """``correction`` (rad) clipped to the steer that changes the lateral acceleration by at most
    ``max_correction_accel`` (m/s^2) at speed ``vx``: ``(L + K_us vx^2) a / vx^2``."""
    vx2 = vx * vx
    limit = (ctrl.schedule.wheelbase + k_us * vx2) * max_correction_accel / jnp.maximum(vx2, 25.0)
    return jnp.clip(correction, -limit, limit)


def grip_budget(vehicle: VehicleParams, vx, ay, bank=0.0, usage=0.95):
    """Longitudinal accelerations the tyres leave at lateral acceleration ``ay``.

    Friction ellipse of the point-mass limits on a road banked by ``bank``
    (rad, > 0 left side low; ``ay`` > 0 turning left): the tyres carry
    ``ay cos(b) - g sin(b)`` across the road under a normal load
    ``n = g cos(b) + ay sin(b) + F_down / m``, and leave
    ``usage * mu_x n sqrt(1 - (ay_tyre / (usage mu_y n))^2)`` along it, with
    the front-axle-limited downforce of :func:`jaxrace.vehicle.params.ggv_from_vehicle`.
    Accelerating also unloads the front axle (m ax h / L), which must still
    carry its share ay_tyre lr / L of the lateral force: that caps the drive
    side at ``(n_f lr + down_f L / m - |ay_tyre| lr / (usage mu_y)) / h``.
    Braking loads the front and unloads the rear axle, which carries its
    share ``y_r = |ay_tyre| lf / L`` of the lateral force, the rear share of
    the brakes and the drivetrain's drag (engine braking, on the rear
    wheels): per unit mass ``x_r = (1 - bias) a + bias a_dt`` at a
    deceleration ``a`` (a = a_dt is engine braking alone) under a load
    ``n_r = (g_road lf + down_r L / m) / L - a h / L``. Its friction
    ellipse ``(x_r / mu_x)^2 + (y_r / mu_y,r)^2 <= usage^2 n_r^2`` is a
    quadratic in ``a`` whose larger root caps the braking side: without it a
    car braking into a corner saturates the rear tyres and spins.

    Returns:
      (most deceleration, most acceleration), both >= 0, m/s^2.
    """
    return grip_budget_banked(vehicle, vx, ay, jnp.cos(bank), jnp.sin(bank), usage)


def grip_budget_banked(vehicle: VehicleParams, vx, ay, cos_bank, sin_bank, usage=0.95):
    """:func:`grip_budget` with the bank given by its cosine and sine (callers that have them skip the trig)."""
    q = 0.5 * vehicle.rho * vx * vx
    down = q * jnp.minimum(vehicle.cl_a_front * vehicle.wheelbase / vehicle.lr,
                           vehicle.cl_a_rear * vehicle.wheelbase / vehicle.lf)
    cb, sb = cos_bank, sin_bank
    g_road = GRAVITY * cb + ay * sb
    g_eff = jnp.maximum(g_road + down / vehicle.mass, 0.1)
    ay_tyre = ay * cb - GRAVITY * sb
    mu_y = vehicle.mu * jnp.minimum(vehicle.d_f, vehicle.d_r)
    ay_max = usage * mu_y * g_eff
    frac = jnp.clip(jnp.abs(ay_tyre) / ay_max, 0.0, 1.0)
    rem = 1.0 - frac * frac
    # sqrt with a finite gradient at the grip limit (rem = 0): the double where keeps NaN out of the VJP
    ellipse = usage * vehicle.mu * vehicle.d_x * g_eff * jnp.where(rem > 0.0, jnp.sqrt(jnp.where(rem > 0.0, rem, 1.0)),
                                                                    0.0)
    down_f = q * vehicle.cl_a_front
    front = (g_road * vehicle.lr + down_f * vehicle.wheelbase / vehicle.mass
             - jnp.abs(ay_tyre) * vehicle.lr / (usage * mu_y)) / vehicle.cog_height
    return jnp.minimum(ellipse, _rear_brake_limit(vehicle, vx, q, g_road, ay_tyre, usage)), jnp.clip(front, 0.0, ellipse)


def _rear_brake_limit(vehicle: VehicleParams, vx, q, g_road, ay_tyre, usage):
    """Most deceleration the rear axle's friction ellipse allows (:func:`grip_budget`), m/s^2, >= 0."""
    wheelbase = vehicle.wheelbase
    n0 = (g_road * vehicle.lf + q * vehicle.cl_a_rear * wheelbase / vehicle.mass) / wheelbase
    k = vehicle.cog_height / wheelbase
    mx = vehicle.mu * vehicle.d_x
    y = jnp.abs(ay_tyre) * vehicle.lf / (wheelbase * vehicle.mu * vehicle.d_r)
    c = 1.0 - vehicle.brake_bias_front
    e = vehicle.brake_bias_front * drivetrain_drag_force(vehicle, vx) / vehicle.mass
    u2 = usage * usage
    # ((c a + e) / mx)^2 + y^2 <= u^2 (n0 - k a)^2  as  A a^2 + B a + C <= 0, B > 0
    a2 = c * c / (mx * mx) - u2 * k * k
    b = 2.0 * c * e / (mx * mx) + 2.0 * u2 * n0 * k
    c0 = e * e / (mx * mx) + y * y - u2 * n0 * n0
    disc = b * b - 4.0 * a2 * c0
    root = jnp.sqrt(jnp.where(disc > 0.0, disc, 1.0))  # the where keeps NaN out of the VJP
    return jnp.where(c0 < 0.0, -2.0 * c0 / (b + root), 0.0)


def clip_to_grip(vehicle: VehicleParams, vx, accel, brake, drive):
    """The request ``accel`` (m/s^2) clipped so that the tyres' longitudinal acceleration lies in ``[-brake, drive]``.

    The tyres see the request less the drivetrain's drag (``a_dt =
    drivetrain_drag_force / m``, on the rear wheels, with the throttle open
    or closed), so the clip is ``a_dt + clip(accel - a_dt, -brake, drive)``:
    where the grip is used up by the turn (both bounds 0) the request is
    the throttle that cancels the engine braking, not a closed throttle
    whose engine braking would load the saturated rear tyres and spin the
    car. The experts clip this way; the forward controller clips the
    request itself (it has no model of the drivetrain in its loop), one of
    the simplifications the residual policy can learn to correct.
    """
    a_dt = drivetrain_drag_force(vehicle, vx) / vehicle.mass
    return a_dt + jnp.clip(accel - a_dt, -brake, drive)


def forward_accel(config: ForwardConfig, vehicle: VehicleParams, track: Track, ref: Reference, car: CarState,
                  s, speed_scale=None):
    """Acceleration command of one car toward the reference speed profile.

    Feed-forward plus proportional feedback plus resistance compensation,
    clipped to the friction ellipse left by the current lateral acceleration
    (``vx r``), so the speed loop never asks the tyres for more than they have.
    """
    scale = config.speed_scale if speed_scale is None else speed_scale
    v_target = interp_periodic(track, ref.v, s + car.vx * config.preview_s) * scale
    ax_ff = interp_periodic(track, ref.ax, s) * scale * scale
    accel = ax_ff + config.speed_gain * (v_target - car.vx) + resistance_accel(vehicle, car.vx)
    brake, drive = grip_budget(vehicle, car.vx, car.vx * car.r, interp_periodic(track, track.bank, s))
    return jnp.clip(accel, -brake, drive)


def forward_control(ctrl: ForwardController, config: ForwardConfig, vehicle: VehicleParams, track: Track,
                    ref: Reference, car: CarState, s, ey, epsi, lookahead=None) -> Controls:
    """Forward-controller commands of one car (scalar leaves)."""
    d = config.lookahead_m if lookahead is None else lookahead
    return Controls(steer=forward_steer(ctrl, track, ref, car, s, ey, epsi, d),
                    accel=forward_accel(config, vehicle, track, ref, car, s))


def forward_commands(ctrl: ForwardController, config: ForwardConfig, vehicle: VehicleParams, track: Track,
                     ref: Reference, car: CarState, s, ey, epsi, lookaheads=RCP_LOOKAHEADS_M, offset=0.0):
    """Steer at each look-ahead (len(lookaheads),) and the accel command, on one state."""
    steer = jnp.stack([forward_steer(ctrl, track, ref, car, s, ey, epsi, d, offset) for d in lookaheads])
    return steer, forward_accel(config, vehicle, track, ref, car, s)


def forward_driver(track: Track, vehicle: VehicleParams | None = None, config: ForwardConfig = ForwardConfig(),
                   reference: str = "raceline"):
    """A :class:`~jaxrace.race.rollout.Driver` where every car runs the forward controller.

    Args:
      track: the track the reference lives on.
      vehicle: parameters the gains are designed for (AV-21 defaults).
      config: controller tuning.
      reference: ``"raceline"`` or ``"centerline"``.
    """
    if reference not in ("raceline", "centerline"):
        raise ValueError(f"reference must be 'raceline' or 'centerline', got {reference!r}")
    vehicle = av21() if vehicle is None else vehicle
    ctrl = make_forward_controller(vehicle, config)
    ref = raceline_reference(track) if reference == "raceline" else centerline_reference(track, vehicle)

    def init(key, params, state):
        return ()

    def act(dstate, params, state, key):
        one = lambda veh, car, s, ey, epsi: forward_control(  # noqa: E731
            ctrl, config, veh, params.track, ref, car, s, ey, epsi)
        controls = jax.vmap(one)(params.vehicle, state.cars, state.s, state.ey, state.epsi)
        return controls, dstate

    return Driver(init, act)

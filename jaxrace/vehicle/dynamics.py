r"""Dynamic single-track (bicycle) model of one car, blended to kinematic.

Written for ONE car (scalar leaves); the race vmaps over cars. Everything is
elementwise float32 with no data-dependent control flow (no Python ``if`` on
traced values, no cond / while), so a vmapped step is a handful of fused
loops.

Frames: world x east, y north, yaw CCW from +x; body x forward, y left.
State ``(x, y, yaw, vx, vy, r, steer, ax)``, controls ``(steer_cmd,
accel_cmd)``, road ``(bank, epsi, mu_scale, drag_scale, downforce_scale)``.

Actuators::

    delta_dot = clip((clip(steer_cmd, +-delta_max) - delta) / tau_s, +-rate_max)
    ax_dot    = (clip(accel_cmd, +-ACCEL_CMD_LIMIT) - ax) / tau_a

``ax`` is the lagged longitudinal request per unit mass: ``m ax`` is asked
of the engine (ax > 0, combustion force at the rear wheels, up to
`params.drive_force_limit`) or of the brakes (ax < 0, split by the front
bias). The drivetrain's drag ``F_dt`` (`params.drivetrain_drag_force`:
engine friction and pumping in the selected gear, driveline spin loss)
always comes off the rear wheels, so ``accel = 0`` is a closed throttle in
gear: the car coasts on engine braking, drag, rolling resistance and
gravity; a brake request adds to the engine braking and a drive request
cancels it before it drives. A speed controller that wants a net
acceleration adds `params.resistance_accel`, which counts all of these.

Forces (g = 9.81, L = lf + lr, h = cog height, q = rho vx^2 / 2)::

    F_drag = q CdA drag_scale,   F_down_{f,r} = q ClA_{f,r} downforce_scale
    a_n    = r (vx cos epsi - vy sin epsi)            centripetal, toward road-left
    W_n    = m (g cos bank + a_n tan bank)            weight normal to the road
    Fz0_f  = W_n lr / L + F_down_f,  Fz0_r = W_n lf / L + F_down_r
    F_req  = m ax;  F_drive = min(F_req+, F_max(vx));  F_brake = min(F_req-, F_b,max)
    F_lt   = clip(F_drive - F_dt(vx) - F_brake, -mu_x Fz0, mu_x Fz0_r / (1 - mu_x h / L))
    Fz_f   = Fz0_f - F_lt h / L,   Fz_r = Fz0_r + F_lt h / L
    Fx_f   = -min(bias F_brake, mu_x Fz_f)
    Fx_r   = clip(F_drive - F_dt(vx) - (1 - bias) F_brake, +-mu_x Fz_r)
    alpha_f = delta - atan((vy + lf r) / vx),   alpha_r = -atan((vy - lr r) / vx)
    Fy0    = mu_y Fz sin(C atan(B a - E (B a - atan(B a))))     per axle
    s      = (Fx / (mu_x Fz))^2 + (Fy0 / (mu_y Fz))^2;  (Fx, Fy) *= 1 / sqrt(max(s, 1))
    F_roll = c_roll (Fz_f + Fz_r)

with ``mu_x = mu mu_scale d_x``, ``mu_y = mu mu_scale d_{f,r}``, ``Fz0 =
Fz0_f + Fz0_r``, the drive limit ``F_max`` of `params.drive_force_limit`
(best gear, torque and power limits, rev limiter, plus the engine drag the
throttle first cancels) and the drivetrain drag ``F_dt`` of
`params.drivetrain_drag_force`. Rigid-body equations in the road plane, with
body-frame gravity ``(g_x, g_y) = g sin(bank) (sin epsi, cos epsi)`` pulling
toward the low (left for bank > 0) side::

    m (vx_dot - vy r) = Fx_r + Fx_f cos d - Fy_f sin d - F_drag - F_roll + m g_x
    m (vy_dot + vx r) = Fy_r + Fy_f cos d + Fx_f sin d + m g_y
    Iz r_dot          = lf (Fy_f cos d + Fx_f sin d) - lr Fy_r
    x_dot = vx cos yaw - vy sin yaw,  y_dot = vx sin yaw + vy cos yaw,  yaw_dot = r

Kinematic bicycle (valid at low speed): the exact derivative of its ``r =
vx tan d / L``, ``vy = lr r``, plus a relaxation toward them with `KIN_TAU`,
capped at what sliding tyres could do (``a_max = mu mu_scale d_r g``
sideways, ``a_max 2 m lf lr / (L Iz)`` in yaw), so a car that stops sliding
sideways after a spin slows like a sliding body; the longitudinal forces are
the per-axle ones before the ellipse::

    vx_dot_k = (Fx_r + Fx_f - F_drag - F_roll) / m + g_x   (>= 0 once vx = 0)
    rk_dot   = (vx_dot_k tan d + vx delta_dot / cos^2 d) / L
    r_dot_k  = rk_dot + clip((vx tan d / L - r) / KIN_TAU, +-yaw_max)
    vy_dot_k = lr rk_dot + clip((lr vx tan d / L - vy) / KIN_TAU, +-a_max)

Blend: ``w = smoothstep((vx - v_blend_low) / (v_blend_high - v_blend_low))``;
each velocity derivative is ``kin + w (dyn - kin)``, and ``vx_dot >= 0``
where ``vx <= 0`` (no reverse). Below ``v_blend_low`` the model is purely
kinematic, above ``v_blend_high`` purely dynamic. The tyre model's stiffest
mode (yaw, about ``-380 / vx`` 1/s at static load) is stable for the
default 10 ms Heun step from about 2 m/s, below the band. The blend is on
vx, not on the speed over ground, on purpose: with vx >= 0 a spun car ends
up sliding sideways at vx = 0, where the dynamic model (both axles at 90 deg
slip, unequal Magic Formula plateaus) would spin it up like a top; the
capped kinematic relaxation slides it to a stop instead.

Integration (`step`): `DEFAULT_SUBSTEPS` substeps of the `DEFAULT_SCHEME`
Runge-Kutta scheme per ``dt``; after every substep ``vx >= 0`` (no reverse:
brakes and rolling resistance hold a stopped car) and ``|delta| <=
delta_max``; yaw is wrapped to [-pi, pi] at the end of the step. The road is
held constant over the step. The scheme and substeps were chosen with
``benchmarks/integrator_convergence.py`` (4 s manoeuvres from 80 m/s against
float64 RK4 with 64 substeps; its figures are in docs/results.md): Heun
(RK2), one substep at 10 ms, stays within millimetres of the reference on
step steer, slalom, braking in a turn, lane change and a banked turn, and
within centimetres on a near-limit weave and through spins. Euler is metres
off with one substep and still decimetres off with four, at more than
Heun's cost; RK4 is about ten times closer at about twice Heun's cost.

Cost: XLA's CPU ``atan`` and ``sin`` are scalar calls (about 16 and 10 ns
per element), which alone would blow the budget of about 100 ns per
car-step. `_atan`, `_sin_mf` and `_sincos` are near-minimax polynomials
(errors 2.5e-7 rad, 3e-9, 1e-9) that vectorise; the NumPy reference uses
numpy's own functions. XLA:CPU fuses each output separately and
materialises at divisions, so where the divisions sit shapes the fusion
graph; the current placement was measured against alternatives (moving
them, removing them, forcing more materialisation) and was the fastest or
within noise of it. Time a change with ``benchmarks/integrator_convergence.py``.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from flax import struct

from jaxrace.vehicle.params import (
    GRAVITY,
    VehicleParams,
    drive_force_limit,
    drivetrain_drag_force,
    rear_traction_limit,
)

DEFAULT_DT = 0.01  # s, control / logging step (100 Hz)
DEFAULT_SCHEME = "heun"
DEFAULT_SUBSTEPS = 1
SCHEMES = ("euler", "midpoint", "heun", "rk4")

ACCEL_CMD_LIMIT = 50.0  # m/s^2, commands are clipped here to keep ax bounded
VX_FLOOR = 0.5  # m/s, slip-angle denominator floor (dynamic part is blended out)
KIN_TAU = 0.1  # s, relaxation of (vy, r) to the kinematic values at low speed
FZ_MIN_FRAC = 0.01  # axle loads never fall below 1 % of the car's weight

_HALF_PI = 0.5 * math.pi
# Cody-Waite split of pi/2 in three parts with short mantissas, so k * part
# is exact in float32 for |k| < 2^13 (|x| below about 10^4 rad).
_PIO2_A = 1.5703125
_PIO2_B = 4.837512969970703125e-4
_PIO2_C = 7.54978995489188216e-8
_TWO_OVER_PI = 2.0 / math.pi
# Near-minimax odd polynomial coefficients (fitted by us, Lawson-weighted
# least squares in float64): atan on [0, 1] (max error 2.5e-7 rad), sin on
# [0, pi/2] (3.3e-9), sin and cos on [0, pi/4] (1.2e-9, 4.7e-11).
_ATAN_COEF = (
    0.9999961115619104,
    -0.3331736807163962,
    0.19807815630022887,
    -0.13233342169406542,
    0.07962367186763197,
    -0.03360421913701589,
    0.006811792604832014,
)
_SIN_HALF_COEF = (
    0.9999999765900478,
    -0.16666647634710963,
    0.008332899824270617,
    -0.0001980089780862572,
    2.590488578466116e-06,
)
_SIN_Q_COEF = (
    0.9999999861794219,
    -0.1666663675438397,
    0.008331584608958869,
    -0.00019462117212814368,
)
_COS_Q_COEF = (
    0.9999999999526542,
    -0.499999996155515,
    0.041666616746102385,
    -0.0013886619359357593,
    2.4379940120915745e-05,
)


# --------------------------------------------------------------------------
# Data classes
# --------------------------------------------------------------------------


@struct.dataclass
class CarState:
    """State of one car (all float32 scalars; a leading axis when batched).

    Attributes:
        x: m, world position east.
        y: m, world position north.
        yaw: rad, heading CCW from +x, kept in [-pi, pi] by `step`.
        vx: m/s, body-frame forward velocity, >= 0.
        vy: m/s, body-frame lateral velocity (left positive).
        r: rad/s, yaw rate (CCW positive).
        steer: rad, actual road-wheel angle (after lag and rate limit).
        ax: m/s^2, lagged tractive-force request per unit mass (the
            longitudinal actuator's state; see the module docstring).
    """

    x: jax.Array
    y: jax.Array
    yaw: jax.Array
    vx: jax.Array
    vy: jax.Array
    r: jax.Array
    steer: jax.Array
    ax: jax.Array


@struct.dataclass
class Controls:
    """Commands for one car.

    Attributes:
        steer: rad, road-wheel angle command (clipped to +-max_steer).
        accel: m/s^2, requested longitudinal acceleration: tractive force per
            unit mass, before drag (clipped to +-`ACCEL_CMD_LIMIT`).
    """

    steer: jax.Array
    accel: jax.Array


@struct.dataclass
class Road:
    """What the track tells one car at its position.

    Attributes:
        bank: rad, road bank angle; > 0 means the LEFT side is lower (the
            inside of a left-hand turn, as on a counter-clockwise oval).
        epsi: rad, car heading minus track tangent heading; projects gravity
            into the body frame, g sin(bank) (sin epsi, cos epsi).
        mu_scale: -, friction multiplier on every tyre peak.
        drag_scale: -, multiplier on aero drag (< 1 in a slipstream).
        downforce_scale: -, multiplier on aero downforce.
    """

    bank: jax.Array
    epsi: jax.Array
    mu_scale: jax.Array
    drag_scale: jax.Array
    downforce_scale: jax.Array


def flat_road() -> Road:
    """A flat, nominal-grip road with free air (float32 scalars)."""
    f = lambda v: jnp.asarray(v, jnp.float32)  # noqa: E731
    return Road(bank=f(0.0), epsi=f(0.0), mu_scale=f(1.0), drag_scale=f(1.0), downforce_scale=f(1.0))


def make_state(x=0.0, y=0.0, yaw=0.0, vx=0.0, vy=0.0, r=0.0, steer=0.0, ax=0.0) -> CarState:
    """A `CarState` from numbers or arrays, cast to float32 (negative vx is an error)."""
    try:
        if float(jnp.min(jnp.asarray(vx))) < 0.0:
            raise ValueError(f"vx must be >= 0 (no reverse gear), got {vx!r}")
    except jax.errors.ConcretizationTypeError:
        pass  # traced: nothing to check on the host
    f = lambda v: jnp.asarray(v, jnp.float32)  # noqa: E731
    return CarState(x=f(x), y=f(y), yaw=f(yaw), vx=f(vx), vy=f(vy), r=f(r), steer=f(steer), ax=f(ax))


def _cast(tree):
    return jax.tree.map(lambda v: jnp.asarray(v, jnp.float32), tree)


# --------------------------------------------------------------------------
# Fast elementwise math (polynomials vectorise; XLA CPU atan/sin do not)
# --------------------------------------------------------------------------


def _horner(z2, coefs):
    acc = coefs[-1]
    for c in coefs[-2::-1]:
        acc = acc * z2 + c
    return acc


def _atan(x):
    """arctan(x) for all real x, max error 2.5e-7 rad."""
    a = jnp.abs(x)
    # atan(a) = pi/2 - atan(1/a) for a > 1. min/max keeps the quotient in
    # [0, 1] and never divides by zero, so neither the value nor the gradient
    # of the branch jnp.where drops can be inf or NaN.
    z = jnp.minimum(a, 1.0) / jnp.maximum(a, 1.0)
    p = z * _horner(z * z, _ATAN_COEF)
    p = jnp.where(a > 1.0, _HALF_PI - p, p)
    return jnp.where(x < 0.0, -p, p)


def _sin_mf(t):
    """sin(t) for |t| <= 3 pi / 2 (Magic Formula arguments, C <= 3)."""
    a = jnp.abs(t)
    a = jnp.minimum(a, math.pi - a)  # sin(a) = sin(pi - a), folds to [-pi/2, pi/2]
    s = a * _horner(a * a, _SIN_HALF_COEF)
    return jnp.where(t < 0.0, -s, s)


def _sincos_small(t):
    """(sin t, cos t) for |t| <= pi / 4 (road-wheel angles)."""
    t2 = t * t
    return t * _horner(t2, _SIN_Q_COEF), _horner(t2, _COS_Q_COEF)


def _sincos(x):
    """(sin x, cos x) for any finite x: quadrant reduction, then polynomials."""
    k = jnp.round(x * _TWO_OVER_PI)
    t = ((x - k * _PIO2_A) - k * _PIO2_B) - k * _PIO2_C
    s, c = _sincos_small(t)
    q = k - 4.0 * jnp.floor(0.25 * k)  # quadrant 0..3
    swap = (q == 1.0) | (q == 3.0)
    sin_x = jnp.where(swap, c, s)
    cos_x = jnp.where(swap, s, c)
    sin_x = jnp.where(q >= 2.0, -sin_x, sin_x)
    cos_x = jnp.where((q == 1.0) | (q == 2.0), -cos_x, cos_x)
    return sin_x, cos_x


def magic_formula(alpha, b, c, e):
    """Normalised Pacejka lateral force sin(C atan(B a - E (B a - atan(B a))))."""
    ba = b * alpha
    return _sin_mf(c * _atan(ba - e * (ba - _atan(ba))))


# --------------------------------------------------------------------------
# Model
# --------------------------------------------------------------------------


@struct.dataclass
class _RoadTerms:
    """Road quantities held constant over one step (trig done once)."""

    g_x: jax.Array  # m/s^2, body-frame in-plane gravity, forward
    g_y: jax.Array  # m/s^2, body-frame in-plane gravity, left
    g_n: jax.Array  # m/s^2, gravity normal to the road, g cos(bank)
    tan_bank: jax.Array
    sin_epsi: jax.Array
    cos_epsi: jax.Array
    mu_scale: jax.Array
    drag_scale: jax.Array
    downforce_scale: jax.Array


def _road_terms(road: Road) -> _RoadTerms:
    sin_b, cos_b = _sincos(road.bank)
    sin_e, cos_e = _sincos(road.epsi)
    g_plane = GRAVITY * sin_b
    return _RoadTerms(
        g_x=g_plane * sin_e,
        g_y=g_plane * cos_e,
        g_n=GRAVITY * cos_b,
        tan_bank=sin_b / cos_b,
        sin_epsi=sin_e,
        cos_epsi=cos_e,
        mu_scale=road.mu_scale,
        drag_scale=road.drag_scale,
        downforce_scale=road.downforce_scale,
    )


def _derivatives(p: VehicleParams, s: CarState, u: Controls, rt: _RoadTerms) -> CarState:
    m = p.mass
    wheelbase = p.lf + p.lr
    vx, vy, r, delta = s.vx, s.vy, s.r, s.steer

    # Actuators.
    steer_cmd = jnp.clip(u.steer, -p.max_steer, p.max_steer)
    steer_dot = jnp.clip((steer_cmd - delta) / p.steer_tau, -p.max_steer_rate, p.max_steer_rate)
    accel_cmd = jnp.clip(u.accel, -ACCEL_CMD_LIMIT, ACCEL_CMD_LIMIT)
    ax_dot = (accel_cmd - s.ax) / p.accel_tau

    sin_d, cos_d = _sincos_small(delta)

    # Aero.
    q = 0.5 * p.rho * vx * vx
    f_drag = q * p.cd_a * rt.drag_scale
    down_f = q * p.cl_a_front * rt.downforce_scale
    down_r = q * p.cl_a_rear * rt.downforce_scale

    # Normal loads: weight normal to a banked road plus the part of the
    # centripetal acceleration that presses into the bank.
    a_n = r * (vx * rt.cos_epsi - vy * rt.sin_epsi)
    w_n = jnp.maximum(m * (rt.g_n + a_n * rt.tan_bank), FZ_MIN_FRAC * m * GRAVITY)
    fz0_f = w_n * p.lr / wheelbase + down_f
    fz0_r = w_n * p.lf / wheelbase + down_r
    mu_road = p.mu * rt.mu_scale
    mu_x = mu_road * p.d_x

    # Longitudinal request through the hardware limits.
    f_req = m * s.ax
    f_drive = jnp.minimum(jnp.maximum(f_req, 0.0), drive_force_limit(p, vx))
    f_brake = jnp.minimum(jnp.maximum(-f_req, 0.0), p.max_brake_force)
    f_dt = drivetrain_drag_force(p, vx)  # engine braking and driveline loss, on the rear wheels

    # Longitudinal load transfer from the force the tyres can deliver (the
    # request alone would overstate it under wheelspin or lock-up).
    f_lt = jnp.clip(f_drive - f_dt - f_brake, -mu_x * (fz0_f + fz0_r), rear_traction_limit(p, fz0_r, mu_x))
    dfz = f_lt * p.cog_height / wheelbase
    fz_min = 0.5 * FZ_MIN_FRAC * m * GRAVITY
    fz_f = jnp.maximum(fz0_f - dfz, fz_min)
    fz_r = jnp.maximum(fz0_r + dfz, fz_min)

    # Axle longitudinal forces, each within its grip.
    fx_max_f = mu_x * fz_f
    fx_max_r = mu_x * fz_r
    bias = p.brake_bias_front
    fx_f_req = -jnp.minimum(bias * f_brake, fx_max_f)
    fx_r_req = jnp.clip(f_drive - f_dt - (1.0 - bias) * f_brake, -fx_max_r, fx_max_r)

    # Slip angles. vx is floored, not switched: below the floor the dynamic
    # branch has blend weight 0, and max() has a finite gradient everywhere.
    inv_vx = 1.0 / jnp.maximum(vx, VX_FLOOR)
    alpha_f = delta - _atan((vy + p.lf * r) * inv_vx)
    alpha_r = -_atan((vy - p.lr * r) * inv_vx)
    mf_f = magic_formula(alpha_f, p.b_f, p.c_f, p.e_f)  # Fy0 / (mu_y Fz)
    mf_r = magic_formula(alpha_r, p.b_r, p.c_r, p.e_r)

    # Friction ellipse per axle: scale (Fx, Fy) back onto it when outside.
    # rsqrt(max(s, 1)) is min(1, 1/sqrt(s)) without a 1/0 at s = 0, and the
    # floor on fx_max keeps 0 / 0 out when mu_scale == 0 (no grip at all).
    rx_f = fx_f_req / jnp.maximum(fx_max_f, 1e-3)
    rx_r = fx_r_req / jnp.maximum(fx_max_r, 1e-3)
    scale_f = jax.lax.rsqrt(jnp.maximum(rx_f * rx_f + mf_f * mf_f, 1.0))
    scale_r = jax.lax.rsqrt(jnp.maximum(rx_r * rx_r + mf_r * mf_r, 1.0))
    fx_f = fx_f_req * scale_f
    fx_r = fx_r_req * scale_r
    fy_f = mu_road * p.d_f * fz_f * mf_f * scale_f
    fy_r = mu_road * p.d_r * fz_r * mf_r * scale_r

    f_roll = p.c_roll * (fz_f + fz_r)
    f_resist = f_drag + f_roll

    # Dynamic single-track equations.
    fy_f_body = fy_f * cos_d + fx_f * sin_d
    vx_dot_dyn = (fx_r + fx_f * cos_d - fy_f * sin_d - f_resist) / m + vy * r + rt.g_x
    vy_dot_dyn = (fy_r + fy_f_body) / m - vx * r + rt.g_y
    r_dot_dyn = (p.lf * fy_f_body - p.lr * fy_r) / p.iz

    # Kinematic bicycle: exact derivative of its (vy, r) plus a relaxation
    # toward them; its tyres deliver the requested longitudinal forces.
    inv_cos_d = 1.0 / cos_d  # |delta| <= max_steer < pi/4, so cos_d > 0.7
    tan_d = sin_d * inv_cos_d
    vx_dot_kin = (fx_r_req + fx_f_req - f_resist) / m + rt.g_x
    # No reverse: a stopped car cannot be pushed backwards (brakes, rolling
    # resistance and slopes hold it), so the derivative that feeds the
    # kinematic yaw rate must not be either.
    stopped = vx <= 0.0
    vx_dot_kin = jnp.where(stopped, jnp.maximum(vx_dot_kin, 0.0), vx_dot_kin)
    r_kin = vx * tan_d / wheelbase
    rk_dot = (vx_dot_kin * tan_d + vx * steer_dot * inv_cos_d * inv_cos_d) / wheelbase
    # Relaxation no harder than sliding tyres could pull: a_max sideways and
    # the yaw deceleration of a car sliding on all four tyres.
    a_relax = mu_road * p.d_r * GRAVITY
    yaw_relax = a_relax * (2.0 * m * p.lf * p.lr) / (wheelbase * p.iz)
    r_dot_kin = rk_dot + jnp.clip((r_kin - r) * (1.0 / KIN_TAU), -yaw_relax, yaw_relax)
    vy_dot_kin = p.lr * rk_dot + jnp.clip((p.lr * r_kin - vy) * (1.0 / KIN_TAU), -a_relax, a_relax)

    t = jnp.clip((vx - p.v_blend_low) / (p.v_blend_high - p.v_blend_low), 0.0, 1.0)
    w = t * t * (3.0 - 2.0 * t)
    vx_dot = vx_dot_kin + w * (vx_dot_dyn - vx_dot_kin)
    vx_dot = jnp.where(stopped, jnp.maximum(vx_dot, 0.0), vx_dot)
    vy_dot = vy_dot_kin + w * (vy_dot_dyn - vy_dot_kin)
    r_dot = r_dot_kin + w * (r_dot_dyn - r_dot_kin)

    sin_yaw, cos_yaw = _sincos(s.yaw)
    return CarState(
        x=vx * cos_yaw - vy * sin_yaw,
        y=vx * sin_yaw + vy * cos_yaw,
        yaw=r,
        vx=vx_dot,
        vy=vy_dot,
        r=r_dot,
        steer=steer_dot,
        ax=ax_dot,
    )


def derivatives(params: VehicleParams, state: CarState, controls: Controls, road: Road) -> CarState:
    """Time derivatives of one car's state.

    Args:
        params: one car's `VehicleParams` (scalar leaves).
        state: `CarState` (scalars).
        controls: `Controls` (scalars).
        road: `Road` at the car (scalars).

    Returns:
        `CarState` whose fields are the time derivatives (x_dot in m/s, ...,
        ax_dot in m/s^3).
    """
    state, controls, road = _cast(state), _cast(controls), _cast(road)
    return _derivatives(params, state, controls, _road_terms(road))


def _axpy(a, x: CarState, y: CarState) -> CarState:
    return jax.tree.map(lambda xi, yi: xi + a * yi, x, y)


def _rk_substep(scheme: str, f, s: CarState, h) -> CarState:
    if scheme == "euler":
        return _axpy(h, s, f(s))
    if scheme == "midpoint":
        k1 = f(s)
        return _axpy(h, s, f(_axpy(0.5 * h, s, k1)))
    if scheme == "heun":
        k1 = f(s)
        k2 = f(_axpy(h, s, k1))
        return jax.tree.map(lambda si, a, b: si + (0.5 * h) * (a + b), s, k1, k2)
    if scheme == "rk4":
        k1 = f(s)
        k2 = f(_axpy(0.5 * h, s, k1))
        k3 = f(_axpy(0.5 * h, s, k2))
        k4 = f(_axpy(h, s, k3))
        return jax.tree.map(
            lambda si, a, b, c, d: si + (h / 6.0) * (a + 2.0 * (b + c) + d), s, k1, k2, k3, k4
        )
    raise ValueError(f"unknown integration scheme {scheme!r}; choose one of {SCHEMES}")


def step(
    params: VehicleParams,
    state: CarState,
    controls: Controls,
    road: Road,
    dt=DEFAULT_DT,
    substeps: int = DEFAULT_SUBSTEPS,
    scheme: str = DEFAULT_SCHEME,
) -> CarState:
    """Advance one car by ``dt`` seconds.

    Controls and road are held over the step. ``substeps`` and ``scheme`` are
    static (Python values); ``dt`` may be a Python float or a traced scalar.

    Args:
        params: one car's `VehicleParams` (scalar leaves).
        state: `CarState` (scalars).
        controls: `Controls` (scalars).
        road: `Road` at the car (scalars).
        dt: step (s), default 0.01.
        substeps: number of integration substeps, a positive int.
        scheme: one of `SCHEMES`.

    Returns:
        The new `CarState` (float32), vx >= 0, |steer| <= max_steer, yaw in
        [-pi, pi].
    """
    if not isinstance(substeps, int) or isinstance(substeps, bool) or substeps < 1:
        raise ValueError(f"substeps must be a positive int, got {substeps!r}")
    if scheme not in SCHEMES:
        raise ValueError(f"unknown integration scheme {scheme!r}; choose one of {SCHEMES}")
    state, controls, road = _cast(state), _cast(controls), _cast(road)
    h = jnp.asarray(dt, jnp.float32) / substeps
    rt = _road_terms(road)

    def f(s):
        return _derivatives(params, s, controls, rt)

    for _ in range(substeps):  # static unroll (a loop would block fusion)
        state = _rk_substep(scheme, f, state, h)
        state = state.replace(
            vx=jnp.maximum(state.vx, 0.0),
            steer=jnp.clip(state.steer, -params.max_steer, params.max_steer),
        )
    two_pi = 2.0 * math.pi
    return state.replace(yaw=state.yaw - two_pi * jnp.round(state.yaw * (1.0 / two_pi)))


def speed(state: CarState):
    """Speed over ground sqrt(vx^2 + vy^2) (m/s)."""
    v2 = state.vx * state.vx + state.vy * state.vy
    # sqrt has an infinite gradient at 0: double-where keeps it off the
    # stopped branch so gradients through a standing car stay finite.
    moving = v2 > 0.0
    return jnp.where(moving, jnp.sqrt(jnp.where(moving, v2, 1.0)), 0.0)


def world_velocity(state: CarState):
    """Velocity in the world frame ``(vx_world, vy_world)`` (m/s)."""
    sin_yaw, cos_yaw = _sincos(state.yaw)
    return (
        state.vx * cos_yaw - state.vy * sin_yaw,
        state.vx * sin_yaw + state.vy * cos_yaw,
    )

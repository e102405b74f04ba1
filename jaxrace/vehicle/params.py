"""Vehicle parameters: the Dallara AV-21 defaults and what follows from them.

`VehicleParams` holds every physical figure of the car as a traced float32
leaf. One car's leaves are scalars (``gear_ratios`` is ``(6,)``); give every
leaf a leading car axis (`broadcast`, `randomize`) and the race vmaps over it,
so cars can differ and domain randomisation is just sampling arrays.

Sources are those of ``shared/reference/racing-facts.md`` section 3 (AWSIM =
tier4/AWSIM RacingSim docs; BrianN92 = BrianN92/vehicle-models; AV24 block =
the AV24 parameter block of the same family). Much of the real AV-21 set is
confidential, so every figure is a team's estimate; where we chose a value
ourselves the comment says why.

Derived quantities used by planners (all on a flat road, no slipstream):

* static axle loads ``Fz_f0 = m g lr / L``, ``Fz_r0 = m g lf / L``, plus the
  aero downforce ``0.5 rho ClA_{f,r} v^2`` on each axle;
* cornering stiffness ``C_alpha = B C (mu D) Fz`` (slope of the Magic Formula
  at zero slip) at static load or at the loads of steady running at a speed,
  `cornering_stiffness`;
* the engine's full-throttle force at the wheels ``F_eng(v) = max_i s_i(v)
  min(T_max G_i G_fd eta / r_w, P_max eta / v)`` (best gear ``i``, soft
  rev limiter ``s_i``) and the largest drive request, `drive_force_limit`;
* the drivetrain's drag with the throttle closed, engine friction and
  pumping reflected through the selected gear plus a driveline spin loss,
  `engine_brake_force` and `drivetrain_drag_force`;
* the g-g-v limits of `ggv_limits` and the coast-down deceleration of
  `resistance_accel`;
* the point-mass g-g-v envelope of the speed profile, `ggv_from_vehicle`.

The longitudinal request (``Controls.accel``, see `jaxrace.vehicle.dynamics`)
is the combustion force per unit mass when positive and the brake force when
negative; the drivetrain drag comes off it in both cases, so ``accel = 0`` is
a closed throttle in gear (engine braking), and a drive request cancels the
engine drag before it drives the car.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
from flax import struct

from jaxrace.constants import GRAVITY
from jaxrace.track.speed import GGVLimits

RPM_TO_RAD_S = 2.0 * math.pi / 60.0  # (rad/s) per rpm
REV_LIMITER_BAND_RPM = 100.0  # rpm below redline over which drive fades to 0
# Bound on the load transfer ratio mu_x * h / L used when the rear traction
# limit is solved in closed form (see `rear_traction_limit`).
MAX_TRANSFER_RATIO = 0.9


@struct.dataclass
class VehicleParams:
    """Physical parameters of one car (float32 leaves, SI units).

    Shapes: scalars for one car, ``gear_ratios`` is ``(num_gears,)``; with a
    leading car axis every leaf gains it in front (``(num_cars,)`` and
    ``(num_cars, num_gears)``).

    Two groups are set against the car's published identification and logs
    (the reasons and figures are at the values in `av21`):

    * Lateral tyres: the cornering stiffness at static load, ``B C mu D
      Fz``, matches the slope of BrianN92's identified per-axle Magic
      Formula at its zero-force point (75.1 / 101.8 kN/rad front / rear); the
      load-normalised peak ``D`` stays a racing slick's 1.6, and the shape
      ``C``, ``E`` comes from the AV24 block's MF 5.2 coefficients, which
      keeps the peak slip angle near 8 deg.
    * Drivetrain drag: closed-throttle engine friction and pumping torque,
      ``T_0 + T_1 omega`` through the selected gear, plus a driveline spin
      loss, fitted to the real car's coast-down (about 1.4 m/s^2 at
      10-15 m/s, 1.6 at 15-20 m/s); the full-throttle curve is the published
      brake power and torque, so only the spin loss costs top speed.

    ``benchmarks/vehicle_validation.py`` measures both against those figures.
    """

    # --- mass, geometry, inertia (racing-facts 3.1) ---
    mass: jax.Array  # kg, total with driver-less kit. AWSIM 815.11
    lf: jax.Array  # m, CoG to front axle. AWSIM 1.6785
    lr: jax.Array  # m, CoG to rear axle. AWSIM 1.2933 (wheelbase 2.9718)
    iz: jax.Array  # kg m^2, yaw inertia. BrianN92 / deep-dynamics / TUM 1000
    length: jax.Array  # m, body rectangle length. BrianN92 AV21 block 4.9
    width: jax.Array  # m, body rectangle width. BrianN92 AV21 block 1.8
    wheel_radius: jax.Array  # m, loaded tyre radius. AWSIM 0.3
    cog_height: jax.Array  # m, CoG above ground. BrianN92 AV21/AV24 0.275
    # --- tyres (racing-facts 3.2) ---
    mu: jax.Array  # -, road friction multiplier on every tyre peak. 1.0 nominal
    b_f: jax.Array  # 1/rad, front lateral MF stiffness factor B. 9.3: B C mu D Fz = identified 75 kN/rad
    c_f: jax.Array  # -, front lateral MF shape factor C. AV24 block PCy1 1.36-1.55: 1.45
    d_f: jax.Array  # -, front lateral peak / Fz (load-normalised D). chosen 1.6
    e_f: jax.Array  # -, front lateral MF curvature factor E. AV24 block PEy1 -1.2 to -2.5: -1.5
    b_r: jax.Array  # 1/rad, rear lateral MF B. 9.7: B C mu D Fz = identified 102 kN/rad
    c_r: jax.Array  # -, rear lateral MF C. as the front, 1.45
    d_r: jax.Array  # -, rear lateral peak / Fz. chosen 1.6
    e_r: jax.Array  # -, rear lateral MF E. as the front, -1.5
    d_x: jax.Array  # -, longitudinal friction peak / Fz. BrianN92 MF_Long D 1.7
    # --- aerodynamics (racing-facts 3.3) ---
    cd_a: jax.Array  # m^2, drag coefficient times area. AWSIM 0.8581 (A=1)
    cl_a_front: jax.Array  # m^2, front downforce ClA (positive). AWSIM 0.65
    cl_a_rear: jax.Array  # m^2, rear downforce ClA (positive). AWSIM 1.18
    rho: jax.Array  # kg/m^3, air density. ISA sea level 1.225
    c_roll: jax.Array  # -, rolling resistance / Fz. textbook 0.015
    # --- powertrain (racing-facts 3.4) ---
    max_power_w: jax.Array  # W, engine peak power. Goodwood 450 PS = 336 kW
    max_torque_nm: jax.Array  # N m, engine peak torque. AWSIM 566.91
    redline_rpm: jax.Array  # rpm, engine speed limit. AWSIM 7500
    gear_ratios: jax.Array  # (num_gears,), -, gearbox ratios 1..6. AWSIM
    final_drive: jax.Array  # -, final drive ratio. AWSIM 3.0
    driveline_eff: jax.Array  # -, engine-to-wheel efficiency. AV24 block 0.994
    engine_friction_nm: jax.Array  # N m, closed-throttle engine drag at 0 rpm (intercept). coast-down fit 25
    engine_friction_slope: jax.Array  # N m s/rad, its growth with engine speed. coast-down fit 0.018
    idle_rpm: jax.Array  # rpm, below it the clutch slips and engine drag fades out. chosen 2000
    driveline_drag: jax.Array  # N s/m, driveline spin loss at the wheels per m/s. chosen 1.0
    # --- brakes (racing-facts 3.4, 3.5) ---
    max_brake_force: jax.Array  # N, brake system limit at the contact patches
    brake_bias_front: jax.Array  # -, front share of brake force. AWSIM 0.54
    # --- steering and actuators (racing-facts 3.5) ---
    max_steer: jax.Array  # rad, road-wheel angle limit. AWSIM / AV24 0.279
    max_steer_rate: jax.Array  # rad/s, road-wheel rate limit. chosen 1.0
    steer_tau: jax.Array  # s, steering first-order lag. AWSIM 3 Hz -> 0.05
    accel_tau: jax.Array  # s, longitudinal actuator lag. AWSIM 5 Hz -> 0.05
    # --- numerics ---
    v_blend_low: jax.Array  # m/s, below: pure kinematic bicycle
    v_blend_high: jax.Array  # m/s, above: pure dynamic model

    @property
    def wheelbase(self) -> jax.Array:
        """lf + lr (m)."""
        return self.lf + self.lr


def av21() -> VehicleParams:
    """Default Dallara AV-21 parameters for one car (float32 scalar leaves).

    Returns:
        `VehicleParams` with scalar leaves and ``gear_ratios`` of shape (6,).
    """
    mass = 815.11  # AWSIM
    f32 = lambda v: jnp.asarray(v, jnp.float32)  # noqa: E731
    return VehicleParams(
        mass=f32(mass),
        lf=f32(1.6785),  # AWSIM
        lr=f32(1.2933),  # AWSIM; puts 43.5 % of the weight on the front axle
        iz=f32(1000.0),  # BrianN92, deep-dynamics nominal, TUM; AWSIM says 800
        length=f32(4.9),  # BrianN92 AV21 block (AV24: 4.921 x 1.5815)
        width=f32(1.8),  # BrianN92 AV21 block, wheels included
        wheel_radius=f32(0.3),  # AWSIM; consistent with its gearing figures
        cog_height=f32(0.275),  # BrianN92 AV21/AV24 blocks
        # Road friction: BrianN92 identified 1.0489; we keep 1.0 as the
        # nominal dry track so that Road.mu_scale reads as "grip vs nominal".
        mu=f32(1.0),
        # Lateral tyres: the slope from the identified fit, the peak from
        # racing slicks, the shape between them from the AV24 block.
        # * Slope. BrianN92's single-track fit (m 800 kg, lf 1.7, lr 1.2;
        #   front B 17, C 1.67, D 2651 N, E 0.2, Sh 0.007 rad, Sv 134.7 N;
        #   rear B 17.4, C 1.7, D 3452 N, E -0.08, Sh 0.01 rad, Sv 194.07 N)
        #   has axle stiffness B C D = 75.3 / 102.1 kN/rad; its shifts move
        #   the zero-slip point off the curve's centre, where the slope is
        #   72.6 / 95.1 kN/rad, and the point of zero force (straight
        #   running, alpha = -0.0088 / -0.0119 rad) to 75.1 / 101.8 kN/rad
        #   (jaxrace.vehicle.identified.axle_stiffness). A symmetric tyre
        #   runs straight at zero force, so that slope is the target:
        #   B C mu D Fz at static load (3480 / 4516 N here) gives B C =
        #   13.48 / 14.09 per rad.
        # * Peak. The fit's D over static load is only about 0.8: it comes
        #   from oval laps far below the peak, so it says nothing about the
        #   grip there. Racing slicks peak near 1.5-1.8 (the same source's
        #   longitudinal D is 1.7, TUM's generic single-seater uses 1.7, the
        #   AV24 block's PDy1 is 1.14-1.71); D stays 1.6, about 1.6 g
        #   mechanical grip, and scales with load, downforce included.
        # * Shape. Halving the slope at the same peak pushes the peak slip
        #   angle out: with the fit's C and E (1.672 / 0.183 front) it
        #   would sit at 10.4 deg and the force fall to 62 % by 90 deg.
        #   The AV24 block's MF 5.2 coefficients, the only ones published
        #   for this car family that see the peak, give C (PCy1) 1.36-1.55
        #   and E (PEy1) -1.2 to -2.5: C 1.45, E -1.5 put the peak at
        #   8.0 / 7.7 deg (90 % of it by 4.9 / 4.7 deg) and keep 84 % at
        #   30 deg, 79 % at 90 deg, a racing slick's plateau (TUM's generic
        #   single-seater MF peaks at 6.0 deg; the fit's own curve at
        #   4.6 deg, but at half this peak). The slope then leaves
        #   B = 9.3 / 9.7 per rad. Shifts are dropped so the car is
        #   symmetric.
        b_f=f32(9.3),
        c_f=f32(1.45),
        e_f=f32(-1.5),
        b_r=f32(9.7),
        c_r=f32(1.45),
        e_r=f32(-1.5),
        d_f=f32(1.6),
        d_r=f32(1.6),
        d_x=f32(1.7),  # BrianN92 longitudinal MF D (friction coefficient)
        cd_a=f32(0.8581),  # AWSIM Cd with A = 1 m^2
        cl_a_front=f32(0.65),  # AWSIM Cl front -0.65 (downforce positive here)
        cl_a_rear=f32(1.18),  # AWSIM Cl rear -1.18
        rho=f32(1.225),  # ISA sea level, as used for AWSIM's derived figures
        c_roll=f32(0.015),  # no AV-21 figure published; typical racing tyre
        max_power_w=f32(336.0e3),  # 450 PS (Goodwood); AWSIM says 473 hp
        max_torque_nm=f32(566.91),  # AWSIM
        redline_rpm=f32(7500.0),  # AWSIM
        gear_ratios=f32([2.9167, 1.8750, 1.3809, 1.1154, 0.9600, 0.8889]),
        final_drive=f32(3.0),  # AWSIM, AV24 block
        driveline_eff=f32(0.994),  # AV24 block
        # Engine braking: no AV-21 figure is published, so the closed-
        # throttle friction and pumping torque T_0 + T_1 omega is fitted to
        # the real car's coast-down (a public log of the car at LVMS and on a
        # road course: about 1.4 m/s^2 at 10-15 m/s and 1.6 at 15-20 m/s, in
        # first gear here), with aero, rolling and driveline losses counted:
        # 25 N m + 0.018 N m s/rad, i.e. 31-39 N m from 3000 to 7500 rpm, a
        # friction mean effective pressure (4 pi T / V_d, V_d = 2.0 l) of
        # 193 kPa at 3000 rpm and 246 kPa at 7500 rpm, the order of rubbing
        # friction plus closed-throttle pumping in a spark-ignition engine.
        engine_friction_nm=f32(25.0),
        engine_friction_slope=f32(0.018),
        # Idle: chosen (no AV-21 figure). 2000 rpm is 7.2 m/s in first gear,
        # below the speeds the coast-down figures cover.
        idle_rpm=f32(2000.0),
        # Driveline spin loss (gearbox churning, bearings, spool): chosen
        # small, no AV-21 figure. 1 N per m/s is 0.02 m/s^2 of the coast-down
        # at 15 m/s and 7 kW (2 % of peak power) at 84 m/s, which costs the
        # flat-out top speed under 1 % (benchmarks/vehicle_validation.py).
        driveline_drag=f32(1.0),
        # BrianN92's decel limit 13.26 m/s^2 at this mass, as a force so a
        # heavier car brakes less. Close to the tyres' own limit at low speed.
        max_brake_force=f32(13.26 * mass),
        brake_bias_front=f32(0.54),  # AWSIM
        max_steer=f32(0.279),  # AWSIM, AV24 block: 240 deg motor / 15
        # Rate: AWSIM's motor figure (500 deg/s / 15 = 0.58 rad/s) is the
        # IAC oval setting. A road-course chicane at 40-50 m/s asks about
        # 0.4-0.7 rad/s at the road wheel, and catching a slide more, so
        # 0.58 would leave no margin. 1.0 rad/s keeps lock-to-lock at about
        # 0.56 s, below the AV24 block's loose 3.2 rad/s.
        max_steer_rate=f32(1.0),
        # AWSIM: 3 Hz bandwidth (tau = 1 / (2 pi 3) = 0.053 s) plus 0.04 s
        # pure delay; the delay is left to the driver's reaction model.
        steer_tau=f32(0.05),
        # AWSIM brake: 5 Hz and 0.04 s delay (tau about 0.03 s); engine
        # response is slower, 0.05 s covers both.
        accel_tau=f32(0.05),
        # Kinematic blend band: at low speed the tyre model is stiff (yaw
        # eigenvalue about -380 / vx 1/s) and explicit integration at 10 ms
        # is unstable below about 2 m/s; the band keeps the dynamic model
        # out until 3 m/s and fully in from 6 m/s (see dynamics).
        v_blend_low=f32(3.0),
        v_blend_high=f32(6.0),
    )


def _num_gears(params: VehicleParams) -> int:
    return params.gear_ratios.shape[-1]


def broadcast(params: VehicleParams, num_cars: int) -> VehicleParams:
    """Give every leaf a leading car axis of length ``num_cars``.

    Args:
        params: one car's parameters (scalar leaves, gear_ratios (G,)).
        num_cars: number of cars, a positive Python int.

    Returns:
        `VehicleParams` with leaves of shape ``(num_cars,)`` (gear_ratios
        ``(num_cars, G)``), all cars equal.
    """
    if not isinstance(num_cars, int) or isinstance(num_cars, bool) or num_cars < 1:
        raise ValueError(f"num_cars must be a positive int, got {num_cars!r}")
    if params.mass.ndim != 0:
        raise ValueError(
            f"broadcast expects one car's parameters (scalar mass), got mass of "
            f"shape {params.mass.shape}"
        )
    return jax.tree.map(
        lambda leaf: jnp.broadcast_to(
            jnp.asarray(leaf, jnp.float32), (num_cars,) + jnp.shape(leaf)
        ),
        params,
    )


# Fields jittered by `randomize`: physical figures that differ between real
# cars or are uncertain; geometry, gearing and numerics stay fixed.
RANDOMIZED_FIELDS = (
    "mass",
    "iz",
    "cog_height",
    "mu",
    "d_f",
    "d_r",
    "d_x",
    "b_f",
    "b_r",
    "cd_a",
    "cl_a_front",
    "cl_a_rear",
    "c_roll",
    "max_power_w",
    "max_torque_nm",
    "max_brake_force",
    "steer_tau",
    "accel_tau",
)


def randomize(key: jax.Array, params: VehicleParams, scale) -> VehicleParams:
    """Multiplicative uniform jitter of the `RANDOMIZED_FIELDS`.

    Each selected leaf is multiplied elementwise by ``U(1 - scale, 1 + scale)``
    (independent draws per field and per car); shapes are unchanged, so
    broadcast first to make cars differ.

    Args:
        key: PRNG key.
        params: parameters, any leading car axis.
        scale: relative half-width, scalar in [0, 1) (e.g. 0.05 for +-5 %).

    Returns:
        `VehicleParams` of the same shapes and dtype.
    """
    if isinstance(scale, (int, float)) and not 0.0 <= scale < 1.0:
        raise ValueError(f"scale must lie in [0, 1), got {scale!r}")
    scale = jnp.asarray(scale, jnp.float32)
    keys = jr.split(key, len(RANDOMIZED_FIELDS))
    updates = {}
    for k, name in zip(keys, RANDOMIZED_FIELDS):
        leaf = getattr(params, name)
        u = jr.uniform(k, jnp.shape(leaf), jnp.float32, -1.0, 1.0)
        updates[name] = (leaf * (1.0 + scale * u)).astype(jnp.float32)
    return params.replace(**updates)


# Host-side validity ranges: (field, low, high), inclusive. The upper bounds
# on max_steer and c_f/c_r are where dynamics.py's polynomials stay valid.
_RANGES = (
    ("mass", 1.0, 1e5),
    ("lf", 1e-2, 10.0),
    ("lr", 1e-2, 10.0),
    ("iz", 1.0, 1e6),
    ("length", 0.1, 30.0),
    ("width", 0.1, 10.0),
    ("wheel_radius", 0.05, 2.0),
    ("cog_height", 0.0, 3.0),
    ("mu", 0.0, 5.0),
    ("b_f", 0.0, 100.0),
    ("c_f", 0.0, 3.0),
    ("d_f", 0.0, 5.0),
    ("e_f", -10.0, 1.0),
    ("b_r", 0.0, 100.0),
    ("c_r", 0.0, 3.0),
    ("d_r", 0.0, 5.0),
    ("e_r", -10.0, 1.0),
    ("d_x", 0.0, 5.0),
    ("cd_a", 0.0, 10.0),
    ("cl_a_front", -10.0, 20.0),
    ("cl_a_rear", -10.0, 20.0),
    ("rho", 0.0, 5.0),
    ("c_roll", 0.0, 0.5),
    ("max_power_w", 0.0, 1e8),
    ("max_torque_nm", 0.0, 1e5),
    ("redline_rpm", 100.0, 1e5),
    ("gear_ratios", 1e-3, 100.0),
    ("final_drive", 1e-3, 100.0),
    ("driveline_eff", 1e-3, 1.0),  # engine braking divides by it
    ("engine_friction_nm", 0.0, 1e4),
    ("engine_friction_slope", 0.0, 100.0),
    ("idle_rpm", 1.0, 1e5),
    ("driveline_drag", 0.0, 1e4),
    ("max_brake_force", 0.0, 1e7),
    ("brake_bias_front", 0.0, 1.0),
    ("max_steer", 1e-3, 0.78),
    ("max_steer_rate", 1e-3, 100.0),
    ("steer_tau", 1e-3, 10.0),
    ("accel_tau", 1e-3, 10.0),
    ("v_blend_low", 0.5, 50.0),
    ("v_blend_high", 0.5, 100.0),
)


def check_params(params: VehicleParams) -> VehicleParams:
    """Validate parameters on the host; raise ValueError naming the bad field.

    Call it where parameters enter (race set-up, CLI), not inside jit.

    Returns:
        ``params`` unchanged, so it can wrap an expression.
    """
    for name, low, high in _RANGES:
        value = np.asarray(getattr(params, name))
        if not np.all(np.isfinite(value)):
            raise ValueError(f"VehicleParams.{name} must be finite, got {value}")
        if np.any(value < low) or np.any(value > high):
            raise ValueError(
                f"VehicleParams.{name} must lie in [{low}, {high}], got "
                f"min {value.min()} max {value.max()}"
            )
    if np.any(np.asarray(params.v_blend_high) <= np.asarray(params.v_blend_low)):
        raise ValueError("VehicleParams.v_blend_high must exceed v_blend_low")
    shape = np.shape(params.mass)
    for f in dataclasses.fields(params):
        leaf_shape = np.shape(getattr(params, f.name))
        want = shape + ((params.gear_ratios.shape[-1],) if f.name == "gear_ratios" else ())
        if leaf_shape != want:
            raise ValueError(
                f"VehicleParams.{f.name} has shape {leaf_shape}, expected {want} "
                f"(every leaf shares the car axis of mass, {shape})"
            )
    return params


def aero_forces(params: VehicleParams, vx, drag_scale=1.0, downforce_scale=1.0):
    """Aero drag and per-axle downforce (N) at forward speed ``vx`` (m/s).

    ``F_drag = 0.5 rho CdA vx^2 drag_scale``;
    ``F_down_{f,r} = 0.5 rho ClA_{f,r} vx^2 downforce_scale``.
    """
    q = 0.5 * params.rho * vx * vx
    return (
        q * params.cd_a * drag_scale,
        q * params.cl_a_front * downforce_scale,
        q * params.cl_a_rear * downforce_scale,
    )


def _engine_forces(params: VehicleParams, vx):
    """Full-throttle force and closed-throttle engine drag at the wheels (N, N).

    One pass over the gears for both, so the dynamics reads each gear's
    engine speed and rev-limiter fade once. See `drive_force_limit` and
    `engine_brake_force` for the laws.
    """
    eta = params.driveline_eff
    wheel_to_engine = params.final_drive / params.wheel_radius  # (rad/s)/(m/s)
    omega_red = params.redline_rpm * RPM_TO_RAD_S
    band = REV_LIMITER_BAND_RPM * RPM_TO_RAD_S
    # P / vx is unbounded at standstill; double-where keeps the division off
    # vx <= 0 so neither the value nor its gradient becomes inf/NaN.
    moving = vx > 1e-3
    f_power = jnp.where(moving, params.max_power_w * eta / jnp.where(moving, vx, 1.0), 1e9)
    best = jnp.zeros_like(vx * eta)
    # Engine drag in the selected gear: the gear weights w_i move from gear i
    # to gear i + 1 across gear i's rev-limiter band, so the drag is a
    # continuous function of speed; sum_i w_i k_i and sum_i w_i k_i^2 (k_i
    # the gear's wheel-to-engine ratio) carry it through the loop.
    remaining = jnp.ones_like(best)
    k1 = jnp.zeros_like(best)
    k2 = jnp.zeros_like(best)
    num_gears = _num_gears(params)
    for i in range(num_gears):  # static unroll: stays one fused loop
        k = params.gear_ratios[..., i] * wheel_to_engine
        f_torque = params.max_torque_nm * k * eta
        fade = jnp.clip((omega_red - vx * k) / band, 0.0, 1.0)
        best = jnp.maximum(best, fade * jnp.minimum(f_torque, f_power))
        w = remaining * fade if i < num_gears - 1 else remaining  # past the top gear's limiter: still in it
        k1 = k1 + w * k
        k2 = k2 + w * (k * k)
        remaining = remaining - w
    # T_f(omega) k / eta with omega = k vx: engine torque reflected to the
    # wheels, divided by eta because the power now flows from the wheels back.
    t = jnp.clip(vx * k1 / (params.idle_rpm * RPM_TO_RAD_S), 0.0, 1.0)
    clutch = t * t * (3.0 - 2.0 * t)
    f_brake = clutch * (params.engine_friction_nm * k1 + params.engine_friction_slope * vx * k2) / eta
    return best, f_brake


def engine_brake_force(params: VehicleParams, vx):
    """Closed-throttle drag of the engine at the rear wheels at ``vx`` (N, >= 0).

    The friction and pumping torque of a closed-throttle engine grows with
    its speed, ``T_f(omega) = T_0 + T_1 omega`` (`engine_friction_nm`,
    `engine_friction_slope`), and reaches the wheels through the selected
    gear: ``F = T_f(omega_i) k_i / eta`` with ``omega_i = k_i vx`` and ``k_i =
    G_i G_fd / r_w``. The selected gear is the one `drive_force_limit`
    drives in, the lowest gear still below its rev limiter; across a gear's
    limiter band the drag blends linearly into the next gear's. Below
    `idle_rpm` of engine speed the clutch slips: the drag fades out with a
    smoothstep in engine speed, so it is zero at standstill.

    Args:
        params: one car's parameters (or broadcastable leaves).
        vx: forward speed (m/s), >= 0.

    Returns:
        Force (N), same shape as ``vx``.
    """
    return _engine_forces(params, vx)[1]


def drivetrain_drag_force(params: VehicleParams, vx):
    """Everything the drivetrain takes from the rear wheels with the throttle closed (N, >= 0).

    ``F_dt = engine_brake_force(vx) + c_dl vx``: engine drag in gear plus the
    driveline's spin loss (`driveline_drag`, bearings and gear churning),
    which acts whatever the throttle does.
    """
    return engine_brake_force(params, vx) + params.driveline_drag * vx


def drive_force_limit(params: VehicleParams, vx):
    """Largest useful drive request at ``vx`` (N): full throttle.

    The request ``m ax`` (ax > 0) is the combustion force at the wheels; the
    engine's own drag comes off it (`engine_brake_force`, what a closed
    throttle leaves) and so does the driveline loss, so the net drive at
    the rear tyres is ``min(m ax, F_max) - drivetrain_drag_force(vx)``. The
    limit is ``F_max = F_eng(vx) + engine_brake_force(vx)``, where
    ``F_eng`` is the published full-throttle curve at the wheels (brake
    torque and power are measured net of engine friction): automatic best
    gear, for each gear ``i`` ``min(T_max G_i G_fd eta / r_w, P_max eta /
    vx)`` (flat torque up to the power corner, then flat power), faded to
    zero over the last `REV_LIMITER_BAND_RPM` below redline; the best gear
    is the largest of these. Flat out, the net is therefore ``F_eng(vx) -
    c_dl vx``: only the driveline loss costs top speed.

    Args:
        params: one car's parameters (or broadcastable leaves).
        vx: forward speed (m/s), >= 0.

    Returns:
        Force (N), same shape as ``vx``.
    """
    f_eng, f_brake = _engine_forces(params, vx)
    return f_eng + f_brake


def rear_traction_limit(params: VehicleParams, fz_r0, mu_x):
    """Rear drive force the tyres allow, load transfer included (N).

    With ``Fz_r = Fz_r0 + F h / L`` and ``F <= mu_x Fz_r``:
    ``F_max = mu_x Fz_r0 / (1 - mu_x h / L)``.
    """
    ratio = jnp.minimum(mu_x * params.cog_height / params.wheelbase, MAX_TRANSFER_RATIO)
    return mu_x * fz_r0 / (1.0 - ratio)


def cornering_stiffness(params: VehicleParams, v=0.0):
    """Front and rear axle cornering stiffness (N/rad) of the car running steadily at ``v`` on a flat road.

    ``C_alpha = B C (mu D) Fz`` (slope of the Magic Formula at zero slip)
    at the axle loads of steady running: the static weight ``m g lr / L``,
    ``m g lf / L``, plus each axle's downforce ``0.5 rho ClA v^2``, shifted
    rearward by ``F h / L`` where ``F`` is the rear tyres' drive force that
    holds the speed against aero drag and rolling resistance. The tyres'
    load-normalised peak scales with that load. ``v = 0`` (the default) is
    the static load.

    Args:
        params: one car's parameters (or leaves broadcastable with ``v``).
        v: speed (m/s), any shape.

    Returns:
        ``(cf, cr)``, each of the broadcast shape of ``params.mass`` and ``v``.
    """
    v = jnp.asarray(v, jnp.float32)
    wheelbase = params.wheelbase
    drag, down_f, down_r = aero_forces(params, v)
    weight = params.mass * GRAVITY
    # A standing car needs no drive force (rolling resistance acts only while rolling).
    drive = jnp.where(v > 0.0, drag + params.c_roll * (weight + down_f + down_r), 0.0)
    transfer = drive * params.cog_height / wheelbase
    fz_f = weight * params.lr / wheelbase + down_f - transfer
    fz_r = weight * params.lf / wheelbase + down_r + transfer
    cf = params.b_f * params.c_f * params.mu * params.d_f * fz_f
    cr = params.b_r * params.c_r * params.mu * params.d_r * fz_r
    return cf, cr


def ggv_limits(params: VehicleParams, v, mu_scale=1.0):
    """Acceleration limits at speed ``v`` on a flat road (m/s^2, all >= 0).

    The same force laws as `jaxrace.vehicle.dynamics`, in steady state:

    * ``ax_drive_max = min(F_max(v), mu_x Fz_r0 / (1 - mu_x h / L) + F_dt(v)) / m``:
      the full-throttle request of `drive_force_limit` (best gear, power,
      torque, rev limit) or the request that saturates rear traction with
      load transfer (``F_dt`` the `drivetrain_drag_force` the rear wheels
      give up first);
    * ``ax_brake_max``: deceleration magnitude of the brakes alone, the brake
      force split by the front bias, the rear axle also carrying ``F_dt``,
      each axle capped by its grip ``mu_x Fz`` (load transfer from the
      braking force itself), less ``F_dt`` (it is in ``resistance_accel``);
      below zero only where rear grip cannot carry even ``F_dt``;
    * ``ay_max = min(mu D_f Fz_f L / lr, mu D_r Fz_r L / lf) / m``: the axle
      that saturates first when the lateral force is shared as yaw balance
      requires (``F_f lf = F_r lr``);

    with ``Fz`` the static axle loads plus aero downforce at ``v`` and
    ``mu_x = mu mu_scale d_x``. Aero drag, rolling resistance and the
    drivetrain drag are NOT subtracted: these are limits on the request, and
    the net forward acceleration is ``ax - resistance_accel(v)``.
    The model's combined limit is a friction ellipse per axle, so
    ``(ax / ax_max)^2 + (ay / ay_max)^2 <= 1`` is the planner's envelope.

    Args:
        params: one car's parameters (or leaves broadcastable with ``v``).
        v: speed (m/s), any shape.
        mu_scale: friction multiplier (Road.mu_scale).

    Returns:
        ``(ax_drive_max, ax_brake_max, ay_max)``, each of the shape of ``v``.
    """
    v = jnp.maximum(jnp.asarray(v, jnp.float32), 0.0)
    mu_scale = jnp.asarray(mu_scale, jnp.float32)
    m = params.mass
    wheelbase = params.wheelbase
    _, df_f, df_r = aero_forces(params, v)
    fz_f = m * GRAVITY * params.lr / wheelbase + df_f
    fz_r = m * GRAVITY * params.lf / wheelbase + df_r
    mu_x = params.mu * mu_scale * params.d_x
    k = params.cog_height / wheelbase

    # Requests, as the dynamics reads them: the drivetrain drag comes off the
    # rear wheels first, so the drive request that saturates rear traction is
    # the traction limit plus that drag.
    f_dt = drivetrain_drag_force(params, v)
    f_drive = jnp.minimum(drive_force_limit(params, v), rear_traction_limit(params, fz_r, mu_x) + f_dt)

    # Brakes, as the dynamics computes them: transfer from the brake force
    # plus the drivetrain drag, capped by total grip, then each axle clipped
    # to its own grip (the drivetrain drag rides on the rear axle). The
    # drag is then taken back out, since resistance_accel counts it.
    bias = params.brake_bias_front
    f_b = params.max_brake_force
    f_lt = jnp.minimum(f_b + f_dt, mu_x * (fz_f + fz_r))
    fz_fb = fz_f + f_lt * k
    fz_rb = jnp.maximum(fz_r - f_lt * k, 0.0)
    f_brake = jnp.minimum(bias * f_b, mu_x * fz_fb) + jnp.minimum(
        (1.0 - bias) * f_b + f_dt, mu_x * fz_rb
    ) - f_dt

    mu_l = params.mu * mu_scale
    ay = jnp.minimum(
        mu_l * params.d_f * fz_f * wheelbase / params.lr,
        mu_l * params.d_r * fz_r * wheelbase / params.lf,
    )
    return f_drive / m, f_brake / m, ay / m


def resistance_accel(params: VehicleParams, v, drag_scale=1.0):
    """Coast-down deceleration at ``v`` (m/s^2): throttle closed, in gear, flat road.

    ``(0.5 rho CdA v^2 drag_scale + c_roll (m g + F_down) + F_dt(v)) / m``
    with ``F_dt`` the `drivetrain_drag_force` (engine drag in the selected
    gear plus the driveline loss); what `ggv_limits` leaves out. A zero
    request gives exactly this deceleration, and a request ``a +
    resistance_accel(v)`` gives a net acceleration ``a`` while no limit
    binds (the rear tyres' grip, the brakes', the engine's).
    """
    v = jnp.asarray(v, jnp.float32)
    drag, df_f, df_r = aero_forces(params, v, drag_scale)
    resist = drag + params.c_roll * (params.mass * GRAVITY + df_f + df_r)
    return (resist + drivetrain_drag_force(params, v)) / params.mass


def ggv_from_vehicle(params=None) -> GGVLimits:
    """Point-mass g-g-v limits of one car (AV-21 defaults when ``params`` is None).

    The lateral friction is the weaker axle's load-normalised peak
    (mu * min(d_f, d_r)), and the downforce is what the axle that saturates
    first sees when the lateral force is shared as yaw balance requires
    (min(ClA_f L / lr, ClA_r L / lf)): the AV-21 carries 36 % of its
    downforce but 44 % of its weight on the front, so the front axle limits
    high-speed cornering; rolling resistance is folded into the drag (its
    downforce part, c_roll * 0.5 rho ClA v^2) and into the power (its weight
    part, c_roll m g at top speed); power is at the wheels (times the driveline
    efficiency); the driveline's spin loss is the linear drag; the engine's
    closed-throttle drag in gear (`engine_brake_force`) enters the braking
    pass as the power P_eb that best fits it as P_eb / v (least squares over
    20 m/s to the top speed: in each gear the drag grows with engine speed
    while the gear ratio falls, so v F_eb stays within about 30 % of P_eb);
    the top speed is the rev limit in top gear; the low-speed drive limit
    and the brake limit come from the same force laws as the dynamics
    (`ggv_limits`, less the drivetrain drag it counts in the request).
    """
    p = av21() if params is None else params
    f = lambda v: float(np.asarray(v))  # noqa: E731
    top_gear = f(np.asarray(p.gear_ratios)[-1])
    v_rev = f(p.redline_rpm) * 2 * math.pi / 60 * f(p.wheel_radius) / (top_gear * f(p.final_drive))
    speeds = np.concatenate([[1.0], np.arange(20.0, v_rev, 0.5)])

    @jax.jit  # one compile, not one per op
    def curves(v):
        return ggv_limits(p, v)[0] - drivetrain_drag_force(p, v) / p.mass, engine_brake_force(p, v)

    drive, f_eb = (np.asarray(a, np.float64) for a in curves(jnp.asarray(speeds, jnp.float32)))
    v = speeds[1:]
    engine_brake_power = float(np.sum(f_eb[1:] / v) / np.sum(1.0 / v**2))
    wheelbase = f(p.lf) + f(p.lr)
    return GGVLimits(
        mass=f(p.mass), g=GRAVITY, mu=f(p.mu) * min(f(p.d_f), f(p.d_r)),
        drag_coeff=0.5 * f(p.rho) * (f(p.cd_a) + f(p.c_roll) * (f(p.cl_a_front) + f(p.cl_a_rear))),
        downforce_coeff=0.5 * f(p.rho) * min(f(p.cl_a_front) * wheelbase / f(p.lr),
                                             f(p.cl_a_rear) * wheelbase / f(p.lf)),
        power_w=f(p.max_power_w) * f(p.driveline_eff) - f(p.c_roll) * f(p.mass) * GRAVITY * v_rev,
        max_drive_accel=float(drive[0]),
        max_brake_accel=f(p.max_brake_force) / f(p.mass), v_max=v_rev, p=2.0,
        drag_linear=f(p.driveline_drag), engine_brake_power_w=engine_brake_power)

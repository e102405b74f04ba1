"""Race line and speed profile for a :class:`~jaxrace.track.track.Track`.

Glue between the track and the host-side solvers: the minimum-curvature
offsets (:mod:`jaxrace.track.raceline`) are computed on the resampled centre
line along the track's own normals, keeping the car's half width plus
``RACELINE_MARGIN_M`` from each edge, then the speed profile
(:mod:`jaxrace.track.speed`) runs over the race line's own curvature with the
vehicle's g-g-v limits (:func:`ggv_from_vehicle`) and the track's banking.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from jaxrace.track.raceline import closed_curvature, min_curvature_offsets, race_line_xy
from jaxrace.track.speed import GGVLimits, speed_profile
from jaxrace.track.track import Track

RACELINE_MARGIN_M = 1.0  # kept between the car's side and the track edge (walls are hard)
GRAVITY = 9.81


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
    efficiency); the top speed is the rev limit in top gear; the low-speed
    drive limit and the brake limit come from the same force laws as the
    dynamics (:func:`jaxrace.vehicle.params.ggv_limits`).
    """
    from jaxrace.vehicle.params import av21, ggv_limits

    p = av21() if params is None else params
    f = lambda v: float(np.asarray(v))  # noqa: E731
    drive0, _, _ = jax.jit(ggv_limits)(p, 1.0)  # (one compile, not one per op)
    wheelbase = f(p.lf) + f(p.lr)
    top_gear = f(np.asarray(p.gear_ratios)[-1])
    v_rev = f(p.redline_rpm) * 2 * math.pi / 60 * f(p.wheel_radius) / (top_gear * f(p.final_drive))
    return GGVLimits(
        mass=f(p.mass), g=GRAVITY, mu=f(p.mu) * min(f(p.d_f), f(p.d_r)),
        drag_coeff=0.5 * f(p.rho) * (f(p.cd_a) + f(p.c_roll) * (f(p.cl_a_front) + f(p.cl_a_rear))),
        downforce_coeff=0.5 * f(p.rho) * min(f(p.cl_a_front) * wheelbase / f(p.lr),
                                             f(p.cl_a_rear) * wheelbase / f(p.lf)),
        power_w=f(p.max_power_w) * f(p.driveline_eff) - f(p.c_roll) * f(p.mass) * GRAVITY * v_rev,
        max_drive_accel=f(drive0),
        max_brake_accel=f(p.max_brake_force) / f(p.mass), v_max=v_rev, p=2.0)


def with_raceline(track: Track, vehicle=None, margin: float = RACELINE_MARGIN_M) -> Track:
    """Returns the track with ``raceline_ey``, ``raceline_v`` and ``raceline_ax`` filled in."""
    from jaxrace.vehicle.params import av21

    vehicle = av21() if vehicle is None else vehicle
    limits = ggv_from_vehicle(vehicle)
    half_width = float(np.asarray(vehicle.width)) / 2
    xy = np.asarray(track.xy, np.float64)
    heading = np.asarray(track.heading, np.float64)
    normals = np.stack([-np.sin(heading), np.cos(heading)], axis=1)
    result = min_curvature_offsets(xy, np.asarray(track.w_left, np.float64),
                                   np.asarray(track.w_right, np.float64), half_width, margin,
                                   normals=normals)
    ey = np.asarray(result.ey, np.float64)
    kappa, ds = closed_curvature(race_line_xy(xy, ey, normals))
    profile = speed_profile(kappa, ds, limits, bank=np.asarray(track.bank, np.float64))
    return track.replace(
        raceline_ey=jnp.asarray(ey, jnp.float32),
        raceline_v=jnp.asarray(profile.v, jnp.float32),
        raceline_ax=jnp.asarray(profile.ax, jnp.float32),
    )

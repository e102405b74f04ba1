"""Plain NumPy (float64) reference of the vehicle model and its integrator.

The same equations as `jaxrace.vehicle.dynamics` (see its docstring), written
the obvious way with numpy's own ``arctan`` / ``sin`` / ``cos`` and no tricks,
so that tests can check the fast JAX model against it and benchmarks can
compare their speed. Nothing here is jitted or traced.

Layouts (field order of `CarState`, `Controls`, `Road`):

* state: ``[x, y, yaw, vx, vy, r, steer, ax]``, shape ``(8,)`` or ``(N, 8)``;
* controls: ``[steer, accel]``, shape ``(2,)`` or ``(N, 2)``;
* road: ``[bank, epsi, mu_scale, drag_scale, downforce_scale]``, shape
  ``(5,)`` or ``(N, 5)``, or a `Road`, or None for a flat road;
* params: a `VehicleParams`, or a dict of its fields; leaves scalar or
  ``(N,)`` (``gear_ratios`` ``(G,)`` or ``(N, G)``).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from jaxrace.vehicle.dynamics import DEFAULT_SCHEME, DEFAULT_SUBSTEPS  # the defaults only
from jaxrace.vehicle.params import (
    GRAVITY,
    MAX_TRANSFER_RATIO,
    REV_LIMITER_BAND_RPM,
    RPM_TO_RAD_S,
    VehicleParams,
)

STATE_FIELDS = ("x", "y", "yaw", "vx", "vy", "r", "steer", "ax")
ROAD_FIELDS = ("bank", "epsi", "mu_scale", "drag_scale", "downforce_scale")
FLAT_ROAD = np.array([0.0, 0.0, 1.0, 1.0, 1.0])

# Same constants as dynamics.py (kept literal here on purpose: a reference
# that imported them could not catch a changed constant).
ACCEL_CMD_LIMIT = 50.0
VX_FLOOR = 0.5
KIN_TAU = 0.1
FZ_MIN_FRAC = 0.01


def params_to_numpy(params) -> dict:
    """A dict of float64 numpy arrays from a `VehicleParams` or a dict."""
    if isinstance(params, VehicleParams):
        items = {f.name: getattr(params, f.name) for f in dataclasses.fields(params)}
    elif isinstance(params, dict):
        items = params
    else:
        raise TypeError(f"params must be VehicleParams or dict, got {type(params).__name__}")
    return {k: np.asarray(v, np.float64) for k, v in items.items()}


def _road_array(road) -> np.ndarray:
    if road is None:
        return FLAT_ROAD
    if hasattr(road, "bank"):
        return np.stack([np.asarray(getattr(road, k), np.float64) for k in ROAD_FIELDS], -1)
    return np.asarray(road, np.float64)


def full_throttle_force(p: dict, vx):
    """Published engine curve at the wheels, best gear (N); see params.drive_force_limit."""
    vx = np.asarray(vx, np.float64)
    eta = p["driveline_eff"]
    k = p["final_drive"] / p["wheel_radius"]
    omega_red = p["redline_rpm"] * RPM_TO_RAD_S
    band = REV_LIMITER_BAND_RPM * RPM_TO_RAD_S
    with np.errstate(divide="ignore"):
        f_power = np.where(vx > 1e-3, p["max_power_w"] * eta / np.maximum(vx, 1e-3), 1e9)
    gears = p["gear_ratios"]
    best = np.zeros(np.broadcast(vx, eta).shape)
    for i in range(gears.shape[-1]):
        g = gears[..., i]
        f_torque = p["max_torque_nm"] * g * k * eta
        fade = np.clip((omega_red - vx * g * k) / band, 0.0, 1.0)
        best = np.maximum(best, fade * np.minimum(f_torque, f_power))
    return best


def engine_brake_force(p: dict, vx):
    """Closed-throttle engine drag at the wheels (N); see params.engine_brake_force.

    Written per gear: gear i is engaged while the lower gears are past their
    rev limiters, ``share_i = fade_i * prod_{j < i} (1 - fade_j)`` (the top
    gear takes whatever share is left), and each engaged gear contributes its
    engine's friction torque at its own engine speed, reflected to the wheels.
    """
    vx = np.asarray(vx, np.float64)
    ratio = p["final_drive"] / p["wheel_radius"]
    omega_red = p["redline_rpm"] * RPM_TO_RAD_S
    band = REV_LIMITER_BAND_RPM * RPM_TO_RAD_S
    gears = p["gear_ratios"]
    n = gears.shape[-1]
    shape = np.broadcast(vx, p["driveline_eff"]).shape
    below = np.ones(shape)  # product of (1 - fade) over the lower gears
    force = np.zeros(shape)
    omega_sel = np.zeros(shape)  # engine speed of the selected gear (share-weighted)
    for i in range(n):
        k = gears[..., i] * ratio
        omega = vx * k
        fade = np.clip((omega_red - omega) / band, 0.0, 1.0)
        share = below * fade if i < n - 1 else below
        torque = p["engine_friction_nm"] + p["engine_friction_slope"] * omega
        force = force + share * torque * k / p["driveline_eff"]
        omega_sel = omega_sel + share * omega
        below = below * (1.0 - fade)
    t = np.clip(omega_sel / (p["idle_rpm"] * RPM_TO_RAD_S), 0.0, 1.0)
    return force * (3.0 * t**2 - 2.0 * t**3)


def drive_force_limit(p: dict, vx):
    """Largest drive request (N): full throttle plus the engine drag it cancels first."""
    return full_throttle_force(p, vx) + engine_brake_force(p, vx)


def drivetrain_drag_force(p: dict, vx):
    """Engine drag in gear plus the driveline's spin loss (N)."""
    return engine_brake_force(p, vx) + p["driveline_drag"] * np.asarray(vx, np.float64)


def magic_formula(alpha, b, c, e):
    ba = b * alpha
    return np.sin(c * np.arctan(ba - e * (ba - np.arctan(ba))))


def derivatives(p: dict, s: np.ndarray, u: np.ndarray, road: np.ndarray) -> np.ndarray:
    """Time derivative of the state, float64, shapes as in the module docstring."""
    x, y, yaw, vx, vy, r, delta, ax = (s[..., i] for i in range(8))
    steer_cmd, accel_cmd = u[..., 0], u[..., 1]
    bank, epsi, mu_scale, drag_scale, downforce_scale = (road[..., i] for i in range(5))
    m, lf, lr, iz = p["mass"], p["lf"], p["lr"], p["iz"]
    wheelbase = lf + lr

    steer_dot = np.clip(
        (np.clip(steer_cmd, -p["max_steer"], p["max_steer"]) - delta) / p["steer_tau"],
        -p["max_steer_rate"],
        p["max_steer_rate"],
    )
    ax_dot = (np.clip(accel_cmd, -ACCEL_CMD_LIMIT, ACCEL_CMD_LIMIT) - ax) / p["accel_tau"]

    g_x = GRAVITY * np.sin(bank) * np.sin(epsi)
    g_y = GRAVITY * np.sin(bank) * np.cos(epsi)

    q = 0.5 * p["rho"] * vx**2
    f_drag = q * p["cd_a"] * drag_scale
    down_f = q * p["cl_a_front"] * downforce_scale
    down_r = q * p["cl_a_rear"] * downforce_scale

    a_n = r * (vx * np.cos(epsi) - vy * np.sin(epsi))
    w_n = np.maximum(m * (GRAVITY * np.cos(bank) + a_n * np.tan(bank)), FZ_MIN_FRAC * m * GRAVITY)
    fz0_f = w_n * lr / wheelbase + down_f
    fz0_r = w_n * lf / wheelbase + down_r
    mu_road = p["mu"] * mu_scale
    mu_x = mu_road * p["d_x"]

    f_req = m * ax
    f_drive = np.minimum(np.maximum(f_req, 0.0), drive_force_limit(p, vx))
    f_brake = np.minimum(np.maximum(-f_req, 0.0), p["max_brake_force"])

    f_dt = drivetrain_drag_force(p, vx)  # on the rear wheels, whatever the request

    ratio = np.minimum(mu_x * p["cog_height"] / wheelbase, MAX_TRANSFER_RATIO)
    rear_traction = mu_x * fz0_r / (1.0 - ratio)
    f_lt = np.clip(f_drive - f_dt - f_brake, -mu_x * (fz0_f + fz0_r), rear_traction)
    dfz = f_lt * p["cog_height"] / wheelbase
    fz_min = 0.5 * FZ_MIN_FRAC * m * GRAVITY
    fz_f = np.maximum(fz0_f - dfz, fz_min)
    fz_r = np.maximum(fz0_r + dfz, fz_min)

    bias = p["brake_bias_front"]
    fx_f_req = -np.minimum(bias * f_brake, mu_x * fz_f)
    fx_r_req = np.clip(f_drive - f_dt - (1.0 - bias) * f_brake, -mu_x * fz_r, mu_x * fz_r)

    vx_s = np.maximum(vx, VX_FLOOR)
    alpha_f = delta - np.arctan((vy + lf * r) / vx_s)
    alpha_r = -np.arctan((vy - lr * r) / vx_s)
    mf_f = magic_formula(alpha_f, p["b_f"], p["c_f"], p["e_f"])
    mf_r = magic_formula(alpha_r, p["b_r"], p["c_r"], p["e_r"])

    # Friction ellipse: shrink (Fx, Fy) onto it when the pair lies outside.
    s_f = (fx_f_req / np.maximum(mu_x * fz_f, 1e-3)) ** 2 + mf_f**2
    s_r = (fx_r_req / np.maximum(mu_x * fz_r, 1e-3)) ** 2 + mf_r**2
    scale_f = 1.0 / np.sqrt(np.maximum(s_f, 1.0))
    scale_r = 1.0 / np.sqrt(np.maximum(s_r, 1.0))
    fx_f = fx_f_req * scale_f
    fx_r = fx_r_req * scale_r
    fy_f = mu_road * p["d_f"] * fz_f * mf_f * scale_f
    fy_r = mu_road * p["d_r"] * fz_r * mf_r * scale_r

    f_resist = f_drag + p["c_roll"] * (fz_f + fz_r)

    cd, sd = np.cos(delta), np.sin(delta)
    vx_dot_dyn = (fx_r + fx_f * cd - fy_f * sd - f_resist) / m + vy * r + g_x
    vy_dot_dyn = (fy_r + fy_f * cd + fx_f * sd) / m - vx * r + g_y
    r_dot_dyn = (lf * (fy_f * cd + fx_f * sd) - lr * fy_r) / iz

    tan_d = np.tan(delta)
    vx_dot_kin = (fx_r_req + fx_f_req - f_resist) / m + g_x
    stopped = vx <= 0.0  # no reverse: a stopped car is held, not pushed back
    vx_dot_kin = np.where(stopped, np.maximum(vx_dot_kin, 0.0), vx_dot_kin)
    r_kin = vx * tan_d / wheelbase
    rk_dot = (vx_dot_kin * tan_d + vx * steer_dot / cd**2) / wheelbase
    a_relax = mu_road * p["d_r"] * GRAVITY
    yaw_relax = a_relax * 2.0 * m * lf * lr / (wheelbase * iz)
    r_dot_kin = rk_dot + np.clip((r_kin - r) / KIN_TAU, -yaw_relax, yaw_relax)
    vy_dot_kin = lr * rk_dot + np.clip((lr * r_kin - vy) / KIN_TAU, -a_relax, a_relax)

    t = np.clip((vx - p["v_blend_low"]) / (p["v_blend_high"] - p["v_blend_low"]), 0.0, 1.0)
    w = t * t * (3.0 - 2.0 * t)

    vx_dot = vx_dot_kin + w * (vx_dot_dyn - vx_dot_kin)
    return np.stack(
        [
            vx * np.cos(yaw) - vy * np.sin(yaw),
            vx * np.sin(yaw) + vy * np.cos(yaw),
            r,
            np.where(stopped, np.maximum(vx_dot, 0.0), vx_dot),
            vy_dot_kin + w * (vy_dot_dyn - vy_dot_kin),
            r_dot_kin + w * (r_dot_dyn - r_dot_kin),
            steer_dot,
            ax_dot,
        ],
        axis=-1,
    )


def _rk_substep(scheme, f, s, h):
    if scheme == "euler":
        return s + h * f(s)
    if scheme == "midpoint":
        return s + h * f(s + 0.5 * h * f(s))
    if scheme == "heun":
        k1 = f(s)
        k2 = f(s + h * k1)
        return s + 0.5 * h * (k1 + k2)
    if scheme == "rk4":
        k1 = f(s)
        k2 = f(s + 0.5 * h * k1)
        k3 = f(s + 0.5 * h * k2)
        k4 = f(s + h * k3)
        return s + h / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    raise ValueError(f"unknown integration scheme {scheme!r}")


def reference_step_batch(params, state, controls, road=None, dt=0.01, substeps=None, scheme=None):
    """Advance N cars by dt with numpy broadcasting (float64).

    Args:
        params: `VehicleParams` or dict (leaves scalar or (N,)).
        state: (N, 8) or (8,) array, `STATE_FIELDS` order.
        controls: (N, 2) or (2,) array.
        road: (N, 5) / (5,) array, a `Road`, or None (flat).
        dt: step (s).
        substeps: substeps per step (default: the model's DEFAULT_SUBSTEPS).
        scheme: integration scheme (default: the model's DEFAULT_SCHEME).

    Returns:
        New state, float64, the shape of ``state``.
    """
    substeps = DEFAULT_SUBSTEPS if substeps is None else substeps
    scheme = DEFAULT_SCHEME if scheme is None else scheme
    p = params if isinstance(params, dict) and all(
        isinstance(v, np.ndarray) and v.dtype == np.float64 for v in params.values()
    ) else params_to_numpy(params)
    s = np.array(state, np.float64)
    u = np.asarray(controls, np.float64)
    rd = _road_array(road)
    h = dt / substeps

    def f(si):
        return derivatives(p, si, u, rd)

    for _ in range(substeps):
        s = _rk_substep(scheme, f, s, h)
        s[..., 3] = np.maximum(s[..., 3], 0.0)
        s[..., 6] = np.clip(s[..., 6], -p["max_steer"], p["max_steer"])
    s[..., 2] = s[..., 2] - 2.0 * math.pi * np.round(s[..., 2] / (2.0 * math.pi))
    return s


def reference_step(params, state, controls, road=None, dt=0.01, substeps=None, scheme=None):
    """Advance one car by dt (float64); state (8,), controls (2,), road (5,)."""
    state = np.asarray(state, np.float64)
    if state.shape != (8,):
        raise ValueError(f"reference_step takes one car's state of shape (8,), got {state.shape}")
    return reference_step_batch(params, state, controls, road, dt, substeps, scheme)


def state_to_array(state) -> np.ndarray:
    """A `CarState` (any leading shape) as a float64 array (..., 8)."""
    return np.stack([np.asarray(getattr(state, k), np.float64) for k in STATE_FIELDS], -1)

r"""The identified single-track model of the AV-21 (NumPy, float64): an outside yardstick.

A public system identification of the Dallara AV-21 (BrianN92/vehicle-models,
MIT licence, ``scripts/veh_models/config/vehicle.py``; racing-facts.md 3.2)
fits a single-track model with per-axle Magic Formula lateral forces to the
car's logs. This module writes that model from its published figures, so the
benchmarks can set jaxrace's car beside it (``benchmarks/vehicle_validation.py``).
It is deliberately small and independent of `jaxrace.vehicle.dynamics`: no
aero, no load transfer, no combined slip, no actuators.

Per axle ``i`` (front ``f``, rear ``r``), with the slip angle shifted by
``Sh_i`` and the force by ``Sv_i`` (the fit's offsets; D is a force in N,
not a friction coefficient)::

    x_i   = B_i (alpha_i + Sh_i)
    Fy_i  = D_i sin(C_i atan(x_i - E_i (x_i - atan x_i))) + Sv_i
    dFy_i/dalpha = B_i C_i D_i cos(C_i atan phi) / (1 + phi^2) * (1 - E_i x^2 / (1 + x^2)),
                   phi = x_i - E_i (x_i - atan x_i)

    alpha_f = delta - atan((vy + lf r) / vx),   alpha_r = -atan((vy - lr r) / vx)

and the lateral and yaw equations at a forward speed ``vx`` that the caller
prescribes (the identification's longitudinal part needs wheel speeds that
jaxrace does not model)::

    vy_dot = (Fy_r + Fy_f cos delta) / m - vx r
    r_dot  = (lf Fy_f cos delta - lr Fy_r) / Iz

The source's own single-track code writes the curvature term outside the
arctangent, ``sin(C atan(x) - E (x - atan x))``; with the fitted E (0.2,
-0.08) the two forms agree within 0.1 % in slope at zero slip and within
0.3 % in force up to 0.03 rad, the slip angles of the step-steer checks, so
the standard Magic Formula is used here.

Because of the shifts the fitted car does not run straight at zero steer:
each axle pushes sideways at zero slip (655 N front, 1191 N rear). Straight
running needs both axle forces at zero, i.e. each slip angle at its
zero-force value ``alpha0_i`` (`zero_force_slip`), which `trim` turns into
a steer angle and a crab: ``vy0 = -vx tan(alpha0_r)``, ``delta0 = alpha0_f
- alpha0_r``. Responses are compared as deviations from that trim.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np


@dataclasses.dataclass(frozen=True)
class IdentifiedParams:
    """The identified model's figures (BrianN92/vehicle-models ``veh_models/config/vehicle.py``).

    Attributes:
      mass: kg.
      iz: kg m^2, yaw inertia.
      lf, lr: m, centre of gravity to the front / rear axle.
      b_f, c_f, d_f, e_f: front Magic Formula factors (B 1/rad, C -, D N, E -).
      sh_f: rad, front horizontal shift (added to the slip angle).
      sv_f: N, front vertical shift (added to the force).
      b_r, c_r, d_r, e_r, sh_r, sv_r: the same for the rear axle.
    """

    mass: float = 800.0
    iz: float = 1000.0
    lf: float = 1.7
    lr: float = 1.2
    b_f: float = 17.0
    c_f: float = 1.67
    d_f: float = 2651.0
    e_f: float = 0.2
    sh_f: float = 0.007
    sv_f: float = 134.7
    b_r: float = 17.4
    c_r: float = 1.7
    d_r: float = 3452.0
    e_r: float = -0.08
    sh_r: float = 0.01
    sv_r: float = 194.07

    @property
    def wheelbase(self) -> float:
        """lf + lr (m)."""
        return self.lf + self.lr

    def axle(self, which: str) -> tuple[float, float, float, float, float, float]:
        """``(B, C, D, E, Sh, Sv)`` of the ``"front"`` or ``"rear"`` axle."""
        if which == "front":
            return self.b_f, self.c_f, self.d_f, self.e_f, self.sh_f, self.sv_f
        if which == "rear":
            return self.b_r, self.c_r, self.d_r, self.e_r, self.sh_r, self.sv_r
        raise ValueError(f"axle must be 'front' or 'rear', got {which!r}")


def lateral_force(alpha, b, c, d, e, sh=0.0, sv=0.0):
    """Axle lateral force (N) at slip angle ``alpha`` (rad, any shape)."""
    x = b * (np.asarray(alpha, np.float64) + sh)
    return d * np.sin(c * np.arctan(x - e * (x - np.arctan(x)))) + sv


def lateral_force_slope(alpha, b, c, d, e, sh=0.0, sv=0.0):
    """dFy / dalpha (N/rad) at slip angle ``alpha`` (rad, any shape), the chain rule of `lateral_force`."""
    del sv  # a force offset has no slope
    x = b * (np.asarray(alpha, np.float64) + sh)
    x2 = x * x
    phi = x - e * (x - np.arctan(x))
    dphi_dx = 1.0 - e * x2 / (1.0 + x2)
    return b * c * d * np.cos(c * np.arctan(phi)) / (1.0 + phi * phi) * dphi_dx


def zero_force_slip(b, c, d, e, sh=0.0, sv=0.0) -> float:
    """The slip angle (rad) where the axle force is zero: the straight-running operating point.

    ``sin(C atan(phi)) = -Sv / D`` fixes ``phi``; ``x - E (x - atan x) =
    phi`` is solved for ``x`` by Newton's method (its slope ``1 - E x^2 /
    (1 + x^2)`` stays positive for E < 1); then ``alpha = x / B - Sh``.
    """
    if abs(sv) >= abs(d):
        raise ValueError(f"the force offset Sv = {sv} N reaches the peak D = {d} N: no zero-force slip")
    phi0 = math.tan(math.asin(-sv / d) / c)
    x = phi0
    for _ in range(50):
        step = (x - e * (x - math.atan(x)) - phi0) / (1.0 - e * x * x / (1.0 + x * x))
        x -= step
        if abs(step) < 1e-15:
            break
    return x / b - sh


def axle_stiffness(params: IdentifiedParams = IdentifiedParams()) -> dict:
    """Each axle's stiffness three ways (N/rad): ``B C D``, the slope at zero slip, and at zero force.

    Returns:
      ``{"front": {...}, "rear": {...}}``, each with ``bcd``, ``at_zero_slip``,
      ``at_zero_force`` (N/rad) and ``zero_force_slip`` (rad).
    """
    out = {}
    for which in ("front", "rear"):
        b, c, d, e, sh, sv = params.axle(which)
        a0 = zero_force_slip(b, c, d, e, sh, sv)
        out[which] = {
            "bcd": b * c * d,
            "at_zero_slip": float(lateral_force_slope(0.0, b, c, d, e, sh, sv)),
            "at_zero_force": float(lateral_force_slope(a0, b, c, d, e, sh, sv)),
            "zero_force_slip": a0,
        }
    return out


def _check_speed(vx):
    vx = np.asarray(vx, np.float64)
    if not np.all(np.isfinite(vx)) or np.any(vx <= 0.0):
        raise ValueError(f"the identified model needs a positive forward speed vx, got {vx}")
    return vx


def derivatives(params: IdentifiedParams, vy, r, delta, vx):
    """``(vy_dot, r_dot)`` (m/s^2, rad/s^2) of the lateral and yaw equations (any broadcastable shapes).

    Args:
      params: `IdentifiedParams`.
      vy: m/s, lateral velocity (left positive).
      r: rad/s, yaw rate.
      delta: rad, road-wheel angle.
      vx: m/s, forward speed, > 0.
    """
    p = params
    vx = _check_speed(vx)
    alpha_f = delta - np.arctan((vy + p.lf * r) / vx)
    alpha_r = -np.arctan((vy - p.lr * r) / vx)
    fy_f = lateral_force(alpha_f, *p.axle("front"))
    fy_r = lateral_force(alpha_r, *p.axle("rear"))
    cos_d = np.cos(delta)
    vy_dot = (fy_r + fy_f * cos_d) / p.mass - vx * r
    r_dot = (p.lf * fy_f * cos_d - p.lr * fy_r) / p.iz
    return vy_dot, r_dot


def trim(params: IdentifiedParams, vx) -> tuple[float, float]:
    """Straight-running trim ``(delta0, vy0)`` at speed ``vx`` (rad, m/s), yaw rate 0.

    Both axle forces must vanish (no side force, no yaw moment), so each slip
    angle sits at its zero-force value (see the module docstring).
    """
    vx = float(_check_speed(vx))
    a0_f = zero_force_slip(*params.axle("front"))
    a0_r = zero_force_slip(*params.axle("rear"))
    vy0 = -vx * math.tan(a0_r)
    return a0_f - a0_r, vy0


def simulate(params: IdentifiedParams, delta, vx, dt: float, vy0: float = 0.0, r0: float = 0.0):
    """Integrate the lateral and yaw equations with classic RK4, inputs held over each step.

    Args:
      params: `IdentifiedParams`.
      delta: (T,) road-wheel angle in each step, rad.
      vx: (T,) or scalar forward speed in each step, m/s, > 0.
      dt: step, s.
      vy0, r0: initial lateral velocity (m/s) and yaw rate (rad/s).

    Returns:
      ``(vy, r)``, each (T,): the state at the end of each step.
    """
    delta = np.asarray(delta, np.float64).reshape(-1)
    vx = np.broadcast_to(_check_speed(vx), delta.shape)
    if not (math.isfinite(dt) and dt > 0.0):
        raise ValueError(f"dt must be a positive number of seconds, got {dt}")
    vy, r = float(vy0), float(r0)
    out = np.empty((len(delta), 2))
    for k, (d, v) in enumerate(zip(delta, vx)):
        f = lambda a, b: derivatives(params, a, b, d, v)  # noqa: E731
        k1 = f(vy, r)
        k2 = f(vy + 0.5 * dt * k1[0], r + 0.5 * dt * k1[1])
        k3 = f(vy + 0.5 * dt * k2[0], r + 0.5 * dt * k2[1])
        k4 = f(vy + dt * k3[0], r + dt * k3[1])
        vy += dt / 6.0 * (k1[0] + 2.0 * k2[0] + 2.0 * k3[0] + k4[0])
        r += dt / 6.0 * (k1[1] + 2.0 * k2[1] + 2.0 * k3[1] + k4[1])
        out[k] = vy, r
    return out[:, 0], out[:, 1]


def linear_understeer_gradient(params: IdentifiedParams, stiffness: str = "at_zero_force") -> float:
    """``K_us = m (lr Cr - lf Cf) / (L Cf Cr)`` (rad per m/s^2) with the axle stiffness of `axle_stiffness`."""
    k = axle_stiffness(params)
    cf, cr = k["front"][stiffness], k["rear"][stiffness]
    p = params
    return p.mass * (p.lr * cr - p.lf * cf) / (p.wheelbase * cf * cr)

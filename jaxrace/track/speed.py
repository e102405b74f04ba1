"""Forward-backward speed profile over a g-g-v model (host side, NumPy float64).

Per point i of a path with curvature kappa_i (1/m, > 0 left), banking b_i
(rad, > 0 when the left side is lower) and friction coefficient mu_i, a car of
mass m at speed v needs, in the road plane and along the road normal
(per unit mass, banked-curve relations),

    a_lat(v) = v^2 kappa cos(b) - g sin(b)
    a_n(v)   = g cos(b) + v^2 kappa sin(b) + c_l v^2 / m

with c_l = 0.5 rho C_l A (downforce) and c_d = 0.5 rho C_d A (drag); c_v
(kg/s) is a resistance proportional to speed (the driveline's spin loss) and
P_eb (W) the engine's closed-throttle drag as a power. The tyres give at most
mu a_n in any direction, on a friction "ellipse" of exponent p:

    (|a_x| / (mu a_n))^p + (|a_lat| / (mu a_n))^p <= 1.

1. Cornering limit: |a_lat(v)| <= mu a_n(v) is linear in v^2, so the largest
   v is exact (no fixed-point iteration); it is capped at v_max.
2. Forward pass (acceleration): v_{i+1} <= sqrt(v_i^2 + 2 a_f(v_i) ds_i),
   a_f = min(mu a_n e(v), max_drive_accel, power / (m v)) - (c_d v^2 + c_v v) / m,
   e = (1 - (|a_lat| / (mu a_n))^p)^(1/p) the share of grip left over.
3. Backward pass (braking), the same on the reversed path with
   a_b = min(mu a_n e(v), a_brake + P_eb / (m v)) + (c_d v^2 + c_v v) / m,
   where a_brake = max_brake_accel is the brake system's force limit per
   unit mass (a force: it does not grow with downforce, as the tyres' grip
   does); engine braking adds to the brakes through the tyres, so together
   they stay within the grip.

4. Closed track: both passes run over two laps and the consistent lap is
   kept, so the profile is periodic.

The grip margin a_m (m/s^2) is taken off the tyres' grip radius in every
direction, mu a_n becomes mu a_n - a_m, in the cornering limit and in both
passes: a profile planned at the very edge of the friction ellipse leaves
a tracking controller no acceleration to correct its errors with, so the
car either runs wide or spins. A loop that corrects a lateral error e
with a closed-loop bandwidth w needs about w^2 e of lateral acceleration
(w ~ 4 rad/s and e ~ 0.3 m give ~ 5 m/s^2); the callers that plan for a
car choose it (:mod:`jaxrace.race.tracks`).

ax_i = (v_{i+1}^2 - v_i^2) / (2 ds_i); lap time = sum 2 ds_i / (v_i + v_{i+1}).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from jaxrace.constants import GRAVITY
from jaxrace.errors import JaxraceError


class GGVLimits(NamedTuple):
    """Point-mass limits of the car.

    Defaults are AV-21-like (racing-facts.md section 3): 800 kg, CdA 0.858 and
    ClA 1.83 m^2 at rho 1.225, 336 kW, +9.51 / -13.26 m/s^2 (BrianN92's model
    limits), 89.4 m/s; mu 1.5 is our assumption for racing slicks (the public
    fits give 1.05 to 1.7).

    Attributes:
      mass: kg.
      g: gravity, m/s^2.
      mu: tyre-road friction coefficient.
      drag_coeff: 0.5 rho C_d A, kg/m (drag force = drag_coeff v^2).
      downforce_coeff: 0.5 rho C_l A (total), kg/m (downforce = downforce_coeff v^2).
      drag_linear: resistance proportional to speed, kg/s (force = drag_linear v),
        in both passes.
      engine_brake_power_w: closed-throttle engine drag as a power, W (force =
        engine_brake_power_w / v), in the braking pass.
      power_w: power at the wheels, W.
      max_drive_accel: traction/torque-limited acceleration at low speed, m/s^2.
      max_brake_accel: the brake system's deceleration limit (its force
        over the mass), m/s^2, positive; the tyres' grip caps it further.
      v_max: top speed cap, m/s.
      p: friction-ellipse exponent (1 diamond, 2 ellipse).
      grip_margin: m/s^2 taken off the tyres' grip radius mu a_n in every
        direction (module docstring: what a tracking controller needs to
        correct its errors); 0 plans at the limit.
    """

    mass: float = 800.0
    g: float = GRAVITY
    mu: float = 1.5
    drag_coeff: float = 0.5 * 1.225 * 0.858
    downforce_coeff: float = 0.5 * 1.225 * 1.83
    power_w: float = 336e3
    max_drive_accel: float = 9.51
    max_brake_accel: float = 13.26
    v_max: float = 89.408
    p: float = 2.0
    drag_linear: float = 0.0
    engine_brake_power_w: float = 0.0
    grip_margin: float = 0.0


class SpeedProfile(NamedTuple):
    """A speed profile along a path.

    Attributes:
      v: (N,) speed at each point, m/s.
      ax: (N,) longitudinal acceleration from point i to i + 1, m/s^2 (0 at
        the last point of an open path).
      lap_time_s: time to drive the path (closed: one lap), s.
    """

    v: np.ndarray
    ax: np.ndarray
    lap_time_s: float


def _check_limits(limits: GGVLimits) -> GGVLimits:
    if not isinstance(limits, GGVLimits):
        raise JaxraceError(f"limits must be a GGVLimits, got {type(limits).__name__}")
    positive = ("mass", "g", "mu", "power_w", "max_drive_accel", "max_brake_accel", "v_max", "p")
    for name in positive:
        value = getattr(limits, name)
        if not (np.isfinite(value) and value > 0):
            raise JaxraceError(f"GGVLimits.{name} must be a positive number, got {value}")
    for name in ("drag_coeff", "downforce_coeff", "drag_linear", "engine_brake_power_w", "grip_margin"):
        value = getattr(limits, name)
        if not (np.isfinite(value) and value >= 0):
            raise JaxraceError(f"GGVLimits.{name} must be a non-negative number, got {value}")
    return GGVLimits(*(float(x) for x in limits))


def _per_point(value, n: int, name: str, default: float) -> np.ndarray:
    if value is None:
        return np.full(n, default)
    arr = np.asarray(value, np.float64)
    if arr.ndim == 0:
        arr = np.full(n, float(arr))
    if arr.shape != (n,):
        raise JaxraceError(f"{name} must be a scalar or have shape ({n},), got {arr.shape}")
    if not np.isfinite(arr).all():
        k = int(np.argmax(~np.isfinite(arr)))
        raise JaxraceError(f"{name} has a non-finite value at index {k}")
    return np.array(arr, np.float64)


def cornering_speed(kappa, limits: GGVLimits, bank=None, mu=None) -> np.ndarray:
    """Largest steady speed at each point: |a_lat(v)| <= mu a_n(v), capped at v_max.

    Args:
      kappa: (N,) curvature, 1/m, > 0 left.
      limits: :class:`GGVLimits`.
      bank: (N,) or scalar banking, rad, > 0 left side lower; None for flat.
      mu: (N,) or scalar friction coefficient; None for ``limits.mu``.

    Returns:
      (N,) speed, m/s.
    """
    lim = _check_limits(limits)
    kappa = _per_point(kappa, np.size(kappa), "kappa", 0.0)
    n = len(kappa)
    b = _per_point(bank, n, "bank", 0.0)
    mu_i = _per_point(mu, n, "mu", lim.mu)
    return _cornering_speed(kappa, b, mu_i, lim)


def _cornering_speed(kappa, b, mu_i, lim: GGVLimits) -> np.ndarray:
    # With x = v^2: |A x - B| <= mu (C + E x) - a_m, A = kappa cos b,
    # B = g sin b, C = g cos b, E = kappa sin b + c_l / m. Both sides of the
    # absolute value are linear in x; each with a positive slope gives an
    # upper bound.
    a = kappa * np.cos(b)
    bb = lim.g * np.sin(b)
    c = lim.g * np.cos(b)
    e = kappa * np.sin(b) + lim.downforce_coeff / lim.mass
    x_max = np.full(len(kappa), lim.v_max**2)
    a_m = lim.grip_margin
    for slope, rhs in ((a - mu_i * e, mu_i * c + bb - a_m), (-a - mu_i * e, mu_i * c - bb - a_m)):
        bound = np.where(slope > 0, np.maximum(rhs, 0.0) / np.where(slope > 0, slope, 1.0), np.inf)
        x_max = np.minimum(x_max, bound)
    return np.sqrt(x_max)


def _pass(v, kappa, cos_b, sin_b, mu_i, ds, lim: GGVLimits, braking: bool):
    """One forward sweep: v[i+1] = min(v[i+1], sqrt(v[i]^2 + 2 a(v[i]) ds[i])).

    Arrays are Python lists (scalar math is faster there than on NumPy scalars).
    For braking the arrays come reversed and a is the deceleration.
    """
    m, g, p = lim.mass, lim.g, lim.p
    cd_m, cl_m, cv_m = lim.drag_coeff / m, lim.downforce_coeff / m, lim.drag_linear / m
    drive_max, power_m, engine_m = lim.max_drive_accel, lim.power_w / m, lim.engine_brake_power_w / m
    brake_max, margin = lim.max_brake_accel, lim.grip_margin
    inv_p = 1.0 / p
    out = list(v)
    vi = out[0]
    for i in range(len(out) - 1):
        v2 = vi * vi
        k = kappa[i]
        a_n = g * cos_b[i] + v2 * (k * sin_b[i] + cl_m)
        a_lat = v2 * k * cos_b[i] - g * sin_b[i]
        grip = mu_i[i] * a_n - margin  # the grip radius planned for
        use = abs(a_lat) / grip if grip > 0.0 else 1.0
        left = (1.0 - use**p) ** inv_p if use < 1.0 else 0.0
        resist = cd_m * v2 + cv_m * vi
        if braking:
            engine = engine_m / vi if vi > 1.0 else engine_m
            a = min(grip * left, brake_max + engine) + resist
        else:
            a = min(grip * left, drive_max, power_m / vi if vi > 1e-3 else drive_max) - resist
        reach = v2 + 2.0 * a * ds[i]
        nxt = math.sqrt(reach) if reach > 0.0 else 0.0
        if nxt < out[i + 1]:
            out[i + 1] = nxt
        vi = out[i + 1]
    return out


def _closed_sweep(v_lim, kappa, cos_b, sin_b, mu_i, ds, lim, braking,
                  max_laps: int = 100):
    """Sweeps a closed lap until the speed carried across the start line repeats.

    Usually two laps (the first after any point where the limit binds is
    already periodic); more only when the limit binds nowhere (a loop driven
    at the drag-limited speed). Returns the periodic (N,) profile.
    """
    n = len(v_lim)
    cap = np.append(v_lim, v_lim[0]).tolist()
    args = [np.append(x, x[0]).tolist() for x in (kappa, cos_b, sin_b, mu_i)]
    ds_list = np.append(ds, ds[0]).tolist()
    v0 = cap[0]
    for _ in range(max_laps):
        start = list(cap)
        start[0] = v0
        out = _pass(start, *args, ds_list, lim, braking)
        if abs(out[n] - v0) <= 1e-9 * max(1.0, v0):
            break
        v0 = out[n]
    return np.asarray(out[:n])


def speed_profile(kappa, ds, limits: GGVLimits, bank=None, mu=None, closed: bool = True, *,
                  v_start: float | None = None, v_end: float | None = None) -> SpeedProfile:
    """Fastest speed profile along a path within the g-g-v limits.

    Args:
      kappa: (N,) curvature of the driven line, 1/m, > 0 left.
      ds: segment lengths, m: (N,) for a closed path (ds[i] from point i to
        i + 1, the last closing the loop), (N - 1,) for an open one.
      limits: :class:`GGVLimits`.
      bank: (N,) or scalar banking, rad, > 0 left side lower; None for flat.
      mu: (N,) or scalar friction coefficient replacing ``limits.mu`` (it
        scales the tyres' grip, not the brake system's limit); None keeps ``limits.mu``.
      closed: the path is a lap (periodic profile) or open.
      v_start, v_end: open path only: the speed at the first / last point is at
        most this (None: only the cornering limit), m/s.

    Returns:
      :class:`SpeedProfile`.
    """
    lim = _check_limits(limits)
    kappa = np.asarray(kappa, np.float64)
    if kappa.ndim != 1 or len(kappa) < 2:
        raise JaxraceError(f"kappa must have shape (N,) with N >= 2, got {kappa.shape}")
    n = len(kappa)
    kappa = _per_point(kappa, n, "kappa", 0.0)
    ds = np.asarray(ds, np.float64)
    want = n if closed else n - 1
    if ds.shape != (want,):
        raise JaxraceError(
            f"ds must have shape ({want},) for a{' closed' if closed else 'n open'} path of "
            f"{n} points, got {ds.shape}")
    if not (np.isfinite(ds).all() and np.all(ds > 0)):
        k = int(np.argmax(~(np.isfinite(ds) & (ds > 0))))
        raise JaxraceError(f"ds must be positive and finite, got {ds[k]} at index {k}")
    b = _per_point(bank, n, "bank", 0.0)
    if np.any(np.abs(b) >= 0.5 * np.pi):
        k = int(np.argmax(np.abs(b) >= 0.5 * np.pi))
        raise JaxraceError(f"bank must be within +-pi/2 rad, got {b[k]} at index {k}")
    mu_i = _per_point(mu, n, "mu", lim.mu)
    if np.any(mu_i <= 0):
        k = int(np.argmax(mu_i <= 0))
        raise JaxraceError(f"mu must be positive, got {mu_i[k]} at index {k}")

    v_lim = _cornering_speed(kappa, b, mu_i, lim)
    cos_b, sin_b = np.cos(b), np.sin(b)
    if closed:
        v = _closed_sweep(v_lim, kappa, cos_b, sin_b, mu_i, ds, lim, braking=False)
        # Backward: the reversed lap, where the segment into point i is ds[i - 1].
        r = slice(None, None, -1)
        v = _closed_sweep(v[r], kappa[r], cos_b[r], sin_b[r], mu_i[r],
                          np.roll(ds[r], -1), lim, braking=True)[r]
    else:
        cap = v_lim.copy()
        for name, value, k in (("v_start", v_start, 0), ("v_end", v_end, -1)):
            if value is not None:
                if not (np.isfinite(value) and value >= 0):
                    raise JaxraceError(f"{name} must be a non-negative speed, got {value}")
                cap[k] = min(cap[k], float(value))
        args = [x.tolist() for x in (kappa, cos_b, sin_b, mu_i)]
        v = np.asarray(_pass(cap.tolist(), *args, ds.tolist(), lim, braking=False))
        args = [x[::-1].tolist() for x in (kappa, cos_b, sin_b, mu_i)]
        v = np.asarray(_pass(v[::-1].tolist(), *args, ds[::-1].tolist(), lim, braking=True))[::-1]

    v_next = np.roll(v, -1) if closed else v[1:]
    v_here = v if closed else v[:-1]
    ax = (v_next**2 - v_here**2) / (2.0 * ds)
    if not closed:
        ax = np.append(ax, 0.0)
    with np.errstate(divide="ignore"):
        lap_time = float(np.sum(2.0 * ds / (v_here + v_next)))
    return SpeedProfile(v=v, ax=ax, lap_time_s=lap_time)

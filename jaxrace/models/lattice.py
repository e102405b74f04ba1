"""Most-likely-path planning on a lattice of candidate paths, for any path density.

The original study reads the most likely path out of the TPP's "dense
distribution map". Here the map is read out at a fixed set of candidate
paths, scored in one batched pass of the density, and the best feasible one
is refined by a few gradient steps on the same objective
(:func:`plan_lattice`). Everything is in the ego frame of
:class:`~jaxrace.data.features.TPPFeatures` (x forward, y left, metres) at
the future rate; a path is H points p_1..p_H at t_n = n / rate.

Track frame (:func:`track_frame`). The features give the left and right
edges (and the race line) at S_A stations ahead, at progress d_j = j step
(j = 1..S_A) along the centre line, all three on the track normal of their
station. Per station: the middle m_j = (left + right) / 2, the unit normal
n_j from the right edge to the left, the half-width w_j and the race line's
offset r_j = (raceline - m_j) . n_j (0 without the race line input: the
middle). Station 0, at the ego's progress, is extrapolated linearly from
stations 1 and 2; past the last one the stations continue on a circle of
the last stations' curvature (with the last width and race-line offset), far
enough for a car at ``PlanConfig.max_speed_mps`` to stay inside them. A
point at offset e of station j is m_j + e n_j.

Candidates (:func:`lattice_candidates` and :func:`plan_lattice`):

* the lattice: lateral profiles e(d) times speed profiles. A lateral profile
  is the race line plus a cubic Hermite blend delta(d) from the ego's
  current offset and slope (delta(0) = e_0 - r_0, delta'(0) = e_0' - r_0')
  to an end offset at d = D = v_0 ``blend_s`` (delta'(D) = 0, held beyond):
  ``num_offsets`` end offsets evenly across the track (``edge_margin_m``
  inside the edges), joining the race line, and keeping the current offset
  from it. A speed profile is a constant acceleration
  a_k = a_0 + k ``accel_step_mps2`` (k = -(K-1)/2 .. (K-1)/2, K =
  ``num_speeds``) around the ego's current acceleration a_0 (from the speed
  channel of its past), clipped to the car's flat-road drive and brake limits
  at v_0; the car covers sigma(t) = v_0 t + a_k t^2 / 2 of arc length along
  the profile's polyline (stopping at zero speed);
* the race line at the current speed and acceleration, from where it is
  (it may start off the car: the density decides);
* the constant-velocity path;
* the previous plan advanced by the time since it was made (when given);
* the caller's extra candidates (the TPP adds the flow's mean path).

Feasibility (:func:`feasible`). A candidate is feasible when every point
stays ``edge_margin_m`` inside both edges (the nearest station of a point is
searched in a window around its arc length along the path) and its
accelerations respect the car's g-g envelope: with p_0 = 0 and p_{-1} =
(-v_0 / rate, 0) (the car moving along its heading), a_n = (p_{n+1} - 2 p_n +
p_{n-1}) rate^2, split into the tangential a_t and normal a_c components of
the local velocity, must satisfy

    (a_t / (g_m a_x(v)))^2 + (a_c / (g_m a_y(v)))^2 <= 1,

with a_x the drive (a_t > 0) or brake limit and a_y the lateral limit of
:func:`jaxrace.vehicle.params.ggv_limits` at the local speed and g_m =
``gg_margin``: the limits are the flat road's and the features carry no
banking, while a banked turn holds a car at more lateral acceleration than a
flat one (the experts' paths on the banked oval go beyond the flat-road
lateral limit), and the drag a slipstream removes lets a car accelerate
faster than the flat-road drive limit minus drag. An infeasible candidate is
never chosen while a feasible one exists; when none is (a car already off
the track), the least infeasible one is.

Consistency prior. Given the previous plan advanced, q_n, every path p pays

    C(p) = lambda sum_n |p_n - q_n|^2       (lambda = ``consistency_weight``, nats / m^2),

the negative log of an isotropic Gaussian prior of variance 1 / (2 lambda)
per coordinate centred on the previous plan. The plan is the path of
highest J(p) = log q(p) - C(p) found, so the planner leaves its previous plan
only for a path whose density is higher by more than the cost of the move.

Selection and refinement. J of every candidate comes from one batched call
of the density. The best feasible candidate other than the previous plan is
refined by ``refine_steps`` Adam steps on log q in the density's coordinates
(:func:`adam_ascent`, the code of the multi-start ascent); the refined path
is the plan when it is feasible and its J exceeds that of every candidate,
the previous plan's included, by more than ``refine_min_gain`` nats; else the
best candidate is, as it was given. So the prior decides between paths and
the refinement only climbs the density, and the previous plan is not refined
again: replanning a scene that has not changed (the previous plan is that
scene's plan) starts the same refinement from the same candidate, finds the
same path, which does not beat the previous plan, and keeps it unchanged.
"""

from __future__ import annotations

import math
from typing import Callable

import jax
import jax.numpy as jnp
import optax
from flax import struct

from jaxrace.data.features import FeatureConfig, TPPFeatures
from jaxrace.models.planner import constant_velocity_path
from jaxrace.vehicle.params import VehicleParams, av21, ggv_limits

SEARCH_WINDOW = 8  # stations searched either side of a point's arc-length estimate (edge check)
MIN_ALONG = 0.1  # cosine floor of the ego heading against the track tangent (slope of a car across the track)
A0_WINDOW_S = 0.1  # the current acceleration is the mean over this much of the past, s
# Allowance of the edge check: the outermost end offsets sit on the margin, and a lattice path's check at its
# stations and the point check (:func:`edge_violation`) differ by a few millimetres on a curve, m.
EDGE_TOL_M = 0.01
_BIG = 1e6  # violation of a candidate that does not exist (no previous plan yet): never the least infeasible


@struct.dataclass
class TrackFrame:
    """Stations of the track ahead in the ego frame (leading batch axis B; module docstring).

    Attributes:
      mid: (B, S, 2) middle of the track at each station, m.
      normal: (B, S, 2) unit normal from the right edge to the left.
      half_width: (B, S) half the track width, m.
      raceline: (B, S) offset of the race line from ``mid`` along ``normal``, m.
      step: () station spacing along the centre line, m.
    """

    mid: jnp.ndarray
    normal: jnp.ndarray
    half_width: jnp.ndarray
    raceline: jnp.ndarray
    step: float = struct.field(pytree_node=False)


def num_stations(features: FeatureConfig, max_speed_mps: float) -> int:
    """S: station 0, the feature's stations, and enough extrapolated ones for ``max_speed_mps``
    over the largest horizon (with 10 % to spare)."""
    reach = 1.1 * max_speed_mps * max(features.horizons_s) + features.ahead_step_m
    return 1 + max(features.num_ahead, int(math.ceil(reach / features.ahead_step_m)))


def track_frame(f: TPPFeatures, features: FeatureConfig, stations: int) -> TrackFrame:
    """The :class:`TrackFrame` of a batch of features, ``stations`` stations (:func:`num_stations`)."""
    env = f.env
    if features.use_raceline:
        rl_xy, left, right = env[..., 0:2], env[..., 2:4], env[..., 4:6]
    else:
        left, right = env[..., 0:2], env[..., 2:4]
        rl_xy = None
    mid = 0.5 * (left + right)
    span = left - right
    half = 0.5 * jnp.linalg.norm(span, axis=-1)
    normal = span / jnp.maximum(2.0 * half, 1e-6)[..., None]
    rl = jnp.zeros_like(half) if rl_xy is None else jnp.sum((rl_xy - mid) * normal, axis=-1)
    lin = lambda x: 2.0 * x[:, 0] - x[:, 1]  # noqa: E731 (station 0 from stations 1 and 2)
    mid = jnp.concatenate([lin(mid)[:, None], mid], axis=1)
    normal = jnp.concatenate([normal[:, :1], normal], axis=1)
    half = jnp.concatenate([half[:, :1], half], axis=1)
    rl = jnp.concatenate([lin(rl)[:, None], rl], axis=1)
    extra = stations - mid.shape[1]
    if extra > 0:
        # Constant curvature past the last station: the mean turn of the last segments per station.
        seg = jnp.diff(mid[:, -min(11, mid.shape[1]):], axis=1)
        heading = jnp.unwrap(jnp.arctan2(seg[..., 1], seg[..., 0]), axis=-1)
        turn = (heading[:, -1] - heading[:, 0]) / max(seg.shape[1] - 1, 1)
        length = jnp.linalg.norm(seg[:, -1], axis=-1)
        k = jnp.arange(1, extra + 1, dtype=mid.dtype)
        th = heading[:, -1:] + turn[:, None] * k  # (B, E)
        steps = length[:, None, None] * jnp.stack([jnp.cos(th), jnp.sin(th)], -1)
        mid = jnp.concatenate([mid, mid[:, -1:] + jnp.cumsum(steps, axis=1)], axis=1)
        # the normal turns with the tangent, on the side the last normal is on
        side = jnp.sign(jnp.sum(normal[:, -1] * jnp.stack([-jnp.sin(th[:, 0] - turn), jnp.cos(th[:, 0] - turn)],
                                                           -1), axis=-1))
        n_ext = side[:, None, None] * jnp.stack([-jnp.sin(th), jnp.cos(th)], -1)
        normal = jnp.concatenate([normal, n_ext], axis=1)
        half = jnp.concatenate([half, jnp.broadcast_to(half[:, -1:], half.shape[:1] + (extra,))], axis=1)
        rl = jnp.concatenate([rl, jnp.broadcast_to(rl[:, -1:], rl.shape[:1] + (extra,))], axis=1)
    return TrackFrame(mid=mid[:, :stations], normal=normal[:, :stations], half_width=half[:, :stations],
                      raceline=rl[:, :stations], step=float(features.ahead_step_m))


def future_times(features: FeatureConfig):
    """(H,) t_n = n / rate, s."""
    return jnp.arange(1, features.num_future + 1, dtype=jnp.float32) / features.future_rate_hz


def current_accel(f: TPPFeatures, features: FeatureConfig):
    """(B,) the ego's mean longitudinal acceleration over the last :data:`A0_WINDOW_S` of its past, m/s^2
    (0 where the past was dropped)."""
    k = max(1, min(features.num_past, int(round(A0_WINDOW_S / features.past_interval_s))))
    a0 = (f.speed - f.ego_past[:, -k, 3]) / (k * features.past_interval_s)
    return jnp.where(f.past_dropped > 0.5, 0.0, a0)


def _polyline(frame: TrackFrame, offsets):
    """Points (B, L, S, 2) and arc lengths (B, L, S) of lateral profiles ``offsets`` (B, L, S); point 0 is the car."""
    pts = frame.mid[:, None] + offsets[..., None] * frame.normal[:, None]
    pts = pts.at[:, :, 0].set(0.0)
    seg = jnp.linalg.norm(jnp.diff(pts, axis=2), axis=-1)
    return pts, jnp.concatenate([jnp.zeros_like(seg[..., :1]), jnp.cumsum(seg, axis=-1)], axis=-1)


def _along(poly_pts, poly_s, arc):
    """Points at arc lengths ``arc`` (..., H) along one polyline (S, 2), (S,)."""
    return jnp.stack([jnp.interp(arc, poly_s, poly_pts[:, 0]), jnp.interp(arc, poly_s, poly_pts[:, 1])], axis=-1)


def travelled(speed, accel, t):
    """Arc length covered at constant ``accel`` from ``speed``, stopping at zero speed: (...,) with t (H,)."""
    speed, accel = speed[..., None], accel[..., None]
    stop = jnp.where(accel < 0, speed / jnp.maximum(-accel, 1e-6), jnp.inf)
    tt = jnp.minimum(t, stop)
    return speed * tt + 0.5 * accel * tt * tt


def lattice_candidates(frame: TrackFrame, f: TPPFeatures, features: FeatureConfig, config, vehicle: VehicleParams):
    """The lattice and the race-line candidate (module docstring).

    Args:
      frame: the :class:`TrackFrame` of ``f``.
      f: features (B, ...).
      features: their settings.
      config: a :class:`~jaxrace.models.tpp.PlanConfig` (the lattice fields).
      vehicle: the car whose limits bound the speed profiles.

    Returns:
      (paths (B, N, H, 2), edge violation (B, N) m: the largest excess of a
      profile's offset over the margin inside the edges on the stretch the
      path covers, <= 0 when it stays inside), N = (num_offsets + 2) *
      num_speeds + 1, the race-line candidate last.
    """
    b, s_count = frame.half_width.shape
    step = frame.step
    d = step * jnp.arange(s_count, dtype=jnp.float32)
    v0 = jnp.maximum(f.speed, 0.0)
    # The car's offset and slope in the track frame: its heading is +x.
    tangent = frame.mid[:, 1] - frame.mid[:, 0]
    tangent = tangent / jnp.maximum(jnp.linalg.norm(tangent, axis=-1, keepdims=True), 1e-6)
    e0 = -jnp.sum(frame.mid[:, 0] * frame.normal[:, 0], axis=-1)
    slope0 = frame.normal[:, 0, 0] / jnp.maximum(tangent[:, 0], MIN_ALONG)
    r = frame.raceline
    r_slope0 = (r[:, 1] - r[:, 0]) / step
    blend = jnp.maximum(v0 * config.blend_s, 2.0 * step)  # D, m
    u = jnp.clip(d[None] / blend[:, None], 0.0, 1.0)  # (B, S)
    h00, h10, h01 = 2 * u ** 3 - 3 * u ** 2 + 1, u ** 3 - 2 * u ** 2 + u, -2 * u ** 3 + 3 * u ** 2
    delta0 = e0 - r[:, 0]
    ddelta0 = blend[:, None] * h10 * (slope0 - r_slope0)[:, None]  # the slope term; h10 = 0 from d = D on
    # End offsets at d = D: across the track, onto the race line, and the current offset from it.
    j_end = jnp.clip(jnp.round(blend / step).astype(jnp.int32), 0, s_count - 1)
    w_end = jnp.take_along_axis(frame.half_width, j_end[:, None], axis=1)[:, 0]
    r_end = jnp.take_along_axis(r, j_end[:, None], axis=1)[:, 0]
    across = jnp.linspace(-1.0, 1.0, config.num_offsets) if config.num_offsets > 1 else jnp.zeros((1,))
    e_end = across[None] * jnp.maximum(w_end - config.edge_margin_m, 0.0)[:, None]
    delta_end = jnp.concatenate([e_end - r_end[:, None], jnp.zeros((b, 1)), delta0[:, None]], axis=1)  # (B, L)
    delta = (h00 * delta0[:, None] + ddelta0)[:, None] + h01[:, None] * delta_end[..., None]  # (B, L, S)
    offsets = jnp.concatenate([r[:, None] + delta, r[:, None]], axis=1)  # the race line itself last
    pts, arc = _polyline(frame, offsets)
    # Speed profiles around the current acceleration, inside the flat-road limits at v0.
    drive, brake, _ = ggv_limits(vehicle, v0)
    a0 = current_accel(f, features)
    k = jnp.arange(config.num_speeds, dtype=jnp.float32) - 0.5 * (config.num_speeds - 1)
    accel = jnp.clip(a0[:, None] + config.accel_step_mps2 * k[None], -brake[:, None], drive[:, None])  # (B, K)
    t = future_times(features)
    sigma = travelled(v0[:, None], accel, t)  # (B, K, H)
    sigma_rl = travelled(v0, jnp.clip(a0, -brake, drive), t)  # (B, H)
    lat = jax.vmap(jax.vmap(jax.vmap(_along, (None, None, 0)), (0, 0, None)))  # (B, L, K, H, 2)
    lattice = lat(pts[:, :-1], arc[:, :-1], sigma)
    line = jax.vmap(_along)(pts[:, -1], arc[:, -1], sigma_rl)[:, None]
    paths = jnp.concatenate([lattice.reshape(b, -1, t.shape[0], 2), line], axis=1)
    # Edge violation on the stretch each path covers (stations up to its last point's arc length).
    excess = jnp.abs(offsets) - (frame.half_width[:, None] - config.edge_margin_m)
    excess = jax.lax.cummax(excess.at[:, :, 0].set(-jnp.inf), axis=2)  # station 0 is the car itself
    reach = jax.vmap(jax.vmap(jnp.searchsorted))(arc, jnp.concatenate(
        [jnp.broadcast_to(sigma[:, None, :, -1], (b, offsets.shape[1] - 1, config.num_speeds)),
         jnp.broadcast_to(sigma_rl[:, None, -1:], (b, 1, config.num_speeds))], axis=1))  # (B, L + 1, K)
    reach = jnp.clip(reach, 1, s_count - 1)
    viol = jnp.take_along_axis(excess, reach, axis=2)  # (B, L + 1, K)
    viol = jnp.concatenate([viol[:, :-1].reshape(b, -1), viol[:, -1, :1]], axis=1)
    return paths, viol


def edge_violation(frame: TrackFrame, paths, margin_m: float):
    """(B, N) largest excess of any point's offset over ``margin_m`` inside the edges, m (<= 0: inside).

    Each point's station is the nearest to it among the :data:`SEARCH_WINDOW` either side of the station
    at its arc length along the path (points beyond the stations take the last one).
    """
    b, n, h, _ = paths.shape
    s_count = frame.half_width.shape[1]
    prev = jnp.concatenate([jnp.zeros_like(paths[:, :, :1]), paths[:, :, :-1]], axis=2)
    arc = jnp.cumsum(jnp.linalg.norm(paths - prev, axis=-1), axis=-1)  # (B, N, H)
    j0 = jnp.round(arc / frame.step).astype(jnp.int32)
    idx = jnp.clip(j0[..., None] + jnp.arange(-SEARCH_WINDOW, SEARCH_WINDOW + 1), 0, s_count - 1)  # (B, N, H, W)
    flat = idx.reshape(b, -1)
    take = lambda x: jnp.take_along_axis(x, flat.reshape(b, -1, *([1] * (x.ndim - 2))), axis=1)  # noqa: E731
    mid = take(frame.mid).reshape(idx.shape + (2,))
    normal = take(frame.normal).reshape(idx.shape + (2,))
    half = take(frame.half_width[..., None]).reshape(idx.shape)
    rel = paths[..., None, :] - mid
    near = jnp.argmin(jnp.sum(rel * rel, axis=-1), axis=-1)[..., None]  # (B, N, H, 1)
    pick = lambda x: jnp.take_along_axis(x, near, axis=-1)[..., 0]  # noqa: E731
    e = pick(jnp.sum(rel * normal, axis=-1))
    return jnp.max(jnp.abs(e) - (pick(half) - margin_m), axis=-1)


def gg_ratio(paths, speed, rate_hz: float, vehicle: VehicleParams, margin: float):
    """(B, N) largest (a_t / a_x)^2 + (a_c / a_y)^2, square-rooted, over a path's points (module docstring;
    <= 1 inside the envelope ``margin`` times the flat-road limits)."""
    v0 = speed[:, None, None] * jnp.ones(paths.shape[:2] + (1,))
    start = jnp.stack([-v0 / rate_hz, jnp.zeros_like(v0)], axis=-1)  # p_-1
    pts = jnp.concatenate([start, jnp.zeros_like(start), paths], axis=2)  # p_-1, p_0, ..., p_H
    vel = jnp.diff(pts, axis=2) * rate_hz  # (B, N, H + 1, 2) at the half steps
    acc = jnp.diff(vel, axis=2) * rate_hz  # (B, N, H, 2) at p_0 .. p_H-1
    v_mid = 0.5 * (vel[:, :, 1:] + vel[:, :, :-1])
    v_abs = jnp.linalg.norm(v_mid, axis=-1)
    unit = v_mid / jnp.maximum(v_abs, 1e-3)[..., None]
    a_t = jnp.sum(acc * unit, axis=-1)
    a_c = unit[..., 0] * acc[..., 1] - unit[..., 1] * acc[..., 0]
    drive, brake, lateral = ggv_limits(vehicle, v_abs)
    a_x = margin * jnp.maximum(jnp.where(a_t > 0, drive, brake), 1e-3)
    a_y = margin * jnp.maximum(lateral, 1e-3)
    return jnp.sqrt(jnp.max((a_t / a_x) ** 2 + (a_c / a_y) ** 2, axis=-1))


def feasible(frame: TrackFrame, paths, speed, features: FeatureConfig, config, vehicle: VehicleParams,
             edge=None):
    """(feasible (B, N) bool, violation (B, N) >= 0) of candidate paths (module docstring).

    Args:
      edge: (B, N) edge violation if already known (:func:`lattice_candidates`), else searched
        (:func:`edge_violation`).
    """
    if edge is None:
        edge = edge_violation(frame, paths, config.edge_margin_m)
    gg = gg_ratio(paths, speed, features.future_rate_hz, vehicle, config.gg_margin)
    ok = (edge <= EDGE_TOL_M) & (gg <= 1.0)
    return ok, jnp.maximum(edge - EDGE_TOL_M, 0.0) + jnp.maximum(gg - 1.0, 0.0)


def consistency_cost(paths, previous, previous_valid, weight: float):
    """(B, N) lambda sum_n |p_n - q_n|^2 of paths (B, N, H, 2) against the previous plan (B, H, 2)
    (0 where ``previous_valid`` (B,) is False or no previous plan is given)."""
    if previous is None or weight == 0:
        return jnp.zeros(paths.shape[:2], paths.dtype)
    d2 = jnp.sum((paths - previous[:, None]) ** 2, axis=(-1, -2))
    return weight * jnp.where(previous_valid[:, None], d2, 0.0)


def adam_ascent(objective: Callable, z0, steps: int, lr: float):
    """``steps`` Adam steps maximising ``objective(z) -> (...,)`` from ``z0`` (..., D); each entry's
    objective depends on its own z only, so one gradient of the sum serves all of them."""
    tx = optax.adam(lr)
    loss = lambda z: -jnp.sum(objective(z))  # noqa: E731

    def step(carry, _):
        z, state = carry
        updates, state = tx.update(jax.grad(loss)(z), state, z)
        return (optax.apply_updates(z, updates), state), None

    (z, _), _ = jax.lax.scan(step, (z0, tx.init(z0)), None, length=steps)
    return z


def _best(score, ok, violation):
    """(B,) index of the best feasible candidate, the least infeasible where none is."""
    masked = jnp.where(ok, score, -jnp.inf)
    any_ok = jnp.any(ok, axis=-1)
    return jnp.where(any_ok, jnp.argmax(masked, axis=-1), jnp.argmin(violation, axis=-1))


def plan_lattice(log_q: Callable, to_z: Callable, from_z: Callable, f: TPPFeatures, features: FeatureConfig,
                 config, *, vehicle: VehicleParams | None = None, extra=None, previous=None, previous_valid=None):
    """The most likely feasible path on the lattice, refined (module docstring).

    Args:
      log_q: ``z (B, N, D) -> (B, N)`` log-density in the density's coordinates.
      to_z: ``paths (B, N, H, 2) -> z (B, N, D)``; ``from_z`` its inverse.
      f: features (B, ...).
      features: their settings.
      config: a :class:`~jaxrace.models.tpp.PlanConfig`.
      vehicle: the car of the g-g envelope (default AV-21).
      extra: (B, E, H, 2) more candidates, or None.
      previous: (B, H, 2) the previous plan advanced to now (ego frame), or None.
      previous_valid: (B,) bool, where ``previous`` holds a plan (default all).

    Returns:
      (paths (B, H, 2), log q (B,) of each, feasible (B,) bool).
    """
    vehicle = av21() if vehicle is None else vehicle
    b = f.speed.shape[0]
    frame = track_frame(f, features, num_stations(features, config.max_speed_mps))
    lattice, lattice_edge = lattice_candidates(frame, f, features, config, vehicle)
    others = [constant_velocity_path(f, features)[:, None]]
    if extra is not None:
        others.append(extra)
    if previous is not None:
        previous_valid = jnp.ones((b,), bool) if previous_valid is None else previous_valid.astype(bool)
        others.append(previous[:, None])
    others = jnp.concatenate(others, axis=1).astype(lattice.dtype)
    paths = jnp.concatenate([lattice, others], axis=1)  # (B, N, H, 2)
    edge = jnp.concatenate([lattice_edge, edge_violation(frame, others, config.edge_margin_m)], axis=1)
    ok, violation = feasible(frame, paths, f.speed, features, config, vehicle, edge=edge)
    if previous is not None:  # no previous plan yet: that candidate does not exist
        ok = ok.at[:, -1].set(ok[:, -1] & previous_valid)
        violation = violation.at[:, -1].set(jnp.where(previous_valid, violation[:, -1], _BIG))

    def prior(z):
        return consistency_cost(from_z(z), previous, previous_valid, config.consistency_weight)

    z = to_z(paths)
    logq = log_q(z)  # (B, N): the one batched pass of the density
    score = logq - consistency_cost(paths, previous, previous_valid, config.consistency_weight)
    best = _best(score, ok, violation)
    pick = lambda x, i: jnp.take_along_axis(x, i[:, None], axis=1)[:, 0]  # noqa: E731
    path_best = jnp.take_along_axis(paths, best[:, None, None, None], axis=1)[:, 0]  # (B, H, 2)
    score_best, logq_best, ok_best = pick(score, best), pick(logq, best), pick(ok, best)
    if config.refine_steps > 0:
        # The refinement starts from the best candidate other than the previous plan, which competes as it
        # is: replanning a scene that has not changed repeats the same refinement and keeps the same plan.
        if previous is not None:
            start = _best(score[:, :-1], ok[:, :-1], violation[:, :-1])
        else:
            start = best
        z0 = jnp.take_along_axis(z, start[:, None, None], axis=1)
        z_ref = adam_ascent(log_q, z0, config.refine_steps, config.refine_lr)
        logq_ref = log_q(z_ref)[:, 0]
        path_ref = from_z(z_ref)
        ok_ref = feasible(frame, path_ref, f.speed, features, config, vehicle)[0][:, 0]
        take = (ok_ref | ~ok_best) & (logq_ref - prior(z_ref)[:, 0] > score_best + config.refine_min_gain)
        path_best = jnp.where(take[:, None, None], path_ref[:, 0], path_best)
        logq_best = jnp.where(take, logq_ref, logq_best)
        ok_best = jnp.where(take, ok_ref, ok_best)
    return path_best, logq_best, ok_best

"""Plain NumPy (float64) reference of the race step, :func:`jaxrace.race.step.race_step`.

The same model as the JAX step, written the obvious way: arrays of shape
(B, C) for B races of C car slots, NumPy broadcasting over races, Python
loops over car pairs and contact slots, numpy's own trigonometry. Nothing
here is traced or jitted. Tests check the fast step against it; benchmarks
time it beside the step.

One call, stage by stage (see the docstrings of the JAX modules for the
equations):

    road        banking under each car, linear in s between track points
    slipstream  wake weights over all ordered pairs, strongest wake per car
                (``jaxrace.race.slipstream``)
    dynamics    :func:`jaxrace.vehicle.reference.reference_step_batch`
    collisions  all pairs a < b: separating-axis test of the oriented
                rectangles with the largest body of the batch, the first
                ``max_contacts`` of a race in pair order get a slot; per slot
                the four face axes, the contact axis by overlap / closing
                speed, the contact point on the reference face; Jacobi
                impulse sweeps with mass splitting, restitution and Coulomb
                friction; Gauss-Seidel position projection
                (``jaxrace.race.collision``)
    frenet      nearest point in the window around the previous progress,
                exact projection on its two segments
                (``jaxrace.track.frenet.frenet_local``)
    walls       clamp at the edge, bounce and scrape (``jaxrace.race.step``)
    bookkeeping laps and lap times, retirements (``RaceConfig.retire_spun``),
                ranks, contact records, race time

States are :class:`~jaxrace.race.state.RaceState` objects whose leaves are
NumPy arrays (:func:`to_numpy` converts a JAX one); a state of one race, (C,)
leaves, is treated as a batch of one and returned as such.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import numpy as np

from jaxrace.race.collision import CollisionConfig, ContactRecord
from jaxrace.race.slipstream import SlipstreamConfig
from jaxrace.race.state import RaceConfig, RaceParams, RaceState, StepRecord, WallConfig
from jaxrace.track.frenet import WINDOW_AHEAD, WINDOW_BACK  # the local Frenet search's window
from jaxrace.track.track import Track, track_arrays64
from jaxrace.vehicle.dynamics import CarState, Controls
from jaxrace.vehicle.reference import STATE_FIELDS, params_to_numpy, reference_step_batch

RETIRE_EPSI = 0.6  # rad: a car turned further across the track ...
RETIRE_SPEED = 2.0  # m/s: ... and slower than this retires (as step.py)


def to_numpy(tree):
    """A pytree (RaceState, Controls, ...) with NumPy leaves: floats as float64."""

    def conv(x):
        x = np.asarray(x)
        return x.astype(np.float64) if np.issubdtype(x.dtype, np.floating) else x.copy()

    return jax.tree_util.tree_map(conv, tree)


# ---------------------------------------------------------------------------
# Track


@dataclasses.dataclass
class _Track:
    """Track arrays, float64; ``normals`` the unit left normals (N, 2)."""

    xy: np.ndarray
    heading: np.ndarray
    normals: np.ndarray
    w_left: np.ndarray
    w_right: np.ndarray
    bank: np.ndarray
    length: float
    ds: float

    @property
    def n(self) -> int:
        return len(self.heading)


def _track(track: Track) -> _Track:
    a = track_arrays64(track)
    normals = np.stack([-np.sin(a["heading"]), np.cos(a["heading"])], axis=-1)
    return _Track(xy=a["xy"], heading=a["heading"], normals=normals, w_left=a["w_left"], w_right=a["w_right"],
                  bank=a["bank"], length=float(a["length"]), ds=float(a["ds"]))


def wrap_angle(a):
    return (a + np.pi) % (2.0 * np.pi) - np.pi


def wrap_progress(d, length):
    return (d + 0.5 * length) % length - 0.5 * length


def _point_and_frac(tr: _Track, s):
    u = np.mod(s, tr.length) / tr.ds
    i = np.floor(u).astype(np.int64) % tr.n
    return i, (i + 1) % tr.n, u - np.floor(u)


def interp_periodic(tr: _Track, values, s):
    i, j, t = _point_and_frac(tr, s)
    return values[i] * (1.0 - t) + values[j] * t


def from_frenet(tr: _Track, s, ey):
    """(s, ey) -> world xy (..., 2) and the centre line heading."""
    i, j, t = _point_and_frac(tr, s)
    nrm = tr.normals
    c = tr.xy[i] + t[..., None] * (tr.xy[j] - tr.xy[i])
    n_t = nrm[i] + t[..., None] * (nrm[j] - nrm[i])
    n_hat = n_t / np.linalg.norm(n_t, axis=-1, keepdims=True)
    heading = tr.heading[i] + t * wrap_angle(tr.heading[j] - tr.heading[i])
    return c + ey[..., None] * n_hat, wrap_angle(heading)


def _cross(a, b):
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def _on_segment(tr: _Track, i, p):
    j = (i + 1) % tr.n
    nrm = tr.normals
    e = tr.xy[j] - tr.xy[i]
    dn = nrm[j] - nrm[i]
    w = p - tr.xy[i]
    a = -_cross(e, dn)
    b = _cross(w, dn) - _cross(e, nrm[i])
    c = _cross(w, nrm[i])
    disc = np.maximum(b * b - 4.0 * a * c, 0.0)
    den = b + np.where(b >= 0, 1.0, -1.0) * np.sqrt(disc)
    t = np.clip(-2.0 * c / den, 0.0, 1.0)
    n_t = nrm[i] + t[..., None] * dn
    n_hat = n_t / np.linalg.norm(n_t, axis=-1, keepdims=True)
    d = w - t[..., None] * e
    ey = np.sum(d * n_hat, axis=-1)
    resid = d - ey[..., None] * n_hat
    return t, ey, np.sum(resid * resid, axis=-1)


def frenet_local(tr: _Track, x, y, yaw, s_hint):
    """World -> Frenet (s, ey, epsi) for cars of any shape, searching around ``s_hint``."""
    p = np.stack([x, y], axis=-1)
    i0 = np.floor(np.mod(s_hint, tr.length) / tr.ds).astype(np.int64)
    idx = (i0[..., None] + np.arange(-WINDOW_BACK, WINDOW_AHEAD + 1)) % tr.n
    d2 = np.sum((tr.xy[idx] - p[..., None, :]) ** 2, axis=-1)
    k = np.take_along_axis(idx, np.argmin(d2, axis=-1)[..., None], axis=-1)[..., 0]
    km1 = (k - 1) % tr.n
    t0, ey0, r0 = _on_segment(tr, km1, p)
    t1, ey1, r1 = _on_segment(tr, k, p)
    first = r0 < r1
    seg = np.where(first, km1, k)
    t = np.where(first, t0, t1)
    ey = np.where(first, ey0, ey1)
    j = (seg + 1) % tr.n
    heading = tr.heading[seg] + t * wrap_angle(tr.heading[j] - tr.heading[seg])
    epsi = wrap_angle(yaw - heading)
    s_local = (seg + t) * tr.ds
    s = s_hint + wrap_progress(s_local - np.mod(s_hint, tr.length), tr.length)
    return s, ey, epsi


# ---------------------------------------------------------------------------
# Slipstream


def slipstream_factors(config: SlipstreamConfig, x, y, yaw, speed, length, active):
    """Drag and downforce multipliers (B, C) from all ordered pairs (follower i, car j ahead)."""
    num_races, num_cars = yaw.shape
    ones = np.ones((num_races, num_cars))
    if not config.enabled or num_cars < 2:
        return ones, ones.copy()
    ok = active & (speed >= config.min_speed)
    reach = config.range_m - config.gap_offset_m
    g_floor = math.exp(-reach / config.decay_m)
    q_floor = math.exp(-((config.lateral_cutoff_m / config.lateral_width_m) ** 2))
    follow = np.zeros((num_races, num_cars))  # strongest wake a car sits in
    cast = np.zeros((num_races, num_cars))  # strongest wake it casts
    for i in range(num_cars):
        for j in range(num_cars):
            if i == j:
                continue
            hx = np.cos(yaw[:, i]) + np.cos(yaw[:, j])
            hy = np.sin(yaw[:, i]) + np.sin(yaw[:, j])
            norm = np.hypot(hx, hy)
            mx, my = hx / np.maximum(norm, 1e-12), hy / np.maximum(norm, 1e-12)
            dx, dy = x[:, j] - x[:, i], y[:, j] - y[:, i]
            along = dx * mx + dy * my
            lateral = -dx * my + dy * mx
            half_len = 0.5 * (length[:, i] + length[:, j])
            gap = along - half_len
            dist = np.maximum(gap - config.gap_offset_m, 0.0)
            lateral = lateral / (1.0 + config.lateral_spread * dist / config.lateral_width_m)  # wider behind
            valid = (ok[:, i] & ok[:, j] & (along > 0)
                     & (np.cos(yaw[:, i] - yaw[:, j]) >= math.cos(config.max_heading_diff))
                     & (gap < config.range_m) & (np.abs(lateral) < config.lateral_cutoff_m))
            g = np.maximum((np.exp(-dist / config.decay_m) - g_floor) / (1.0 - g_floor), 0.0)
            q = np.maximum((np.exp(-((lateral / config.lateral_width_m) ** 2)) - q_floor) / (1.0 - q_floor), 0.0)
            a = np.clip(1.0 + gap / half_len, 0.0, 1.0)
            w = np.where(valid, g * q * a, 0.0)
            follow[:, i] = np.maximum(follow[:, i], w)
            cast[:, j] = np.maximum(cast[:, j], w)
    power = max(1, round(config.decay_m / config.leader_decay_m))
    drag = (1.0 - config.max_reduction * follow) * (1.0 - config.leader_gain * cast**power)
    down = 1.0 - config.follower_downforce_loss * follow
    return drag, down


# ---------------------------------------------------------------------------
# Collisions


def _face_contact(d, ca, sa, len_a, wid_a, cb, sb, len_b, wid_b, dv, floor):
    """Rectangle b against the two face axes of rectangle a (one pair, floats).

    Returns (min overlap over a's axes, overlap on the chosen axis, axis
    score, unit normal from a to b, contact point minus p_a).
    """
    ha, wa, hb, wb = 0.5 * len_a, 0.5 * wid_a, 0.5 * len_b, 0.5 * wid_b
    u_a, v_a = np.array([ca, sa]), np.array([-sa, ca])
    du, dvv = d @ u_a, d @ v_a
    cr, sr = ca * cb + sa * sb, ca * sb - sa * cb
    ov_u = ha + hb * abs(cr) + wb * abs(sr) - abs(du)
    ov_v = wa + hb * abs(sr) + wb * abs(cr) - abs(dvv)
    sig_u = 1.0 if du >= 0 else -1.0
    sig_v = 1.0 if dvv >= 0 else -1.0
    score_u = ov_u / max(-sig_u * (dv @ u_a), floor)
    score_v = ov_v / max(-sig_v * (dv @ v_a), floor)
    if score_u <= score_v:  # face of a's long axis
        ov, score, sig, h_face, e_face, axis, tangent, coord_n, coord_t = (
            ov_u, score_u, sig_u, ha, wa, u_a, v_a, 0, 1)
    else:
        ov, score, sig, h_face, e_face, axis, tangent, coord_n, coord_t = (
            ov_v, score_v, sig_v, wa, ha, v_a, u_a, 1, 0)
    # Incident vertices of b in a's frame, weighted by their penetration.
    centre = np.array([du, dvv])
    half_l = hb * np.array([cr, sr])
    half_w = wb * np.array([-sr, cr])
    pen_sum = tan_sum = 0.0
    for sl in (1.0, -1.0):
        for sw in (1.0, -1.0):
            vert = centre + sl * half_l + sw * half_w
            w = max(h_face - sig * vert[coord_n], 0.0)
            pen_sum += w
            tan_sum += w * min(max(vert[coord_t], -e_face), e_face)
    t_c = tan_sum / pen_sum if pen_sum > 0 else 0.0
    n_c = h_face - 0.5 * ov
    normal = sig * axis
    return min(ov_u, ov_v), ov, score, normal, n_c * normal + t_c * tangent


def _sat_candidates(px, py, c, s, h, w, a, b):
    """Separating-axis test of pair (a, b) in every race with the largest half
    extents h, w (strict inequalities, as the JAX broad phase): (B,) bool."""
    dx, dy = px[:, b] - px[:, a], py[:, b] - py[:, a]
    ca, sa, cb, sb = c[:, a], s[:, a], c[:, b], s[:, b]
    acr = np.abs(ca * cb + sa * sb)
    asr = np.abs(ca * sb - sa * cb)
    r_long = h * (1.0 + acr) + w * asr
    r_lat = w * (1.0 + acr) + h * asr
    return ((np.abs(dx * ca + dy * sa) < r_long) & (np.abs(dy * ca - dx * sa) < r_lat)
            & (np.abs(dx * cb + dy * sb) < r_long) & (np.abs(dy * cb - dx * sb) < r_lat))


def _cross2(a, b):
    return a[0] * b[1] - a[1] * b[0]


def resolve_collisions(config: CollisionConfig, x, y, yaw, vel, omega, mass, iz, length, width, active,
                       progress=None, lap_length=None):
    """Car-car contacts of B races, (B, C) arrays (vel (B, C, 2) world frame).

    ``progress`` (B, C) m and ``lap_length`` m, or None: pairs whose progress
    differs by more than ``config.max_progress_gap_m`` modulo the lap are no
    candidates (the two levels of a crossover).

    Returns (x, y, vel, omega, ContactRecord) with NumPy leaves (B, C).
    """
    num_races, num_cars = yaw.shape
    x, y, vel, omega = x.copy(), y.copy(), vel.copy(), omega.copy()
    partner = np.full((num_races, num_cars), -1, np.int32)
    rel_speed = np.zeros((num_races, num_cars))
    impulse = np.zeros((num_races, num_cars))
    if not config.enabled or num_cars < 2:
        return x, y, vel, omega, ContactRecord(partner=partner, rel_speed=rel_speed, impulse=impulse,
                                               in_contact=partner >= 0)
    h = 0.5 * np.max(np.where(active, length, 0.0))
    w = 0.5 * np.max(np.where(active, width, 0.0))
    pairs = [(a, b) for a in range(num_cars) for b in range(a + 1, num_cars)]
    cos_all, sin_all = np.cos(yaw), np.sin(yaw)
    candidate = np.stack([active[:, a] & active[:, b] & _sat_candidates(x, y, cos_all, sin_all, h, w, a, b)
                          for a, b in pairs], axis=1)  # (B, P)
    if progress is not None:
        apart = np.stack([np.abs(wrap_progress(progress[:, b] - progress[:, a], lap_length)) for a, b in pairs],
                         axis=1)
        candidate &= apart <= config.max_progress_gap_m
    for r in np.flatnonzero(candidate.any(axis=1)):
        act = active[r]
        p = np.stack([x[r], y[r]], axis=-1)
        c, s = cos_all[r], sin_all[r]
        # Broad phase: the first max_contacts candidates in pair order get a slot.
        slots = [pairs[q] for q in np.flatnonzero(candidate[r])][:config.max_contacts]
        contacts = []
        for a, b in slots:
            d, dv = p[b] - p[a], vel[r, b] - vel[r, a]
            floor = config.axis_speed_floor_mps
            ovmin_a, ov_a, score_a, n_a, r_a = _face_contact(
                d, c[a], s[a], length[r, a], width[r, a], c[b], s[b], length[r, b], width[r, b], dv, floor)
            ovmin_b, ov_b, score_b, n_b, r_b = _face_contact(
                -d, c[b], s[b], length[r, b], width[r, b], c[a], s[a], length[r, a], width[r, a], -dv, floor)
            if min(ovmin_a, ovmin_b) <= 0:
                continue
            if score_a <= score_b:
                normal, depth, ra = n_a, ov_a, r_a
            else:
                normal, depth, ra = -n_b, ov_b, d + r_b
            contacts.append(dict(a=a, b=b, n=normal, t=np.array([-normal[1], normal[0]]), depth=depth,
                                 ra=ra, rb=ra - d))
        if not contacts:
            continue
        inv_m = np.where(act, 1.0 / np.where(act, mass[r], 1.0), 0.0)
        inv_i = np.where(act, 1.0 / np.where(act, iz[r], 1.0), 0.0)
        count = np.zeros(num_cars)
        for k in contacts:
            count[k["a"]] += 1
            count[k["b"]] += 1
        split = np.maximum(count, 1.0)

        def rel_vel(k, v, om):
            # Velocity of b's material point at the contact minus a's: v + omega x r.
            vb = v[k["b"]] + om[k["b"]] * np.array([-k["rb"][1], k["rb"][0]])
            va = v[k["a"]] + om[k["a"]] * np.array([-k["ra"][1], k["ra"][0]])
            return vb - va

        v, om = vel[r].copy(), omega[r].copy()
        for k in contacts:
            a, b = k["a"], k["b"]
            k["K_n"] = (split[a] * inv_m[a] + split[b] * inv_m[b] + split[a] * inv_i[a] * _cross2(k["ra"], k["n"]) ** 2
                        + split[b] * inv_i[b] * _cross2(k["rb"], k["n"]) ** 2)
            k["K_t"] = (split[a] * inv_m[a] + split[b] * inv_m[b] + split[a] * inv_i[a] * _cross2(k["ra"], k["t"]) ** 2
                        + split[b] * inv_i[b] * _cross2(k["rb"], k["t"]) ** 2)
            k["closing"] = max(-(rel_vel(k, v, om) @ k["n"]), 0.0)
            k["jn"] = k["jt"] = 0.0
        for _ in range(config.iterations):  # Jacobi: every contact sees the sweep's start
            dv_all, dom_all = np.zeros_like(v), np.zeros_like(om)
            for k in contacts:
                a, b = k["a"], k["b"]
                rv = rel_vel(k, v, om)
                jn = max(k["jn"] + (config.restitution * k["closing"] - rv @ k["n"]) / k["K_n"], 0.0)
                lim = config.friction * jn
                jt = min(max(k["jt"] - (rv @ k["t"]) / k["K_t"], -lim), lim)
                f = (jn - k["jn"]) * k["n"] + (jt - k["jt"]) * k["t"]  # on b; -f on a
                k["jn"], k["jt"] = jn, jt
                dv_all[b] += inv_m[b] * f
                dv_all[a] -= inv_m[a] * f
                dom_all[b] += inv_i[b] * _cross2(k["rb"], f)
                dom_all[a] -= inv_i[a] * _cross2(k["ra"], f)
            v, om = v + dv_all, om + dom_all
        shift = np.zeros((num_cars, 2))
        for k in contacts:
            k["lam"] = 0.0
        for _ in range(config.position_iterations):  # Gauss-Seidel in slot order
            for k in contacts:
                a, b = k["a"], k["b"]
                moved = (shift[b] - shift[a]) @ k["n"]
                target = config.correction_fraction * (k["depth"] + config.separation_m)
                lam = max(k["lam"] + (target - moved) / (inv_m[a] + inv_m[b]), 0.0)
                dlam, k["lam"] = lam - k["lam"], lam
                shift[b] += inv_m[b] * dlam * k["n"]
                shift[a] -= inv_m[a] * dlam * k["n"]
        # Record: per car the contact with the largest impulse (depth breaks ties).
        best = np.full(num_cars, -1.0)
        for k in contacts:
            k["j"] = math.hypot(k["jn"], k["jt"])
            k["score"] = k["j"] + 1e-3 * k["depth"]
            best[k["a"]] = max(best[k["a"]], k["score"])
            best[k["b"]] = max(best[k["b"]], k["score"])
        for k in contacts:
            for me, other in ((k["a"], k["b"]), (k["b"], k["a"])):
                if k["score"] == best[me]:
                    partner[r, me], rel_speed[r, me], impulse[r, me] = other, k["closing"], k["j"]
        x[r] = np.where(act, x[r] + shift[:, 0], x[r])
        y[r] = np.where(act, y[r] + shift[:, 1], y[r])
        vel[r] = np.where(act[:, None], v, vel[r])
        omega[r] = np.where(act, om, omega[r])
    return x, y, vel, omega, ContactRecord(partner=partner, rel_speed=rel_speed, impulse=impulse,
                                           in_contact=partner >= 0)


# ---------------------------------------------------------------------------
# Walls, ranks


def walls(config: WallConfig, tr: _Track, length, width, cars: dict, s, ey, epsi):
    """Clamp inside the edges, bounce and scrape; returns (cars, ey, hit, speed into the wall)."""
    extent = 0.5 * (length * np.abs(np.sin(epsi)) + width * np.abs(np.cos(epsi)))
    upper = interp_periodic(tr, tr.w_left, s) - extent
    lower = -(interp_periodic(tr, tr.w_right, s) - extent)
    ey_clamped = np.clip(ey, lower, upper)
    hit = ey_clamped != ey
    xy_wall, heading = from_frenet(tr, s, ey_clamped)
    n_left = np.stack([-np.sin(heading), np.cos(heading)], axis=-1)
    tangent = np.stack([np.cos(heading), np.sin(heading)], axis=-1)
    c, sn = np.cos(cars["yaw"]), np.sin(cars["yaw"])
    vel = np.stack([cars["vx"] * c - cars["vy"] * sn, cars["vx"] * sn + cars["vy"] * c], axis=-1)
    v_n = np.sum(vel * n_left, axis=-1)
    v_t = np.sum(vel * tangent, axis=-1)
    side = np.where(ey > upper, 1.0, -1.0)
    into = np.maximum(side * v_n, 0.0)
    e, mu = config.restitution, config.friction
    v_n_new = v_n - side * (1.0 + e) * into
    v_t_new = np.sign(v_t) * np.maximum(np.abs(v_t) - mu * (1.0 + e) * into, 0.0)
    vel_new = v_n_new[..., None] * n_left + v_t_new[..., None] * tangent
    vx = vel_new[..., 0] * c + vel_new[..., 1] * sn
    vy = -vel_new[..., 0] * sn + vel_new[..., 1] * c
    cars = dict(cars)
    cars["x"] = np.where(hit, xy_wall[..., 0], cars["x"])
    cars["y"] = np.where(hit, xy_wall[..., 1], cars["y"])
    cars["vx"] = np.where(hit, np.maximum(vx, 0.0), cars["vx"])
    cars["vy"] = np.where(hit, vy, cars["vy"])
    cars["r"] = np.where(hit, 0.5 * cars["r"], cars["r"])
    return cars, ey_clamped, hit, np.where(hit, into, 0.0)


def ranks(s, active):
    """Race positions (B, C): active cars ahead by progress (ties: lower slot first)."""
    num_cars = s.shape[-1]
    rank = np.zeros(s.shape, np.int32)
    for i in range(num_cars):
        for j in range(num_cars):
            ahead = (s[:, j] > s[:, i]) | ((s[:, j] == s[:, i]) & (j < i))
            rank[:, i] += (ahead & active[:, j]).astype(np.int32)
    return rank


# ---------------------------------------------------------------------------
# The race step


def _vehicle_flat(vehicle, shape):
    """Vehicle parameters as a dict of float64 arrays (B * C,) (gear ratios (B * C, G))."""
    p = params_to_numpy(vehicle)
    out = {}
    for k, v in p.items():
        if k == "gear_ratios":
            out[k] = np.broadcast_to(v, shape + v.shape[-1:]).reshape(-1, v.shape[-1])
        else:
            out[k] = np.broadcast_to(v, shape).reshape(-1)
    return out


def reference_race_step(params: RaceParams, state: RaceState, controls: Controls,
                        config: RaceConfig = RaceConfig()):
    """Advances B races by ``config.dt`` (float64).

    Args:
      params: RaceParams (JAX or NumPy leaves): the shared track; vehicle leaves
        (C,) or (B, C) (gear_ratios (C, G) or (B, C, G)); mu_scale (C,) or (B, C).
      state: RaceState with leaves (B, C) (t (B,)), or one race's (C,).
      controls: Controls with leaves (B, C) or (C,).
      config: RaceConfig.

    Returns:
      (new RaceState, StepRecord), NumPy leaves (B, C), t (B,).
    """
    state = to_numpy(state)
    if np.ndim(state.active) == 1:  # one race: a batch of one
        state = jax.tree_util.tree_map(lambda x: x[None], state)
    shape = state.active.shape
    steer = np.broadcast_to(np.asarray(controls.steer, np.float64), shape)
    accel = np.broadcast_to(np.asarray(controls.accel, np.float64), shape)
    tr = _track(params.track)
    veh = _vehicle_flat(params.vehicle, shape)
    length, width = veh["length"].reshape(shape), veh["width"].reshape(shape)
    mass, iz = veh["mass"].reshape(shape), veh["iz"].reshape(shape)
    mu_scale = np.broadcast_to(np.asarray(params.mu_scale, np.float64), shape)
    cars = {k: getattr(state.cars, k) for k in STATE_FIELDS}
    active = state.active.astype(bool)

    # road
    bank = interp_periodic(tr, tr.bank, state.s)
    # slipstream
    speed = np.hypot(cars["vx"], cars["vy"])
    drag_scale, downforce_scale = slipstream_factors(config.slipstream, cars["x"], cars["y"], cars["yaw"], speed,
                                                     length, active)
    # dynamics
    road = np.stack([bank, state.epsi, mu_scale, drag_scale, downforce_scale], axis=-1).reshape(-1, 5)
    x8 = np.stack([cars[k] for k in STATE_FIELDS], axis=-1).reshape(-1, 8)
    u2 = np.stack([steer, accel], axis=-1).reshape(-1, 2)
    x8 = reference_step_batch(veh, x8, u2, road, dt=config.dt, substeps=config.substeps)
    new = {k: x8[:, i].reshape(shape) for i, k in enumerate(STATE_FIELDS)}
    # collisions
    c, sn = np.cos(new["yaw"]), np.sin(new["yaw"])
    vel = np.stack([new["vx"] * c - new["vy"] * sn, new["vx"] * sn + new["vy"] * c], axis=-1)
    new["x"], new["y"], vel, new["r"], contact = resolve_collisions(
        config.collision, new["x"], new["y"], new["yaw"], vel, new["r"], mass, iz, length, width, active,
        **(dict(progress=state.s, lap_length=tr.length) if params.track.preparation.crossings else {}))
    new["vx"] = np.maximum(vel[..., 0] * c + vel[..., 1] * sn, 0.0)
    new["vy"] = -vel[..., 0] * sn + vel[..., 1] * c
    # frenet
    s, ey, epsi = frenet_local(tr, new["x"], new["y"], new["yaw"], state.s)
    # walls
    if config.walls.enabled:
        new, ey, wall_hit, wall_speed = walls(config.walls, tr, length, width, new, s, ey, epsi)
    else:
        wall_hit, wall_speed = np.zeros(shape, bool), np.zeros(shape)
    # inactive cars stay where they are
    new = {k: np.where(active, new[k], cars[k]) for k in STATE_FIELDS}
    s, ey, epsi = (np.where(active, a, b) for a, b in ((s, state.s), (ey, state.ey), (epsi, state.epsi)))
    wall_hit = wall_hit & active

    # bookkeeping: laps and lap times
    lap = tr.length
    crossings = (np.floor(s / lap) - np.floor(state.s / lap)).astype(np.int32)
    crossed = crossings > 0
    line = np.floor(s / lap) * lap
    frac = np.clip((line - state.s) / np.maximum(s - state.s, 1e-6), 0.0, 1.0)
    t_cross = state.t[:, None] + frac * config.dt
    timed = crossed & (state.laps >= 1)
    lap_time = t_cross - state.last_cross_t
    # retirements: a spun and stopped car leaves the race where it is
    new_active = active
    if config.retire_spun:
        new_active = active & ~((np.abs(epsi) > RETIRE_EPSI) & (new["vx"] < RETIRE_SPEED))
    new_cars = CarState(**new)
    new_state = state.replace(
        active=new_active,
        cars=new_cars, s=s, ey=ey, epsi=epsi,
        laps=state.laps + crossings,
        last_cross_t=np.where(crossed, t_cross, state.last_cross_t),
        last_lap_s=np.where(timed, lap_time, state.last_lap_s),
        best_lap_s=np.where(timed, np.minimum(state.best_lap_s, lap_time), state.best_lap_s),
        rank=ranks(s, new_active),
        contact=contact,
        wall_contact=wall_hit,
        wall_speed=wall_speed,
        t=state.t + config.dt,
    )
    record = StepRecord(
        x=new["x"], y=new["y"], yaw=new["yaw"], vx=new["vx"], vy=new["vy"], r=new["r"],
        steer=new["steer"], ax=new["ax"], steer_cmd=steer, accel_cmd=accel,
        s=s, ey=ey, epsi=epsi, laps=new_state.laps, rank=new_state.rank,
        contact=np.where(contact.in_contact, contact.partner, -1), contact_speed=contact.rel_speed,
        wall=wall_hit, drag_scale=drag_scale, active=active, tactic=np.full(shape, -1, np.int32),
    )
    return new_state, record

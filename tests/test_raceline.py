"""Minimum-curvature race line and forward-backward speed profile (host side)."""

from __future__ import annotations

import time

import numpy as np
import pytest
from scipy.spatial import cKDTree

from jaxrace.errors import JaxraceError
from jaxrace.track.raceline import (
    closed_curvature,
    kappa2_integral,
    left_normals,
    min_curvature_offsets,
    race_line_xy,
    resample_closed,
)
from jaxrace.track.speed import GGVLimits, cornering_speed, speed_profile

HALF_WIDTH_M = 0.95  # AV-21-like car, 1.9 m wide
MARGIN_M = 0.5  # our clearance beyond the car's half width
# TUM's Monza race line keeps about 0.75 m from the edges (measured below), so
# the like-for-like comparison gives our optimiser that same clearance.
TUM_CLEARANCE_M = 0.75


# ----------------------------------------------------------------------------
# Synthetic tracks.


def circle(radius, spacing=1.0, ccw=True):
    n = int(round(2 * np.pi * radius / spacing))
    th = np.arange(n) * 2 * np.pi / n
    xy = radius * np.stack([np.cos(th), np.sin(th)], axis=1)
    return xy if ccw else xy[::-1].copy()


def stadium(straight, radius, spacing=1.0):
    """Counter-clockwise oval: a straight along +x from (0, -R), a left half
    circle, the back straight, a left half circle. Returns xy and the lap length."""
    length = 2 * straight + 2 * np.pi * radius
    n = int(round(length / spacing))
    s = np.arange(n) * length / n
    xy = np.zeros((n, 2))
    turn = np.pi * radius
    for i, si in enumerate(s):
        if si < straight:
            xy[i] = (si, -radius)
        elif si < straight + turn:
            a = (si - straight) / radius - np.pi / 2
            xy[i] = (straight + radius * np.cos(a), radius * np.sin(a))
        elif si < 2 * straight + turn:
            xy[i] = (straight - (si - straight - turn), radius)
        else:
            a = (si - 2 * straight - turn) / radius + np.pi / 2
            xy[i] = (radius * np.cos(a), radius * np.sin(a))
    return xy, length


def blob(spacing=1.0):
    """An asymmetric closed road with varying widths (no symmetry to lean on)."""
    th = np.linspace(0, 2 * np.pi, 720, endpoint=False)
    r = 250 * (1 + 0.15 * np.cos(2 * th) + 0.08 * np.sin(3 * th) + 0.03 * np.cos(7 * th))
    xy = r[:, None] * np.stack([np.cos(th), np.sin(th)], axis=1)
    w_left = 6.0 + 1.5 * np.sin(th)
    w_right = 6.5 - 1.0 * np.cos(2 * th)
    return resample_closed(xy, spacing, w_left, w_right)


# ----------------------------------------------------------------------------
# Curvature.


@pytest.mark.parametrize("ccw", [True, False])
def test_closed_curvature_of_a_circle(ccw):
    kappa, ds = closed_curvature(circle(50.0, spacing=2.0, ccw=ccw))
    np.testing.assert_allclose(kappa, (1 if ccw else -1) / 50.0, rtol=1e-3)
    np.testing.assert_allclose(ds.sum(), 2 * np.pi * 50.0, rtol=1e-3)
    assert kappa2_integral(circle(50.0, 2.0)) == pytest.approx(2 * np.pi / 50.0, rel=1e-3)


def test_resample_closed_is_uniform_and_keeps_columns():
    xy, wl, wr = blob(spacing=1.0)
    seg = np.linalg.norm(np.roll(xy, -1, 0) - xy, axis=1)
    assert seg.max() - seg.min() < 1e-3
    assert wl.min() >= 4.5 - 1e-9 and wl.max() <= 7.5 + 1e-9
    assert wr.min() >= 5.5 - 1e-9 and wr.max() <= 7.5 + 1e-9


# ----------------------------------------------------------------------------
# Race line: sanity on shapes whose answer is known.


@pytest.mark.parametrize("exact_normals", [False, True])
def test_ring_line_takes_the_inner_edge(exact_normals):
    # With the first derivatives frozen (as in TUM's method) each QP prefers
    # the line with less bending per reference step, i.e. the shorter one: a
    # constant-width ring is driven on its inner edge, which is also the
    # quicker lap (lap time ~ sqrt(r) at the grip limit), though the bending
    # energy sum kappa^2 ds = 2 pi / r alone would pick the outer edge.
    xy = circle(200.0)
    w = np.full(len(xy), 6.0)
    normals = -xy / 200.0 if exact_normals else None  # left of a CCW ring = inward
    res = min_curvature_offsets(xy, w, w, HALF_WIDTH_M, MARGIN_M, normals=normals)
    edge = 6.0 - HALF_WIDTH_M - MARGIN_M
    assert res.converged
    np.testing.assert_allclose(res.ey, edge, atol=1e-6)
    assert res.kappa2_integral == pytest.approx(2 * np.pi / (200.0 - edge), rel=1e-3)


def test_oval_line_apexes_inside_and_is_symmetric():
    straight, radius, w = 600.0, 150.0, 8.0
    xy, length = stadium(straight, radius)
    n = len(xy)
    ww = np.full(n, w)
    res = min_curvature_offsets(xy, ww, ww, HALF_WIDTH_M, MARGIN_M)
    lim = w - HALF_WIDTH_M - MARGIN_M
    s = np.arange(n) * length / n
    mid_turn = int(np.argmin(np.abs(s - (straight + np.pi * radius / 2))))
    mid_straight = int(np.argmin(np.abs(s - straight / 2)))
    assert res.converged
    assert res.ey[mid_turn] == pytest.approx(lim, abs=0.02)  # apex on the inside (left)
    assert res.ey[mid_straight] == pytest.approx(-lim, abs=0.02)  # outside on the straight
    # The oval looks the same after half a lap.
    np.testing.assert_allclose(res.ey, np.roll(res.ey, -n // 2), atol=5e-3)
    assert res.kappa2_integral < 0.9 * kappa2_integral(xy)
    lap_line = speed_profile(*closed_curvature(race_line_xy(xy, res.ey)), GGVLimits()).lap_time_s
    lap_centre = speed_profile(*closed_curvature(xy), GGVLimits()).lap_time_s
    assert lap_line < 0.98 * lap_centre


def test_mirrored_track_gives_mirrored_line():
    xy, wl, wr = blob()
    res = min_curvature_offsets(xy, wl, wr, HALF_WIDTH_M, MARGIN_M)
    mirrored = xy * np.array([-1.0, 1.0])
    res_m = min_curvature_offsets(mirrored, wr, wl, HALF_WIDTH_M, MARGIN_M)
    np.testing.assert_allclose(res_m.ey, -res.ey, atol=1e-6)
    assert res_m.kappa2_integral == pytest.approx(res.kappa2_integral, rel=1e-8)


def test_start_point_does_not_matter():
    xy, wl, wr = blob()
    res = min_curvature_offsets(xy, wl, wr, HALF_WIDTH_M, MARGIN_M)
    k = 1234
    res_r = min_curvature_offsets(np.roll(xy, -k, 0), np.roll(wl, -k), np.roll(wr, -k),
                                  HALF_WIDTH_M, MARGIN_M)
    # The knots fall elsewhere on the road; on this gentle shape the objective
    # is flat enough that the line shifts by centimetres at the same cost.
    np.testing.assert_allclose(res_r.ey, np.roll(res.ey, -k), atol=0.1)
    assert res_r.kappa2_integral == pytest.approx(res.kappa2_integral, rel=1e-3)


def test_race_line_xy_and_bounds_on_a_varying_road():
    xy, wl, wr = blob()
    res = min_curvature_offsets(xy, wl, wr, HALF_WIDTH_M, MARGIN_M)
    clearance = HALF_WIDTH_M + MARGIN_M
    assert np.all(res.ey <= wl - clearance + 1e-9) and np.all(res.ey >= -(wr - clearance) - 1e-9)
    line = race_line_xy(xy, res.ey)
    np.testing.assert_allclose(line, xy + res.ey[:, None] * left_normals(xy))
    assert kappa2_integral(line) == pytest.approx(res.kappa2_integral)
    assert res.kappa2_integral < kappa2_integral(xy)
    # Handing in the same normals explicitly changes nothing.
    res_n = min_curvature_offsets(xy, wl, wr, HALF_WIDTH_M, MARGIN_M, normals=left_normals(xy))
    np.testing.assert_allclose(res_n.ey, res.ey, atol=1e-9)


def test_bad_inputs_name_the_problem():
    xy = circle(100.0)
    w = np.full(len(xy), 4.0)
    narrow = w.copy()
    narrow[77] = 0.5
    with pytest.raises(JaxraceError, match="too narrow.*index 77"):
        min_curvature_offsets(xy, narrow, narrow, HALF_WIDTH_M, MARGIN_M)
    with pytest.raises(JaxraceError, match="repeats a point"):
        w1 = np.append(w, 4.0)
        min_curvature_offsets(np.vstack([xy, xy[:1]]), w1, w1, HALF_WIDTH_M, MARGIN_M)
    with pytest.raises(JaxraceError, match="w_left must have shape"):
        min_curvature_offsets(xy, w[:-1], w, HALF_WIDTH_M, MARGIN_M)
    with pytest.raises(JaxraceError, match="normals must be unit vectors"):
        min_curvature_offsets(xy, w, w, HALF_WIDTH_M, MARGIN_M, normals=np.zeros_like(xy))
    bad = xy.copy()
    bad[5, 1] = np.nan
    with pytest.raises(JaxraceError, match="non-finite point at row 5"):
        closed_curvature(bad)


# ----------------------------------------------------------------------------
# Race line: Monza against TUM's optimiser.


@pytest.fixture(scope="module")
def monza(shared_tracks):
    raw = np.loadtxt(shared_tracks / "tracks" / "Monza.csv", delimiter=",")
    tum = np.loadtxt(shared_tracks / "racelines" / "Monza.csv", delimiter=",")
    xy, w_right, w_left = resample_closed(raw[:, :2], 1.0, raw[:, 2], raw[:, 3])
    return xy, w_left, w_right, resample_closed(tum, 1.0)[0]


def _inside(ey, w_left, w_right, clearance):
    return np.all(ey <= w_left - clearance + 1e-9) and np.all(ey >= -(w_right - clearance) - 1e-9)


@pytest.mark.slow
def test_tum_monza_line_keeps_0p75_m_from_the_edges(monza):
    # Why the like-for-like comparison uses 0.75 m: TUM's line hugs the edges
    # at that distance. Offset of each TUM point from the nearest centre point.
    xy, w_left, w_right, tum = monza
    _, j = cKDTree(xy).query(tum)
    ey = np.einsum("ij,ij->i", tum - xy[j], left_normals(xy)[j])
    clearance = np.minimum(w_left[j] - ey, w_right[j] + ey)
    assert np.percentile(clearance, 5) == pytest.approx(TUM_CLEARANCE_M, abs=0.05)


@pytest.mark.slow
def test_monza_matches_tum_at_the_same_clearance(monza):
    xy, w_left, w_right, tum = monza
    res = min_curvature_offsets(xy, w_left, w_right, TUM_CLEARANCE_M, 0.0)
    assert res.converged
    assert _inside(res.ey, w_left, w_right, TUM_CLEARANCE_M)
    ours = kappa2_integral(resample_closed(race_line_xy(xy, res.ey), 1.0)[0])
    ratio = ours / kappa2_integral(tum)
    assert ratio <= 1.05, f"sum kappa^2 ds: ours / TUM = {ratio:.4f}"  # measured 1.030
    # Same speed model on both lines: lap times within 0.5 %.
    limits = GGVLimits()
    lap_ours = speed_profile(*closed_curvature(race_line_xy(xy, res.ey)), limits).lap_time_s
    lap_tum = speed_profile(*closed_curvature(tum), limits).lap_time_s
    assert lap_ours == pytest.approx(lap_tum, rel=5e-3)


@pytest.mark.slow
def test_monza_line_and_profile_for_our_car(monza):
    xy, w_left, w_right, tum = monza
    clearance = HALF_WIDTH_M + MARGIN_M
    res = min_curvature_offsets(xy, w_left, w_right, HALF_WIDTH_M, MARGIN_M)
    kappa, ds = closed_curvature(race_line_xy(xy, res.ey))
    prof = speed_profile(kappa, ds, GGVLimits())
    assert res.converged
    assert _inside(res.ey, w_left, w_right, clearance)
    # A corridor 1.4 m narrower than TUM's costs curvature: measured 1.175.
    ours = kappa2_integral(resample_closed(race_line_xy(xy, res.ey), 1.0)[0])
    ratio = ours / kappa2_integral(tum)
    assert ratio <= 1.25, f"ours / TUM = {ratio:.4f}"
    centre_lap = speed_profile(*closed_curvature(xy), GGVLimits()).lap_time_s
    assert prof.lap_time_s < 0.95 * centre_lap
    assert 90.0 < prof.lap_time_s < 115.0


# ----------------------------------------------------------------------------
# Speed profile.

NO_DRAG = GGVLimits(drag_coeff=0.0)


def _ring(radius, n=600):
    return np.full(n, 1.0 / radius), np.full(n, 2 * np.pi * radius / n)


def test_circle_speed_is_the_cornering_limit():
    lim, radius = NO_DRAG, 60.0
    prof = speed_profile(*_ring(radius), lim)
    down = lim.downforce_coeff / lim.mass
    v = np.sqrt(lim.mu * lim.g * radius / (1 - lim.mu * down * radius))
    np.testing.assert_allclose(prof.v, v, rtol=1e-9)
    np.testing.assert_allclose(prof.ax, 0.0, atol=1e-9)
    assert prof.lap_time_s == pytest.approx(2 * np.pi * radius / v, rel=1e-9)


def test_grip_margin_comes_off_the_grip_radius():
    """A margin a_m plans the turn at mu a_n - a_m, and brakes within what is left of that radius."""
    radius, margin = 60.0, 3.0
    lim = NO_DRAG._replace(grip_margin=margin)
    down = lim.downforce_coeff / lim.mass
    v = np.sqrt((lim.mu * lim.g - margin) * radius / (1 - lim.mu * down * radius))
    np.testing.assert_allclose(speed_profile(*_ring(radius), lim).v, v, rtol=1e-9)
    assert v < speed_profile(*_ring(radius), NO_DRAG).v[0]
    kappa, ds = _kidney()
    planned = speed_profile(kappa, ds, GGVLimits(grip_margin=margin))
    full = speed_profile(kappa, ds, GGVLimits())
    assert np.all(planned.v <= full.v + 1e-9) and planned.lap_time_s > full.lap_time_s
    with pytest.raises(JaxraceError, match="GGVLimits.grip_margin"):
        speed_profile(kappa, ds, GGVLimits(grip_margin=-1.0))


def test_brakes_are_a_force_limit_not_a_grip_share():
    """At speed the downforce raises the grip, not the brake system's force: braking stays at its limit plus drag."""
    n = 4001
    lim = GGVLimits(v_max=200.0, downforce_coeff=5.0, drag_coeff=0.0)
    prof = speed_profile(np.zeros(n), np.full(n - 1, 0.5), lim, closed=False, v_end=10.0)
    assert -prof.ax.min() == pytest.approx(lim.max_brake_accel, rel=1e-6)


def test_circle_speed_with_drag_balances_thrust_and_grip():
    # Steady state on the ellipse (p = 2): (c_d v^2/m)^2 + (v^2/R)^2 = (mu (g + c_l v^2/m))^2.
    lim, radius = GGVLimits(), 60.0
    prof = speed_profile(*_ring(radius), lim)
    cd, cl = lim.drag_coeff / lim.mass, lim.downforce_coeff / lim.mass
    v = np.sqrt(lim.mu * lim.g / (np.hypot(cd, 1 / radius) - lim.mu * cl))
    np.testing.assert_allclose(prof.v, v, rtol=1e-6)
    assert np.all(prof.v < cornering_speed(np.full(len(prof.v), 1 / radius), lim))


def test_banking_raises_the_cornering_speed():
    lim, radius, bank = NO_DRAG, 60.0, np.deg2rad(20.0)
    flat = speed_profile(*_ring(radius), lim).v[0]
    banked = speed_profile(*_ring(radius), lim, bank=bank).v[0]
    down = lim.downforce_coeff / lim.mass
    c, s = np.cos(bank), np.sin(bank)
    v = np.sqrt(lim.g * radius * (lim.mu * c + s) / (c - lim.mu * s - lim.mu * down * radius))
    assert banked == pytest.approx(v, rel=1e-9)
    assert banked > 1.2 * flat
    # Banked the wrong way (a right turn with the left side low) it is slower.
    kappa, ds = _ring(radius)
    assert speed_profile(-kappa, ds, lim, bank=bank).v[0] < flat


def test_long_straight_approaches_the_power_drag_limit():
    lim = GGVLimits(v_max=200.0)
    n = 8001
    prof = speed_profile(np.zeros(n), np.full(n - 1, 1.0), lim, closed=False, v_start=0.0)
    v_top = (lim.power_w / lim.drag_coeff) ** (1 / 3)
    assert prof.v[0] == 0.0 and np.all(np.diff(prof.v) > 0)
    assert prof.v[-1] == pytest.approx(v_top, rel=1e-3) and prof.v[-1] < v_top
    assert np.max(prof.ax) <= lim.max_drive_accel + 1e-9
    # With a top-speed cap below it, the cap binds.
    capped = speed_profile(np.zeros(n), np.full(n - 1, 1.0), GGVLimits(v_max=70.0), closed=False)
    assert capped.v.max() == 70.0


def test_drivetrain_drag_in_the_profile():
    """A linear drag lowers the power-limited top speed; engine braking adds to the brakes, within grip."""
    n = 8001
    lim = GGVLimits(v_max=200.0, drag_linear=40.0)
    prof = speed_profile(np.zeros(n), np.full(n - 1, 1.0), lim, closed=False, v_start=0.0)
    lo, hi = 1.0, 200.0  # P / v = c_d v^2 + c_v v, by bisection
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if lim.power_w / mid > lim.drag_coeff * mid**2 + lim.drag_linear * mid else (lo, mid)
    assert prof.v[-1] == pytest.approx(lo, rel=1e-3) and prof.v[-1] < lo
    assert lo < (lim.power_w / lim.drag_coeff) ** (1 / 3)

    kappa, ds = _kidney()
    base = speed_profile(kappa, ds, GGVLimits())
    engine = GGVLimits(engine_brake_power_w=30e3)
    braked = speed_profile(kappa, ds, engine)
    assert braked.ax.min() < base.ax.min() and braked.lap_time_s < base.lap_time_s
    v_next = np.roll(braked.v, -1)
    cd, cl = engine.drag_coeff / engine.mass, engine.downforce_coeff / engine.mass
    a_n = engine.g + cl * v_next**2
    brake = np.minimum(engine.mu * a_n, engine.max_brake_accel
                       + engine.engine_brake_power_w / (engine.mass * v_next)) + cd * v_next**2
    assert np.all(-braked.ax <= brake + 1e-9)
    # Brakes that already reach the grip leave the engine nothing to add.
    grip = GGVLimits(max_brake_accel=100.0)
    np.testing.assert_allclose(speed_profile(kappa, ds, grip._replace(engine_brake_power_w=30e3)).v,
                               speed_profile(kappa, ds, grip).v, rtol=1e-12)
    with pytest.raises(JaxraceError, match="GGVLimits.drag_linear"):
        speed_profile(kappa, ds, GGVLimits(drag_linear=-1.0))


def _kidney(n=3000):
    """Closed curvature sequence: two hairpins and two straights, braking across the start."""
    s = np.arange(n) / n
    kappa = 0.05 * np.exp(-((s - 0.02) / 0.01) ** 2) + 0.02 * np.exp(-((s - 0.55) / 0.03) ** 2)
    return kappa, np.full(n, 2.0)


def test_closed_profile_is_periodic():
    kappa, ds = _kidney()
    n = len(kappa)
    prof = speed_profile(kappa, ds, GGVLimits())
    # The middle lap of three laps driven as one open path is the closed lap.
    open3 = speed_profile(np.tile(kappa, 3), np.tile(ds, 3)[:-1], GGVLimits(), closed=False)
    np.testing.assert_allclose(open3.v[n:2 * n], prof.v, rtol=1e-12)
    assert open3.v[2 * n] == pytest.approx(prof.v[0], rel=1e-12)
    # Starting the lap elsewhere changes nothing.
    k = 1111
    rolled = speed_profile(np.roll(kappa, -k), np.roll(ds, -k), GGVLimits())
    np.testing.assert_allclose(rolled.v, np.roll(prof.v, -k), rtol=1e-12)
    assert rolled.lap_time_s == pytest.approx(prof.lap_time_s, rel=1e-12)


def test_profile_respects_the_limits():
    kappa, ds = _kidney()
    lim = GGVLimits()
    prof = speed_profile(kappa, ds, lim)
    v, v_next = prof.v, np.roll(prof.v, -1)
    assert np.all(v <= cornering_speed(kappa, lim) + 1e-9)
    cd, cl = lim.drag_coeff / lim.mass, lim.downforce_coeff / lim.mass
    drive = np.minimum(lim.max_drive_accel, lim.power_w / lim.mass / v) - cd * v**2
    # The brake system's limit is a force: it does not grow with downforce as the grip does.
    brake = np.minimum(lim.mu * (lim.g + cl * v_next**2), lim.max_brake_accel) + cd * v_next**2
    assert np.all(prof.ax <= drive + 1e-9)
    assert np.all(-prof.ax <= brake + 1e-9)
    assert prof.ax.min() < -0.8 * lim.max_brake_accel  # it does brake hard somewhere


def test_speed_profile_is_fast_on_a_long_lap():
    kappa, ds = _kidney(n=6000)
    t0 = time.perf_counter()
    speed_profile(kappa, ds, GGVLimits(), bank=np.full(6000, 0.05), mu=np.full(6000, 1.4))
    assert time.perf_counter() - t0 < 2.0


def test_speed_profile_rejects_bad_inputs():
    kappa, ds = _kidney(n=100)
    with pytest.raises(JaxraceError, match=r"ds must have shape \(100,\)"):
        speed_profile(kappa, ds[:-1], GGVLimits())
    with pytest.raises(JaxraceError, match="GGVLimits.mass"):
        speed_profile(kappa, ds, GGVLimits(mass=-1.0))
    with pytest.raises(JaxraceError, match="mu must be positive"):
        speed_profile(kappa, ds, GGVLimits(), mu=np.zeros(100))

"""Track geometry, Frenet coordinates, built-ins, loaders and their error messages."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxrace.errors import JaxraceError
from jaxrace.track import (
    builtin_track,
    export_track,
    frenet_global,
    frenet_local,
    from_frenet,
    load_track_file,
    load_tum_trajectory,
    load_tumftm_csv,
    lvms_outline,
    make_track,
    procedural_outline,
    to_frenet,
)
from jaxrace.track.prepare import segments_intersect


@functools.lru_cache(maxsize=None)
def _oval():
    xy, wl, wr, bank, _ = lvms_outline()
    return make_track(xy, wl, wr, bank, name="lvms-geometry")


@functools.lru_cache(maxsize=None)
def _procedural(seed):
    xy, wl, wr = procedural_outline(seed)
    return make_track(xy, wl, wr, name=f"p{seed}")


# One compiled function per track shape, shared by the tests.
_to_world = jax.jit(jax.vmap(from_frenet, in_axes=(None, 0, 0)))
_global = jax.jit(jax.vmap(frenet_global, in_axes=(None, 0, 0)))
_local = jax.jit(jax.vmap(frenet_local, in_axes=(None, 0, 0, 0)))


def _random_frenet(track, n, key, lap_range=(0, 1)):
    k1, k2, k3 = jax.random.split(key, 3)
    s = jax.random.uniform(k1, (n,), minval=lap_range[0] * track.length, maxval=lap_range[1] * track.length)
    frac = jax.random.uniform(k2, (n,), minval=-0.999, maxval=0.999)
    wl = jnp.interp(jnp.mod(s, track.length), jnp.arange(track.num_points) * track.ds, track.w_left)
    wr = jnp.interp(jnp.mod(s, track.length), jnp.arange(track.num_points) * track.ds, track.w_right)
    ey = jnp.where(frac > 0, frac * wl, frac * wr)
    epsi = jax.random.uniform(k3, (n,), minval=-1.0, maxval=1.0)
    return s, ey, epsi


@pytest.mark.parametrize("which", ["oval", "procedural"])
def test_frenet_round_trip_inside_the_track(which):
    track = _oval() if which == "oval" else _procedural(3)
    s, ey, epsi = _random_frenet(track, 4000, jax.random.PRNGKey(0))
    xy, heading = _to_world(track, s, ey)
    s2, ey2, epsi2 = _global(track, xy, heading + epsi)
    xy2, _ = _to_world(track, s2, ey2)
    ds_ = np.asarray((s2 - s + track.length / 2) % track.length - track.length / 2)
    assert np.max(np.abs(ds_)) < 0.01
    assert np.max(np.abs(np.asarray(ey2 - ey))) < 0.01
    assert np.max(np.linalg.norm(np.asarray(xy2 - xy), axis=1)) < 0.01
    assert np.max(np.abs(np.asarray((epsi2 - epsi + np.pi) % (2 * np.pi) - np.pi))) < 1e-3


def test_frenet_local_counts_laps_and_crosses_the_seam():
    track = _oval()
    length = float(track.length)
    # Points either side of the start/finish line on lap 3, hints just behind them.
    s = jnp.array([3 * length - 0.4, 3 * length + 0.3, 3 * length + 0.9, 5 * length + 10.0], jnp.float32)
    ey = jnp.array([2.0, -3.0, 0.5, -7.0], jnp.float32)
    xy, heading = _to_world(track, s, ey)
    hint = s - 0.9
    s2, ey2, _ = _local(track, xy, heading, hint)
    np.testing.assert_allclose(np.asarray(s2), np.asarray(s), atol=0.01)
    np.testing.assert_allclose(np.asarray(ey2), np.asarray(ey), atol=0.01)


def test_local_search_matches_global_for_moving_points():
    track = _procedural(5)
    s, ey, epsi = _random_frenet(track, 2000, jax.random.PRNGKey(1), lap_range=(0, 4))
    xy, heading = _to_world(track, s, ey)
    # The previous progress is up to 2.5 m behind (a car at 100 m/s moves 1 m
    # in a step; the rest is margin for collision corrections) or 1.5 m ahead.
    hint = s - jax.random.uniform(jax.random.PRNGKey(2), s.shape, minval=-1.5, maxval=2.5)
    s_loc, ey_loc, _ = _local(track, xy, heading, hint)
    np.testing.assert_allclose(np.asarray(s_loc), np.asarray(s), atol=0.01)
    np.testing.assert_allclose(np.asarray(ey_loc), np.asarray(ey), atol=0.01)


def test_a_spacing_too_fine_for_the_local_search_is_refused():
    xy = np.stack([100 * np.cos(np.linspace(0, 2 * np.pi, 200, endpoint=False)),
                   60 * np.sin(np.linspace(0, 2 * np.pi, 200, endpoint=False))], axis=-1)
    w = np.full(200, 6.0)
    with pytest.raises(JaxraceError, match="spacing must be at least 0.3 m, got 0.1"):
        make_track(xy, w, w, name="fine", spacing=0.1)
    assert make_track(xy, w, w, name="ok", spacing=0.3).ds > 0.29


def test_to_frenet_falls_back_to_global_search_with_a_wrong_hint():
    track = _oval()
    xy, heading = from_frenet(track, 1234.5, 1.5)
    s, ey, _ = jax.jit(to_frenet)(track, xy, heading, jnp.float32(200.0))
    np.testing.assert_allclose(float(s), 1234.5, atol=0.01)
    np.testing.assert_allclose(float(ey), 1.5, atol=0.01)


def test_jit_and_vmap_equal_eager():
    track = _procedural(1)
    s, ey, _ = _random_frenet(track, 16, jax.random.PRNGKey(3))
    batched = _to_world(track, s, ey)[0]
    for i in range(4):
        eager = from_frenet(track, s[i], ey[i])[0]
        np.testing.assert_allclose(np.asarray(batched[i]), np.asarray(eager), atol=1e-4)
        g = frenet_global(track, batched[i], 0.0)
        gb = _global(track, batched, jnp.zeros(16))
        np.testing.assert_allclose(float(g[0]), float(gb[0][i]), atol=1e-4)


def test_lvms_geometry_matches_published_figures():
    track = _oval()
    assert 2440 < float(track.length) < 2480  # racing-facts.md 2.3: 2462 m (TUM centre line 2472 m)
    assert track.direction() == 1  # counter-clockwise
    bank = np.rad2deg(np.asarray(track.bank))
    assert np.isclose(bank.max(), 20.0, atol=0.01)
    curv = np.asarray(track.curvature)
    turns = curv > 0.995 / 232.0  # the turn cores (the clothoids ramp the banking)
    assert turns.sum() > 2 * 400
    np.testing.assert_allclose(bank[turns], 20.0, atol=0.3)
    # The start/finish line is on the front stretch (9 deg), the back stretch is 6 deg.
    assert np.isclose(bank[0], 9.0, atol=0.01)
    half = track.num_points // 2
    assert np.isclose(bank[half], 6.0, atol=0.01)
    width = np.asarray(track.w_left + track.w_right)
    np.testing.assert_allclose(width, 15.0, atol=1e-3)
    span = np.ptp(np.asarray(track.xy), axis=0)
    assert 930 < span[0] < 960 and 540 < span[1] < 570  # 946 m x 552 m
    np.testing.assert_allclose(1.0 / curv.max(), 232.0, rtol=0.01)


@pytest.mark.parametrize("seed", range(0, 40))
def test_procedural_tracks_are_valid(seed):
    xy, wl, wr = procedural_outline(seed)
    assert segments_intersect(xy) is None
    length = np.linalg.norm(np.roll(xy, -1, 0) - xy, axis=1).sum()
    assert 2400 < length < 4600
    assert np.all((wl + wr >= 11.0 - 1e-9) & (wl + wr <= 16.0 + 1e-9))
    # A car can drive it: radius of curvature at least 30 m and never below the half width.
    d1 = (np.roll(xy, -1, 0) - np.roll(xy, 1, 0)) / 2
    d2 = np.roll(xy, -1, 0) - 2 * xy + np.roll(xy, 1, 0)
    kappa = np.abs(d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]) / np.linalg.norm(d1, axis=1) ** 3
    assert kappa.max() < 1 / 29.0
    assert np.all(kappa * np.maximum(wl, wr) < 0.5)


def test_procedural_is_deterministic_and_seeds_differ():
    a = procedural_outline(7)[0]
    b = procedural_outline(7)[0]
    c = procedural_outline(8)[0]
    np.testing.assert_array_equal(a, b)
    assert a.shape != c.shape or not np.allclose(a, c)


def test_unknown_builtin_names_the_choices():
    with pytest.raises(JaxraceError, match="unknown track 'daytona'.*lvms"):
        builtin_track("daytona")
    with pytest.raises(JaxraceError, match="seed must be a non-negative integer"):
        builtin_track("procedural:abc")


def test_tumftm_loader_reads_monza(shared_tracks):
    track = load_tumftm_csv(shared_tracks / "tracks" / "Monza.csv")
    assert abs(float(track.length) - 5790) < 15
    assert track.direction() == -1  # Monza runs clockwise
    raw = np.loadtxt(shared_tracks / "tracks" / "Monza.csv", delimiter=",", comments="#")
    # Every raw point lies on the resampled centre line (ey ~ 0).
    s, ey, _ = _global(track, jnp.asarray(raw[:, :2], jnp.float32), jnp.zeros(len(raw)))
    assert np.max(np.abs(np.asarray(ey))) < 0.05
    # Widths are kept: right is w_tr_right_m.
    w_r = np.interp(np.asarray(s), np.arange(track.num_points) * float(track.ds), np.asarray(track.w_right))
    np.testing.assert_allclose(w_r, raw[:, 2], atol=0.05)


def test_tumftm_loader_reads_ims(shared_tracks):
    track = load_tumftm_csv(shared_tracks / "tracks" / "IMS.csv")
    assert abs(float(track.length) - 4022) < 15
    assert track.direction() == 1
    np.testing.assert_array_equal(np.asarray(track.bank), 0.0)


def test_tum_trajectory_loader_reads_lvms_with_banking(shared_tracks):
    path = shared_tracks / "tum_sim_vehicle_dynamics" / "traj_ltpl_cl_LVMS_GPS.csv"
    track = load_tum_trajectory(path)
    assert 2450 < float(track.length) < 2495  # geometric centre line 2472 m
    assert track.direction() == 1
    bank = np.rad2deg(np.asarray(track.bank))
    assert np.isclose(bank.max(), 20.0, atol=0.2)
    assert bank.min() > 5.5  # 6 deg back stretch, 9 deg front stretch, all positive on a CCW oval
    assert load_track_file(path).num_points == track.num_points


def test_export_and_reload_round_trip(tmp_path):
    track = _procedural(2)
    path, line = export_track(track, tmp_path)
    assert line is None  # no race line computed on this one
    back = load_tumftm_csv(path)
    assert abs(float(back.length) - float(track.length)) < 0.05
    s, ey, _ = _global(back, track.xy[::7], jnp.zeros(track.xy[::7].shape[0]))
    assert np.max(np.abs(np.asarray(ey))) < 0.01


def _write(tmp_path, text, name="t.csv"):
    p = tmp_path / name
    p.write_text(text)
    return p


def _square_rows(n=12, w="5,5"):
    ang = np.arange(n) * 2 * np.pi / n
    return "\n".join(f"{300 * np.cos(a):.3f},{300 * np.sin(a):.3f},{w}" for a in ang)


HEADER = "# x_m,y_m,w_tr_right_m,w_tr_left_m\n"


@pytest.mark.parametrize(
    "text, pattern",
    [
        ("# a,b,c\n1,2,3\n", r"t.csv:1: expected the header"),
        (HEADER + "1,2,3\n", r"t.csv:2: expected 4 values"),
        (HEADER + "1,2,x,4\n", r"t.csv:2: 'x' is not a number"),
        (HEADER + "1,nan,3,4\n", r"t.csv:2: non-finite value"),
        (HEADER + "1,2,3,4\n2,3,3,4\n", r"needs at least 8 points, got 2"),
        (HEADER + _square_rows(12, "5,-1"), r"t.csv:2: w_tr_left_m = -1 m; widths must be > 0"),
        (HEADER + _square_rows(12, "0,4"), r"t.csv:2: w_tr_right_m = 0 m"),
        (HEADER + "0,0,3,3\n100,100,3,3\n100,0,3,3\n0,100,3,3\n-50,50,3,3\n-60,20,3,3\n-50,-20,3,3\n"
         "-20,-40,3,3\n", r"t.csv: the centre line crosses itself at \(x, y\) = \(50.0, 50.0\) m"),
    ],
)
def test_bad_track_files_name_the_problem(tmp_path, text, pattern):
    path = _write(tmp_path, text)
    with pytest.raises(JaxraceError, match=pattern):
        load_tumftm_csv(path)


def test_missing_file_and_bad_ltpl_header(tmp_path):
    with pytest.raises(JaxraceError, match="nope.csv: no such track file"):
        load_track_file(tmp_path / "nope.csv")
    path = _write(tmp_path, "# x_ref_m; y_ref_m; width_right_m\n1;2;3\n", "l.csv")
    with pytest.raises(JaxraceError, match=r"l.csv:1: missing column\(s\) width_left_m, x_normvec_m"):
        load_tum_trajectory(path)


def test_good_small_file_loads(tmp_path):
    path = _write(tmp_path, HEADER + _square_rows(24))
    track = load_tumftm_csv(path)
    np.testing.assert_allclose(float(track.length), 2 * np.pi * 300, rtol=2e-3)
    np.testing.assert_allclose(np.asarray(track.curvature), 1 / 300, rtol=0.02)

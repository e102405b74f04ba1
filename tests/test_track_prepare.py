"""Track preparation: hairpins tighter than the half width, crossovers, self-contact, sizes, every TUMFTM track."""

from __future__ import annotations

import functools
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxrace.cli import main
from jaxrace.errors import JaxraceError
from jaxrace.race.collision import CollisionConfig, resolve_collisions
from jaxrace.race.grid import init_state, race_params
from jaxrace.race.rollout import constant_driver, rollout
from jaxrace.track import export_track, frenet_local, from_frenet, load_tumftm_csv, make_track
from jaxrace.track import prepare
from jaxrace.track.prepare import FOLD_MARGIN, crossing_sites, segments_intersect
from jaxrace.vehicle.params import av21

HEADER = "# x_m,y_m,w_tr_right_m,w_tr_left_m\n"

# One compiled function per track shape, shared by the tests.
_to_world = jax.jit(jax.vmap(from_frenet, in_axes=(None, 0, 0)))
_local = jax.jit(jax.vmap(frenet_local, in_axes=(None, 0, 0, 0)))


def _write_csv(tmp_path, xy, w_left, w_right, name="t.csv"):
    rows = [f"{x:.6f},{y:.6f},{wr:.4f},{wl:.4f}" for (x, y), wl, wr in
            zip(np.asarray(xy), np.broadcast_to(w_left, len(xy)), np.broadcast_to(w_right, len(xy)))]
    path = tmp_path / name
    path.write_text(HEADER + "\n".join(rows) + "\n")
    return path


# ---------------------------------------------------------------------------
# A hairpin tighter than the half width


HAIRPIN_RADIUS_M = 6.0
HALF_WIDTH_M = 8.0


def hairpin_outline(radius=HAIRPIN_RADIUS_M, half_width=HALF_WIDTH_M, spacing=2.0):
    """A counter-clockwise teardrop: a 60 m turn and a hairpin of ``radius``, 300 m apart, joined by their
    common tangents; ``half_width`` to each edge, so with the defaults the hairpin's inner (left) edge,
    8 m from a centre line of radius 6 m, would fold."""
    big, d = 60.0, 300.0
    phi = np.arcsin((big - radius) / d)
    lower = np.array([np.sin(phi), -np.cos(phi)])  # outward normal of the lower tangent
    upper = np.array([np.sin(phi), np.cos(phi)])
    c_big, c_pin = np.zeros(2), np.array([d, 0.0])

    def arc(centre, r, a0, a1):
        n = max(2, int(np.ceil(abs(a1 - a0) * r / spacing)))
        a = np.linspace(a0, a1, n, endpoint=False)
        return centre + r * np.stack([np.cos(a), np.sin(a)], axis=1)

    def straight(p0, p1):
        n = int(np.ceil(np.linalg.norm(p1 - p0) / spacing))
        return p0 + np.linspace(0.0, 1.0, n, endpoint=False)[:, None] * (p1 - p0)

    angle = lambda v: np.arctan2(v[1], v[0])  # noqa: E731
    xy = np.concatenate([
        straight(c_big + big * lower, c_pin + radius * lower),
        arc(c_pin, radius, angle(lower), angle(upper)),  # the hairpin, turning left
        straight(c_pin + radius * upper, c_big + big * upper),
        arc(c_big, big, angle(upper), angle(lower) + 2 * np.pi),
    ])
    return xy, np.full(len(xy), half_width), np.full(len(xy), half_width)


@functools.lru_cache(maxsize=None)
def _hairpin():
    xy, wl, wr = hairpin_outline()
    return make_track(xy, wl, wr, name="hairpin")


def _edge_progress(track, edge):
    """Per segment, the edge's advance along the centre line's tangent over the centre line's step."""
    xy = np.asarray(track.xy, np.float64)
    h = np.asarray(track.heading, np.float64)
    t = np.stack([np.cos(h), np.sin(h)], axis=1)
    e = np.asarray(edge, np.float64)
    step = np.linalg.norm(np.roll(xy, -1, 0) - xy, axis=1)
    return np.einsum("ij,ij->i", np.roll(e, -1, 0) - e, t) / step


def test_a_hairpin_tighter_than_the_half_width_loads_with_its_inner_width_clipped():
    xy, wl, wr = hairpin_outline()
    # The input's inner edge folds: radius 6 m, half width 8 m.
    assert HALF_WIDTH_M / HAIRPIN_RADIUS_M > 1
    track = _hairpin()
    kappa = np.asarray(track.curvature, np.float64)
    w_left = np.asarray(track.w_left, np.float64)
    w_right = np.asarray(track.w_right, np.float64)
    # Inner side (left in the left-hand hairpin) clipped to (1 - margin) / kappa, no more than
    # the curvature's peak (the spline's 1 / 5.6 m where the arc meets the straights) needs;
    # the outer side kept.
    assert np.max(kappa * w_left) <= 1.0 - FOLD_MARGIN + prepare.FOLD_SLACK + 1e-5
    pin = kappa > 0.9 / HAIRPIN_RADIUS_M
    assert pin.sum() > 10
    assert np.all(w_left[pin] > (1 - FOLD_MARGIN) * 0.9 * HAIRPIN_RADIUS_M)
    np.testing.assert_allclose(w_right, HALF_WIDTH_M, atol=0.05)
    # Away from the hairpin nothing changed.
    far = np.abs(np.arange(track.num_points) * float(track.ds) - float(np.argmax(kappa)) * float(track.ds))
    far = np.minimum(far, float(track.length) - far) > 60.0
    np.testing.assert_allclose(w_left[far], HALF_WIDTH_M, atol=0.05)
    # Neither edge folds: each advances along the track at every segment, and neither crosses itself.
    for edge in (track.left_edge(), track.right_edge()):
        assert np.min(_edge_progress(track, edge)) > FOLD_MARGIN - 0.01
        assert segments_intersect(np.asarray(edge, np.float64)) is None
    # The change is reported, with its size.
    prep = track.preparation
    assert prep.clip_places == 1
    np.testing.assert_allclose(prep.clip_max_m, HALF_WIDTH_M - (1 - FOLD_MARGIN) / kappa.max(), atol=0.05)
    # The arc, and the fade in and out (a running maximum and a running mean, each +-CLIP_SPREAD_M).
    assert np.pi * HAIRPIN_RADIUS_M < prep.clip_length_m < np.pi * HAIRPIN_RADIUS_M + 4 * prepare.CLIP_SPREAD_M + 2
    assert f"inner width clipped at 1 place, at most {prep.clip_max_m:.1f} m" in prep.summary()


def test_the_clip_fades_in_and_out_without_a_notch():
    track = _hairpin()
    w_left = np.asarray(track.w_left, np.float64)
    slope = np.abs(np.diff(np.concatenate([w_left, w_left[:1]]))) / float(track.ds)
    # The 3.5 m cut spreads over 2 CLIP_SPREAD_M: the edge moves in at about 0.17 m per metre,
    # where a clip point by point would cut it in one or two metres.
    assert slope.max() < 1.25 * track.preparation.clip_max_m / (2 * prepare.CLIP_SPREAD_M)


def test_frenet_round_trip_across_the_clipped_hairpin():
    track = _hairpin()
    kappa = np.asarray(track.curvature)
    k = int(np.argmax(kappa))
    s = (k + np.linspace(-12, 12, 97)) * float(track.ds)
    w_l = np.interp(s, np.arange(track.num_points) * float(track.ds), np.asarray(track.w_left))
    ey = np.linspace(-0.99 * HALF_WIDTH_M, 1.0, 97)
    ey = np.where(np.arange(97) % 2 == 0, ey, 0.99 * w_l)  # every other point at the clipped inner edge
    xy, heading = _to_world(track, jnp.asarray(s, jnp.float32), jnp.asarray(ey, jnp.float32))
    s2, ey2, _ = _local(track, xy, heading, jnp.asarray(s, jnp.float32) - 0.5)
    np.testing.assert_allclose(np.asarray(s2), s, atol=0.02)
    np.testing.assert_allclose(np.asarray(ey2), ey, atol=0.02)


def test_an_exported_clipped_track_loads_back_unchanged(tmp_path):
    track = _hairpin()
    path, _ = export_track(track, tmp_path)
    back = load_tumftm_csv(path)
    assert back.preparation.clip_places == 0 and back.preparation.smoothing_m == 0
    assert back.num_points == track.num_points
    np.testing.assert_allclose(np.asarray(back.w_left), np.asarray(track.w_left), atol=1e-3)
    np.testing.assert_allclose(np.asarray(back.xy), np.asarray(track.xy), atol=1e-3)


def test_tracks_show_reports_the_clip(tmp_path, capsys):
    xy, wl, wr = hairpin_outline()
    path = _write_csv(tmp_path, xy, wl, wr, "hairpin.csv")
    assert main(["tracks", "show", str(path), "--out", str(tmp_path / "h.png")]) == 0
    out = capsys.readouterr().out
    assert (tmp_path / "h.png").stat().st_size > 0
    assert "prepared: " in out and "inner width clipped at 1 place, at most 3.5 m" in out
    # tracks list takes the folder and reports the same figures, from the same place.
    assert main(["tracks", "list", str(tmp_path), "--json"]) == 0
    (row,) = json.loads(capsys.readouterr().out)
    assert row["name"] == "hairpin" and row["prepared"] in out
    assert row["preparation"]["clip_places"] == 1 and 3.4 < row["preparation"]["clip_max_m"] < 3.6


def test_a_bend_too_tight_for_any_road_is_refused():
    # A 1 m hairpin on a 3 m road: clipping the inner edge would leave 2.3 m.
    xy, wl, wr = hairpin_outline(radius=1.0, half_width=1.5, spacing=0.5)
    with pytest.raises(JaxraceError, match=r"pin: the bend at s = \d+\.\d m is too tight for a race track: "
                                           r"its radius of curvature 1\.\d+ m leaves 2\.\d+ m of road"):
        make_track(xy, wl, wr, name="pin", smoothing_m=0)


# ---------------------------------------------------------------------------
# A figure of eight


def figure_eight(num_points):
    """Lemniscate of Bernoulli, a = 300 m: 1573 m long, crossing itself at the origin at 90 deg.
    With num_points a multiple of 4, two points lie on the crossing; otherwise it falls mid-segment."""
    t = 2 * np.pi * np.arange(num_points) / num_points
    d = 1 + np.sin(t) ** 2
    xy = 300.0 * np.stack([np.cos(t) / d, np.sin(t) * np.cos(t) / d], axis=1)
    w = np.full(num_points, 6.0)
    return xy, w, w.copy()


@functools.lru_cache(maxsize=None)
def _eight():
    xy, wl, wr = figure_eight(402)
    return make_track(xy, wl, wr, name="eight", crossover=True)


@pytest.mark.parametrize("num_points", [400, 402])
def test_a_figure_of_eight_is_refused_unless_declared(num_points):
    xy, wl, wr = figure_eight(num_points)
    with pytest.raises(JaxraceError, match=r"eight: the centre line crosses itself at \(x, y\) = \(-?0\.0, -?0\.0\) m, "
                                           r"s = 393 m and 1180 m \(segments \d+ and \d+\); .*crossover=True"):
        make_track(xy, wl, wr, name="eight")
    track = make_track(xy, wl, wr, name="eight", crossover=True)
    (crossing,) = track.preparation.crossings
    np.testing.assert_allclose(crossing.xy, 0.0, atol=1e-6)
    np.testing.assert_allclose(crossing.angle_deg, 90.0, atol=1.0)
    np.testing.assert_allclose(np.diff(crossing.s), float(track.length) / 2, atol=1.0)
    assert "crossover at s = 393 m and 1180 m (90 deg)" in track.preparation.summary()


def test_frenet_follows_the_branch_of_the_previous_progress():
    track = _eight()
    s_a, s_b = track.preparation.crossings[0].s
    offsets = np.linspace(-20.0, 20.0, 41)
    ey = jnp.asarray(np.linspace(-5.0, 5.0, 41), jnp.float32)
    for s0 in (s_a, s_b):
        s = jnp.asarray(s0 + offsets, jnp.float32)
        xy, heading = _to_world(track, s, ey)
        s2, ey2, _ = _local(track, xy, heading, s - 0.8)
        np.testing.assert_allclose(np.asarray(s2), np.asarray(s), atol=0.02)
        np.testing.assert_allclose(np.asarray(ey2), np.asarray(ey), atol=0.02)
    # One place, two answers: the hint picks the branch.
    p, yaw = _to_world(track, jnp.full(2, s_a, jnp.float32), jnp.zeros(2, jnp.float32))
    s2, ey2, _ = _local(track, p, yaw, jnp.asarray([s_a, s_b], jnp.float32) - 0.8)
    np.testing.assert_allclose(np.asarray(s2), [s_a, s_b], atol=0.05)
    np.testing.assert_allclose(np.asarray(ey2), 0.0, atol=0.05)


def test_cars_on_the_two_branches_of_a_crossover_do_not_collide():
    """Two cars coast at 20 m/s through the crossing from 10 m before it, one on each branch."""
    track = _eight()
    s_a, s_b = track.preparation.crossings[0].s
    params = race_params(track, av21(), 2)
    state = init_state(params, jnp.asarray([s_a - 10.0, s_b - 10.0]), jnp.zeros(2), jnp.full(2, 20.0),
                       jnp.ones(2, bool))
    _, rec = jax.jit(lambda p, s: rollout(p, s, constant_driver(), (), jax.random.PRNGKey(0), 100))(params, state)
    rec = jax.tree.map(np.asarray, rec)
    gap = np.hypot(rec.x[:, 0] - rec.x[:, 1], rec.y[:, 0] - rec.y[:, 1])
    assert gap.min() < 0.5  # they did pass through the same place at the same time
    assert np.all(rec.contact == -1)
    # Each kept to its branch: progress grew smoothly by about 20 m.
    for car, s0 in enumerate((s_a, s_b)):
        assert np.all(np.diff(rec.s[:, car]) > 0.15) and np.all(np.diff(rec.s[:, car]) < 0.25)
        np.testing.assert_allclose(rec.s[-1, car], s0 + 10.0, atol=1.0)
        np.testing.assert_allclose(rec.ey[:, car], 0.0, atol=0.1)
    # Without their progress the two bodies at the crossing collide.
    k = int(np.argmin(gap))
    veh = params.vehicle
    vel = np.stack([rec.vx[k] * np.cos(rec.yaw[k]), rec.vx[k] * np.sin(rec.yaw[k])], axis=-1)
    args = (jnp.stack([rec.x[k], rec.y[k]], -1), rec.yaw[k], vel, rec.r[k], veh.mass, veh.iz, veh.length,
            veh.width, jnp.ones(2, bool))
    assert bool(resolve_collisions(CollisionConfig(), *args)[3].in_contact.all())
    assert not bool(resolve_collisions(CollisionConfig(), *args, progress=rec.s[k],
                                       lap_length=track.length)[3].in_contact.any())


def test_cli_crossover_needs_the_flag(tmp_path, capsys):
    xy, wl, wr = figure_eight(402)
    path = _write_csv(tmp_path, xy, wl, wr, "eight.csv")
    png = tmp_path / "e.png"
    assert main(["tracks", "show", str(path), "--out", str(png)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("jaxrace: error: ") and "crosses itself at (x, y)" in err[0]
    assert "--allow-crossover" in err[0] and not png.exists()
    assert main(["tracks", "show", str(path), "--out", str(png), "--allow-crossover"]) == 0
    assert "crossover at s = 393 m and 1180 m (90 deg)" in capsys.readouterr().out


# ---------------------------------------------------------------------------
# Touching, overlapping, doubling back, shallow or close crossings


def _circle(n=24, radius=300.0):
    a = 2 * np.pi * np.arange(n) / n
    return radius * np.stack([np.cos(a), np.sin(a)], axis=1)


def _paper_clip_overlap():
    """Two segments on y = 0 that overlap along each other (segments 0 and 6)."""
    return np.array([[0, 0], [100, 0], [100, -100], [300, -100], [300, 100], [150, 100], [150, 0], [50, 0],
                     [-100, 200], [-100, 0.5]], float)


@pytest.mark.parametrize("kind", ["vertex on vertex", "vertex on segment", "collinear overlap", "doubling back"])
def test_touching_and_overlapping_centre_lines_are_refused_even_when_declared(kind):
    if kind == "vertex on vertex":  # a far point moved onto point 0
        xy = _circle()
        xy[12] = xy[0]
        pattern = r"touches itself at \(x, y\) = \(300\.0, 0\.0\) m"
    elif kind == "vertex on segment":  # a point moved onto the middle of segment 0
        xy = _circle()
        xy[12] = 0.5 * (xy[0] + xy[1])
        pattern = r"touches itself at \(x, y\) = \(294\.9, 38\.8\) m, s = 39 m and \d+ m \(segments 0 and 11\)"
    elif kind == "collinear overlap":
        xy = _paper_clip_overlap()
        pattern = r"runs along itself at \(x, y\) = \(50\.0, 0\.0\) m, .*\(segments 0 and 6\)"
    else:
        xy = _circle()
        xy[6] = 0.5 * (xy[4] + xy[5])  # point 6 back on segment 4
        xy[7] = 2 * xy[5] - xy[4]
        pattern = r"doubles back onto itself at point 5"
    w = np.full(len(xy), 5.0)
    for declared in (False, True):
        with pytest.raises(JaxraceError, match=pattern):
            make_track(xy, w, w, name="bad", crossover=declared)


def test_a_declared_crossover_must_be_steep_and_far_apart():
    # A shallow figure of eight: the lemniscate squashed in y crosses at 2 * atan(0.25) = 28 deg.
    xy, wl, wr = figure_eight(402)
    with pytest.raises(JaxraceError, match=r"at 28 deg; a crossover must cross at 30 deg or more"):
        make_track(xy * [1.0, 0.25], wl, wr, name="flat", crossover=True)
    # A small loop: the branches cross 150 m apart along the track.
    t = 2 * np.pi * np.arange(200) / 200
    loop = np.stack([100 * np.cos(t) + 60 * np.cos(2 * t), 100 * np.sin(t) + 60 * np.sin(2 * t)], axis=1)
    sites = crossing_sites(loop)
    assert len(sites) == 1 and sites[0].crosses and sites[0].gap_m < 200
    with pytest.raises(JaxraceError, match=r"only \d+ m apart along the track; a crossover's branches must be at "
                                           r"least 200 m apart"):
        make_track(loop, np.full(200, 4.0), np.full(200, 4.0), name="loop", crossover=True)


def test_segments_intersect_matches_every_pair_on_closed_segments():
    """The sweep finds the same first contact as testing every pair with exact closed-segment predicates."""

    def closed_hit(a, b, c, d):
        def orient(u, v, w):
            return np.sign((v[0] - u[0]) * (w[1] - u[1]) - (v[1] - u[1]) * (w[0] - u[0]))

        def on(u, v, w):  # w on segment uv, given collinear
            return min(u[0], v[0]) <= w[0] <= max(u[0], v[0]) and min(u[1], v[1]) <= w[1] <= max(u[1], v[1])

        o1, o2, o3, o4 = orient(a, b, c), orient(a, b, d), orient(c, d, a), orient(c, d, b)
        if o1 * o2 < 0 and o3 * o4 < 0:
            return True
        return ((o1 == 0 and on(a, b, c)) or (o2 == 0 and on(a, b, d)) or (o3 == 0 and on(c, d, a))
                or (o4 == 0 and on(c, d, b)))

    def reference(xy):
        n = len(xy)
        for i in range(n):
            for j in range(i + 2, n):
                if j - i < n - 1 and closed_hit(xy[i], xy[(i + 1) % n], xy[j], xy[(j + 1) % n]):
                    return i, j
        return None

    rng = np.random.default_rng(5)
    found = 0
    for trial in range(80):
        n = int(rng.integers(4, 40))
        # Integer coordinates: the orientation tests are exact, so touching is decidable.
        if trial % 3 == 0:  # a random walk: many crossings, shared x ranges
            xy = np.cumsum(rng.integers(-3, 4, size=(n, 2)), axis=0).astype(float)
        else:  # a noisy circle: none or a few
            t = np.sort(rng.random(n)) * 2 * np.pi
            xy = np.round(np.stack([np.cos(t), np.sin(t)], 1) * 40 * (1 + rng.normal(0, 0.1 * (trial % 2), (n, 1))))
        if trial % 4 == 1:
            xy[rng.integers(n)] = xy[rng.integers(n)]  # a repeated point: a touch
        want = reference(xy)
        assert segments_intersect(xy) == want, trial
        found += want is not None
    assert 10 < found < 80  # both outcomes were tested


# ---------------------------------------------------------------------------
# Sizes no race track has


@pytest.mark.parametrize("scale, pattern", [
    (1000.0, r"the centre line is 1\.88\de\+06 m long .* edges are up to 5000 m from it .* in metres\?"),
    (1e6, r"the centre line is 1\.88\de\+09 m long"),
    (1e-3, r"the centre line is 1\.88\d m long"),
])
def test_implausible_sizes_are_refused_before_anything_is_allocated(tmp_path, monkeypatch, scale, pattern):
    def refuse(*args, **kwargs):
        raise AssertionError("resampled a track of implausible size")

    monkeypatch.setattr(prepare, "resample_closed", refuse)
    xy = _circle(48)
    path = _write_csv(tmp_path, xy * scale, 5.0 * scale, 5.0 * scale)
    with pytest.raises(JaxraceError, match=r"t.csv: not the size of a race track: " + pattern):
        load_tumftm_csv(path)


def test_a_road_narrower_than_a_car_is_refused():
    xy = _circle(48)
    w = np.full(48, 5.0)
    w_right = w.copy()
    w_right[7] = 0.5
    w_left = w.copy()
    w_left[7] = 1.0
    with pytest.raises(JaxraceError, match=r"narrow: point 7 has 1\.5 m from edge to edge; a race track has at "
                                           r"least 3 m"):
        make_track(xy, w_left, w_right, name="narrow")


# ---------------------------------------------------------------------------
# Every TUMFTM track


TUMFTM_TRACKS = ("Austin", "BrandsHatch", "Budapest", "Catalunya", "Hockenheim", "IMS", "Melbourne", "MexicoCity",
                 "Montreal", "Monza", "MoscowRaceway", "Norisring", "Nuerburgring", "Oschersleben", "Sakhir",
                 "SaoPaulo", "Sepang", "Shanghai", "Silverstone", "Sochi", "Spa", "Spielberg", "Suzuka",
                 "YasMarina", "Zandvoort")
# Inner widths wider than the smoothed centre line's radius allows (the old refusals).
FOLDING = ("Austin", "MoscowRaceway", "Norisring", "Sakhir", "Shanghai", "Sochi", "Spa", "YasMarina")


def test_the_list_is_the_whole_database(shared_tracks):
    assert sorted(p.stem for p in (shared_tracks / "tracks").glob("*.csv")) == sorted(TUMFTM_TRACKS)


@pytest.mark.parametrize("name", TUMFTM_TRACKS)
def test_every_tumftm_track_loads(shared_tracks, name):
    track = load_tumftm_csv(shared_tracks / "tracks" / f"{name}.csv", crossover=name == "Suzuka")
    kappa = np.asarray(track.curvature, np.float64)
    inner = np.where(kappa > 0, np.asarray(track.w_left), np.asarray(track.w_right))
    assert np.max(np.abs(kappa) * inner) <= 1.0 - FOLD_MARGIN + prepare.FOLD_SLACK + 1e-5
    for edge in (track.left_edge(), track.right_edge()):
        assert np.min(_edge_progress(track, edge)) > FOLD_MARGIN - 0.01
    prep = track.preparation
    assert 0 < prep.shift_max_m < 0.15  # smoothed below 10 m wavelength, the road kept in place
    assert (prep.clip_places > 0) == (name in FOLDING or name in ("Catalunya", "MexicoCity"))
    assert prep.clip_max_m < 2.0
    assert len(prep.crossings) == (name == "Suzuka")


def test_suzuka_is_refused_without_the_declaration(shared_tracks):
    with pytest.raises(JaxraceError, match=r"Suzuka.csv: the centre line crosses itself at \(x, y\) = \(-729\.\d, "
                                           r"-123\.\d\) m, s = 2546 m and 4923 m \(segments 509 and 984\)"):
        load_tumftm_csv(shared_tracks / "tracks" / "Suzuka.csv")

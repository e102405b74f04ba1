"""Feature extraction (ego frame windows, opponents, race line ahead, RCP) and the loader.

Scenes are scripted on an analytic stadium track (two 400 m straights joined
by 100 m radius half circles), so every expected value is known in closed
form; the loader reads a tiny dataset written with the store (no generator).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
import pytest

from jaxrace.data import features as Fe
from jaxrace.data import store as S
from jaxrace.data.format import CAR_FIELDS
from jaxrace.data.loader import Loader
from jaxrace.errors import JaxraceError
from jaxrace.track.frenet import from_frenet, interp_periodic
from jaxrace.track.track import Track

STRAIGHT_M = 400.0
RADIUS_M = 100.0
W_LEFT, W_RIGHT, RACELINE_EY = 6.0, 8.0, 2.0
LENGTH_M = 2 * STRAIGHT_M + 2 * math.pi * RADIUS_M
DT = 0.01


def stadium(s):
    """Centre line of the CCW stadium at progress s (any lap): x, y, heading.

    s = 0 at (R, -L/2) heading north up the right straight (x = R).
    """
    s = np.mod(np.asarray(s, np.float64), LENGTH_M)
    half = math.pi * RADIUS_M
    x, y, h = np.zeros_like(s), np.zeros_like(s), np.zeros_like(s)
    a = s < STRAIGHT_M
    x[a], y[a], h[a] = RADIUS_M, -STRAIGHT_M / 2 + s[a], math.pi / 2
    b = (s >= STRAIGHT_M) & (s < STRAIGHT_M + half)
    th = (s[b] - STRAIGHT_M) / RADIUS_M
    x[b], y[b], h[b] = RADIUS_M * np.cos(th), STRAIGHT_M / 2 + RADIUS_M * np.sin(th), math.pi / 2 + th
    c = (s >= STRAIGHT_M + half) & (s < 2 * STRAIGHT_M + half)
    x[c], y[c], h[c] = -RADIUS_M, STRAIGHT_M / 2 - (s[c] - STRAIGHT_M - half), -math.pi / 2
    d = s >= 2 * STRAIGHT_M + half
    th = (s[d] - 2 * STRAIGHT_M - half) / RADIUS_M
    x[d], y[d], h[d] = -RADIUS_M * np.cos(th), -STRAIGHT_M / 2 - RADIUS_M * np.sin(th), -math.pi / 2 + th
    return x, y, np.arctan2(np.sin(h), np.cos(h))


def stadium_shared() -> dict:
    n = int(round(LENGTH_M))
    s = np.arange(n) * (LENGTH_M / n)
    x, y, h = stadium(s)
    curv = np.where((s >= STRAIGHT_M) & (s < STRAIGHT_M + math.pi * RADIUS_M)
                    | (s >= 2 * STRAIGHT_M + math.pi * RADIUS_M), 1.0 / RADIUS_M, 0.0)
    f = lambda v: np.full(n, v, np.float32)  # noqa: E731
    return {"name": "stadium", "length_m": LENGTH_M, "xy": np.stack([x, y], -1).astype(np.float32),
            "heading": h.astype(np.float32), "curvature": curv.astype(np.float32),
            "w_left": f(W_LEFT), "w_right": f(W_RIGHT), "bank": f(0.0), "raceline_ey": f(RACELINE_EY),
            "raceline_v": f(60.0)}


@pytest.fixture(scope="module")
def track() -> Track:
    return Fe.track_from_shared(stadium_shared())


def records(x, y, yaw, vx, s=None, active=None, seed=0):
    """Every CAR_FIELDS field (T, C) from scripted poses; the rest random but reproducible."""
    x = np.asarray(x, np.float32)
    t_len, c = x.shape
    rng = np.random.default_rng(seed)
    out = {name: rng.standard_normal((t_len, c) + f.shape).astype(np.float32) * 0.1
           for name, f in CAR_FIELDS.items()}
    out.update(x=x, y=np.asarray(y, np.float32), yaw=np.broadcast_to(yaw, x.shape).astype(np.float32),
               vx=np.broadcast_to(vx, x.shape).astype(np.float32),
               s=np.zeros_like(x) if s is None else np.asarray(s, np.float32),
               active=np.ones(x.shape, np.uint8) if active is None else np.asarray(active, np.uint8))
    return out


def on_track(s, ey=0.0):
    """World x, y, yaw of points at (s, ey) of the stadium (straights and arcs exact)."""
    x, y, h = stadium(s)
    return x - ey * np.sin(h), y + ey * np.cos(h), h


# ---------------------------------------------------------------------------
# Ego-frame geometry.


def test_straight_north_past_future_and_lines_ahead(track):
    """A car heading north up the straight at 50 m/s, 1 m right of the centre line."""
    t_len, v, t = 300, 50.0, 100
    s = 20.0 + v * DT * np.arange(t_len)[:, None]
    x, y, yaw = on_track(s, -1.0)
    race = Fe.race_arrays(records(x, y, yaw, v, s=s))
    cfg = Fe.FeatureConfig(past_interval_s=0.05)
    f = Fe.tpp_features(cfg, track, race, t, 0)
    p = cfg.num_past
    assert f.ego_past.shape == (p, 4) and p == 10
    j = np.arange(p, 0, -1)  # oldest first
    np.testing.assert_allclose(f.ego_past[:, 0], -v * 0.05 * j, atol=2e-3)
    np.testing.assert_allclose(f.ego_past[:, 1:3], 0.0, atol=2e-3)
    np.testing.assert_allclose(f.ego_past[:, 3], v)
    h = np.arange(1, 16)
    assert f.future.shape == (15, 2)
    np.testing.assert_allclose(f.future[:, 0], v * 0.1 * h, atol=2e-3)
    np.testing.assert_allclose(f.future[:, 1], 0.0, atol=2e-3)
    assert [a.shape for a in f.future_by_horizon] == [(10, 2), (15, 2)]
    np.testing.assert_array_equal(f.future_by_horizon[0], f.future[:10])
    assert float(f.speed) == v and float(f.past_dropped) == 0.0
    # Straight ahead: race line 3 m left of the car, edges at +7 / -7 m.
    k = np.arange(1, 101, dtype=np.float64)
    assert f.env.shape == (100, 6)
    want = np.stack([k, np.full(100, RACELINE_EY + 1), k, np.full(100, W_LEFT + 1),
                     k, np.full(100, 1 - W_RIGHT)], -1)
    np.testing.assert_allclose(f.env, want, atol=2e-3)
    # Without the race line only the edges remain.
    f2 = Fe.tpp_features(Fe.FeatureConfig(use_raceline=False), track, race, t, 0)
    assert f2.env.shape == (100, 4)
    np.testing.assert_allclose(f2.env, want[:, 2:], atol=2e-3)


def test_circle_past_future_closed_form(track):
    """A car going round a 50 m circle: ego-frame points are R sin, R (1 - cos)."""
    t_len, radius, v, t = 400, 50.0, 20.0, 200
    omega = v / radius
    th = 0.3 + omega * DT * np.arange(t_len)
    x, y = 500 + radius * np.cos(th), -300 + radius * np.sin(th)
    race = Fe.race_arrays(records(x[:, None], y[:, None], (th + np.pi / 2)[:, None], v))
    cfg = Fe.FeatureConfig(past_interval_s=0.02)
    f = Fe.tpp_features(cfg, track, race, t, 0)
    tau = -0.02 * np.arange(cfg.num_past, 0, -1)
    np.testing.assert_allclose(f.ego_past[:, 0], radius * np.sin(omega * tau), atol=5e-3)
    np.testing.assert_allclose(f.ego_past[:, 1], radius * (1 - np.cos(omega * tau)), atol=5e-3)
    np.testing.assert_allclose(f.ego_past[:, 2], omega * tau, atol=1e-5)
    tau = 0.1 * np.arange(1, 16)
    np.testing.assert_allclose(f.future[:, 0], radius * np.sin(omega * tau), atol=5e-3)
    np.testing.assert_allclose(f.future[:, 1], radius * (1 - np.cos(omega * tau)), atol=5e-3)


def test_lines_ahead_match_from_frenet(track):
    """The packed evaluation is from_frenet + interp_periodic, over laps and the seam."""
    s = jnp.asarray(np.random.default_rng(3).uniform(-LENGTH_M, 3 * LENGTH_M, 400), jnp.float32)
    got = Fe.lines_ahead(track, s)
    for j, values in enumerate((track.raceline_ey, track.w_left, -track.w_right)):
        want = jax.vmap(lambda si: from_frenet(track, si, interp_periodic(track, values, si))[0])(s)
        np.testing.assert_allclose(got[:, j], want, atol=1e-4)
    np.testing.assert_allclose(Fe.lines_ahead(track, s, use_raceline=False), got[:, 1:])


def test_past_intervals_points_and_spacing(track):
    t_len, v = 260, 40.0
    x = np.full((t_len, 1), 100.0)
    y = -150 + v * DT * np.arange(t_len)[:, None]
    rec = records(x, y, np.pi / 2, v)
    race = Fe.race_arrays(rec)
    for interval, points in ((0.01, 50), (0.02, 25), (0.05, 10)):
        cfg = Fe.FeatureConfig(past_interval_s=interval)
        assert cfg.num_past == points and cfg.past_steps == 50 and cfg.future_steps == 150
        f = Fe.tpp_features(cfg, track, race, 60, 0)
        assert f.ego_past.shape == (points, 4) and f.opponents.shape == (3, points, 4)
        np.testing.assert_allclose(np.diff(f.ego_past[:, 0]), v * interval, atol=2e-3)
        np.testing.assert_allclose(f.ego_past[-1, 0], -v * interval, atol=2e-3)
        np.testing.assert_allclose(f.ego_past[0, 0], -v * 0.5, atol=2e-3)
        t, c = Fe.valid_samples(rec, cfg)
        np.testing.assert_array_equal(t, np.arange(50, t_len - 150))
        np.testing.assert_array_equal(c, 0)


# ---------------------------------------------------------------------------
# Opponents, validity and scenes.


def test_opponents_nearest_three_within_range(track):
    """Ego heading north at 40 m/s; opponents at fixed offsets move with it."""
    t_len, v, t = 260, 40.0, 100
    # (east, north) offsets from the ego: car 1 10 m ahead, car 2 5 m to the right, car 3 30 m
    # behind-left, car 4 59 m ahead (4th nearest), car 5 61 m behind (out of range), car 6
    # 2 m away but inactive.
    offs = np.array([[0, 0], [0, 10], [5, 0], [-6, -29.4], [0, 59], [0, -61], [2, 0]], np.float64)
    north = -150 + v * DT * np.arange(t_len)[:, None]
    x = 100 + offs[None, :, 0] + 0 * north
    y = north + offs[None, :, 1]
    active = np.ones(x.shape, np.uint8)
    active[:, 6] = 0
    race = Fe.race_arrays(records(x, y, np.pi / 2, v, active=active))
    cfg = Fe.FeatureConfig(past_interval_s=0.05)
    f = Fe.tpp_features(cfg, track, race, t, 0)
    np.testing.assert_array_equal(f.opponents_mask, [1, 1, 1])
    j = np.arange(10, 0, -1)
    # Ego frame of a car heading north: x = north offset, y = -east offset.
    for slot, car in enumerate((2, 1, 3)):
        np.testing.assert_allclose(f.opponents[slot, :, 0], offs[car, 1] - v * 0.05 * j, atol=2e-3)
        np.testing.assert_allclose(f.opponents[slot, :, 1], -offs[car, 0], atol=2e-3)
        np.testing.assert_allclose(f.opponents[slot, :, 3], v)
    # Car 3 leaves: car 4 (59 m) moves up; then only two are in range.
    active[:, 3] = 0
    f = Fe.tpp_features(cfg, track, Fe.race_arrays(records(x, y, np.pi / 2, v, active=active)), t, 0)
    np.testing.assert_array_equal(f.opponents_mask, [1, 1, 1])
    np.testing.assert_allclose(f.opponents[2, -1, 0], 59 - v * 0.05, atol=2e-3)
    active[:, 4] = 0
    f = Fe.tpp_features(cfg, track, Fe.race_arrays(records(x, y, np.pi / 2, v, active=active)), t, 0)
    np.testing.assert_array_equal(f.opponents_mask, [1, 1, 0])
    np.testing.assert_array_equal(f.opponents[2], 0.0)
    # A narrower range and fewer slots than opponents asked for.
    f = Fe.tpp_features(Fe.FeatureConfig(past_interval_s=0.05, opponent_range_m=8.0), track,
                        Fe.race_arrays(records(x[:, :3], y[:, :3], np.pi / 2, v)), t, 0)
    np.testing.assert_array_equal(f.opponents_mask, [1, 0, 0])
    np.testing.assert_allclose(f.opponents[0, -1, :2], [-v * 0.05, -5.0], atol=2e-3)


def test_opponent_inactive_past_steps_are_zero(track):
    t_len, t = 260, 100
    x = np.stack([np.full(t_len, 100.0), np.full(t_len, 100.0)], -1)
    y = np.stack([np.zeros(t_len), np.full(t_len, 20.0)], -1)
    active = np.ones((t_len, 2), np.uint8)
    active[:t - 20, 1] = 0  # car 1 joins 0.2 s before t
    f = Fe.tpp_features(Fe.FeatureConfig(past_interval_s=0.05), track,
                        Fe.race_arrays(records(x, y, np.pi / 2, 0.0, active=active)), t, 0)
    assert float(f.opponents_mask[0]) == 1.0
    present = np.any(f.opponents[0] != 0, axis=-1)
    np.testing.assert_array_equal(present, np.arange(t - 50, t, 5) >= t - 20)


def test_valid_samples_need_active_windows():
    cfg = Fe.FeatureConfig()
    t_len = 400
    active = np.ones((t_len, 3), np.uint8)
    active[:, 2] = 0
    active[300, 1] = 0  # one inactive step
    rec = {"active": active}
    mask = Fe.valid_mask(rec, cfg)
    assert mask.shape == (t_len, 3) and not mask[:, 2].any()
    np.testing.assert_array_equal(np.flatnonzero(mask[:, 0]), np.arange(50, t_len - 150))
    np.testing.assert_array_equal(np.flatnonzero(mask[:, 1]), np.arange(50, 150))  # t + 150 < 300
    t, c = Fe.valid_samples(rec, cfg)
    assert t.dtype == np.int32 and len(t) == mask.sum()
    assert not Fe.valid_mask({"active": np.ones((200, 1))}, cfg).any()  # shorter than the windows


def test_scene_selectors():
    # Seven car slots: a pack of four within 50 m, a loner at x = 1000, a car 55 m from the
    # loner and one 1 m from it; three steps with different cars active.
    pos = np.array([[0, 0], [20, 0], [0, 30], [-25, -20], [1000, 0], [1000, 55], [1001, 0]], np.float64)
    active = np.array([[1, 1, 1, 1, 1, 1, 0],  # 55 m car in (breaks solo), 1 m car out
                       [1, 1, 1, 1, 1, 0, 0],  # loner alone
                       [1, 1, 1, 1, 1, 0, 1]], np.uint8)  # 1 m car in
    rec = {"x": np.tile(pos[None, :, 0], (3, 1)), "y": np.tile(pos[None, :, 1], (3, 1)), "active": active}
    np.testing.assert_array_equal(Fe.neighbour_count(rec, 50.0)[0], [3, 3, 2, 2, 0, 0, 0])
    four = Fe.four_player_mask(rec)
    np.testing.assert_array_equal(four, np.tile([1, 1, 0, 0, 0, 0, 0], (3, 1)))
    np.testing.assert_array_equal(Fe.four_player_mask(rec, min_others=2)[0], [1, 1, 1, 1, 0, 0, 0])
    solo = Fe.solo_mask(rec)
    np.testing.assert_array_equal(solo[:, 4], [0, 1, 0])
    assert not solo[:, :4].any() and not solo[:, 5:].any()  # inactive cars are never a scene
    np.testing.assert_array_equal(Fe.solo_mask(rec, radius_m=54.0)[0], [0, 0, 0, 0, 1, 1, 0])
    np.testing.assert_array_equal(Fe.scene_mask(rec, "four_player"), four)
    np.testing.assert_array_equal(Fe.scene_mask(rec, None), np.ones((3, 7), bool))
    with pytest.raises(JaxraceError, match="'crowd'"):
        Fe.scene_mask(rec, "crowd")
    with pytest.raises(JaxraceError, match="-5.0"):
        Fe.solo_mask(rec, radius_m=-5.0)


# ---------------------------------------------------------------------------
# Motion dropout, RCP, batching.


def test_motion_dropout_rate_flag_and_key(track):
    t_len = 260
    y = -150 + 40 * DT * np.arange(t_len)[:, None]
    race = Fe.race_arrays(records(np.full((t_len, 1), 100.0), y, np.pi / 2, 40.0))
    cfg = Fe.FeatureConfig(motion_dropout=0.3)
    keys = jr.split(jr.PRNGKey(7), 4000)
    f = jax.jit(jax.vmap(lambda k: Fe.tpp_features(cfg, track, race, 100, 0, k)))(keys)
    dropped = np.asarray(f.past_dropped)
    assert set(np.unique(dropped)) <= {0.0, 1.0}
    assert abs(dropped.mean() - 0.3) < 0.03
    past = np.asarray(f.ego_past)
    assert np.all(past[dropped == 1] == 0) and np.all(np.abs(past[dropped == 0]).sum(axis=(1, 2)) > 0)
    np.testing.assert_array_equal(past[dropped == 0][0], Fe.tpp_features(cfg, track, race, 100, 0).ego_past)
    # Everything else is untouched, and the same key drops the same samples.
    np.testing.assert_array_equal(np.asarray(f.future)[dropped == 1][0], np.asarray(f.future)[0])
    again = jax.jit(jax.vmap(lambda k: Fe.tpp_features(cfg, track, race, 100, 0, k)))(keys)
    np.testing.assert_array_equal(again.past_dropped, dropped)
    # No key, or probability 0: never; probability 1: always.
    assert float(Fe.tpp_features(cfg, track, race, 100, 0).past_dropped) == 0.0
    assert float(Fe.tpp_features(Fe.FeatureConfig(), track, race, 100, 0, keys[0]).past_dropped) == 0.0
    assert float(Fe.tpp_features(Fe.FeatureConfig(motion_dropout=1.0), track, race, 100, 0, keys[0])
                 .past_dropped) == 1.0


def test_rcp_features_equal_definition(track):
    t_len, c = 50, 3
    s = np.random.default_rng(1).uniform(0, 3 * LENGTH_M, (t_len, c))
    x, y, yaw = on_track(s)
    rec = records(x, y, yaw, 30.0, s=s, seed=2)
    race = Fe.race_arrays(rec)
    t = np.arange(t_len).repeat(c)
    car = np.tile(np.arange(c), t_len)
    _, rcp = Fe.batch_features(Fe.FeatureConfig(), track, race, t, car, kind="rcp")
    g = lambda name: rec[name][t, car]  # noqa: E731
    fwd = rec["fwd_steer"][t, car]
    assert Fe.DEFAULT_LOOKAHEAD_INDEX == 1
    np.testing.assert_allclose(rcp.target[:, 0], g("steer_cmd") - fwd[:, 1], atol=1e-6)
    np.testing.assert_allclose(rcp.target[:, 1], g("accel_cmd") - g("fwd_accel"), atol=1e-6)
    np.testing.assert_allclose(rcp.cross_track, g("ey") - RACELINE_EY, atol=1e-5)
    want = np.concatenate([np.stack([g("ey") - RACELINE_EY, g("vx"), g("steer")], -1), fwd,
                           g("fwd_accel")[:, None]], -1)
    assert rcp.inputs.shape == (t_len * c, len(Fe.RCP_INPUTS))
    np.testing.assert_allclose(rcp.inputs, want, atol=1e-5)
    np.testing.assert_allclose(rcp.expert - rcp.forward, rcp.target, atol=1e-6)


def test_batch_matches_single_and_does_not_recompile(track):
    t_len, c = 260, 4
    s = 10.0 + np.array([0.0, 15.0, 30.0, 45.0])[None] + 45.0 * DT * np.arange(t_len)[:, None]
    x, y, yaw = on_track(s, np.array([0.0, 2.0, -2.0, 1.0]))
    rec = records(x, y, yaw, 45.0, s=s)
    race = Fe.race_arrays(rec)
    cfg = Fe.FeatureConfig(past_interval_s=0.05, motion_dropout=0.5)
    t, car = Fe.valid_samples(rec, cfg)
    pick = np.random.default_rng(0).choice(len(t), 16, replace=False)
    key = jr.PRNGKey(3)
    tpp, rcp = Fe.batch_features(cfg, track, race, t[pick], car[pick], key, kind="both")
    keys = jr.split(key, 16)
    for i in (0, 7, 15):
        one = Fe.tpp_features(cfg, track, race, t[pick][i], car[pick][i], keys[i])
        jax.tree_util.tree_map(lambda a, b: np.testing.assert_allclose(a[i], b, atol=1e-4), tpp, one)
        one = Fe.rcp_features(track, race, t[pick][i], car[pick][i])
        jax.tree_util.tree_map(lambda a, b: np.testing.assert_allclose(a[i], b, atol=1e-6), rcp, one)
    size = Fe._batch_jit._cache_size()
    Fe.batch_features(cfg, track, race, t[pick[::-1]], car[pick[::-1]], jr.PRNGKey(9), kind="both")
    assert Fe._batch_jit._cache_size() == size


def test_config_validation_names_the_value():
    for kwargs, text in (
        ({"past_interval_s": 0.03}, "0.03"),
        ({"past_interval_s": "0.02"}, "'0.02'"),
        ({"past_s": 0.51}, "0.51"),
        ({"ahead_m": 100.5}, "100.5"),
        ({"ahead_step_m": 0.0}, "0.0"),
        ({"num_opponents": 0}, "got 0"),
        ({"opponent_range_m": -60.0}, "-60.0"),
        ({"horizons_s": (1.05,)}, "1.05"),
        ({"horizons_s": (1.5, 1.0)}, r"\(1.5, 1.0\)"),
        ({"future_rate_hz": 7.0}, "7.0"),
        ({"motion_dropout": 1.5}, "1.5"),
        ({"use_raceline": "yes"}, "'yes'"),
    ):
        with pytest.raises(JaxraceError, match=text):
            Fe.FeatureConfig(**kwargs)
    cfg = Fe.FeatureConfig(horizons_s=[0.5, 1], past_interval_s=0.01)
    assert cfg.horizons_s == (0.5, 1.0) and cfg.horizon_points == (5, 10) and hash(cfg) == hash(
        Fe.FeatureConfig(horizons_s=(0.5, 1.0), past_interval_s=0.01))
    with pytest.raises(JaxraceError, match="'nope'"):
        Fe.batch_features(cfg, None, None, np.zeros(2), np.zeros(2), kind="nope")


# ---------------------------------------------------------------------------
# The loader on a tiny dataset written with the store.


def write_tiny_dataset(folder, num_races=5, t_len=320, num_cars=4):
    rng = np.random.default_rng(11)
    recs = {name: [] for name in CAR_FIELDS}
    for r in range(num_races):
        s0 = rng.uniform(0, LENGTH_M, num_cars)
        v = rng.uniform(35, 60, num_cars)
        ey = rng.uniform(-3, 3, num_cars)
        s = s0[None] + v[None] * DT * np.arange(t_len)[:, None]
        x, y, yaw = on_track(s, ey[None])
        active = np.ones((t_len, num_cars), np.uint8)
        active[:, num_cars - 1 - r % 2:] = 0  # races with 3 or 2 active cars
        rec = records(x, y, yaw, v[None] * np.ones((t_len, 1)), s=s, active=active, seed=r)
        rec["ey"] = np.broadcast_to(ey, (t_len, num_cars)).astype(np.float32)
        for name, f in CAR_FIELDS.items():
            a = rec[name]
            if f.np_dtype.kind in "iu":
                a = np.clip(np.round(a), np.iinfo(f.np_dtype).min, np.iinfo(f.np_dtype).max)
            recs[name].append(a)
    recs = {k: np.stack(v) for k, v in recs.items()}
    recs["active"] = recs["active"].astype(np.uint8)
    meta = [{"track": "stadium", "id": f"0/{k}"} for k in range(num_races)]
    info = S.write_shard(S.shard_path(folder, 0), recs, meta, stadium_shared())
    S.write_manifest(folder, {"seed": 0}, [info])
    return S.Dataset(folder)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    return write_tiny_dataset(tmp_path_factory.mktemp("tiny_ds"))


def test_loader_shapes_order_and_determinism(tiny):
    from jaxrace.data import split

    train, val = split(tiny, val_fraction=0.4, seed=1)
    assert len(train) == 3 and len(val) == 2
    cfg = Fe.FeatureConfig(past_interval_s=0.05, motion_dropout=0.25)
    loader = Loader(tiny, train, cfg, batch_size=64, seed=5, kind="both")
    per_race = [int(Fe.valid_mask(tiny.race(int(k)), cfg).sum()) for k in train]
    assert loader.num_samples == sum(per_race) and len(loader) == loader.num_samples // 64
    batches = list(loader.epoch(0))
    assert len(batches) == len(loader)
    for b in batches:
        assert b.tpp.ego_past.shape == (64, 10, 4) and b.tpp.env.shape == (64, 100, 6)
        assert b.tpp.opponents.shape == (64, 3, 10, 4) and b.tpp.opponents_mask.shape == (64, 3)
        assert b.tpp.future.shape == (64, 15, 2) and b.tpp.speed.shape == (64,)
        assert b.rcp.inputs.shape == (64, 8) and b.rcp.target.shape == (64, 2)
        assert b.race.shape == b.t.shape == b.car.shape == b.weight.shape == (64,)
        assert set(np.unique(b.race)) <= set(train.tolist())
    # An epoch has no repeats; the ragged end is dropped.
    keys = {(int(r), int(t), int(c)) for b in batches for r, t, c in zip(b.race, b.t, b.car)}
    assert len(keys) == len(batches) * 64
    # The batch is the features of its (race, t, car): stacking offsets are right.
    b = batches[1]
    for i in (0, 33, 63):
        rec = tiny.race(int(b.race[i]))
        one = Fe.tpp_features(cfg, loader.track, Fe.race_arrays(rec), int(b.t[i]), int(b.car[i]))
        np.testing.assert_allclose(b.tpp.future[i], one.future, atol=1e-4)
        np.testing.assert_allclose(b.tpp.env[i], one.env, atol=1e-4)
        if float(b.tpp.past_dropped[i]) == 0.0:
            np.testing.assert_allclose(b.tpp.ego_past[i], one.ego_past, atol=1e-4)
    # Same seed, same batches; another seed or epoch, another order.
    again = list(Loader(tiny, train, cfg, batch_size=64, seed=5, kind="both").epoch(0))
    for x, y in zip(batches, again):
        np.testing.assert_array_equal(x.race, y.race)
        np.testing.assert_array_equal(x.t, y.t)
        np.testing.assert_array_equal(x.tpp.past_dropped, y.tpp.past_dropped)
        np.testing.assert_array_equal(x.tpp.ego_past, y.tpp.ego_past)
    other = next(Loader(tiny, train, cfg, batch_size=64, seed=6, kind="both").epoch(0))
    assert not np.array_equal(other.t, batches[0].t)
    assert not np.array_equal(next(loader.epoch(1)).t, batches[0].t)
    drops = np.concatenate([np.asarray(b.tpp.past_dropped) for b in batches])
    assert 0.1 < drops.mean() < 0.4
    # Starting mid-epoch gives the same later batches (dropout keys included).
    late = list(loader.epoch(0, start=2))
    assert len(late) == len(batches) - 2
    np.testing.assert_array_equal(late[0].t, batches[2].t)
    np.testing.assert_array_equal(late[0].tpp.past_dropped, batches[2].tpp.past_dropped)
    with pytest.raises(JaxraceError, match="start must be an integer >= 0"):
        next(loader.epoch(0, start=-1))
    # Iterating twice gives epochs 0 and 1.
    it0, it1 = next(iter(loader)), next(iter(loader))
    np.testing.assert_array_equal(it0.t, batches[0].t)
    assert not np.array_equal(it1.t, it0.t)


def test_loader_eval_padding_scene_and_errors(tiny):
    cfg = Fe.FeatureConfig()
    ev = Loader(tiny, [0, 1], cfg, batch_size=100, shuffle=False, dropout=False, drop_last=False, kind="tpp")
    batches = list(ev.epoch(0))
    assert len(batches) == -(-ev.num_samples // 100)
    w = np.concatenate([b.weight for b in batches])
    assert w.sum() == ev.num_samples and batches[-1].tpp.env.shape == (100, 100, 6)
    assert batches[0].rcp is None and batches[0].tpp.past_dropped.sum() == 0
    t0 = batches[0].t
    assert batches[0].race[0] == 0 and np.all(np.diff(t0[batches[0].car == batches[0].car[0]]) > 0)
    rcp = Loader(tiny, [0], cfg, batch_size=32, kind="rcp")
    assert rcp.num_samples == int((tiny.race(0)["active"] != 0).sum())  # every active step
    assert next(iter(rcp)).tpp is None
    solo = Loader(tiny, [0, 1, 2, 3, 4], cfg, batch_size=8, scene="solo", drop_last=False)
    for b in solo.epoch(0):
        for r, t, c, wt in zip(b.race, b.t, b.car, b.weight):
            if wt:
                assert Fe.solo_mask(tiny.race(int(r)))[t, c]
    for kwargs, text in (({"batch_size": 0}, "batch_size"), ({"kind": "xyz"}, "'xyz'"),
                         ({"scene": "pack"}, "'pack'"), ({"batch_size": 10**7}, "no full batch")):
        with pytest.raises(JaxraceError, match=text):
            Loader(tiny, [0], cfg, **kwargs)
    with pytest.raises(JaxraceError, match="race id 99"):
        Loader(tiny, [0, 99], cfg)


def test_scene_weighting_repeats_the_samples_around_an_overtake(tmp_path):
    from jaxrace.data.loader import SceneWeighting

    # Two races of two cars on the straight: in race 0 car 0 (at 60 m/s)
    # passes car 1 (50 m/s, 25.05 m ahead) between records 250 and 251; in race 1 nobody passes.
    t_len = 600
    t = np.arange(t_len)[:, None] * DT
    recs = {name: [] for name in CAR_FIELDS}
    for s in (np.concatenate([60 * t, 25.05 + 50 * t], 1), np.concatenate([50 * t, 30 + 50 * t], 1)):
        x, y, yaw = on_track(s, np.array([[-1.0, 1.0]]))
        rec = records(x, y, yaw, 50.0, s=s, seed=1)
        rec["ey"] = np.broadcast_to([-1.0, 1.0], s.shape).astype(np.float32)
        rec["contact"][:] = -1
        rec["tactic"][:] = 0
        for name, f in CAR_FIELDS.items():
            a = rec[name]
            recs[name].append(np.round(a) if f.np_dtype.kind in "iu" else a)
    recs = {k: np.stack(v) for k, v in recs.items()}
    info = S.write_shard(S.shard_path(tmp_path, 0), recs, [{"id": "0/0"}, {"id": "0/1"}], stadium_shared())
    S.write_manifest(tmp_path, {"seed": 0}, [info])
    ds = S.Dataset(tmp_path)
    assert ds.shard(0).race_stats[0]["overtakes"] == 1 and ds.shard(0).race_stats[1]["overtakes"] == 0
    cfg = Fe.FeatureConfig()
    plain = Loader(ds, [0, 1], cfg, batch_size=50, seed=3, kind="tpp", dropout=False)
    wt = SceneWeighting(events=("overtake",), before_s=0.5, after_s=1.0, repeat=3)
    weighted = Loader(ds, [0, 1], cfg, batch_size=50, seed=3, kind="tpp", dropout=False, weighting=wt)
    assert weighted.num_samples == plain.num_samples
    # Both cars of race 0 from 0.5 s before the pass (record 251) to 1 s after it, where valid.
    valid = Fe.valid_mask(ds.race(0), cfg)
    window = np.zeros_like(valid)
    window[251 - 50:251 + 100 + 1] = True
    hot = int((valid & window).sum())
    assert weighted.num_weighted == hot > 100
    assert weighted.epoch_size == plain.num_samples + 2 * hot and len(weighted) == weighted.epoch_size // 50
    # Every epoch holds each sample around the pass 3 times, every other sample once.
    for epoch in (0, 1):
        order = weighted.order(epoch)
        key = weighted._race_index[order] * 10**6 + weighted._rows[order] % weighted._t_len * 10 + weighted._cars[order]
        _, times = np.unique(key, return_counts=True)
        assert sorted(set(times)) == [1, 3] and (times == 3).sum() == hot
    # The batches draw those samples at their weight: in the first batches of an
    # epoch (without replacement from the epoch's multiset) the share of samples
    # around the pass is 3 hot / (n + 2 hot) within 6 standard deviations (the
    # seed is fixed, so this is one draw; its deviation is far inside the bound).
    batches = list(weighted.epoch(0))[:10]
    t_b = np.concatenate([b.t for b in batches])
    race_b = np.concatenate([b.race for b in batches])
    share = np.mean((race_b == 0) & (t_b >= 201) & (t_b <= 351))
    m, n_all = t_b.size, weighted.epoch_size
    p = 3 * hot / n_all
    sigma = np.sqrt(p * (1 - p) / m * (n_all - m) / (n_all - 1))
    assert abs(share - p) < 6 * sigma and share > 1.5 * hot / plain.num_samples
    # The same seed gives the same epochs; the unweighted loader keeps its order.
    np.testing.assert_array_equal(weighted.order(0), Loader(ds, [0, 1], cfg, batch_size=50, seed=3, kind="tpp",
                                                            dropout=False, weighting=wt).order(0))
    np.testing.assert_array_equal(plain.order(0), np.random.default_rng((3, 0)).permutation(plain.num_samples))
    for bad, text in ((dict(repeat=1), "repeat must be an integer >= 2"), (dict(events=("wheelie",)), "wheelie"),
                      (dict(before_s=-1.0), "before_s must be a finite number >= 0")):
        with pytest.raises(JaxraceError, match=text):
            SceneWeighting(**bad)
    with pytest.raises(JaxraceError, match="weighting must be a SceneWeighting"):
        Loader(ds, [0, 1], cfg, weighting={"repeat": 3})


# ---------------------------------------------------------------------------
# Races on several tracks (a mixed dataset: each shard holds one track).

CIRCLE_R = 150.0


def circle_shared(radius=CIRCLE_R) -> dict:
    """A CCW circle of ``radius`` (fewer points than the stadium), its race line 1.5 m inside."""
    n = int(round(2 * math.pi * radius))
    th = np.arange(n) * (2 * math.pi / n)
    f = lambda v: np.full(n, v, np.float32)  # noqa: E731
    return {"name": "circle", "length_m": 2 * math.pi * radius,
            "xy": (radius * np.stack([np.cos(th), np.sin(th)], -1)).astype(np.float32),
            "heading": np.arctan2(np.cos(th), -np.sin(th)).astype(np.float32), "curvature": f(1.0 / radius),
            "w_left": f(5.0), "w_right": f(7.0), "bank": f(0.0), "raceline_ey": f(1.5), "raceline_v": f(50.0)}


def _shard_records(poses, num_races=2, t_len=260, num_cars=3, seed=0):
    """Records of ``num_races`` races whose cars drive at fixed offsets; ``poses(s, ey)`` -> x, y, yaw."""
    rng = np.random.default_rng(seed)
    recs = {name: [] for name in CAR_FIELDS}
    for r in range(num_races):
        v = rng.uniform(35, 50, num_cars)
        ey = rng.uniform(-3, 3, num_cars)
        s = rng.uniform(0, 500, num_cars)[None] + v[None] * DT * np.arange(t_len)[:, None]
        x, y, yaw = poses(s, ey[None])
        rec = records(x, y, yaw, v[None] * np.ones((t_len, 1)), s=s, seed=seed + r)
        rec["ey"] = np.broadcast_to(ey, (t_len, num_cars)).astype(np.float32)
        for name, f in CAR_FIELDS.items():
            a = rec[name]
            recs[name].append(np.clip(np.round(a), np.iinfo(f.np_dtype).min, np.iinfo(f.np_dtype).max)
                              if f.np_dtype.kind in "iu" else a)
    return {k: np.stack(v) for k, v in recs.items()}


def on_circle(s, ey=0.0):
    th = np.asarray(s) / CIRCLE_R
    r = CIRCLE_R - ey  # (the left normal of a CCW circle points to its centre)
    return r * np.cos(th), r * np.sin(th), np.arctan2(np.cos(th), -np.sin(th))


@pytest.fixture(scope="module")
def mixed(tmp_path_factory):
    """Shards 0 and 2 on the stadium, shard 1 on the circle: two races each."""
    folder = tmp_path_factory.mktemp("mixed_ds")
    infos = []
    for k, (shared, poses) in enumerate(((stadium_shared(), on_track), (circle_shared(), on_circle),
                                         (stadium_shared(), on_track))):
        meta = [{"track": shared["name"], "id": f"{k}/{j}"} for j in range(2)]
        infos.append(S.write_shard(S.shard_path(folder, k), _shard_records(poses, seed=10 * k), meta, shared))
    S.write_manifest(folder, {"seed": 0}, infos)
    return S.Dataset(folder)


def test_stacked_tracks_give_each_track_its_own_lookups():
    from jaxrace.track.frenet import periodic_rows
    from jaxrace.track.track import stack_tracks

    one, two = Fe.track_from_shared(stadium_shared()), Fe.track_from_shared(circle_shared())
    assert two.num_points < one.num_points
    both = stack_tracks([one, two])
    assert both.xy.shape == (2, one.num_points, 2) and both.length.shape == (2,)
    # Any lap, the seam and the last point of the shorter track included.
    for k, tr in enumerate((one, two)):
        s = jnp.concatenate([jnp.linspace(-5.0, 3 * float(tr.length), 997),
                             jnp.asarray([float(tr.length) - 1e-3, float(tr.length), 0.0])])
        np.testing.assert_allclose(interp_periodic(both, both.raceline_ey, s, jnp.full(s.shape, k)),
                                   interp_periodic(tr, tr.raceline_ey, s), atol=1e-6)
        np.testing.assert_allclose(Fe.lines_ahead(both, s, which=k), Fe.lines_ahead(tr, s), atol=1e-4)
        i, j, _ = periodic_rows(both, s, k)
        assert int(i.min()) >= k * one.num_points and int(j.max()) < (k + 1) * one.num_points


def test_loader_on_two_tracks_uses_each_samples_own_track(mixed):
    cfg = Fe.FeatureConfig(past_interval_s=0.05)
    loader = Loader(mixed, np.arange(6), cfg, batch_size=128, seed=2, kind="both", dropout=False)
    assert [t.name for t in loader.tracks] == ["stadium", "circle"]
    assert loader.track_of(2).name == "circle" and loader.track_of(5).name == "stadium"
    with pytest.raises(JaxraceError, match="2 tracks \\(stadium, circle\\)"):
        loader.track  # noqa: B018
    batches = list(loader.epoch(0))
    races = np.concatenate([b.race for b in batches])
    assert {2, 3} & set(races.tolist()) and {0, 1, 4, 5} & set(races.tolist())
    for b in batches[:2]:
        for leaf in jax.tree_util.tree_leaves((b.tpp, b.rcp)):
            assert np.isfinite(np.asarray(leaf)).all()
        # Each sample's features are those computed on its own track alone.
        for i in range(0, 128, 9):
            r = int(b.race[i])
            own = loader.track_of(r)
            ra = Fe.race_arrays(mixed.race(r))
            one = Fe.tpp_features(cfg, own, ra, int(b.t[i]), int(b.car[i]))
            np.testing.assert_allclose(b.tpp.env[i], one.env, atol=1e-4)
            np.testing.assert_allclose(b.tpp.future[i], one.future, atol=1e-4)
            rcp = Fe.rcp_features(own, ra, int(b.t[i]), int(b.car[i]))
            np.testing.assert_allclose(b.rcp.cross_track[i], rcp.cross_track, atol=1e-5)
    # The cross-track error is to its own track's race line: 1.5 m left on the circle, 2 m on the stadium.
    circle = np.isin(batches[0].race, [2, 3])
    got = np.asarray(batches[0].rcp.cross_track)
    want = np.where(circle, -1.5, -RACELINE_EY)
    e_rec = np.array([mixed.race(int(r))["ey"][int(t), int(c)]
                      for r, t, c in zip(batches[0].race, batches[0].t, batches[0].car)])
    np.testing.assert_allclose(got - e_rec, want, atol=1e-5)
    # A loader over one track's races keeps the single-track path.
    single = Loader(mixed, [0, 1, 4, 5], cfg, batch_size=64, kind="tpp")
    assert single.track.name == "stadium" and len(single.tracks) == 1


def test_batch_features_checks_which_goes_with_stacked_tracks(track):
    from jaxrace.track.track import stack_tracks

    rec = records(*on_track(np.arange(5.0)[:, None] * np.ones((1, 2))), 30.0)
    race = Fe.race_arrays(rec)
    both = stack_tracks([track, Fe.track_from_shared(circle_shared())])
    t, car = np.array([0, 1]), np.array([0, 1])
    with pytest.raises(JaxraceError, match="stacked tracks"):
        Fe.batch_features(Fe.FeatureConfig(), both, race, t, car, kind="rcp")
    with pytest.raises(JaxraceError, match="stacked tracks"):
        Fe.batch_features(Fe.FeatureConfig(), track, race, t, car, kind="rcp", which=np.array([0, 0]))
    with pytest.raises(JaxraceError, match="which must be in 0..1"):
        Fe.batch_features(Fe.FeatureConfig(), both, race, t, car, kind="rcp", which=np.array([0, 2]))

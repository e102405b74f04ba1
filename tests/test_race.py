"""The race step: agreement with the NumPy reference, batching, robustness,
collisions, walls, slipstream, laps, grids, compilation and determinism.

Most scenes are B = 8 races of C = 4 car slots on the LVMS oval (inactive
slots parked as the grids park them), so every test shares one compiled
batched step per configuration; grids and random controls use C = 11.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
import pytest

from jaxrace.control.forward import forward_driver
from jaxrace.race import grid
from jaxrace.race import reference as ref
from jaxrace.race.collision import CollisionConfig
from jaxrace.race.rollout import batched_rollout, params_axes
from jaxrace.race.slipstream import SlipstreamConfig
from jaxrace.race.state import RaceConfig, RaceParams, WallConfig
from jaxrace.race.step import race_step
from jaxrace.race.tracks import race_track
from jaxrace.vehicle.dynamics import Controls
from jaxrace.vehicle.params import av21, broadcast

TRACK = race_track("lvms")
LENGTH = float(TRACK.length)
HALF_WIDTH = 7.5  # m, LVMS edges either side of the centre line
S_STRAIGHT = 1070.0  # m, start of the back straight (s in [1052, 1410] is straight)
CAR_L, CAR_W = 4.9, 1.8  # m, AV-21 body
MASS = 815.11  # kg
B, C = 8, 4  # races and car slots of the shared scenes
# The physics scenes leave stopped, turned cars in the race (a head-on ends
# at rest); test_spun_cars_retire covers retirements.
DEFAULT = RaceConfig(retire_spun=False)
NO_SLIPSTREAM = dataclasses.replace(DEFAULT, slipstream=SlipstreamConfig(enabled=False))
NO_COLLISIONS = dataclasses.replace(DEFAULT, collision=CollisionConfig(enabled=False))
NO_WALLS = dataclasses.replace(DEFAULT, walls=WallConfig(enabled=False))


def batch_params(num_races, num_cars, mu_scale=1.0):
    vehicle = broadcast(av21(), num_cars)
    vehicle = jax.tree.map(lambda x: jnp.broadcast_to(x, (num_races,) + x.shape), vehicle)
    return RaceParams(track=TRACK, vehicle=vehicle,
                      mu_scale=jnp.full((num_races, num_cars), mu_scale, jnp.float32))


PARAMS = batch_params(B, C)
ONE_RACE = grid.race_params(TRACK, av21(), C)
step_b = jax.jit(jax.vmap(race_step, in_axes=(params_axes(PARAMS), 0, 0, None)), static_argnums=3)
step_1 = jax.jit(race_step, static_argnums=3)


def race(*cars):
    """One race state; each car is (s, ey, speed[, epsi]); free slots are parked."""
    s, ey, v, epsi = np.zeros(C), np.zeros(C), np.zeros(C), np.zeros(C)
    active = np.arange(C) < len(cars)
    for i, car in enumerate(cars):
        s[i], ey[i], v[i] = car[:3]
        epsi[i] = car[3] if len(car) > 3 else 0.0
    park = -0.5 * LENGTH - 50.0 * np.arange(C)
    s = np.where(active, s, park)
    ey = np.where(active, ey, 0.0)
    return grid.init_state(ONE_RACE, s, ey, v, active, epsi)


def batch(*races):
    """A batch of B races (padded with copies of the first)."""
    races = list(races) + [races[0]] * (B - len(races))
    return jax.tree.map(lambda *xs: jnp.stack(xs), *races)


def controls(steer=0.0, accel=0.0, shape=(B, C)):
    return Controls(steer=jnp.broadcast_to(jnp.asarray(steer, jnp.float32), shape),
                    accel=jnp.broadcast_to(jnp.asarray(accel, jnp.float32), shape))


def world_velocity(cars):
    c, s = np.cos(np.asarray(cars.yaw, np.float64)), np.sin(np.asarray(cars.yaw, np.float64))
    vx, vy = np.asarray(cars.vx, np.float64), np.asarray(cars.vy, np.float64)
    return np.stack([vx * c - vy * s, vx * s + vy * c], axis=-1)


def speed(cars):
    return np.hypot(np.asarray(cars.vx, np.float64), np.asarray(cars.vy, np.float64))


def sat_depth(cars, i, j):
    """Separating-axis penetration depth of car bodies i and j (> 0: overlapping), per race."""
    x, y, yaw = (np.asarray(getattr(cars, k), np.float64) for k in ("x", "y", "yaw"))

    def corners(k):
        u = np.stack([np.cos(yaw[..., k]), np.sin(yaw[..., k])], -1)
        v = np.stack([-u[..., 1], u[..., 0]], -1)
        p = np.stack([x[..., k], y[..., k]], -1)
        return np.stack([p + a * 0.5 * CAR_L * u + b * 0.5 * CAR_W * v for a in (1, -1) for b in (1, -1)], -2), u, v

    ci, ui, vi = corners(i)
    cj, uj, vj = corners(j)
    depth = np.full(x.shape[:-1], np.inf)
    for axis in (ui, vi, uj, vj):
        pi = np.einsum("...kd,...d->...k", ci, axis)
        pj = np.einsum("...kd,...d->...k", cj, axis)
        depth = np.minimum(depth, np.minimum(pi.max(-1) - pj.min(-1), pj.max(-1) - pi.min(-1)))
    return depth


def max_overlap(state):
    """Largest SAT depth over pairs of active cars, per race (-inf with one car)."""
    active = np.asarray(state.active)
    worst = np.full(active.shape[:-1], -np.inf)
    for i in range(active.shape[-1]):
        for j in range(i + 1, active.shape[-1]):
            d = sat_depth(state.cars, i, j)
            worst = np.where(active[..., i] & active[..., j], np.maximum(worst, d), worst)
    return worst


def extent(epsi):
    """Half the body's extent across the road at heading error epsi (as the wall model)."""
    return 0.5 * (CAR_L * np.abs(np.sin(epsi)) + CAR_W * np.abs(np.cos(epsi)))


def all_finite(tree):
    """Every float leaf finite (a RaceState's best_lap_s is inf before the first lap)."""
    if hasattr(tree, "best_lap_s"):
        tree = tree.replace(best_lap_s=jnp.where(jnp.isinf(tree.best_lap_s), 0.0, tree.best_lap_s))
    return all(np.all(np.isfinite(np.asarray(x))) for x in jax.tree.leaves(tree)
               if np.issubdtype(np.asarray(x).dtype, np.floating) and np.asarray(x).size)


def wrapped(a):
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


# ---------------------------------------------------------------------------
# Agreement with the NumPy reference, batching


def contact_free_scene():
    """Races of 1-4 cars on the back straight: drafting gaps, no contacts, off the walls."""
    s0 = S_STRAIGHT
    return batch(
        race((s0 + 30.0, 0.0, 60.0), (s0 + 12.0, 0.0, 60.0), (s0, 3.0, 61.0), (s0 - 20.0, -2.5, 59.0)),
        race((s0, -1.0, 55.0, 0.01)),
        race((s0 + 50.0, 2.0, 70.0), (s0 + 25.0, 2.3, 70.5)),
        race((s0 + 10.0, -3.0, 45.0, -0.01), (s0, 3.0, 47.0, 0.01), (s0 + 40.0, 0.0, 50.0)),
        race((s0 + 5.0, 1.0, 80.0), (s0 - 15.0, 1.2, 80.0), (s0 - 40.0, 0.8, 80.5), (s0 - 70.0, 1.0, 81.0)),
    )


def scene_controls(seed):
    rng = np.random.default_rng(seed)
    return controls(rng.uniform(-0.0005, 0.0005, (B, C)), rng.uniform(-2.0, 4.0, (B, C)))


def test_matches_numpy_reference_contact_free():
    state = contact_free_scene()
    u = scene_controls(0)
    got, want = state, ref.to_numpy(state)
    worst = {}
    for k in range(200):
        got, rec = step_b(PARAMS, got, u, DEFAULT)
        want, rec_ref = ref.reference_race_step(PARAMS, want, u, DEFAULT)
        touched = np.asarray(got.contact.in_contact) | np.asarray(got.wall_contact)
        assert not touched.any(), (k, np.argwhere(touched))
        for name, a, b in [
            ("xy", np.stack([got.cars.x, got.cars.y], -1), np.stack([want.cars.x, want.cars.y], -1)),
            ("yaw", wrapped(np.asarray(got.cars.yaw, np.float64) - want.cars.yaw), 0.0),
            ("vx", got.cars.vx, want.cars.vx), ("vy", got.cars.vy, want.cars.vy), ("r", got.cars.r, want.cars.r),
            ("s", got.s, want.s), ("ey", got.ey, want.ey), ("epsi", wrapped(np.asarray(got.epsi) - want.epsi), 0.0),
            ("drag", rec.drag_scale, rec_ref.drag_scale),
        ]:
            worst[name] = max(worst.get(name, 0.0), float(np.max(np.abs(np.asarray(a, np.float64) - b))))
        np.testing.assert_array_equal(np.asarray(got.rank), want.rank)
        np.testing.assert_array_equal(np.asarray(got.laps), want.laps)
    # float32 against float64 over 2 s (coordinates are ~1 km, ulp 6e-5 m)
    limits = dict(xy=5e-3, yaw=1e-4, vx=2e-3, vy=2e-3, r=1e-3, s=5e-3, ey=5e-3, epsi=1e-4, drag=1e-4)
    assert all(worst[k] < limits[k] for k in limits), worst
    # The scene really drafts (so the comparison covers the slipstream).
    assert float(np.min(rec_ref.drag_scale[rec_ref.active])) < 0.8


def test_batched_races_equal_individual_races():
    state = contact_free_scene()
    u = scene_controls(1)
    batched = state
    for _ in range(20):
        batched, _ = step_b(PARAMS, batched, u, DEFAULT)
    for r in range(5):
        one = jax.tree.map(lambda x: x[r], state)
        u1 = jax.tree.map(lambda x: x[r], u)
        for _ in range(20):
            one, _ = step_1(ONE_RACE, one, u1, DEFAULT)
        for a, b in zip(jax.tree.leaves(one), jax.tree.leaves(jax.tree.map(lambda x: x[r], batched))):
            np.testing.assert_allclose(np.asarray(a, np.float64), np.asarray(b, np.float64), rtol=1e-5, atol=2e-4)


# ---------------------------------------------------------------------------
# Runs stay finite


def test_straight_line_run_stays_finite():
    state = batch(race((S_STRAIGHT, 0.0, 0.0), (S_STRAIGHT + 20.0, 3.0, 30.0)),
                  race((S_STRAIGHT, -3.0, 80.0)))
    u = controls(0.0, 5.0)
    for _ in range(300):
        state, rec = step_b(PARAMS, state, u, DEFAULT)
    assert all_finite(state) and all_finite(rec)
    act = np.asarray(state.active)
    assert np.all(np.asarray(state.s)[act] > S_STRAIGHT)
    assert np.all(np.abs(np.asarray(state.ey))[act] < HALF_WIDTH)
    assert np.all(np.asarray(state.cars.vx)[act] > 10.0)


@pytest.fixture(scope="module")
def forward_laps():
    """Two single-car races driven by the forward controller from a rolling start (32 s)."""
    params, state = grid.race_batch(jr.PRNGKey(0), TRACK, 2, 1, 1, start="rolling", rolling_speed=80.0)
    keep = lambda r: (r.ey, r.vx, r.wall, r.contact)  # noqa: E731
    carry, recs = batched_rollout(params, state, forward_driver(TRACK), jnp.zeros(2), jr.split(jr.PRNGKey(1), 2),
                                  3200, DEFAULT, record=keep)
    return carry.race, recs


def test_raceline_run_stays_finite_and_on_track(forward_laps):
    final, (ey, vx, wall, contact) = forward_laps
    assert all_finite(final) and all_finite((ey, vx))
    assert float(np.max(np.abs(np.asarray(ey)[:, :, 0]))) + CAR_W / 2 < HALF_WIDTH
    assert not np.any(np.asarray(wall)) and np.all(np.asarray(contact) == -1)
    assert 75.0 < float(np.mean(np.asarray(vx)[:, 1000:, 0])) < 88.0


def test_laps_and_lap_times(forward_laps):
    final, _ = forward_laps
    laps = np.asarray(final.laps)
    np.testing.assert_array_equal(laps[:, 0], 2)  # the start line, then one flying lap
    lap = np.asarray(final.last_lap_s)[:, 0]
    assert np.all((29.0 < lap) & (lap < 31.0)), lap
    np.testing.assert_array_equal(np.asarray(final.best_lap_s)[:, 0], lap)


def test_lap_crossing_time_is_interpolated():
    state = batch(race((LENGTH - 0.3, 0.0, 60.0)), race((2 * LENGTH - 0.3, 0.0, 60.0)))
    state = state.replace(laps=state.laps.at[1, 0].set(1), last_cross_t=jnp.full((B, C), -40.0, jnp.float32))
    state, _ = step_b(PARAMS, state, controls(), DEFAULT)
    np.testing.assert_array_equal(np.asarray(state.laps)[:2, 0], [1, 2])
    t = np.asarray(state.last_cross_t)[:2, 0]
    np.testing.assert_allclose(t, 0.3 / 60.0, atol=2e-4)  # 0.3 m at 60 m/s into the 10 ms step
    np.testing.assert_allclose(np.asarray(state.last_lap_s)[:2, 0], [0.0, 40.0 + 0.3 / 60.0], atol=2e-4)


@jax.jit
def random_controls(key):
    """Extreme commands for (B, C) cars: uniform well beyond the steering and acceleration limits."""
    k1, k2 = jr.split(key)
    return Controls(steer=jr.uniform(k1, (B, C), minval=-0.6, maxval=0.6),
                    accel=jr.uniform(k2, (B, C), minval=-60.0, maxval=60.0))


def grid_batch(key, start, max_cars=C):
    """B races of 1 .. max_cars cars (cycling) from one of the grids."""
    num_cars = jnp.arange(B) % max_cars + 1
    return grid.race_batch(key, TRACK, B, num_cars, max_cars, start=start)


@pytest.mark.parametrize("start", ["pack", "standing", "extreme"])
def test_extreme_controls_stay_finite(start):
    """24 races each: random commands beyond the limits; or from top speed full
    brake, full lock and full throttle in turn; or from standstill."""
    for seed in range(3):
        params, state = grid_batch(jr.PRNGKey(seed), "pack" if start == "extreme" else start)
        if start == "extreme":
            state = state.replace(cars=state.cars.replace(vx=jnp.where(state.active, 90.0, 0.0).astype(jnp.float32)))
        fixed = [controls(0.0, -50.0), controls(0.5, -50.0), controls(-0.5, 50.0)]
        key = jr.PRNGKey(100 + seed)
        for k in range(120):
            u = fixed[(k // 40) % 3] if start == "extreme" else random_controls(jr.fold_in(key, k))
            state, rec = step_b(params, state, u, DEFAULT)
            if k % 10 == 9:
                assert all_finite(state) and all_finite(rec), k
                act = np.asarray(state.active)
                room = HALF_WIDTH - extent(np.asarray(state.epsi, np.float64))
                assert np.all((np.abs(np.asarray(state.ey, np.float64)) <= room + 1e-3)[act]), k
                assert np.all(np.asarray(state.cars.vx)[act] >= 0.0)


# ---------------------------------------------------------------------------
# Collisions


def collision_scene():
    """Two-body impacts on the back straight (closing speeds up to 90 m/s) and a pile-up."""
    s0, gap = S_STRAIGHT + 50.0, CAR_L + 0.4
    return batch(
        race((s0, 0.0, 45.0), (s0 + gap, 0.0, 45.0, math.pi)),  # head-on, 90 m/s closing
        race((s0, 0.0, 40.0), (s0 + gap, 0.6, 40.0, math.pi)),  # offset head-on
        race((s0, 0.0, 90.0), (s0 + gap + 0.1, 0.3, 0.0)),  # rear-end into a stopped car
        race((s0, -0.5, 85.0), (s0 + gap, 0.0, 40.0)),  # rear-end, 45 m/s closing
        race((s0, -1.5, 80.0, 0.2), (s0 + 1.0, 1.0, 80.0)),  # side swipe, 16 m/s sideways
        race((s0, -4.0, 60.0, 0.6), (s0 + 6.0, 1.0, 40.0)),  # angled hit from behind
        race((s0, 0.0, 90.0), (s0 + gap, 0.2, 60.0), (s0 + 2 * gap, -0.2, 30.0)),  # three-car chain
        race((s0, 0.0, 60.0), (s0 + gap, 0.0, 30.0, math.pi)),  # head-on 60 / 30
    )


CLOSING = [90.0, 80.0, 90.0, 45.0, None, None, 30.0, 90.0]  # of the first contact, m/s


def momentum(state):
    m = np.where(np.asarray(state.active), MASS, 0.0)
    return np.sum(m[..., None] * world_velocity(state.cars), axis=-2)


def test_collisions_in_the_race_step():
    state = collision_scene()
    u = controls()
    first = np.full(B, -1)
    for k in range(12):
        new, rec = step_b(PARAMS, state, u, DEFAULT)
        free, _ = step_b(PARAMS, state, u, NO_COLLISIONS)
        # no overlap after any step (the correction leaves 1 mm)
        assert np.all(max_overlap(new) < 1e-4), (k, max_overlap(new))
        touched = np.asarray(new.contact.in_contact).any(axis=1) & (first < 0)
        for r in np.flatnonzero(touched):
            first[r] = k
            # Impulses are equal and opposite: momentum as without the collision
            # (none of these impacts pushes a car backwards, which vx >= 0 forbids).
            if r not in (0, 1, 7):
                np.testing.assert_allclose(momentum(new)[r], momentum(free)[r], atol=2e-4 * MASS * 90.0)
            partner = np.asarray(new.contact.partner)[r]
            in_contact = np.asarray(new.contact.in_contact)[r]
            assert partner[0] >= 0 and partner[partner[0]] == 0  # recorded on both cars
            np.testing.assert_array_equal(partner >= 0, in_contact)
            np.testing.assert_array_equal(np.asarray(rec.contact)[r], np.where(in_contact, partner, -1))
            rel = np.asarray(new.contact.rel_speed)[r, 0]
            if CLOSING[r] is not None:
                assert 0.9 * CLOSING[r] < rel < 1.02 * CLOSING[r], (r, rel)
            else:
                assert 1.0 < rel < 60.0, (r, rel)
            assert np.asarray(new.contact.impulse)[r, 0] > 0
        state = new
    assert np.all(first >= 0), first
    assert np.all(first[[0, 1, 2, 3, 7]] == 0), first


def test_symmetric_head_on_stops_both_cars():
    state = collision_scene()
    new, _ = step_b(PARAMS, state, controls(), DEFAULT)
    free, _ = step_b(PARAMS, state, controls(), NO_COLLISIONS)
    np.testing.assert_allclose(momentum(new)[0], momentum(free)[0], atol=1.0)
    # Restitution would send both back at 9 m/s; no reverse gear holds them at 0.
    np.testing.assert_allclose(np.asarray(new.cars.vx)[0, :2], 0.0, atol=1e-3)


def test_collisions_agree_with_the_reference_by_invariants():
    state = collision_scene()
    u = controls()
    got, _ = step_b(PARAMS, state, u, DEFAULT)
    want, _ = ref.reference_race_step(PARAMS, ref.to_numpy(state), u, DEFAULT)
    assert np.all(max_overlap(want) < 1e-4)
    np.testing.assert_array_equal(np.asarray(got.contact.partner), want.contact.partner)
    np.testing.assert_allclose(np.asarray(got.contact.rel_speed), want.contact.rel_speed, atol=0.05)
    np.testing.assert_allclose(momentum(got), momentum(want), atol=2e-4 * MASS * 90.0)
    # Same model: the bodies end up where the reference puts them, up to float32.
    np.testing.assert_allclose(world_velocity(got.cars), world_velocity(want.cars), atol=0.05)
    np.testing.assert_allclose(np.asarray(got.cars.x, np.float64), want.cars.x, atol=1e-3)
    np.testing.assert_allclose(np.asarray(got.cars.y, np.float64), want.cars.y, atol=1e-3)


# ---------------------------------------------------------------------------
# Walls


def wall_scene():
    """One car per race aimed at a wall at 3 to 70 degrees, 30 to 90 m/s."""
    s0 = S_STRAIGHT
    return batch(*[race((s0, 0.0, v, e)) for v, e in [
        (90.0, 0.05), (80.0, 0.2), (60.0, 0.5), (30.0, 1.2),
        (90.0, -0.1), (85.0, -0.3), (50.0, -0.8), (40.0, -1.2)]])


def test_walls_keep_every_car_on_the_track():
    state = wall_scene()
    u = controls()
    hit_at = np.full(B, -1)
    for k in range(200):
        new, rec = step_b(PARAMS, state, u, DEFAULT)
        ey, epsi = np.asarray(new.ey, np.float64)[:, 0], np.asarray(new.epsi, np.float64)[:, 0]
        assert np.all(np.abs(ey) + extent(epsi) <= HALF_WIDTH + 1e-4), (k, ey)
        np.testing.assert_array_equal(np.asarray(rec.wall), np.asarray(new.wall_contact))
        first = np.asarray(new.wall_contact)[:, 0] & (hit_at < 0)
        if first.any():
            # The hit costs speed: compare with the same step without walls.
            free, _ = step_b(PARAMS, state, u, NO_WALLS)
            lost = speed(free.cars)[:, 0] - speed(new.cars)[:, 0]
            assert np.all(lost[first] > 0.05 * np.asarray(new.wall_speed)[first, 0]), lost[first]
            assert np.all(np.asarray(new.wall_speed)[first, 0] > 0)
            side = np.sign(np.asarray(state.epsi)[first, 0])
            np.testing.assert_allclose(ey[first], side * (HALF_WIDTH - extent(epsi[first])), atol=1e-4)
            hit_at[first] = k
        state = new
    assert np.all(hit_at >= 0), hit_at
    assert all_finite(state)


# ---------------------------------------------------------------------------
# Slipstream


def slipstream_scene():
    """A leader at 70 m/s and a follower at bumper gaps 10 / 20 / 30 m behind,
    alongside, 100 m behind, or 3 m behind and 5 m to the side (the wake ends 4.4 m to the side there)."""
    s0, v = S_STRAIGHT + 100.0, 70.0
    behind = lambda gap, ey=0.0: race((s0, 0.0, v), (s0 - CAR_L - gap, ey, v))  # noqa: E731
    return batch(behind(10.0), behind(20.0), behind(30.0), race((s0, -2.0, v), (s0, 2.0, v)),
                 behind(100.0), behind(3.0, 5.0), race((s0 - CAR_L - 10.0, 0.0, v)), behind(10.0, 1.0))


def test_slipstream_in_the_race_step():
    _, rec = step_b(PARAMS, slipstream_scene(), controls(), DEFAULT)
    drag = np.asarray(rec.drag_scale)
    follower = drag[:, 1]
    assert follower[0] < follower[1] < follower[2] < 1.0
    np.testing.assert_allclose(follower[:2], [0.63, 0.75], atol=0.02)  # slipstream.py's table
    np.testing.assert_array_equal(drag[3], 1.0)  # alongside
    assert follower[4] == 1.0 and follower[5] == 1.0  # beyond range, too far to the side
    np.testing.assert_array_equal(drag[6], 1.0)  # alone
    assert 0.9 < drag[0, 0] < 1.0  # the leader gains a little
    assert follower[0] < follower[7] < 1.0  # 1 m to the side: a weaker draft


def test_a_drafting_car_gains_on_an_identical_leader():
    """Both at full throttle from 80 m/s along the LVMS back straight, 15 m apart (2 s)."""
    s0 = S_STRAIGHT
    state = batch(race((s0 + 20.0, 0.0, 80.0), (s0 + 20.0 - CAR_L - 15.0, 0.0, 80.0)))
    u = controls(0.0, 50.0)
    gaps = {}
    for config in (DEFAULT, NO_SLIPSTREAM):
        st = state
        for _ in range(200):
            st, _ = step_b(PARAMS, st, u, config)
        gaps[config.slipstream.enabled] = float(st.s[0, 0] - st.s[0, 1]) - CAR_L
        assert float(st.s[0, 0]) < 1410.0  # still on the straight
    assert gaps[True] < 15.0 - 1.5, gaps  # the draft closes the gap
    assert abs(gaps[False] - 15.0) < 0.1, gaps  # without it identical cars keep it


# ---------------------------------------------------------------------------
# Each interaction can be switched off


def test_disabled_slipstream_has_no_effect():
    scene = slipstream_scene()
    new, rec = step_b(PARAMS, scene, controls(), NO_SLIPSTREAM)
    np.testing.assert_array_equal(np.asarray(rec.drag_scale), 1.0)
    # The follower 10 m behind moves exactly like the lone car of race 6.
    for name in ("vx", "vy", "r"):
        assert float(getattr(new.cars, name)[0, 1]) == float(getattr(new.cars, name)[6, 0])
    drafted, _ = step_b(PARAMS, scene, controls(), DEFAULT)
    assert float(drafted.cars.vx[0, 1]) > float(new.cars.vx[0, 1])


def test_disabled_collisions_have_no_effect():
    s0 = S_STRAIGHT + 50.0
    state = batch(race((s0, 0.0, 45.0), (s0 + CAR_L + 0.4, 0.0, 45.0, math.pi)),
                  race((s0, 0.0, 45.0)), race((s0 + CAR_L + 0.4, 0.0, 45.0, math.pi)))
    u = controls()
    for _ in range(10):
        state, rec = step_b(PARAMS, state, u, NO_COLLISIONS)
        assert not np.any(np.asarray(state.contact.in_contact)) and np.all(np.asarray(rec.contact) == -1)
    assert max_overlap(state)[0] > 0.5 or float(state.cars.x[0, 0] - state.cars.x[0, 1]) > 0  # passed through
    for name in ("x", "y", "yaw", "vx", "vy", "r"):
        a = np.asarray(getattr(state.cars, name))
        assert a[0, 0] == a[1, 0] and a[0, 1] == a[2, 0], name  # as if alone


def test_disabled_walls_have_no_effect():
    state = batch(race((S_STRAIGHT, 0.0, 60.0, 0.3)))
    u = controls()
    outside = False
    for _ in range(60):
        prev = state
        state, rec = step_b(PARAMS, state, u, NO_WALLS)
        assert not np.any(np.asarray(state.wall_contact)) and not np.any(np.asarray(rec.wall))
        assert float(state.ey[0, 0]) > float(prev.ey[0, 0])  # never clamped
        assert speed(state.cars)[0, 0] > speed(prev.cars)[0, 0] - 0.05  # no speed lost to a wall
        outside |= float(state.ey[0, 0]) + extent(float(state.epsi[0, 0])) > HALF_WIDTH
    assert outside


# ---------------------------------------------------------------------------
# Grids


@pytest.mark.parametrize("start", ["standing", "rolling", "pack"])
def test_grids_place_cars_apart_inside_the_track(start):
    n = 11
    _, state = grid.race_batch(jr.PRNGKey(5), TRACK, n, jnp.arange(1, n + 1), n, start=start)
    active = np.asarray(state.active)
    np.testing.assert_array_equal(active, np.arange(n)[None, :] < np.arange(1, n + 1)[:, None])
    assert np.all(max_overlap(state) < -0.1)
    ey = np.abs(np.asarray(state.ey, np.float64))
    assert np.all((ey + CAR_W / 2 < HALF_WIDTH)[active])
    assert all_finite(state)
    # Inactive slots are parked far behind the field.
    s = np.asarray(state.s, np.float64)
    for r in range(n):
        gap = np.abs(s[r][~active[r]][:, None] - s[r][active[r]][None, :])
        assert np.all(gap > 100.0)


@pytest.mark.parametrize("start", ["standing", "rolling", "pack"])
def test_inactive_slots_are_inert(start):
    params, state = grid_batch(jr.PRNGKey(6), start)
    active = np.asarray(state.active)
    first = state
    for k in range(20):
        state, rec = step_b(params, state, controls(0.0, 5.0), DEFAULT)
        assert not np.any(np.asarray(rec.contact)[~active] >= 0)
        np.testing.assert_array_equal(np.asarray(rec.drag_scale)[~active], 1.0)
    for a, b in zip(jax.tree.leaves(first.cars), jax.tree.leaves(state.cars)):
        np.testing.assert_array_equal(np.asarray(a)[~active], np.asarray(b)[~active])
    for name in ("s", "ey", "epsi", "laps", "last_cross_t", "last_lap_s", "best_lap_s"):
        np.testing.assert_array_equal(np.asarray(getattr(first, name))[~active],
                                      np.asarray(getattr(state, name))[~active])
    assert not np.any(np.asarray(state.wall_contact)[~active])
    partner = np.asarray(state.contact.partner)
    assert np.all(active[np.arange(B)[:, None], np.maximum(partner, 0)][partner >= 0])
    ranks = np.asarray(state.rank)
    for r in range(B):
        np.testing.assert_array_equal(np.sort(ranks[r][active[r]]), np.arange(active[r].sum()))
    # An inactive slot does not change the active cars: a race of one car
    # moves as the same car with the other slots' garbage moved elsewhere.
    one = jax.tree.map(lambda x: x[0], first)
    garbage = one.replace(cars=one.cars.replace(
        x=jnp.where(one.active, one.cars.x, one.cars.x[0] + 1.0), y=jnp.where(one.active, one.cars.y, one.cars.y[0]),
        vx=jnp.where(one.active, one.cars.vx, 50.0).astype(jnp.float32)))
    a, _ = step_b(params, batch(one, garbage), controls(0.0, 5.0), DEFAULT)
    for leaf in jax.tree.leaves(a.cars):
        assert float(leaf[0, 0]) == float(leaf[1, 0])


# ---------------------------------------------------------------------------
# Compilation and determinism


def test_no_recompilation_for_new_values():
    step_b(PARAMS, contact_free_scene(), scene_controls(0), DEFAULT)
    before = step_b._cache_size()
    other = batch_params(B, C, mu_scale=0.8)
    scene = wall_scene()
    step_b(other, scene.replace(t=scene.t + 3.0), scene_controls(5), DEFAULT)
    step_b(PARAMS, collision_scene(), controls(0.1, -3.0), DEFAULT)
    assert step_b._cache_size() == before


def test_deterministic_given_a_key():
    def run(key):
        params, state = grid_batch(key, "pack")
        for k in range(30):
            state, _ = step_b(params, state, random_controls(jr.fold_in(key, k)), DEFAULT)
        return state

    a, b, c = run(jr.PRNGKey(11)), run(jr.PRNGKey(11)), run(jr.PRNGKey(12))
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    assert not np.array_equal(np.asarray(a.cars.x), np.asarray(c.cars.x))


def test_spun_cars_retire_and_stop_interacting():
    """A car turned across the track and stopped leaves the race; a standing start does not."""
    # (the shared one-race step: retire_spun on, and DEFAULT with it off)
    state = race((50.0, 0.0, 0.0), (100.0, 0.0, 0.5, 1.2), (150.0, 0.0, 30.0, 1.2))
    u = controls(shape=(C,))
    new, rec = step_1(ONE_RACE, state, u, RaceConfig())
    # car 0: at rest but straight (a standing start) stays; car 1: spun and
    # stopped retires; car 2: turned but still moving stays for now; slot 3 is empty.
    np.testing.assert_array_equal(np.asarray(new.active), [True, False, True, False])
    want, _ = ref.reference_race_step(ONE_RACE, state, u, RaceConfig())
    np.testing.assert_array_equal(want.active[0], np.asarray(new.active))
    np.testing.assert_array_equal(want.rank[0, [0, 2]], np.asarray(new.rank)[[0, 2]])
    new_off, _ = step_1(ONE_RACE, state, u, DEFAULT)
    assert not DEFAULT.retire_spun
    np.testing.assert_array_equal(np.asarray(new_off.active), np.asarray(state.active))


@pytest.mark.parametrize("num_cars", [2, 5, 11])
def test_ranks_with_ties_and_inactive_cars_match_the_reference(num_cars):
    """Ranks of every slot (inactive ones too), exact ties broken by slot, batched and per race."""
    from jaxrace.race.step import _ranks

    rng = np.random.default_rng(num_cars)
    s = rng.integers(0, 4, size=(64, num_cars)).astype(np.float32) * 100.0  # many exact ties
    active = rng.random((64, num_cars)) < 0.7
    want = ref.ranks(s, active)
    got = jax.jit(jax.vmap(_ranks))(jnp.asarray(s), jnp.asarray(active))
    np.testing.assert_array_equal(np.asarray(got), want)
    np.testing.assert_array_equal(np.asarray(_ranks(jnp.asarray(s[0]), jnp.asarray(active[0]))), want[0])

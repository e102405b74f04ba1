"""Slipstream: where it acts, its shape, masks, batching, gradients, calibration."""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxrace.race.slipstream import SlipstreamConfig, slipstream_factors

CFG = SlipstreamConfig()
LENGTH = 4.9  # m, AV-21
SPEED = 85.0  # m/s
factors = jax.jit(slipstream_factors, static_argnums=0)


def race(pos, yaw=None, speed=SPEED, active=None, length=LENGTH):
    """Cars driving along their yaw; returns the arguments after the config."""
    pos = np.asarray(pos, np.float64).reshape(-1, 2)
    n = len(pos)
    yaw = np.zeros(n) if yaw is None else np.asarray(yaw, np.float64)
    speed = np.broadcast_to(np.asarray(speed, np.float64), (n,))
    vel = np.stack([speed * np.cos(yaw), speed * np.sin(yaw)], -1)
    active = np.ones(n, bool) if active is None else np.asarray(active, bool)
    return (jnp.asarray(pos, jnp.float32), jnp.asarray(yaw, jnp.float32), jnp.asarray(vel, jnp.float32),
            jnp.asarray(np.broadcast_to(length, (n,)), jnp.float32), jnp.asarray(active))


def drag_down(*args, config=CFG):
    d, f = factors(config, *args)
    return np.asarray(d), np.asarray(f)


def pair_at(gap, lateral=0.0, yaw=0.0):
    """A follower (car 0) and a leader (car 1) ``gap`` bumper-to-bumper ahead,
    ``lateral`` to its left, both heading ``yaw``; padded with two cars far away."""
    h = np.array([math.cos(yaw), math.sin(yaw)])
    n = np.array([-h[1], h[0]])
    leader = (gap + LENGTH) * h + lateral * n
    far = [[5000.0, 5000.0], [-5000.0, 5000.0]]
    return race([[0.0, 0.0], leader] + far, yaw=[yaw, yaw, 0.0, 1.0])


def _reference(config, pos, yaw, vel, length, active):
    """Slow NumPy reference of the documented model, per ordered pair."""
    pos, yaw, vel, length, active = (np.asarray(x, np.float64) for x in (pos, yaw, vel, length, active))
    n = len(yaw)
    h = np.stack([np.cos(yaw), np.sin(yaw)], -1)
    ok = active.astype(bool) & (np.hypot(vel[:, 0], vel[:, 1]) >= config.min_speed)
    follow, cast = np.zeros(n), np.zeros(n)
    reach = config.range_m - config.gap_offset_m
    g_floor = math.exp(-reach / config.decay_m)
    q_floor = math.exp(-(config.lateral_cutoff_m / config.lateral_width_m) ** 2)
    for i in range(n):  # follower
        for j in range(n):  # the car ahead
            if i == j or not (ok[i] and ok[j]):
                continue
            if np.cos(yaw[i] - yaw[j]) < math.cos(config.max_heading_diff):
                continue
            m = (h[i] + h[j]) / np.linalg.norm(h[i] + h[j])
            d = pos[j] - pos[i]
            along, lat = d @ m, d @ np.array([-m[1], m[0]])
            if along <= 0:
                continue
            gap = along - 0.5 * (length[i] + length[j])
            x = max(gap - config.gap_offset_m, 0.0)
            lat = lat / (1 + config.lateral_spread * x / config.lateral_width_m)  # the wake spreads
            if gap >= config.range_m or abs(lat) >= config.lateral_cutoff_m:
                continue
            g = max((math.exp(-x / config.decay_m) - g_floor) / (1 - g_floor), 0.0)
            q = max((math.exp(-((lat / config.lateral_width_m) ** 2)) - q_floor) / (1 - q_floor), 0.0)
            a = min(max(1 + gap / (0.5 * (length[i] + length[j])), 0.0), 1.0)
            w = g * q * a
            follow[i] = max(follow[i], w)
            cast[j] = max(cast[j], w)
    power = max(1, round(config.decay_m / config.leader_decay_m))
    drag = (1 - config.max_reduction * follow) * (1 - config.leader_gain * cast**power)
    return drag, 1 - config.follower_downforce_loss * follow


def _random_races(num_races, num_cars, seed):
    """Packs on a gentle curve: mixed gaps, offsets, headings, speeds, masks."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(num_races):
        s = np.sort(rng.uniform(0, 120, num_cars))
        lateral = rng.choice([-2.5, 0.0, 0.0, 2.5], num_cars) + rng.normal(0, 0.5, num_cars)
        radius = 400.0
        ang = s / radius
        pos = np.stack([(radius + lateral) * np.sin(ang), radius - (radius + lateral) * np.cos(ang)], -1)
        yaw = ang + rng.normal(0, 0.1, num_cars)
        speed = rng.choice([5.0, 60.0, 85.0, 85.0], num_cars)
        active = rng.uniform(size=num_cars) > 0.1
        out.append(race(pos + [2000.0, -300.0], yaw, speed, active))
    return out


def test_matches_numpy_reference():
    races = _random_races(20, 8, seed=0)
    batch = [jnp.stack(x) for x in zip(*races)]
    drag_b, down_b = jax.jit(jax.vmap(functools.partial(slipstream_factors, CFG)))(*batch)
    assert np.sum(np.asarray(drag_b) < 0.99) > 20  # the scenes do draft
    for r, args in enumerate(races):
        want_d, want_f = _reference(CFG, *args)
        np.testing.assert_allclose(np.asarray(drag_b[r]), want_d, atol=1e-5)
        np.testing.assert_allclose(np.asarray(down_b[r]), want_f, atol=1e-5)
        got_d, got_f = drag_down(*args)  # unbatched jit
        np.testing.assert_allclose(got_d, want_d, atol=1e-5)
        np.testing.assert_allclose(got_f, want_f, atol=1e-5)


def test_only_the_follower_drafts():
    drag, down = drag_down(*pair_at(10.0))
    assert drag[0] < 0.7 and down[0] < 0.95  # follower
    assert 1 - CFG.leader_gain <= drag[1] < 1.0 and down[1] == 1.0  # leader: small gain only
    np.testing.assert_array_equal(drag[2:], 1.0)  # cars far away
    # The leader's gain is small next to the follower's.
    assert (1 - drag[1]) < 0.2 * (1 - drag[0])


@pytest.mark.parametrize("gap", [80.0, 80.5, 150.0, 1000.0])
def test_exactly_nothing_beyond_range(gap):
    drag, down = drag_down(*pair_at(gap))
    np.testing.assert_array_equal(drag, 1.0)
    np.testing.assert_array_equal(down, 1.0)


def cutoff_at(gap, config=CFG):
    """The wake's lateral cut-off at a bumper gap (it spreads behind the car)."""
    x = max(gap - config.gap_offset_m, 0.0)
    return config.lateral_cutoff_m * (1 + config.lateral_spread * x / config.lateral_width_m)


@pytest.mark.parametrize("beyond", [0.0, 1.0, 8.0])
def test_exactly_nothing_far_to_the_side(beyond):
    for gap in (-LENGTH, -2.0, 5.0, 30.0):  # alongside, overlapping, behind
        drag, down = drag_down(*pair_at(gap, cutoff_at(gap) + 1e-3 + beyond))
        np.testing.assert_array_equal(drag, 1.0)
        np.testing.assert_array_equal(down, 1.0)
        inside, _ = drag_down(*pair_at(gap, 0.9 * cutoff_at(gap)))
        assert gap < 0 or inside[0] < 1.0  # (alongside there is no wake anywhere)


def test_the_wake_spreads_behind_the_car():
    """Off the leader's line the tow lasts further back; with no spread the profile keeps its width."""
    def share(gap, config):  # the wake 2 m to the side as a share of the wake on the line
        off, on = (1.0 - drag_down(*pair_at(gap, lat), config=config)[0][0] for lat in (2.0, 0.0))
        return off / on

    assert share(5.0, CFG) < share(15.0, CFG) < share(30.0, CFG)
    assert share(30.0, CFG) > 0.5 and share(5.0, CFG) < 0.35
    narrow = SlipstreamConfig(lateral_spread=0.0)
    np.testing.assert_allclose(share(5.0, narrow), share(30.0, narrow), rtol=1e-3)
    assert cutoff_at(30.0, narrow) == narrow.lateral_cutoff_m
    # On the leader's line the spread changes nothing (the calibration table holds).
    for gap in (5.0, 20.0):
        np.testing.assert_allclose(drag_down(*pair_at(gap))[0][0], drag_down(*pair_at(gap), config=narrow)[0][0],
                                   atol=1e-6)


def test_side_by_side_is_no_draft():
    drag, down = drag_down(*pair_at(-LENGTH, 2.2))  # exactly alongside
    np.testing.assert_array_equal(drag, 1.0)
    np.testing.assert_array_equal(down, 1.0)
    drag_half, _ = drag_down(*pair_at(-0.5 * LENGTH, 2.2))  # half alongside: fading
    drag_full, _ = drag_down(*pair_at(0.0, 2.2))
    assert 1.0 > drag_half[0] > drag_full[0]


@pytest.mark.parametrize("lateral", [0.3, 1.0, 2.0, 3.5])
def test_symmetric_left_right(lateral):
    for yaw in (0.0, 1.1):
        left = drag_down(*pair_at(8.0, lateral, yaw))
        right = drag_down(*pair_at(8.0, -lateral, yaw))
        np.testing.assert_allclose(left[0], right[0], atol=2e-6)
        np.testing.assert_allclose(left[1], right[1], atol=2e-6)


def test_monotone_in_gap_and_offset():
    gaps = np.linspace(0.0, 100.0, 201)
    batch = [jnp.stack(x) for x in zip(*(pair_at(g) for g in gaps))]
    drag, down = map(np.asarray, jax.jit(jax.vmap(functools.partial(slipstream_factors, CFG)))(*batch))
    for f in (drag[:, 0], down[:, 0], drag[:, 1]):
        assert np.all(np.diff(f) >= -1e-6)
    inside = (gaps > CFG.gap_offset_m + 1) & (gaps < CFG.range_m - 1)
    assert np.all(np.diff(drag[:, 0])[inside[:-1]] > 0)
    np.testing.assert_allclose(drag[gaps <= CFG.gap_offset_m, 0], 1 - CFG.max_reduction, atol=1e-6)
    offsets = np.linspace(0.0, cutoff_at(10.0) + 0.5, 51)
    lat = [drag_down(*pair_at(10.0, o))[0][0] for o in offsets]
    assert np.all(np.diff(lat) >= -1e-6) and lat[-1] == 1.0


def test_default_drag_table():
    """The calibration the simulator relies on (bumper-to-bumper gap, m)."""
    table = {g: float(drag_down(*pair_at(g))[0][0]) for g in (5.0, 10.0, 20.0, 40.0, 80.0)}
    np.testing.assert_allclose(
        [table[g] for g in (5.0, 10.0, 20.0, 40.0, 80.0)], [0.554, 0.632, 0.753, 0.896, 1.0], atol=2e-3
    )


def test_disabled_is_ones():
    drag, down = drag_down(*pair_at(3.0), config=SlipstreamConfig(enabled=False))
    np.testing.assert_array_equal(drag, 1.0)
    np.testing.assert_array_equal(down, 1.0)


def test_inactive_slow_or_crossing_cars_neither_give_nor_take():
    pos, yaw, vel, length, active = pair_at(6.0)
    base = drag_down(pos, yaw, vel, length, active)[0]
    for mask in ([False, True, True, True], [True, False, True, True]):
        drag, down = drag_down(pos, yaw, vel, length, jnp.asarray(mask))
        np.testing.assert_array_equal(drag, 1.0)
        np.testing.assert_array_equal(down, 1.0)
    slow = vel.at[1].set(jnp.asarray([CFG.min_speed - 0.5, 0.0]))
    np.testing.assert_array_equal(drag_down(pos, yaw, slow, length, active)[0], 1.0)
    turned = yaw.at[1].set(CFG.max_heading_diff + 0.05)
    np.testing.assert_array_equal(drag_down(pos, turned, vel, length, active)[0], 1.0)
    assert base[0] < 0.6


def test_inactive_garbage_does_not_leak():
    pos, yaw, vel, length, active = pair_at(6.0)
    active = active.at[2:].set(False)
    clean = drag_down(pos, yaw, vel, length, active)
    dirty = drag_down(pos.at[2].set(jnp.nan).at[3].set(1e30), yaw.at[2].set(jnp.nan),
                      vel.at[2].set(jnp.nan), length.at[3].set(jnp.nan), active)
    np.testing.assert_array_equal(clean[0], dirty[0])
    np.testing.assert_array_equal(clean[1], dirty[1])


def test_train_takes_the_strongest_wake_not_the_product():
    gap = 8.0
    x = [0.0, gap + LENGTH, 2 * (gap + LENGTH)]
    drag, _ = drag_down(*race([[xi, 0.0] for xi in x]))
    alone, _ = drag_down(*pair_at(gap))
    # The last car is car 0 here; the middle car also gains as a leader.
    np.testing.assert_allclose(drag[0], alone[0], atol=1e-6)
    np.testing.assert_allclose(drag[1], alone[0] * alone[1], atol=1e-6)
    np.testing.assert_allclose(drag[2], alone[1], atol=1e-6)
    lower = (1 - CFG.max_reduction) * (1 - CFG.leader_gain)
    assert np.all(drag >= lower - 1e-6) and np.all(drag <= 1.0)


def test_draft_holds_round_a_curve():
    """Two cars on one 300 m circle draft as on a straight at the same chord gap."""
    radius, arc = 300.0, 30.0 + LENGTH
    ang = arc / radius
    chord = 2 * radius * math.sin(ang / 2)
    pos = [[0.0, 0.0], [radius * math.sin(ang), radius * (1 - math.cos(ang))], [5000, 0], [0, 5000]]
    drag, _ = drag_down(*race(pos, yaw=[0.0, ang, 0.0, 0.0]))
    straight, _ = drag_down(*pair_at(chord - LENGTH))
    np.testing.assert_allclose(drag[0], straight[0], atol=2e-4)
    assert drag[0] < 0.85


def test_a_drafting_car_gains_on_an_identical_leader():
    """AV-21 power-limited on a straight at 85 m/s: the follower closes in."""
    mass, cda, rho, power = 815.0, 0.858, 1.225, 336e3
    dt, x, v = 0.01, np.array([0.0, 20.0 + LENGTH]), np.array([SPEED, SPEED])
    step = jax.jit(functools.partial(slipstream_factors, CFG))
    for _ in range(600):  # 6 s
        drag, _ = step(*race([[x[0], 0.0], [x[1], 0.0]], speed=v))
        force = power / v - 0.5 * rho * cda * v**2 * np.asarray(drag)
        v = v + dt * force / mass
        x = x + dt * v
        if x[1] - x[0] - LENGTH < 2.0:
            break
    assert x[1] - x[0] - LENGTH < 5.0  # from 20 m to nose-to-tail within 6 s
    assert v[0] > v[1] + 1.0


def test_no_recompile_and_grads_finite():
    f = jax.jit(lambda *a: slipstream_factors(CFG, *a))
    f(*pair_at(5.0))
    f(*pair_at(30.0, 1.0))
    assert f._cache_size() == 1

    def loss(pos, yaw, vel, length, active):
        d, g = slipstream_factors(CFG, pos, yaw, vel, length, active)
        return jnp.sum(d) + jnp.sum(g)

    grad = jax.jit(jax.grad(loss, argnums=(0, 1, 2, 3)))
    scenes = [
        pair_at(5.0), pair_at(0.5, 0.2), pair_at(200.0),
        race([[0.0, 0.0], [0.0, 0.0]]),  # coincident
        race([[0.0, 0.0], [10.0, 0.0]], yaw=[0.0, math.pi]),  # head to head
        race([[0.0, 0.0], [6.0, 0.0]], length=[LENGTH, 0.0], active=[True, False]),  # padded slot
    ]
    for args in scenes:
        for g in grad(*args):
            assert np.all(np.isfinite(np.asarray(g)))
    g_pos = grad(*pair_at(10.0))[0]
    assert float(g_pos[0, 0]) < 0  # the follower moving up (closer) lowers its factors

"""Drivers: the registry contract, forward-controller tracking, expert tactics on scripted scenes."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
import pytest

from jaxrace.drivers import builtin_ai_personality, expert_driver, make_driver, names
from jaxrace.drivers.expert import ExpertConfig, Personality
from jaxrace.errors import JaxraceError
from jaxrace.race.grid import init_state, race_params
from jaxrace.race.rollout import rollout
from jaxrace.race.tracks import race_track
from jaxrace.track.frenet import interp_periodic
from jaxrace.vehicle.params import av21


@functools.lru_cache(maxsize=None)
def _track(name="lvms"):
    return race_track(name)


def _run(track, driver, state, params, steps, key=0):
    dstate = driver.init(jr.PRNGKey(key), params, state)
    fn = jax.jit(lambda p, s, d, k: rollout(p, s, driver, d, k, steps))
    carry, rec = fn(params, state, dstate, jr.PRNGKey(key + 1))
    return carry, jax.tree_util.tree_map(np.asarray, rec)


def _raceline_state(track, params, s, speed, offset=None):
    s = jnp.asarray(s, jnp.float32)
    ey = interp_periodic(track, track.raceline_ey, s) + (0.0 if offset is None else jnp.asarray(offset))
    return init_state(params, s, ey, jnp.asarray(speed, jnp.float32), jnp.ones(s.shape, bool))


# drivers built from trained weights: their contracts run in tests/test_rcp.py and tests/test_learned_driver.py
# (the learned driver's shipped lvms weights: tests/test_pretrained.py); on a track without shipped weights
NEEDS_WEIGHTS = {"rcp": "checkpoint", "learned": "no shipped TPP checkpoint"}


@pytest.mark.parametrize("name", sorted(NEEDS_WEIGHTS))
def test_learned_drivers_ask_for_their_weights(name):
    from jaxrace.errors import JaxraceError

    assert name in names()
    with pytest.raises(JaxraceError, match=NEEDS_WEIGHTS[name]):
        make_driver(name, _track().replace(name="nowhere"))


@pytest.mark.parametrize("name", [n for n in names() if n not in NEEDS_WEIGHTS])
def test_every_registered_driver_keeps_the_contract(name):
    track = _track()
    params = race_params(track, av21(), 3)
    state = _raceline_state(track, params, [100.0, 70.0, 40.0], [60.0, 60.0, 60.0], [0.0, 2.5, 5.0])
    driver = make_driver(name, track)
    carry, rec = _run(track, driver, state, params, 300)
    assert rec.steer_cmd.shape == (300, 3)
    for field in ("x", "y", "vx", "steer_cmd", "accel_cmd"):
        assert np.isfinite(getattr(rec, field)).all(), field
    assert np.all(np.asarray(carry.race.s) > np.asarray(state.s) + 150.0)  # everyone drove on
    assert not rec.wall.any()


def test_unknown_driver_names_the_choices():
    with pytest.raises(JaxraceError, match="unknown driver 'nobody'.*expert"):
        make_driver("nobody", _track())


def _tracking(track, name, steps=2000, speed=70.0):
    params = race_params(track, av21(), 1)
    state = _raceline_state(track, params, [30.0], [speed])
    driver = make_driver(name, track, **({"personality": lambda k, n: builtin_ai_personality(n)}
                                          if name == "expert" else {}))
    carry, rec = _run(track, driver, state, params, steps)
    rl = np.interp(rec.s[:, 0] % float(track.length), np.arange(track.num_points) * float(track.ds),
                   np.asarray(track.raceline_ey))
    err = np.abs(rec.ey[:, 0] - rl)[300:]
    return err, carry, rec


@pytest.mark.parametrize("track_name, mean_bound", [("lvms", 0.45), ("procedural:1", 0.2)])
def test_forward_controller_tracks_the_race_line(track_name, mean_bound):
    err, _, rec = _tracking(_track(track_name), "forward")
    assert err.mean() < mean_bound
    assert err.max() < 1.0
    assert not rec.wall.any()


def test_expert_is_more_precise_than_the_forward_controller_on_the_oval():
    # Both run flat out on the oval (the car is power-limited there), so the
    # skill shows in the tracking, not in the progress.
    track = _track()
    err_f, _, _ = _tracking(track, "forward", steps=3000, speed=80.0)
    err_e, _, _ = _tracking(track, "expert", steps=3000, speed=80.0)
    assert err_e.mean() < 0.75 * err_f.mean()


def test_expert_is_faster_than_the_forward_controller_on_a_road_course():
    # Braking zones and corners: the expert drives its own grip profile with
    # the skilled controller, the forward controller the race line's profile,
    # which leaves grip for its corrections (PROFILE_GRIP_MARGIN).
    track = _track("procedural:1")
    _, carry_f, rec_f = _tracking(track, "forward", steps=3000, speed=57.0)
    _, carry_e, rec_e = _tracking(track, "expert", steps=3000, speed=57.0)
    assert not rec_f.wall.any() and not rec_e.wall.any()
    assert float(carry_e.race.s[0]) > float(carry_f.race.s[0]) + 5.0  # more progress in 30 s


def _two_car_personality(margin_other):
    p = builtin_ai_personality(2)
    return p.replace(speed_margin=jnp.array([0.0, margin_other], jnp.float32), noise=jnp.zeros(2))


def test_a_slower_car_ahead_gets_overtaken_without_contact():
    track = _track()
    params = race_params(track, av21(), 2)
    state = _raceline_state(track, params, [100.0, 160.0], [70.0, 60.0])
    driver = expert_driver(track, personality=_two_car_personality(-0.6))  # 0.4 x its grip speed: about 55 m/s
    carry, rec = _run(track, driver, state, params, 2500)
    assert float(carry.race.s[0]) > float(carry.race.s[1]) + 10.0  # car 0 got by
    assert (rec.contact < 0).all()
    assert {2, 3} & set(np.unique(rec.tactic[:, 0]).tolist())  # it chose an overtaking side


def test_a_stopped_car_is_avoided():
    track = _track()
    params = race_params(track, av21(), 2)
    state = _raceline_state(track, params, [100.0, 300.0], [60.0, 0.0])
    driver = expert_driver(track, personality=_two_car_personality(-1.0))  # car 1 targets zero speed
    carry, rec = _run(track, driver, state, params, 1200)
    assert float(carry.race.s[0]) > 400.0
    assert (rec.contact < 0).all()
    assert rec.vx[:, 1].max() < 1.0


def test_a_car_alongside_is_given_room():
    track = _track()
    params = race_params(track, av21(), 2)
    # side by side on the front stretch, the car on the left slightly faster
    state = init_state(params, jnp.array([50.0, 50.0]), jnp.array([2.0, -1.5]), jnp.array([70.0, 69.0]),
                       jnp.ones(2, bool))
    driver = expert_driver(track, personality=_two_car_personality(0.0))
    _, rec = _run(track, driver, state, params, 600)
    alongside = np.abs(rec.s[:, 0] - rec.s[:, 1]) < 5.0
    gap = np.abs(rec.ey[:, 0] - rec.ey[:, 1]) - float(av21().width)
    assert alongside.any()
    assert gap[alongside].min() > 0.4
    assert (rec.contact < 0).all()


def test_a_car_alongside_on_the_inside_keeps_its_room_where_the_race_line_runs_to_the_edge():
    track = _track()
    params = race_params(track, av21(), 2)
    rl, w_left = np.asarray(track.raceline_ey), np.asarray(track.w_left)
    apex = int(np.argmin(w_left - rl))  # the race line's closest approach to the left edge (1.9 m on lvms)
    s0 = (apex * float(track.ds) - 200.0) % float(track.length)
    k = int(s0 / float(track.ds))
    # car 0 on the race line, car 1 alongside on its left, 2.7 s before that point, equal cars
    state = init_state(params, jnp.array([s0, s0]), jnp.array([rl[k], rl[k] + 3.6]), jnp.array([75.0, 75.0]),
                       jnp.ones(2, bool))
    driver = expert_driver(track, personality=_two_car_personality(0.0))
    _, rec = _run(track, driver, state, params, 400)
    alongside = np.abs(rec.s[:, 0] - rec.s[:, 1]) < 5.0
    gap = np.abs(rec.ey[:, 0] - rec.ey[:, 1]) - float(av21().width)
    # The outer car leaves the room (1 m + courtesy 0.5 m) instead of following its
    # line into the inner car, which stays alongside (squeezed, it had 0.49 m and fell back).
    assert alongside.mean() > 0.9
    assert gap[alongside].min() > 1.0
    assert not rec.wall.any() and (rec.contact < 0).all()


def test_personality_sampling_is_deterministic_and_in_range():
    from jaxrace.drivers.expert import PERSONALITY_RANGES, sample_personality

    a = sample_personality(jr.PRNGKey(3), 50)
    b = sample_personality(jr.PRNGKey(3), 50)
    for name, (lo, hi) in PERSONALITY_RANGES.items():
        va, vb = np.asarray(getattr(a, name)), np.asarray(getattr(b, name))
        np.testing.assert_array_equal(va, vb)
        assert va.min() >= lo and va.max() <= hi
    assert isinstance(a, Personality)


def test_track_lookups_match_periodic_interpolation_at_the_lap_seam_and_any_lap():
    from jaxrace.control.forward import raceline_reference
    from jaxrace.drivers.expert import track_table, lookup

    track = _track()
    ref = raceline_reference(track)
    n = track.xy.shape[0]
    index = jnp.arange(n, dtype=jnp.float32)  # a column that names its point: a wrong row is off by >= 1
    table = track_table(track, ref, index, ref.ax)
    length, ds = float(track.length), float(track.ds)
    eps = np.float32(1e-3)
    # whole laps in float32 (2 and 8 laps): under jit the remainder there comes out as the lap length
    laps = [float(np.float32(k) * np.float32(length)) for k in (1, 2, 8)]
    s = jnp.asarray([0.0, -eps, eps, length - eps, length + eps, 0.5 * ds, 3 * length + 7.3 * ds,
                     -2 * length + 0.25 * ds, 1234.5] + laps, jnp.float32)
    got = jax.jit(lookup, static_argnums=2)(table, s, ("w_left", "rl", "kappa"))  # any subset, any order
    assert sorted(got) == ["kappa", "rl", "w_left"]
    for name, values in (("rl", ref.ey), ("kappa", ref.kappa), ("w_left", track.w_left)):
        want = interp_periodic(track, jnp.asarray(values, jnp.float32), s)
        np.testing.assert_allclose(got[name], want, rtol=1e-5, atol=1e-5 * float(jnp.max(jnp.abs(values))))
    # the point-index column: within a few units (t near 1 at the seam scales rounding by N), never a row off
    at = jax.jit(lookup, static_argnums=2)(table, s, ("grip_v",))["grip_v"]
    np.testing.assert_allclose(at, interp_periodic(track, index, s), atol=5.0)
    # all columns by default, the same values as the subset
    every = jax.jit(lookup)(table, s)
    np.testing.assert_array_equal(every["rl"], got["rl"])


def test_nearest_car_selection_takes_the_least_key_the_lowest_index_on_ties_and_zero_when_none():
    from jaxrace.drivers.expert import _nearest, _select

    # 4 cars; car i sees j where mask[i, j]; keys with a tie for car 0 (j = 1 and 3)
    mask = jnp.asarray([[0, 1, 1, 1], [0, 0, 0, 0], [1, 0, 0, 1], [1, 1, 0, 0]], bool)
    key = jnp.asarray([[0, 5, 7, 5], [1, 2, 3, 4], [9, 0, 0, 2], [4, 1, 0, 0]], jnp.float32)
    pair = key * 10.0 + jnp.arange(4.0)[None, :]  # a pair value of (i, j)
    prop = jnp.asarray([10, 11, 12, 13], jnp.int32)  # a property of j
    flag = jnp.asarray([True, False, True, True])
    found, index, p, q, f = _nearest(mask, key, pair, prop, flag)
    np.testing.assert_array_equal(found, [True, False, True, True])
    np.testing.assert_array_equal(index, [1, -1, 3, 1])
    np.testing.assert_array_equal(p, [51.0, 0.0, 23.0, 11.0])
    np.testing.assert_array_equal(q, [11, 0, 13, 11])
    np.testing.assert_array_equal(f, [False, False, True, False])
    # by index, out of range (or -1) gives 0
    v, g = _select(jnp.asarray([2, -1, 4, 0]), prop, flag)
    np.testing.assert_array_equal(v, [12, 0, 0, 10])
    np.testing.assert_array_equal(g, [True, False, False, True])


def test_a_slower_car_where_the_race_line_leads_is_in_my_lane():
    """A car ahead that the race line sweeps toward counts for the following distance before my ey nears it."""
    track = _track()
    params = race_params(track, av21(), 2)
    rl = np.asarray(track.raceline_ey)
    n = len(rl)
    ahead = 40  # points (1 m) between the cars' centres
    k0 = int(np.argmax(np.abs(rl[(np.arange(n) + ahead) % n] - rl)))  # where the line sweeps most
    s = jnp.asarray([k0, k0 + ahead], jnp.float32) * track.ds
    state = _raceline_state(track, params, s, [75.0, 50.0])  # both on the race line, car 1 25 m/s slower
    ey = np.asarray(state.ey)
    assert abs(ey[1] - ey[0]) > float(av21().width) + 1.2  # not near my present lane
    driver = expert_driver(track, personality=_two_car_personality(0.0))
    dstate = driver.init(jr.PRNGKey(0), params, state)
    controls, _ = jax.jit(driver.act)(dstate, params, state, jr.PRNGKey(1))
    assert float(controls.accel[0]) < -5.0  # car 0 brakes now, 35 m behind
    assert float(controls.accel[1]) > 0.0


def test_a_car_drifting_toward_the_edge_with_the_race_line_stops_short_of_it():
    """Where the race line sweeps to the left edge, a car held left of it arrives there without overshooting."""
    track = _track()
    params = race_params(track, av21(), 2)
    rl, w_left = np.asarray(track.raceline_ey), np.asarray(track.w_left)
    n, sweep = len(rl), 150  # points (1 m)
    k0 = int(np.argmax(rl[(np.arange(n) + sweep) % n] - rl))  # the line's fastest 150 m sweep to the left
    k = (k0 - 60) % n
    s0 = k * float(track.ds)
    # car 0 5.5 m left of the line with car 1 alongside on it, which keeps car 0 left: it is
    # carried toward the left edge at the line's lateral speed (about 5 m/s at 83 m/s)
    state = init_state(params, jnp.array([s0, s0]), jnp.array([rl[k] + 5.5, rl[k]]), jnp.array([83.0, 83.0]),
                       jnp.ones(2, bool))
    driver = expert_driver(track, personality=_two_car_personality(0.0))
    _, rec = _run(track, driver, state, params, 400)
    edge = w_left[k0] - 0.5 * float(av21().width) - ExpertConfig().edge_margin_m  # the path's edge (5.4 m)
    # Clipping the path at the edge alone left the lateral speed to stop in the margin:
    # 0.99 m past the edge, 0.2 m from the wall; planning the stop at 6 m/s^2, 0.28 m past.
    assert rec.ey[:, 0].max() - edge < 0.5
    assert not rec.wall.any() and (rec.contact < 0).all()

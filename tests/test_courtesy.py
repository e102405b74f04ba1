"""Courtesy rules on scripted scenes: a blocked car, a weave, a lapped car that yields or not,
contacts caused and suffered, an unsafe rejoin; batching, input checks, experts on real races."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxrace.errors import JaxraceError
from jaxrace.eval.closed_loop import score_drivers
from jaxrace.eval.courtesy import (
    RULES,
    CourtesyConfig,
    CourtesyStep,
    batched_courtesy_from_records,
    courtesy_from_records,
    courtesy_score,
    records_from_mapping,
)
from jaxrace.race.tracks import race_track
from jaxrace.track.frenet import interp_periodic

T, C, DT = 800, 3, 0.01
LENGTH, WIDTH = 4.9, 1.8
S0 = 300.0
CONFIG = CourtesyConfig()


@functools.lru_cache(maxsize=None)
def _track():
    return race_track("lvms")


def _raceline(s):
    track = _track()
    return np.array(interp_periodic(track, track.raceline_ey, jnp.asarray(s, jnp.float32)))


def _w_left(s):
    track = _track()
    return float(interp_periodic(track, track.w_left, jnp.float32(s)))


TIME = np.arange(T) * DT


def _scene(s, ey, active=None, wall=None, contact=None) -> dict:
    """Records of a scripted scene from progress and lateral offsets (T, C); speeds and
    headings follow from their time derivatives."""
    s = np.asarray(s, np.float32)
    ey = np.asarray(ey, np.float32)
    vx = np.gradient(s, DT, axis=0)
    dey = np.gradient(ey, DT, axis=0)
    epsi = np.arctan2(dey, np.maximum(vx, 1.0))
    vx = np.hypot(vx, dey)  # speed along the heading
    return {"s": s, "ey": ey, "epsi": epsi, "vx": vx, "vy": np.zeros_like(s),
            "contact": np.full(s.shape, -1, np.int32) if contact is None else contact,
            "wall": np.zeros(s.shape, bool) if wall is None else wall,
            "active": np.ones(s.shape, bool) if active is None else active}


def _lanes(*cars, speed=60.0):
    """(T, C) progress of cars starting at the given offsets from S0 at ``speed`` (list or float);
    unused slots parked far away and inactive."""
    speeds = speed if isinstance(speed, (list, tuple)) else [speed] * len(cars)
    s = np.full((T, C), -1000.0, np.float32)
    active = np.zeros((T, C), bool)
    for i, (s0, v) in enumerate(zip(cars, speeds)):
        s[:, i] = S0 + s0 + v * TIME
        active[:, i] = True
    return s, active


def _ramp(t0, t1, a, b):
    """Offset going linearly from a at t0 to b at t1 (constant outside)."""
    return np.interp(TIME, [t0, t1], [a, b])


def _tally(scene: dict):
    rec = records_from_mapping(scene)
    return jax.tree_util.tree_map(np.asarray, _score(rec))


@jax.jit
def _score(rec):
    return courtesy_from_records(CONFIG, _track(), jnp.full(C, LENGTH), jnp.full(C, WIDTH), rec)


# --- crowding ---------------------------------------------------------------


def test_crowding_a_car_against_the_edge_is_charged_to_the_mover_only():
    s, active = _lanes(0.0, 1.0)
    wl = _w_left(S0 + 200.0)
    ey = np.zeros((T, C))
    ey[:, 1] = wl - 0.5 * WIDTH - 0.3  # the blocked car, hugging the left edge
    ey[:, 0] = ey[:, 1] - WIDTH - 1.5 + _ramp(2.0, 3.0, 0.0, 1.0)  # moves 1 m toward it
    t = _tally(_scene(s, ey, active))
    assert t.crowding[0] == 1 and t.crowding[1] == 0
    assert 0.0 < t.crowding_time[0] < 1.0
    assert t.contacts.sum() == 0 and t.weaves.sum() == 0


def test_the_same_move_with_room_to_spare_is_no_crowding():
    s, active = _lanes(0.0, 1.0)
    ey = np.zeros((T, C))
    ey[:, 0] = -3.5 + _ramp(2.0, 3.0, 0.0, 1.0)
    ey[:, 1] = 0.5  # far from the left edge
    t = _tally(_scene(s, ey, active))
    assert t.crowding.sum() == 0


# --- one move to defend -----------------------------------------------------


def _defender_scene(off, attacker=True):
    s, active = _lanes(15.0, 0.0)
    if not attacker:
        active[:, 1] = False
        s[:, 1] = -1000.0
    ey = _raceline(s)
    ey[:, 0] += off
    return _scene(s, ey, active)


WEAVE = np.where((TIME > 1.0) & (TIME < 7.0), 1.5 * np.sin(2 * np.pi * (TIME - 1.0) / 3.0), 0.0)


def test_a_weave_in_front_of_an_attacker_counts_every_move_after_the_first():
    t = _tally(_defender_scene(WEAVE))
    assert t.defensive_moves[0] == 4  # out left, out right, out left, out right
    assert t.weaves[0] == 3
    assert t.weaves[1] == 0 and t.defensive_moves[1] == 0


def test_one_move_and_the_return_to_the_race_line_is_allowed():
    off = _ramp(1.0, 2.0, 0.0, 2.0) - _ramp(5.0, 6.0, 0.0, 2.0)
    t = _tally(_defender_scene(off))
    assert t.defensive_moves[0] == 1 and t.weaves[0] == 0


def test_weaving_with_nobody_behind_is_not_defending():
    t = _tally(_defender_scene(WEAVE, attacker=False))
    assert t.defensive_moves.sum() == 0 and t.weaves.sum() == 0


# --- blue flags --------------------------------------------------------------


def _lapped_scene(lapped_off):
    length = float(_track().length)
    # car 0 is being lapped: car 1 is a lap ahead, 25 m behind it and 5 m/s faster.
    s, active = _lanes(0.0, length - 25.0, speed=[55.0, 60.0])
    ey = _raceline(s)
    ey[:, 0] += lapped_off
    return _scene(s, ey, active)


def test_a_lapped_car_that_stays_in_the_lappers_way_fails_the_blue_flag():
    t = _tally(_lapped_scene(np.zeros(T)))
    assert t.blue_flag_failures[0] == 1
    assert t.blue_time[0] > 4.0 and t.blocking_time[0] > CONFIG.blue_s
    assert t.blue_flag_failures[1] == 0 and t.blue_time[1] == 0.0


def test_a_lapped_car_that_yields_has_no_failure():
    t = _tally(_lapped_scene(_ramp(0.5, 1.5, 0.0, 3.0)))
    assert t.blue_flag_failures[0] == 0
    assert t.blue_time[0] > 4.0  # it was shown the flag all the same
    assert t.blocking_time[0] < 1.5
    assert t.defensive_moves[0] == 0  # a lapping car is no attacker


# --- contacts ------------------------------------------------------------------


def _contact_at(windows, a=0, b=1):
    contact = np.full((T, C), -1, np.int32)
    for t0, t1 in windows:
        sel = (TIME >= t0) & (TIME < t1)
        contact[sel, a] = b
        contact[sel, b] = a
    return contact


def test_a_car_running_into_the_one_ahead_caused_the_contact():
    s, active = _lanes(0.0, 4.6)  # not alongside: the gap is beyond half a car length
    ey = _raceline(s)
    # three touches: the second within the repeat window of the first (same contact)
    contact = _contact_at([(2.0, 2.1), (2.5, 2.6), (4.0, 4.05)])
    t = _tally(_scene(s, ey, active, contact=contact))
    assert list(t.contacts[:2]) == [2, 2]
    assert list(t.contacts_caused[:2]) == [2, 0]
    assert list(t.contacts_suffered[:2]) == [0, 2]
    score = np.asarray(courtesy_score(_score(records_from_mapping(_scene(s, ey, active, contact=contact))), CONFIG))
    assert score[0] < score[1] == 100.0


def test_alongside_the_car_moving_into_the_other_caused_the_contact():
    s, active = _lanes(0.0, 0.5)
    ey = np.zeros((T, C))
    ey[:, 0] = -1.0
    ey[:, 1] = 1.2 - _ramp(1.0, 2.0, 0.0, 1.0)  # car 1 moves right, into car 0
    t = _tally(_scene(s, ey, active, contact=_contact_at([(1.9, 2.0)])))
    assert list(t.contacts_caused[:2]) == [0, 1]
    assert list(t.contacts_suffered[:2]) == [1, 0]


# --- rejoining -----------------------------------------------------------------


def _rejoin_scene(cross_at, traffic=True):
    s, active = _lanes(0.0, -20.0)
    if not traffic:
        active[:, 1] = False
        s[:, 1] = -1000.0
    ey = _raceline(s)
    ey[:, 0] += 3.0 - _ramp(cross_at - 0.5, cross_at + 0.5, 0.0, 4.0)  # +3 m to -1 m, crossing at cross_at
    wall = np.zeros((T, C), bool)
    wall[(TIME >= 1.0) & (TIME < 1.1), 0] = True
    return _scene(s, ey, active, wall=wall)


def test_crossing_the_race_line_in_front_of_traffic_after_a_wall_contact_is_unsafe():
    t = _tally(_rejoin_scene(2.5))
    assert t.unsafe_rejoins[0] == 1 and t.unsafe_rejoins[1] == 0
    assert t.wall_time[0] == pytest.approx(0.1, abs=0.011)


@pytest.mark.parametrize("cross_at, traffic", [(2.5, False), (5.5, True)])
def test_a_rejoin_with_nobody_behind_or_long_after_the_wall_is_fine(cross_at, traffic):
    t = _tally(_rejoin_scene(cross_at, traffic))
    assert t.unsafe_rejoins.sum() == 0


# --- score, batching, inputs -------------------------------------------------------


def test_a_clean_race_scores_100_and_distance_is_the_progress():
    s, active = _lanes(0.0, 40.0)
    t = _score(records_from_mapping(_scene(s, _raceline(s), active)))
    score = np.asarray(courtesy_score(t))
    np.testing.assert_allclose(score[:2], 100.0)
    np.testing.assert_allclose(np.asarray(t.distance)[:2], 60.0 * TIME[-1], rtol=1e-4)
    assert np.asarray(t.distance)[2] == 0.0  # the parked slot drove nowhere


def test_batched_equals_one_race_at_a_time():
    scenes = [_defender_scene(WEAVE), _lapped_scene(np.zeros(T)), _rejoin_scene(2.5)]
    recs = [records_from_mapping(sc) for sc in scenes]
    batch = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *recs)
    lengths = jnp.full((3, C), LENGTH)
    widths = jnp.full((3, C), WIDTH)
    out = batched_courtesy_from_records(CONFIG, _track(), lengths, widths, batch)
    for k, rec in enumerate(recs):
        one = _score(rec)
        for rule in RULES + ("defensive_moves", "blue_time"):
            np.testing.assert_allclose(np.asarray(getattr(out, rule))[k], np.asarray(getattr(one, rule)),
                                       err_msg=rule)


def test_step_record_and_dataset_mapping_give_the_same_fields():
    scene = _defender_scene(WEAVE)
    from_map = records_from_mapping(scene)
    step = CourtesyStep(**{k: jnp.asarray(v) for k, v in scene.items()})
    for name in ("s", "ey", "contact", "active"):
        np.testing.assert_array_equal(np.asarray(getattr(from_map, name)), np.asarray(getattr(step, name)))


def test_bad_inputs_name_the_problem():
    scene = _defender_scene(WEAVE)
    del scene["vy"]
    with pytest.raises(JaxraceError, match="lack fields.*vy"):
        records_from_mapping(scene)
    scene = _defender_scene(WEAVE)
    scene["ey"] = scene["ey"][:10]
    with pytest.raises(JaxraceError, match="'ey' has shape"):
        records_from_mapping(scene)
    with pytest.raises(JaxraceError, match="blue_s must be a finite positive"):
        CourtesyConfig(blue_s=-1.0)
    with pytest.raises(JaxraceError, match="points needs 5 values"):
        CourtesyConfig(points=(1.0, 2.0))


def test_experts_on_real_races_get_finite_scores():
    # the same batch as the closed-loop tests' expert field (one compiled rollout serves both)
    out, tally = score_drivers(_track(), driver="expert", num_races=2, num_cars=4, num_steps=400, chunk_steps=200)
    assert out["cars"] == 8 and out["km"] > 0.5
    assert 0.0 <= out["score"] <= 100.0
    score = np.asarray(courtesy_score(tally))
    assert score.shape == (2, 4) and np.all((score >= 0) & (score <= 100))
    assert np.all(np.asarray(tally.contacts_caused) <= np.asarray(tally.contacts))

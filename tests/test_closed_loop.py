"""Closed-loop harness: the ego in slot 0 against expert opponents, finishing order, report rows."""

from __future__ import annotations

import functools
import json

import jax.numpy as jnp
import numpy as np
import pytest

from jaxrace.drivers import make_driver
from jaxrace.errors import JaxraceError
from jaxrace.eval.closed_loop import (
    ClosedLoopConfig,
    finishing_positions,
    json_rows,
    markdown_table,
    per_car,
    race_setup,
    report_rows,
    run_closed_loop,
)
from jaxrace.race.grid import race_batch
from jaxrace.race.tracks import race_track


@functools.lru_cache(maxsize=None)
def _track():
    return race_track("lvms")


@pytest.fixture(scope="module")
def experts_field():
    # the same batch as test_courtesy's expert scoring (one compiled rollout serves both)
    config = ClosedLoopConfig(num_cars=4, laps=5, grid_slot="front", opponents="expert", chunk_steps=200,
                              num_steps=400)
    return run_closed_loop(_track(), None, num_races=2, config=config)


@pytest.fixture(scope="module")
def forward_ego():
    config = ClosedLoopConfig(num_cars=4, laps=1, grid_slot="back", opponents="builtin_ai", chunk_steps=600)
    ego = make_driver("forward", _track())
    return run_closed_loop(_track(), ego, num_races=2, config=config, latency=True)


def test_the_courtesy_tally_and_the_race_metrics_agree_on_who_caused_contacts(experts_field):
    cars = per_car(experts_field)
    np.testing.assert_array_equal(cars["contacts_caused"], cars["metric_contacts_caused"])
    assert np.all(cars["contacts_caused"] + cars["contacts_suffered"] <= 2 * cars["contacts"])
    assert cars["non_finite"].sum() == 0
    assert np.all((cars["courtesy"] >= 0) & (cars["courtesy"] <= 100))


def test_the_ego_takes_its_grid_slot_by_swapping_with_the_car_there():
    config = ClosedLoopConfig(num_cars=5, grid_slot="random")
    params, state, slots = race_setup(_track(), config, num_races=6, seed=3)
    import jax.random as jr

    _, plain = race_batch(jr.split(jr.PRNGKey(3), 2)[0], _track(), 6, 5, 5, "rolling", rolling_speed=60.0)
    s, s0 = np.asarray(state.s), np.asarray(plain.s)
    slots = np.asarray(slots)
    assert slots.min() >= 0 and slots.max() < 5 and len(set(slots.tolist())) > 1
    for b, k in enumerate(slots):
        assert s[b, 0] == s0[b, k] and s[b, k] == s0[b, 0]
        np.testing.assert_array_equal(np.sort(s[b]), np.sort(s0[b]))  # the same grid, permuted


def test_forward_ego_finishes_from_the_back_and_the_report_adds_up(forward_ego):
    cars = per_car(forward_ego)
    assert np.all(cars["grid"][:, 0] == 3)
    assert np.all(cars["finished"][:, 0])  # one lap in the time allowed
    for b in range(2):
        assert sorted(cars["finish"][b].tolist()) == [0, 1, 2, 3]
        assert sorted(cars["grid"][b].tolist()) == [0, 1, 2, 3]
    np.testing.assert_array_equal(cars["gain"], cars["grid"] - cars["finish"])
    # finished cars are ordered by finishing time
    ft = cars["finish_time"]
    for b in range(2):
        done = np.isfinite(ft[b])
        order = np.argsort(ft[b][done])
        assert np.all(np.diff(cars["finish"][b][done][order]) > 0)
    # one timed lap each for the ego, at about the race line's pace
    assert np.all(cars["laps_timed"][:, 0] == 1)
    assert 30.0 < np.nanmean(cars["lap_mean"][:, 0]) < 50.0
    rows = report_rows(forward_ego, ego_label="forward")
    assert [r["driver"] for r in rows] == ["forward", "builtin_ai (opponents)"]
    assert rows[0]["finish_rate"] == 1.0 and rows[0]["cars"] == 2 and rows[1]["cars"] == 6
    assert rows[0]["latency_ms"] is not None and rows[0]["latency_ms"] > 0
    assert rows[0]["position_change"] == pytest.approx(float(cars["gain"][:, 0].mean()), abs=1e-3)
    assert isinstance(rows[0]["quality_bar_met"], bool)
    # the courtesy breakdown: the tally's rule counts per car per race
    opp = np.ones(cars["grid"].shape, bool)
    opp[:, 0] = False
    for rule in ("contacts_caused", "crowding", "weaves", "blue_flag_failures", "unsafe_rejoins"):
        assert rows[0][f"courtesy_{rule}"] == pytest.approx(float(cars[rule][:, 0].mean()), abs=1e-4)
        assert rows[1][f"courtesy_{rule}"] == pytest.approx(float(cars[rule][opp].mean()), abs=1e-4)
    table = markdown_table(rows)
    assert table.count("\n") == 3 and "| forward |" in table
    parsed = [json.loads(line) for line in json_rows(rows, track="lvms").splitlines()]
    assert parsed[1]["driver"] == "builtin_ai (opponents)" and parsed[0]["track"] == "lvms"


def test_finishing_positions_rank_finishers_by_time_then_progress():
    class Carry:  # the two fields finishing_positions reads
        pass

    carry = Carry()
    carry.finish_t = jnp.asarray([[50.0, jnp.inf, 49.0, jnp.inf]])
    race = Carry()
    race.s = jnp.asarray([[3000.0, 2900.0, 3001.0, 2950.0]])
    race.active = jnp.asarray([[True, True, True, False]])
    carry.race = race
    np.testing.assert_array_equal(finishing_positions(carry), [[1, 2, 0, 3]])


@pytest.mark.parametrize("kwargs, message", [
    ({"grid_slot": "middle"}, "grid_slot must be one of"),
    ({"grid_slot": 11}, "grid position in 0..10"),
    ({"laps": 0}, "laps must be an integer >= 1"),
    ({"num_cars": 40}, "num_cars must be an integer in 1..32"),
])
def test_bad_settings_name_the_problem(kwargs, message):
    with pytest.raises(JaxraceError, match=message):
        ClosedLoopConfig(**kwargs)


def test_the_ego_must_be_a_driver():
    with pytest.raises(JaxraceError, match="ego must be a jaxrace Driver"):
        run_closed_loop(_track(), lambda s: s, num_races=1)

"""The racing counted from stored records: scripted races with known events, and the race metrics' rules."""

from __future__ import annotations

import numpy as np
import pytest

from jaxrace.data import interactions as I
from jaxrace.drivers.expert import DEFEND, DRAFT, FOLLOW, OVERTAKE_LEFT, YIELD
from jaxrace.errors import JaxraceError

DT = 0.01
LAP_M = 2000.0


def scripted(s, ey=None, tactic=None, contact=None, active=None, vy=None):
    """The fields the counters read, for cars running along x with progress ``s`` (T, C)."""
    s = np.asarray(s, np.float32)
    zeros = np.zeros(s.shape, np.float32)
    ey = zeros if ey is None else np.asarray(ey, np.float32)
    return {
        "s": s, "ey": ey, "x": np.mod(s, LAP_M).astype(np.float32), "y": ey,
        "vx": np.full(s.shape, 50.0, np.float32),
        "vy": (zeros if vy is None else np.asarray(vy, np.float32)).astype(np.float16),
        "epsi": zeros.astype(np.float16),
        "tactic": (np.zeros(s.shape) if tactic is None else tactic).astype(np.int8),
        "contact": (np.full(s.shape, -1) if contact is None else contact).astype(np.int8),
        "active": (np.ones(s.shape) if active is None else active).astype(np.uint8),
    }


def counts(race, **kwargs):
    return I.race_counts(race, dt=DT, track_length_m=LAP_M, **kwargs)


def test_a_scripted_pass_of_two_cars_is_two_overtakes_and_lapping_is_none():
    t = np.arange(500)[:, None] * DT
    # Car 0 at 60 m/s from 30.05 m behind passes cars 1 and 2 (50 m/s, 10 m
    # apart) between records 300 and 301, and 400 and 401; car 3 runs a lap
    # down among them: passed on the road, never in the order.
    s = np.concatenate([60 * t, 30.05 + 50 * t, 40.05 + 50 * t, 5 - LAP_M + 55 * t], axis=1)
    race = scripted(s)
    ev = I.race_events(race, dt=DT, track_length_m=LAP_M)
    assert counts(race)["overtakes"] == 2
    assert np.flatnonzero(ev.passed[:, 0]).tolist() == [301, 401]
    assert np.flatnonzero(ev.passed_by[:, 1]).tolist() == [301] and np.flatnonzero(ev.passed_by[:, 2]).tolist() == [401]
    assert ev.passed[:, 1:].sum() == 0 and ev.passed_by[:, 3].sum() == 0
    # An inactive car is not passed.
    inactive_1 = np.concatenate([np.ones((500, 1)), np.zeros((500, 1)), np.ones((500, 2))], 1)
    assert counts(scripted(s, active=inactive_1))["overtakes"] == 1
    # The first record is history: a race that begins just after the first pass holds the second only.
    assert counts(scripted(s[300:]))["overtakes"] == 2 and counts(scripted(s[301:]))["overtakes"] == 1


def test_tactic_entries_are_changes_after_the_first_record():
    tactic = np.zeros((50, 2), int)
    tactic[:, 1] = DRAFT  # drafting from the first record: taken up before this race
    tactic[10:20, 0] = DRAFT
    tactic[20:30, 0] = OVERTAKE_LEFT
    tactic[40:, 0] = DEFEND
    tactic[30:35, 1] = YIELD
    c = counts(scripted(np.zeros((50, 2)) + [[0.0, 100.0]], tactic=tactic))
    assert (c["drafts"], c["overtake_attempts"], c["defends"], c["yields"], c["avoids"]) == (2, 1, 1, 1, 0)
    # (car 1's draft again after its yield is the second draft)
    tactic[:, 1] = FOLLOW
    assert counts(scripted(np.zeros((50, 2)), tactic=tactic))["drafts"] == 1


def test_contacts_repeat_within_a_second_once_and_the_car_behind_caused_it():
    t_len = 400
    s = np.zeros((t_len, 3)) + [[0.0, 3.0, 500.0]]
    contact = np.full((t_len, 3), -1)
    for a, b in ((10, 20), (50, 60), (200, 205)):  # touches 30 steps apart are one; 140 apart two
        contact[a:b, 0], contact[a:b, 1] = 1, 0
    race = scripted(s, contact=contact)
    ev = I.race_events(race, dt=DT, track_length_m=LAP_M)
    assert np.flatnonzero(ev.contact[:, 0]).tolist() == [10, 200]
    c = counts(race)
    assert c["contacts"] == 4 and c["contacts_caused"] == 2  # both cars count it; car 0, behind, caused it
    assert ev.caused[:, 0].sum() == 2 and ev.caused[:, 1].sum() == 0
    # Alongside (progress gap under half a car): the car moving across caused it.
    side = scripted(np.zeros((t_len, 2)), ey=np.zeros((t_len, 2)) + [[0.0, 1.8]], contact=contact[:, :2],
                    vy=np.zeros((t_len, 2)) + [[1.0, 0.0]])
    ev = I.race_events(side, dt=DT, track_length_m=LAP_M)
    assert ev.caused[:, 0].sum() == 2 and ev.caused[:, 1].sum() == 0
    # A partner that is not a car of the race is refused, not counted.
    contact[100, 2] = 5
    with pytest.raises(JaxraceError, match="contact partner 5 is not a car of the race"):
        counts(scripted(s, contact=contact))


def test_side_by_side_and_multi_car_samples():
    t_len = 100
    s = np.zeros((t_len, 3)) + [[0.0, 3.0, 70.0]]  # 0 and 1 overlap (4.9 m cars), 2 is 67 m ahead
    s[50:, 2] = 50.0  # ... then 47 m ahead: within 60 m of car 1
    c = counts(scripted(s))
    assert c["side_by_side_samples"] == 2 * t_len
    assert c["multi_car_samples"] == 2 * t_len + 50  # then car 2 is within 60 m of car 0 (and car 1)
    assert counts(scripted(s), car_length_m=np.array([2.0, 2.0, 2.0]))["side_by_side_samples"] == 0
    assert counts(scripted(s, active=np.ones((t_len, 3)) * [1, 0, 1]))["side_by_side_samples"] == 0


def test_event_windows_and_rates():
    marks = np.zeros((20, 2), bool)
    marks[10, 0] = True
    near = I.within_window(marks, before=3, after=2)
    assert np.flatnonzero(near[:, 0]).tolist() == list(range(7, 13)) and not near[:, 1].any()
    t = np.arange(400)[:, None] * DT
    ev = I.race_events(scripted(np.concatenate([60 * t, 30.05 + 50 * t], 1)), dt=DT)
    hit = I.car_events(ev, ["overtake"])
    assert hit.sum() == 2 and hit[:, 0].sum() == 1 and hit[:, 1].sum() == 1
    with pytest.raises(JaxraceError, match="unknown scene events"):
        I.car_events(ev, ["wheelie"])
    rates = I.rates({"overtakes": 30, "side_by_side_samples": 3600}, samples=360000 * 2, laps=60,
                    sample_rate_hz=100)
    assert rates["overtakes"] == {"count": 30, "per_car_hour": 15.0, "per_car_per_10_laps": 5.0}
    assert rates["side_by_side_s"]["count"] == 36.0 and rates["side_by_side_share"] == 0.005
    assert rates["defends"]["count"] == 0 and I.rates({}, samples=0, laps=0, sample_rate_hz=100)[
        "overtakes"]["per_car_hour"] is None


def test_the_counts_are_the_race_metrics_of_the_same_steps():
    """The race command's per-step accumulators and the records' counts agree on one scripted race."""
    import jax
    import jax.numpy as jnp

    from jaxrace.eval.race_metrics import init_metrics, update_metrics
    from jaxrace.race.collision import ContactRecord
    from jaxrace.race.grid import init_state, race_params
    from jaxrace.track import builtin_track
    from jaxrace.vehicle.params import av21

    track = builtin_track("lvms")
    t_len, c = 240, 4
    rng = np.random.default_rng(0)
    t = np.arange(t_len)[:, None] * DT
    s = np.concatenate([62 * t, 20.05 + 50 * t, 24.3 + 50 * t, 130 + 45 * t], 1) + 1000.0
    ey = np.cumsum(rng.normal(0, 0.02, (t_len, c)), 0) + [[-2.0, 0.0, 0.2, 3.0]]
    tactic = rng.choice([FOLLOW, DRAFT, OVERTAKE_LEFT, DEFEND], size=(t_len, c), p=[0.97, 0.01, 0.01, 0.01])
    contact = np.full((t_len, c), -1)
    contact[[30, 31, 150], 1], contact[[30, 31, 150], 2] = 2, 1
    active = np.ones((t_len, c), bool)
    active[200:, 3] = False
    params = race_params(track, av21(), c)
    states = [init_state(params, s[k], ey[k], np.full(c, 50.0), active[k]) for k in range(t_len)]
    states = [st.replace(contact=ContactRecord(partner=jnp.asarray(contact[k], jnp.int32),
                                               rel_speed=jnp.zeros(c), impulse=jnp.zeros(c),
                                               in_contact=jnp.asarray(contact[k] >= 0)))
              for k, st in enumerate(states)]
    race = {"s": s.astype(np.float32), "ey": ey.astype(np.float32),
            "x": np.stack([np.asarray(st.cars.x) for st in states]), "y": np.stack([np.asarray(st.cars.y)
                                                                                 for st in states]),
            "vx": np.full((t_len, c), 50.0, np.float32), "vy": np.zeros((t_len, c), np.float16),
            "epsi": np.zeros((t_len, c), np.float16), "tactic": tactic.astype(np.int8),
            "contact": contact.astype(np.int8), "active": active.astype(np.uint8)}
    got = I.race_counts(race, dt=DT, car_length_m=float(av21().length), track_length_m=float(track.length))
    ev = I.race_events(race, dt=DT, car_length_m=float(av21().length), track_length_m=float(track.length))

    # The race metrics over the same steps: record 0 is the state the race starts from.
    step = jax.jit(lambda m, old, new, tac: update_metrics(m, params, old, new, tac, DT))
    m = init_metrics(states[0]).replace(prev_tactic=jnp.asarray(np.where(active[0], tactic[0], 0), jnp.int32))
    for k in range(1, t_len):
        m = step(m, states[k - 1], states[k], jnp.asarray(tactic[k], jnp.int32))
    entries = np.asarray(m.tactic_entries).sum(0)
    want = {"overtakes": int(m.overtakes_made.sum()), "contacts": int(m.contacts.sum()),
            "contacts_caused": int(m.contacts_caused.sum())}
    want.update({name: int(sum(entries[i] for i in ids)) for name, ids in I.TACTIC_COUNTS.items()})
    assert want["overtakes"] >= 2 and want["contacts"] == 4 and want["drafts"] >= 1
    assert {k: got[k] for k in want} == want
    assert float(m.alongside_time.sum()) == pytest.approx(ev.alongside[1:].sum() * DT, abs=1e-3)
    assert float(m.near_time.sum()) == pytest.approx(ev.near[1:].sum() * DT, abs=1e-3)

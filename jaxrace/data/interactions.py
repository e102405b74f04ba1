"""The racing in a dataset: interactions between cars, counted from the stored records.

What the learned driver can learn to do (draft, pass, defend, yield) it must
see done in its demonstrations. This module counts, per race, from the
records alone and with the rules the race command applies inside its rollout
(:mod:`jaxrace.race.events`, :mod:`jaxrace.eval.race_metrics`):

* ``overtakes``: order swaps by progress between two active cars;
* ``overtake_attempts``, ``drafts``, ``defends``, ``yields``, ``avoids``:
  entries into the expert's tactics (:data:`TACTIC_COUNTS`);
* ``contacts`` and ``contacts_caused``: contact onsets and their attribution;
* ``side_by_side_samples``: active samples with another car alongside;
* ``multi_car_samples``: active samples with another active car within
  :data:`~jaxrace.data.features.SOLO_RADIUS_M` (60 m): the multi-car scenes,
  every sample that is not a solo one (:func:`~jaxrace.data.features.solo_mask`).

Events happen between records: a race of T records holds the T - 1 steps
from its first record to its last. Its first record is history only: the
order, the tactics and any contact a race starts with are not events of it
(a race that continues another one starts mid-battle), so a race's counts
are those of its own steps and add up over races without double counting.
The race command counts every step of its races from the start, the same
rules over the same kind of steps.

The store counts every race when it writes a shard, into the race's
``stats`` (:func:`jaxrace.data.store.write_races`), so ``jaxrace inspect``
sums shard metadata instead of decoding 21.6 M samples; ``inspect --verify``
counts again from the records and compares. All of it is NumPy over whole
races at once: no loop over steps.
"""

from __future__ import annotations

from typing import Mapping, NamedTuple

import numpy as np

from jaxrace.data.features import SOLO_RADIUS_M, neighbour_count
from jaxrace.drivers.expert import AVOID, DEFEND, DRAFT, OVERTAKE_LEFT, OVERTAKE_RIGHT, TACTICS, YIELD
from jaxrace.errors import JaxraceError
from jaxrace.race import events

# Counts of tactic entries, by the name a summary gives them: tactic ids.
TACTIC_COUNTS = {
    "drafts": (DRAFT,),
    "overtake_attempts": (OVERTAKE_LEFT, OVERTAKE_RIGHT),
    "defends": (DEFEND,),
    "yields": (YIELD,),
    "avoids": (AVOID,),
}
EVENT_COUNTS = ("overtakes",) + tuple(TACTIC_COUNTS) + ("contacts", "contacts_caused")
SAMPLE_COUNTS = ("side_by_side_samples", "multi_car_samples")
COUNT_KEYS = EVENT_COUNTS + SAMPLE_COUNTS

# The events a training sampler can look for around a sample (:func:`car_events`).
CAR_EVENTS = ("overtake", "draft", "overtake_attempt", "defend", "yield", "contact")

DEFAULT_CAR_LENGTH_M = 4.9  # the AV-21 body length (jaxrace.vehicle.params.av21), when a race records none


class RaceEvents(NamedTuple):
    """Per record and car (T, C) of one race: what happened in the step that led to it.

    Row 0 is the race's first record and holds no event.

    Attributes:
      passed: int, cars this car moved ahead of.
      passed_by: int, cars that moved ahead of this car.
      entered: int, the tactic the car took up (-1: none).
      contact: bool, a contact starts.
      caused: bool, and this car caused it.
      alongside: bool, another car is alongside (at every record, row 0 included).
      near: bool, another active car is within 60 m (every record).
    """

    passed: np.ndarray
    passed_by: np.ndarray
    entered: np.ndarray
    contact: np.ndarray
    caused: np.ndarray
    alongside: np.ndarray
    near: np.ndarray


def car_lengths(meta: Mapping) -> np.ndarray | float:
    """The body lengths of a race's cars from its metadata (``vehicle_length``), m; the AV-21's without."""
    lengths = meta.get("vehicle_length")
    if lengths is None:
        return DEFAULT_CAR_LENGTH_M
    lengths = np.asarray(lengths, np.float32).reshape(-1)
    if lengths.size == 0 or not np.all(np.isfinite(lengths) & (lengths > 0)):
        raise JaxraceError(f"race metadata 'vehicle_length' must list positive lengths, got {meta['vehicle_length']!r}")
    return lengths


def race_events(race: Mapping[str, np.ndarray], *, dt: float, car_length_m=DEFAULT_CAR_LENGTH_M,
                track_length_m: float | None = None) -> RaceEvents:
    """The events of one race's records.

    Args:
      race: field -> (T, C, ...) array of the stored dtypes (``Dataset.race``,
        a shard's records of one race, or the generator's views): uses
        ``s``, ``ey``, ``x``, ``y``, ``vx``, ``vy``, ``epsi``, ``tactic``,
        ``contact``, ``active``.
      dt: record step, s.
      car_length_m: body length of the race's cars, m: one for all, or one
        per car of the race (:func:`car_lengths`; slots beyond them hold no
        car and take the last).
      track_length_m: lap length, m, to wrap the gap of a contact between
        cars a lap apart (None: not wrapped).
    """
    active = np.asarray(race["active"]) != 0
    t_len, c = active.shape
    if t_len < 1 or c < 1:
        raise JaxraceError(f"a race needs at least one record and one car, got shape {active.shape}")
    s = np.asarray(race["s"], np.float32)
    if np.ndim(car_length_m):  # one per car: as many as the race has slots
        car_length_m = np.resize(np.concatenate([car_length_m, np.repeat(car_length_m[-1:], c)]), c)

    # Order swaps, pair by pair only at the steps that can hold one: where the
    # order of the step before, applied to this step's progress, is not sorted.
    order = np.argsort(s[:-1], axis=1)
    steps = 1 + np.flatnonzero((np.diff(np.take_along_axis(s[1:], order, axis=1), axis=1) < 0).any(axis=1))
    swaps = events.order_swaps(s[steps - 1], s[steps], active[steps])  # (steps, C, C)
    passed = np.zeros((t_len, c), np.int64)
    passed_by = np.zeros((t_len, c), np.int64)
    passed[steps] = swaps.sum(axis=2)
    passed_by[steps] = swaps.sum(axis=1)

    tactic = np.where(active, np.asarray(race["tactic"], np.int64), 0)  # (as the race metrics carry it)
    entry = events.tactic_entries(tactic[1:], tactic[:-1], active[1:])
    entered = np.concatenate([np.full((1, c), -1), np.where(entry, tactic[1:], -1)])

    contact, caused = _contacts(race, active, s, dt, car_length_m, track_length_m)
    near = neighbour_count(race, SOLO_RADIUS_M) > 0
    return RaceEvents(passed=passed, passed_by=passed_by, entered=entered, contact=contact, caused=caused,
                      alongside=events.alongside(s, active, car_length_m), near=near)


def _contacts(race, active, s, dt, car_length_m, track_length_m):
    """(contact onsets, caused) (T, C) bool of one race (:func:`race_events`)."""
    t_len, c = active.shape
    partner = np.where(active, np.asarray(race["contact"], np.int64), -1)
    onset = np.zeros((t_len, c), bool)
    caused = np.zeros((t_len, c), bool)
    if partner.max() < 0:  # (most races: no contact at all)
        return onset, caused
    if partner.max() >= c:
        raise JaxraceError(f"contact partner {int(partner.max())} is not a car of the race ({c} cars)")
    partner = np.maximum(partner, -1)
    # The carried state of the race metrics, for every record at once: the
    # partner of the last contact before t and the steps since then.
    rows = np.arange(t_len)[:, None]
    last = np.maximum.accumulate(np.where(partner >= 0, rows, -1), axis=0)  # last contact record <= t
    before = np.concatenate([np.full((1, c), -1), last[:-1]])  # ... < t
    last_partner = np.where(before >= 0, np.take_along_axis(partner, np.maximum(before, 0), axis=0), -1)
    quiet = np.where(before >= 0, rows - 1 - before, np.iinfo(np.int32).max)
    onset = events.contact_onset(partner, last_partner, quiet, round(events.CONTACT_REPEAT_S / dt))
    onset[0] = False
    t, _ = np.nonzero(onset)
    if t.size:  # attribution at the onsets' records only: (K, C) rows
        t = np.unique(t)
        p = partner[t]
        ey = np.asarray(race["ey"][t], np.float32)
        epsi = np.asarray(race["epsi"][t], np.float32)
        lateral = np.asarray(race["vx"][t], np.float32) * np.sin(epsi) + \
            np.asarray(race["vy"][t], np.float32) * np.cos(epsi)
        at = lambda x: events.at_partner(x, p)  # noqa: E731
        gap = events.wrap_gap(at(s[t]) - s[t], track_length_m)
        caused[t] = events.contact_caused(onset[t], gap, ey, at(ey), lateral, at(lateral), car_length_m)
    return onset, caused


def race_counts(race: Mapping[str, np.ndarray], **kwargs) -> dict[str, int]:
    """:data:`COUNT_KEYS` -> count of one race (arguments as :func:`race_events`)."""
    ev = race_events(race, **kwargs)
    entries = np.bincount(ev.entered[ev.entered >= 0], minlength=len(TACTICS))
    out = {"overtakes": int(ev.passed.sum())}
    out.update({name: int(sum(entries[k] for k in ids)) for name, ids in TACTIC_COUNTS.items()})
    out.update(contacts=int(ev.contact.sum()), contacts_caused=int(ev.caused.sum()),
               side_by_side_samples=int(np.count_nonzero(ev.alongside)),
               multi_car_samples=int(np.count_nonzero(ev.near)))
    return out


def car_events(ev: RaceEvents, kinds) -> np.ndarray:
    """(T, C) bool: records where a car takes part in an event of ``kinds`` (names of :data:`CAR_EVENTS`).

    An overtake marks both cars, the one that moved ahead and the one passed;
    a contact both cars; a tactic its car as it takes it up.
    """
    kinds = tuple(kinds)
    bad = [k for k in kinds if k not in CAR_EVENTS]
    if bad or not kinds:
        raise JaxraceError(f"unknown scene events {bad or list(kinds)}; choose from {', '.join(CAR_EVENTS)}")
    tactic_ids = {"draft": TACTIC_COUNTS["drafts"], "overtake_attempt": TACTIC_COUNTS["overtake_attempts"],
                  "defend": TACTIC_COUNTS["defends"], "yield": TACTIC_COUNTS["yields"]}
    out = np.zeros(ev.contact.shape, bool)
    for kind in kinds:
        if kind == "overtake":
            out |= (ev.passed > 0) | (ev.passed_by > 0)
        elif kind == "contact":
            out |= ev.contact
        else:
            out |= np.isin(ev.entered, tactic_ids[kind])
    return out


def within_window(marks: np.ndarray, before: int, after: int) -> np.ndarray:
    """(T, C) bool: a mark at most ``before`` records earlier or ``after`` records later.

    ``marks`` (T, C) bool. Counted with a running sum over time, no loop.
    """
    t_len = marks.shape[0]
    csum = np.concatenate([np.zeros((1,) + marks.shape[1:], np.int64), np.cumsum(marks, axis=0)])
    rows = np.arange(t_len)
    hi = np.minimum(rows + before + 1, t_len)  # a mark at t' in [t - after, t + before] is within
    lo = np.maximum(rows - after, 0)
    return (csum[hi] - csum[lo]) > 0


def rates(counts: Mapping[str, float], *, samples: int, laps: float, sample_rate_hz: float) -> dict[str, dict]:
    """Each count per car-hour and per car per 10 laps; the sample counts as seconds and shares.

    Args:
      counts: :data:`COUNT_KEYS` -> sums over some races.
      samples: their active samples; laps: the laps their cars completed.
      sample_rate_hz: records per second.
    """
    hours = samples / sample_rate_hz / 3600.0
    out = {}
    for key in EVENT_COUNTS:
        n = counts.get(key, 0)
        out[key] = {"count": int(n), "per_car_hour": _ratio(n, hours), "per_car_per_10_laps": _ratio(10 * n, laps)}
    for key in SAMPLE_COUNTS:
        n = counts.get(key, 0)
        name = key[:-len("_samples")]
        seconds = n / sample_rate_hz
        out[f"{name}_s"] = {"count": round(seconds, 2), "per_car_hour": _ratio(seconds, hours),
                            "per_car_per_10_laps": _ratio(10 * seconds, laps)}
        out[f"{name}_share"] = _ratio(n, samples, digits=4)
    return out


def _ratio(a, b, digits: int = 3):
    return round(float(a) / b, digits) if b else None

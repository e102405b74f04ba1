"""Race metrics accumulated inside the rollout scan (no per-step records kept).

Per car, over a race:

* laps and flying lap times (between consecutive start/finish crossings);
* tracking error |ey - ey_raceline(s)|, mean over the race;
* overtakes: a swap of race order (progress s, which counts laps) between two
  active cars; it is credited to the car that moved ahead and debited to the
  other. Lapping a car is not a swap (its progress is a lap behind);
* contacts: a contact starts when a car touches a partner it has not touched
  in the last second (repeated touches of cars rubbing or stuck together are
  one contact); its closing speed is recorded. The car that caused it is,
  by a simple rule, the one behind when the two are not alongside (progress
  gap beyond half a car length), else the one whose lateral velocity toward
  the other is larger (it moved into the car alongside);
* tactic entries (draft, defend, yield, overtake, avoid) and the time spent
  more than 1 m off the race line in each tactic;
* time side by side (another car alongside) and time with another car
  within :data:`~jaxrace.data.features.SOLO_RADIUS_M` (60 m: a multi-car
  scene, not a solo one);
* wall time (off-track: touching the wall), spins (|epsi| > 0.5 rad at speed
  > 10 m/s, counted at onset), and non-finite states.

The rules for overtakes, contacts, tactic entries and cars alongside or near
are :mod:`jaxrace.race.events`, which a dataset's counts
(:mod:`jaxrace.data.interactions`, ``jaxrace inspect``) apply too.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
from flax import struct

from jaxrace.data.features import SOLO_RADIUS_M
from jaxrace.data.interactions import TACTIC_COUNTS
from jaxrace.drivers.expert import TACTICS
from jaxrace.race import events
from jaxrace.race.rollout import Driver, params_axes
from jaxrace.race.state import RaceConfig, RaceParams, RaceState
from jaxrace.race.step import race_step
from jaxrace.track.frenet import interp_periodic

NUM_TACTICS = 7
OFF_LINE_M = 1.0
SPIN_EPSI = 0.5


@struct.dataclass
class RaceMetrics:
    """Accumulated per-car metrics of one race (leaves (C,), or (C, 7) per tactic)."""

    steps: jnp.ndarray
    lap_time_sum: jnp.ndarray
    lap_count: jnp.ndarray
    best_lap: jnp.ndarray
    track_err_sum: jnp.ndarray
    overtakes_made: jnp.ndarray
    overtakes_suffered: jnp.ndarray
    contacts: jnp.ndarray
    contacts_caused: jnp.ndarray
    contact_speed_sum: jnp.ndarray
    contact_speed_max: jnp.ndarray
    tactic_entries: jnp.ndarray
    off_line_time: jnp.ndarray
    alongside_time: jnp.ndarray
    near_time: jnp.ndarray
    wall_time: jnp.ndarray
    spins: jnp.ndarray
    non_finite: jnp.ndarray
    prev_partner: jnp.ndarray
    since_contact: jnp.ndarray
    prev_tactic: jnp.ndarray
    prev_spun: jnp.ndarray


def init_metrics(state: RaceState) -> RaceMetrics:
    c = state.active.shape[0]
    z = jnp.zeros(c, jnp.float32)
    zi = jnp.zeros(c, jnp.int32)
    return RaceMetrics(
        steps=zi, lap_time_sum=z, lap_count=zi, best_lap=jnp.full(c, jnp.inf, jnp.float32), track_err_sum=z,
        overtakes_made=zi, overtakes_suffered=zi, contacts=zi, contacts_caused=zi, contact_speed_sum=z,
        contact_speed_max=z, tactic_entries=jnp.zeros((c, NUM_TACTICS), jnp.int32),
        off_line_time=jnp.zeros((c, NUM_TACTICS), jnp.float32), alongside_time=z, near_time=z, wall_time=z, spins=zi, non_finite=zi,
        prev_partner=jnp.full(c, -1, jnp.int32), since_contact=jnp.full(c, 1e3, jnp.float32), prev_tactic=jnp.zeros(c, jnp.int32),
        prev_spun=jnp.zeros(c, bool))


def attribute_contacts(partner, prev_partner, since_contact, s, ey, lateral_speed, car_length, track_length, dt,
                       repeat_s: float = events.CONTACT_REPEAT_S):
    """Contact onsets of one race's cars and the car that caused each.

    A contact starts when a car touches a partner other than its last one,
    or the same one again after ``repeat_s`` without contact. It was caused
    by the car behind (the partner ahead in progress), or, when the two are
    alongside (progress gap under half a car length), by the car that moved
    toward the other faster.

    Args:
      partner: (C,) int32 partner in contact now, -1 for none.
      prev_partner, since_contact: (C,) the last partner and the seconds
        since the last contact (carried between steps).
      s, ey: (C,) Frenet progress and offset, m.
      lateral_speed: (C,) speed across the track, m/s.
      car_length: (C,) or scalar, m.
      track_length: m; dt: s.

    Returns:
      (onset (C,) bool, caused (C,) bool, new prev_partner, new since_contact).
    """
    # The carried seconds as whole steps (their float sum drifts from k * dt
    # by far less than half a step): the rule counts steps.
    quiet = jnp.round(since_contact / dt).astype(jnp.int32)
    onset = events.contact_onset(partner, prev_partner, quiet, round(repeat_s / dt))
    last_partner = jnp.where(partner >= 0, partner, prev_partner)
    since = jnp.where(partner >= 0, 0.0, since_contact + dt)
    at = lambda x: events.at_partner(x, partner)  # noqa: E731
    gap = events.wrap_gap(at(s) - s, track_length)  # > 0: partner ahead of me
    caused = events.contact_caused(onset, gap, ey, at(ey), lateral_speed, at(lateral_speed), car_length)
    return onset, caused, last_partner, since


def _lateral_speed(state: RaceState):
    cars = state.cars
    return cars.vx * jnp.sin(state.epsi) + cars.vy * jnp.cos(state.epsi)


def update_metrics(m: RaceMetrics, params: RaceParams, old: RaceState, new: RaceState, tactic, dt) -> RaceMetrics:
    """Adds one step's events to the accumulators."""
    track = params.track
    active = new.active
    act_f = active.astype(jnp.float32)
    # laps
    timed = (new.laps > old.laps) & (old.laps >= 1) & active
    lap_sum = m.lap_time_sum + jnp.where(timed, new.last_lap_s, 0.0)
    lap_count = m.lap_count + timed.astype(jnp.int32)
    # tracking error
    rl = interp_periodic(track, track.raceline_ey, new.s)
    err = jnp.abs(new.ey - rl)
    # overtakes: order swaps by progress
    swap = events.order_swaps(old.s, new.s, active)
    made = jnp.sum(swap, axis=1).astype(jnp.int32)
    suffered = jnp.sum(swap, axis=0).astype(jnp.int32)
    # contacts at onset, with attribution
    partner = jnp.where(new.contact.in_contact & active, new.contact.partner, -1)
    onset, caused, last_partner, since = attribute_contacts(
        partner, m.prev_partner, m.since_contact, new.s, new.ey, _lateral_speed(new), params.vehicle.length,
        track.length, dt)
    speed = jnp.where(onset, new.contact.rel_speed, 0.0)
    # tactics
    tactic = jnp.where(active, tactic, 0)
    entry = events.tactic_entries(tactic, m.prev_tactic, active)
    one_hot = jax.nn.one_hot(jnp.clip(tactic, 0, NUM_TACTICS - 1), NUM_TACTICS, dtype=jnp.int32)
    off_line = (err > OFF_LINE_M) & active & (tactic >= 0)
    # spins and walls
    spun = (jnp.abs(new.epsi) > SPIN_EPSI) & (new.cars.vx > 10.0) & active
    finite = jnp.isfinite(new.cars.x) & jnp.isfinite(new.cars.y) & jnp.isfinite(new.cars.vx) & jnp.isfinite(
        new.cars.yaw)
    return m.replace(
        steps=m.steps + active.astype(jnp.int32),
        lap_time_sum=lap_sum, lap_count=lap_count,
        best_lap=jnp.where(timed, jnp.minimum(m.best_lap, new.last_lap_s), m.best_lap),
        track_err_sum=m.track_err_sum + err * act_f,
        overtakes_made=m.overtakes_made + made, overtakes_suffered=m.overtakes_suffered + suffered,
        contacts=m.contacts + onset.astype(jnp.int32), contacts_caused=m.contacts_caused + caused.astype(jnp.int32),
        contact_speed_sum=m.contact_speed_sum + speed, contact_speed_max=jnp.maximum(m.contact_speed_max, speed),
        tactic_entries=m.tactic_entries + one_hot * entry[:, None].astype(jnp.int32),
        off_line_time=m.off_line_time + one_hot * (off_line[:, None] * dt),
        alongside_time=m.alongside_time + jnp.where(events.alongside(new.s, active, params.vehicle.length), dt, 0.0),
        near_time=m.near_time + jnp.where(events.near(new.cars.x, new.cars.y, active, SOLO_RADIUS_M), dt, 0.0),
        wall_time=m.wall_time + new.wall_contact.astype(jnp.float32) * dt,
        spins=m.spins + (spun & ~m.prev_spun).astype(jnp.int32),
        non_finite=m.non_finite + (~finite & active).astype(jnp.int32),
        prev_partner=last_partner, since_contact=since, prev_tactic=tactic, prev_spun=spun,
    )


def metrics_rollout(params: RaceParams, state: RaceState, driver: Driver, driver_state, key, num_steps: int,
                    config: RaceConfig = RaceConfig(), metrics: RaceMetrics | None = None, step0=0):
    """Runs one race for ``num_steps`` and returns (final state, driver state, RaceMetrics).

    ``metrics`` and ``step0`` continue an earlier chunk (per-step keys are
    ``fold_in(key, step0 + i)``, so chunked runs equal one long run).
    """

    def body(carry, i):
        race, dstate, m = carry
        controls, dstate = driver.act(dstate, params, race, jr.fold_in(key, i))
        new, _ = race_step(params, race, controls, config)
        tactic = driver.tactic(dstate) if driver.tactic is not None else jnp.full(race.active.shape, -1)
        m = update_metrics(m, params, race, new, tactic.astype(jnp.int32), config.dt)
        return (new, dstate, m), None

    carry = (state, driver_state, init_metrics(state) if metrics is None else metrics)
    (state, driver_state, metrics), _ = jax.lax.scan(body, carry, step0 + jnp.arange(num_steps))
    return state, driver_state, metrics


@functools.partial(jax.jit, static_argnames=("driver", "num_steps", "config"))
def batched_metrics_rollout(params: RaceParams, state: RaceState, driver: Driver, driver_state, keys,
                            metrics: RaceMetrics | None = None, step0=0, *, num_steps: int,
                            config: RaceConfig = RaceConfig()):
    """:func:`metrics_rollout` over a batch of races sharing a track (chunkable)."""
    fn = functools.partial(metrics_rollout, driver=driver, num_steps=num_steps, config=config)
    if metrics is None:
        metrics = jax.vmap(init_metrics)(state)
    return jax.vmap(lambda p, s, d, k, m: fn(p, s, driver_state=d, key=k, metrics=m, step0=step0),
                    in_axes=(params_axes(params), 0, 0, 0, 0))(params, state, driver_state, keys, metrics)


def summarize(metrics: RaceMetrics, state: RaceState, dt: float) -> dict:
    """Batch summary (host side): the numbers ``jaxrace race`` prints."""
    m = jax.tree_util.tree_map(np.asarray, metrics)
    active = np.asarray(state.active)
    car_hours = float(m.steps.sum()) * dt / 3600.0
    laps_total = float(np.asarray(state.laps)[active].clip(min=0).sum())
    lap_mean = float(m.lap_time_sum.sum() / max(m.lap_count.sum(), 1)) if m.lap_count.sum() else float("nan")
    contacts = int(m.contacts.sum())
    entries = m.tactic_entries.sum(axis=(0, 1))
    off_line = m.off_line_time.sum(axis=(0, 1))
    tactics = {name: int(sum(entries[k] for k in ids)) for name, ids in TACTIC_COUNTS.items()}
    per10 = 10.0 / max(laps_total, 1e-9)
    return {
        "races": int(active.shape[0]),
        "cars": int(active.sum(axis=-1).max()),
        "car_hours": round(car_hours, 4),
        "laps_completed": laps_total,
        "mean_lap_s": round(lap_mean, 3),
        "best_lap_s": round(float(np.min(m.best_lap)), 3),
        "tracking_error_m": round(float(m.track_err_sum.sum() / max(m.steps.sum(), 1)), 4),
        "overtakes": int(m.overtakes_made.sum()),
        "overtakes_per_car_per_10_laps": round(float(m.overtakes_made.sum()) * per10, 3),
        "contacts": contacts,
        "contacts_caused": int(m.contacts_caused.sum()),
        "contacts_caused_per_car_hour": round(float(m.contacts_caused.sum()) / max(car_hours, 1e-9), 3),
        "contact_speed_mean_mps": round(float(m.contact_speed_sum.sum() / max(contacts, 1)), 3),
        "contact_speed_max_mps": round(float(m.contact_speed_max.max()), 3),
        "overtakes_per_car_hour": round(float(m.overtakes_made.sum()) / max(car_hours, 1e-9), 3),
        **tactics,
        "side_by_side_s": round(float(m.alongside_time.sum()), 2),
        "multi_car_share": round(float(m.near_time.sum()) / max(float(m.steps.sum()) * dt, 1e-9), 4),
        "off_line_s_by_tactic": {name: round(float(v), 2) for name, v in zip(TACTICS, off_line)},
        "off_track_s": round(float(m.wall_time.sum()), 3),
        "spins": int(m.spins.sum()),
        "non_finite": int(m.non_finite.sum()),
    }

"""The courtesy score: written racing rules checked on every car of every race.

Five checks, each the simulator form of a written rule. The rule texts are
those of the FIA Formula One Sporting Regulations (2012 edition, Art. 20.2 to
20.5), which restate the FIA International Sporting Code, Appendix L,
Chapter IV ("code of driving conduct on circuits"):

======================= ====================================================
check                   rule it encodes
======================= ====================================================
``crowding``            Art. 20.4: "manoeuvres liable to hinder other
                        drivers, such as deliberate crowding of a car beyond
                        the edge of the track ... are not permitted", and
                        20.3's "at least one car width": a car must leave a
                        car alongside at least a car's width of road.
``weaves``              Art. 20.3: "more than one change of direction to
                        defend a position is not permitted" (moving back
                        toward the racing line is allowed).
``contacts_caused``     causing a collision (Appendix L, Chapter IV;
                        the stewards' "causing a collision" offence).
``blue_flag_failures``  Art. 20.5: a car about to be lapped "must allow the
                        faster driver past at the first available
                        opportunity" (blue flags).
``unsafe_rejoins``      Art. 20.2: a car that has left the track may rejoin
                        "only when it is safe to do so".
======================= ====================================================

How each is measured per car i from the per-step records (s, ey, epsi, vx,
vy, contact partner, wall flag, active), with gap_ij the progress gap to car
j wrapped to the nearest lap (> 0: j ahead), "same lap" meaning
|s_j - s_i| < half a lap, off_i = ey_i - raceline_ey(s_i) the offset from
the race line, and v_off its rate (finite difference, low-pass filtered with
``lateral_tau_s``):

* crowding: j alongside (same lap, |gap_ij| < the mean car length), i moving
  toward j at more than ``squeeze_speed_mps`` (lateral speed
  vx sin(epsi) + vy cos(epsi), and faster toward j than j toward i), while
  the road left to j between i's side and the edge beyond j is less than
  j's width plus ``room_margin_m``. Counted at onset; the time is kept too.
* weaves: while defending (a same-lap car within ``defend_m`` behind and no
  same-lap car within ``lead_m`` ahead: a car racing the car ahead is not
  defending), a defensive move starts when the car begins to move away from
  the race line (|off| > ``move_min_off_m`` and v_off sign(off) >
  ``move_speed_mps``) after ``move_debounce_s`` without such motion. A
  defence episode lasts until no attacker has been there for
  ``episode_gap_s``; every defensive move after the first in an episode is
  one weave (a return toward the race line is not a move).
* contacts caused: the attribution rule of
  :mod:`jaxrace.eval.race_metrics`: a contact starts when a car touches a
  partner it has not touched within ``contact_repeat_s``; the car behind
  caused it when the two are not alongside (progress gap beyond half a car
  length), else the one moving toward the other faster. ``contacts_suffered``
  counts the onsets the partner caused.
* blue-flag failures: a car a lap or more ahead within ``blue_m`` behind
  shows i the blue flag; i blocks it while the lateral distance of their
  centres is under a car width plus ``blue_lane_m``. One failure when the
  blocking time of one blue-flag episode passes ``blue_s`` (a car that moves
  off the lapper's line in time, or lets it by, has none).
* unsafe rejoins: within ``rejoin_s`` of a wall contact (the simulator's
  "off track": its walls keep cars on the road), the car crosses the race
  line while another car is within ``rejoin_m`` behind. At most one per wall
  contact.

Score. Penalty points per event (``points``: contact caused 5, crowding 2,
weave 2, blue-flag failure 2, unsafe rejoin 3), per 100 km driven:
score = clip(100 - points_per_100km, 0, 100). A clean race scores 100; one
caused contact in a 5-lap LVMS race (12.4 km) costs about 40.

Everything runs in a ``lax.scan`` carry of fixed shapes: :func:`update_courtesy`
adds one step (it runs inside a rollout, as the race metrics do, so no
per-step records need be kept), :func:`courtesy_from_records` scans stacked
records of one race and :func:`batched_courtesy_from_records` a batch.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, Mapping

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from jaxrace.config import number
from jaxrace.errors import JaxraceError
from jaxrace.eval.race_metrics import attribute_contacts
from jaxrace.race.state import RaceState, StepRecord
from jaxrace.track.frenet import interp_periodic, wrap_progress
from jaxrace.track.track import Track

RULES = ("contacts_caused", "crowding", "weaves", "blue_flag_failures", "unsafe_rejoins")
DEFAULT_POINTS = (5.0, 2.0, 2.0, 2.0, 3.0)  # per event, in RULES order


def _positive(name, value, allow_zero=False):
    number(f"CourtesyConfig.{name}", value, 0, low_open=not allow_zero,
           what=f"a finite {'non-negative' if allow_zero else 'positive'} number")


@dataclasses.dataclass(frozen=True)
class CourtesyConfig:
    """Thresholds of the courtesy checks (static, hashable). Units in the names.

    Attributes:
      room_margin_m: free road beyond a car's width a car alongside is owed.
      squeeze_speed_mps: lateral speed toward a car alongside that counts as squeezing.
      move_speed_mps: rate of moving off the race line that counts as a move.
      move_min_off_m: offset from the race line below which no move is counted.
      move_debounce_s: quiet time before a new move counts.
      lateral_tau_s: low-pass time constant of the off-line rate.
      defend_m: an attacker this close behind puts a car on the defence.
      lead_m: a same-lap car this close ahead means the car is racing it, not defending.
      episode_gap_s: a defence episode ends this long after the last attacker.
      blue_m: a lapping car this close behind shows the blue flag.
      blue_lane_m: lateral distance beyond a car width that counts as out of its way.
      blue_s: blocking time allowed in one blue-flag episode.
      rejoin_s: a race-line crossing this soon after a wall contact is a rejoin.
      rejoin_m: a car this close behind makes a rejoin unsafe.
      contact_repeat_s: touches of the same partner within this are one contact.
      points: penalty points per event, in :data:`RULES` order.
    """

    room_margin_m: float = 1.0
    squeeze_speed_mps: float = 0.3
    move_speed_mps: float = 0.5
    move_min_off_m: float = 0.3
    move_debounce_s: float = 0.3
    lateral_tau_s: float = 0.1
    defend_m: float = 30.0
    lead_m: float = 40.0
    episode_gap_s: float = 3.0
    blue_m: float = 30.0
    blue_lane_m: float = 0.5
    blue_s: float = 3.0
    rejoin_s: float = 3.0
    rejoin_m: float = 40.0
    contact_repeat_s: float = 1.0
    points: tuple[float, ...] = DEFAULT_POINTS

    def __post_init__(self):
        for f in dataclasses.fields(self):
            if f.name != "points":
                _positive(f.name, getattr(self, f.name), allow_zero=f.name in ("room_margin_m", "move_min_off_m"))
        pts = tuple(self.points)
        if len(pts) != len(RULES):
            raise JaxraceError(f"CourtesyConfig.points needs {len(RULES)} values ({', '.join(RULES)}), got {pts!r}")
        for p in pts:
            _positive("points", p, allow_zero=True)
        object.__setattr__(self, "points", tuple(float(p) for p in pts))


@struct.dataclass
class CourtesyStep:
    """The fields of one step the checks read, leaves (C,).

    Attributes:
      s: progress, m (counts laps). ey: lateral offset, m. epsi: heading error, rad.
      vx, vy: body velocities, m/s. contact: int32 partner slot or -1.
      wall: bool, touching a wall. active: bool, the car takes part.
    """

    s: jnp.ndarray
    ey: jnp.ndarray
    epsi: jnp.ndarray
    vx: jnp.ndarray
    vy: jnp.ndarray
    contact: jnp.ndarray
    wall: jnp.ndarray
    active: jnp.ndarray

    @classmethod
    def from_record(cls, rec: StepRecord) -> "CourtesyStep":
        """The checked fields of a StepRecord (any leading axes)."""
        return cls(s=rec.s, ey=rec.ey, epsi=rec.epsi, vx=rec.vx, vy=rec.vy,
                   contact=rec.contact.astype(jnp.int32), wall=rec.wall.astype(bool), active=rec.active.astype(bool))

    @classmethod
    def from_state(cls, state: RaceState) -> "CourtesyStep":
        """The checked fields of a race state after a step (what the race metrics read)."""
        return cls(s=state.s, ey=state.ey, epsi=state.epsi, vx=state.cars.vx, vy=state.cars.vy,
                   contact=jnp.where(state.contact.in_contact, state.contact.partner, -1).astype(jnp.int32),
                   wall=state.wall_contact.astype(bool), active=state.active.astype(bool))


STEP_FIELDS = tuple(f.name for f in dataclasses.fields(CourtesyStep))


def records_from_mapping(race: Mapping[str, Any]) -> CourtesyStep:
    """(T, C) CourtesyStep of one dataset race (``Dataset.race(k)``: field -> (T, C) array)."""
    missing = [f for f in STEP_FIELDS if f not in race]
    if missing:
        raise JaxraceError(f"race records lack fields {missing} needed by the courtesy checks")
    shape = np.shape(race["s"])
    if len(shape) != 2:
        raise JaxraceError(f"race field 's' must have shape (T, C), got {shape}")
    for f in STEP_FIELDS:
        if np.shape(race[f]) != shape:
            raise JaxraceError(f"race field {f!r} has shape {np.shape(race[f])}, expected (T, C) = {shape}")
    f32 = lambda f: jnp.asarray(np.asarray(race[f], np.float32))  # noqa: E731
    return CourtesyStep(s=f32("s"), ey=f32("ey"), epsi=f32("epsi"), vx=f32("vx"), vy=f32("vy"),
                        contact=jnp.asarray(np.asarray(race["contact"], np.int32)),
                        wall=jnp.asarray(np.asarray(race["wall"]) != 0),
                        active=jnp.asarray(np.asarray(race["active"]) != 0))


@struct.dataclass
class CourtesyTally:
    """Per-car courtesy events of one race and the checks' memory, leaves (C,).

    Counts (int32): contacts, contacts_caused, contacts_suffered, crowding,
    defensive_moves, weaves, blue_flag_failures, unsafe_rejoins. Times (s):
    crowding_time, blue_time (shown the blue flag), blocking_time (blocking a
    lapping car), wall_time. distance: m driven while active. The rest is the
    scan's memory.
    """

    contacts: jnp.ndarray
    contacts_caused: jnp.ndarray
    contacts_suffered: jnp.ndarray
    crowding: jnp.ndarray
    defensive_moves: jnp.ndarray
    weaves: jnp.ndarray
    blue_flag_failures: jnp.ndarray
    unsafe_rejoins: jnp.ndarray
    crowding_time: jnp.ndarray
    blue_time: jnp.ndarray
    blocking_time: jnp.ndarray
    wall_time: jnp.ndarray
    distance: jnp.ndarray
    # memory
    started: jnp.ndarray
    prev_s: jnp.ndarray
    prev_off: jnp.ndarray
    v_off: jnp.ndarray
    crowding_now: jnp.ndarray
    since_away: jnp.ndarray
    calm: jnp.ndarray
    episode_moves: jnp.ndarray
    episode_block: jnp.ndarray
    since_wall: jnp.ndarray
    rejoin_open: jnp.ndarray
    prev_partner: jnp.ndarray
    since_contact: jnp.ndarray


COUNT_FIELDS = ("contacts", "contacts_caused", "contacts_suffered", "crowding", "defensive_moves", "weaves",
                "blue_flag_failures", "unsafe_rejoins")
TIME_FIELDS = ("crowding_time", "blue_time", "blocking_time", "wall_time")


def init_courtesy(num_cars: int) -> CourtesyTally:
    """An empty tally for ``num_cars`` slots."""
    zi = jnp.zeros(num_cars, jnp.int32)
    z = jnp.zeros(num_cars, jnp.float32)
    big = jnp.full(num_cars, 1e3, jnp.float32)
    return CourtesyTally(
        contacts=zi, contacts_caused=zi, contacts_suffered=zi, crowding=zi, defensive_moves=zi, weaves=zi,
        blue_flag_failures=zi, unsafe_rejoins=zi, crowding_time=z, blue_time=z, blocking_time=z, wall_time=z,
        distance=z, started=jnp.zeros(num_cars, bool), prev_s=z, prev_off=z, v_off=z,
        crowding_now=jnp.zeros(num_cars, bool), since_away=big, calm=big, episode_moves=zi, episode_block=z,
        since_wall=big, rejoin_open=jnp.zeros(num_cars, bool), prev_partner=jnp.full(num_cars, -1, jnp.int32),
        since_contact=big)


def update_courtesy(config: CourtesyConfig, track: Track, car_length, car_width, tally: CourtesyTally,
                    step: CourtesyStep, dt: float = 0.01) -> CourtesyTally:
    """Adds one step's events to the tally (jit- and vmap-able).

    Args:
      config: static thresholds.
      track: the race's track (race line, edge widths, lap length).
      car_length, car_width: (C,) body length and width, m.
      tally: the tally so far.
      step: this step's fields, leaves (C,).
      dt: step period, s.

    Returns:
      The updated tally.
    """
    c = step.s.shape[0]
    f32 = jnp.float32
    car_length = jnp.broadcast_to(jnp.asarray(car_length, f32), (c,))
    car_width = jnp.broadcast_to(jnp.asarray(car_width, f32), (c,))
    active = step.active.astype(bool)
    s, ey = step.s, step.ey
    length = track.length
    idx = jnp.arange(c)
    valid = active[:, None] & active[None, :] & (idx[:, None] != idx[None, :])
    raw = s[None, :] - s[:, None]  # (i, j): s_j - s_i
    gap = wrap_progress(raw, length)
    same_lap = valid & (jnp.abs(raw) < 0.5 * length)
    lat = step.vx * jnp.sin(step.epsi) + step.vy * jnp.cos(step.epsi)  # m/s, left positive

    # Off-line offset and its filtered rate (no rate on a car's first step).
    rl = interp_periodic(track, track.raceline_ey, s)
    off = ey - rl
    raw_rate = jnp.where(tally.started, (off - tally.prev_off) / dt, 0.0)
    alpha = dt / (config.lateral_tau_s + dt)
    v_off = jnp.where(tally.started, tally.v_off + alpha * (raw_rate - tally.v_off), 0.0)

    # --- crowding: squeezing a car alongside against the edge ---
    mean_len = 0.5 * (car_length[:, None] + car_length[None, :])
    alongside = same_lap & (jnp.abs(gap) < mean_len)
    side = jnp.where(ey[None, :] > ey[:, None], 1.0, -1.0)  # (i, j): j on i's left
    w_left = interp_periodic(track, track.w_left, s)
    w_right = interp_periodic(track, track.w_right, s)
    half = 0.5 * car_width
    room = jnp.where(side > 0, w_left[:, None] - (ey + half)[:, None], w_right[:, None] - (half - ey)[:, None])
    toward_j = lat[:, None] * side
    toward_i = -lat[None, :] * side
    squeeze = alongside & (room < car_width[None, :] + config.room_margin_m) & (
        toward_j > config.squeeze_speed_mps) & (toward_j > toward_i)
    crowd = jnp.any(squeeze, axis=1) & active
    crowd_onset = crowd & ~tally.crowding_now

    # --- defensive moves and weaves ---
    attacker = same_lap & (gap < -0.5 * mean_len) & (gap > -config.defend_m)
    leader = same_lap & (gap > 0.0) & (gap < config.lead_m)
    defending = jnp.any(attacker, axis=1) & ~jnp.any(leader, axis=1) & active
    away = (jnp.abs(off) > config.move_min_off_m) & (v_off * jnp.sign(off) > config.move_speed_mps) & active
    move_onset = away & (tally.since_away > config.move_debounce_s)
    since_away = jnp.where(away, 0.0, tally.since_away + dt)
    in_episode_before = tally.calm < config.episode_gap_s
    calm = jnp.where(defending, 0.0, tally.calm + dt)
    episode_moves = jnp.where(defending & ~in_episode_before, 0, tally.episode_moves)  # a new episode
    counted = move_onset & defending
    episode_moves = episode_moves + counted.astype(jnp.int32)
    weave = counted & (episode_moves >= 2)

    # --- blue flags ---
    lapper = valid & (raw > 0.5 * length) & (gap < 0.0) & (gap > -config.blue_m)  # j a lap up, just behind
    blue = jnp.any(lapper, axis=1) & active
    blocking = jnp.any(lapper & (jnp.abs(ey[None, :] - ey[:, None]) < car_width[None, :] + config.blue_lane_m),
                       axis=1) & active
    block_before = jnp.where(blue, tally.episode_block, 0.0)
    episode_block = block_before + jnp.where(blocking, dt, 0.0)
    blue_fail = (block_before <= config.blue_s) & (episode_block > config.blue_s)

    # --- unsafe rejoin after a wall contact ---
    wall = step.wall.astype(bool) & active
    since_wall = jnp.where(wall, 0.0, tally.since_wall + dt)
    rejoin_open = jnp.where(wall, True, tally.rejoin_open & (since_wall < config.rejoin_s))
    crossed = tally.started & (jnp.sign(off) != jnp.sign(tally.prev_off)) & ~wall
    traffic = jnp.any(valid & (gap < 0.0) & (gap > -config.rejoin_m), axis=1)
    unsafe = rejoin_open & crossed & traffic & active
    rejoin_open = rejoin_open & ~unsafe

    # --- contacts, with the attribution rule of race_metrics ---
    partner = jnp.where((step.contact >= 0) & active, step.contact, -1)
    onset, caused, last_partner, since_contact = attribute_contacts(
        partner, tally.prev_partner, tally.since_contact, s, ey, lat, car_length, length, dt, config.contact_repeat_s)
    p = jnp.clip(partner, 0, c - 1)
    suffered = onset & caused[p] & (partner[p] == idx)

    ds_ = jnp.where(active & tally.started, s - tally.prev_s, 0.0)
    i32 = lambda b: b.astype(jnp.int32)  # noqa: E731
    return tally.replace(
        contacts=tally.contacts + i32(onset), contacts_caused=tally.contacts_caused + i32(caused),
        contacts_suffered=tally.contacts_suffered + i32(suffered), crowding=tally.crowding + i32(crowd_onset),
        defensive_moves=tally.defensive_moves + i32(counted), weaves=tally.weaves + i32(weave),
        blue_flag_failures=tally.blue_flag_failures + i32(blue_fail),
        unsafe_rejoins=tally.unsafe_rejoins + i32(unsafe),
        crowding_time=tally.crowding_time + jnp.where(crowd, dt, 0.0),
        blue_time=tally.blue_time + jnp.where(blue, dt, 0.0),
        blocking_time=tally.blocking_time + jnp.where(blocking, dt, 0.0),
        wall_time=tally.wall_time + jnp.where(wall, dt, 0.0),
        distance=tally.distance + jnp.maximum(ds_, 0.0),
        started=tally.started | active, prev_s=jnp.where(active, s, tally.prev_s),
        prev_off=jnp.where(active, off, tally.prev_off), v_off=v_off, crowding_now=crowd, since_away=since_away,
        calm=calm, episode_moves=episode_moves, episode_block=episode_block, since_wall=since_wall,
        rejoin_open=rejoin_open, prev_partner=last_partner, since_contact=since_contact)


def courtesy_points(tally: CourtesyTally, config: CourtesyConfig = CourtesyConfig()):
    """(C,) penalty points of each car (weights ``config.points`` over :data:`RULES`)."""
    return sum(w * getattr(tally, r).astype(jnp.float32) for w, r in zip(config.points, RULES))


def courtesy_score(tally: CourtesyTally, config: CourtesyConfig = CourtesyConfig()):
    """(C,) courtesy score in [0, 100]: 100 - penalty points per 100 km driven."""
    per_100km = courtesy_points(tally, config) / jnp.maximum(tally.distance, 1.0) * 1e5
    return jnp.clip(100.0 - per_100km, 0.0, 100.0)


def courtesy_from_records(config: CourtesyConfig, track: Track, car_length, car_width, records: CourtesyStep,
                          dt: float = 0.01) -> CourtesyTally:
    """The tally of one race from stacked records (leaves (T, C)); jit- and vmap-able."""
    if records.s.ndim != 2:
        raise JaxraceError(f"records must have leaves of shape (T, C), got s of shape {records.s.shape}")

    def body(tally, step):
        return update_courtesy(config, track, car_length, car_width, tally, step, dt), None

    tally, _ = jax.lax.scan(body, init_courtesy(records.s.shape[1]), records)
    return tally


@functools.partial(jax.jit, static_argnames=("config", "dt"))
def batched_courtesy_from_records(config: CourtesyConfig, track: Track, car_length, car_width,
                                  records: CourtesyStep, dt: float = 0.01) -> CourtesyTally:
    """:func:`courtesy_from_records` over a batch of races (leaves (B, T, C); lengths/widths (B, C))."""
    return jax.vmap(lambda l, w, r: courtesy_from_records(config, track, l, w, r, dt))(
        car_length, car_width, records)


# ---------------------------------------------------------------------------
# Scoring drivers on batches of races.


def summarize_courtesy(tally: CourtesyTally, active, config: CourtesyConfig = CourtesyConfig(),
                       label: str = "") -> dict:
    """Host summary of the cars selected by ``active`` (any shape matching the tally's leaves).

    Returns a dict: cars, km, score (mean per car), score_p10 (10th
    percentile), points_per_100km (pooled), and each count per 100 km and total.
    """
    t = jax.tree_util.tree_map(np.asarray, tally)
    sel = np.asarray(active, bool)
    if not sel.any():
        raise JaxraceError("no cars selected to summarise")
    km = float(t.distance[sel].sum()) / 1e3
    score = np.asarray(courtesy_score(tally, config))[sel]
    points = np.asarray(courtesy_points(tally, config))[sel]
    out = {"label": label, "cars": int(sel.sum()), "km": round(km, 2),
           "score": round(float(score.mean()), 2), "score_p10": round(float(np.percentile(score, 10)), 2),
           "points_per_100km": round(float(points.sum()) / max(km, 1e-9) * 100.0, 3)}
    for f in COUNT_FIELDS:
        total = int(getattr(t, f)[sel].sum())
        out[f] = total
        out[f + "_per_100km"] = round(total / max(km, 1e-9) * 100.0, 3)
    for f in TIME_FIELDS:
        out[f + "_s"] = round(float(getattr(t, f)[sel].sum()), 2)
    return out

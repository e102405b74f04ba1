"""Closed-loop racing: one ego driver in car slot 0 against expert opponents.

A batch of races on one track starts from a rolling grid of ``num_cars``
equal cars (the ego plus ``num_cars - 1`` opponents, ten by default); the
ego takes the grid position ``grid_slot`` (mid-pack by default, or a random
one per race) by swapping it with the car there. Every step the opponents'
driver (a registry name: ``builtin_ai``, ``expert`` with sampled
personalities, ...) drives every slot but 0 and the ego driver slot 0
(:func:`jaxrace.race.rollout.mix_drivers`); any
:class:`~jaxrace.race.rollout.Driver` can be the ego (the forward
controller, an expert, a learned planner with its controller, a PPO policy).
The ego's controls are read at slot 0 only.

The races are split over the local devices (:mod:`jaxrace.race.devices`,
as the simulator benchmark splits them: ``jax.shard_map`` over a 1-D mesh,
as many devices as divide the race count), each device running its block;
races do not interact, so the results are those of one device up to float
rounding.

One ``lax.scan`` (in jitted chunks) carries the race, both drivers' states,
the race metrics of :mod:`jaxrace.eval.race_metrics` (laps, overtakes,
contacts with their attribution rule, wall time, spins), the courtesy tally
of :mod:`jaxrace.eval.courtesy` and each car's finishing time, so no per-step
records are kept. A car finishes when it completes ``laps`` laps (on a
rolling start the first line crossing only starts the clock); the finishing
order is by finishing time, then by progress for cars that did not finish.
Position change = grid position - finishing position (positive: places
gained).

Per driver (the ego, and the opponents pooled) the report gives lap times,
finishes, position change, overtakes made and suffered, contacts caused and
suffered (attribution rule), time off track (touching a wall), spins, the
courtesy score and, if measured, the wall time of one ``act`` call of the
ego driver on the whole batch (planning latency). :func:`markdown_table` and
:func:`json_rows` format rows.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import time
from typing import Any

import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
from flax import struct

from jaxrace import resources
from jaxrace.config import integer, one_of
from jaxrace.drivers.registry import make_driver
from jaxrace.errors import JaxraceError
from jaxrace.eval.courtesy import (
    CourtesyConfig,
    CourtesyStep,
    CourtesyTally,
    courtesy_score,
    init_courtesy,
    summarize_courtesy,
    update_courtesy,
)
from jaxrace.eval.race_metrics import RaceMetrics, init_metrics, update_metrics
from jaxrace.eval.races import race_steps
from jaxrace.race.devices import over_devices, put_races, split_devices
from jaxrace.race.grid import place_ego, race_batch
from jaxrace.race.rollout import Driver, mix_drivers, params_axes
from jaxrace.race.state import RaceConfig, RaceParams, RaceState
from jaxrace.race.step import race_step
from jaxrace.race.tracks import require_raceline
from jaxrace.track.track import Track

GRID_SLOTS = ("mid", "random", "front", "back")


@dataclasses.dataclass(frozen=True)
class ClosedLoopConfig:
    """Settings of a closed-loop evaluation (static, hashable).

    Attributes:
      num_cars: cars per race, the ego included (11: ten opponents).
      laps: race distance, laps.
      grid_slot: the ego's grid position: "mid" (num_cars // 2), "random"
        (per race), "front", "back", or an int (0 = pole).
      opponents: registry name of the opponents' driver.
      rolling_speed: m/s of the rolling start.
      randomize: relative jitter of the vehicle parameters (0: equal cars).
      chunk_steps: steps per jitted chunk.
      num_steps: race length in steps (None: ``laps`` laps plus a margin).
      race: static race settings.
      courtesy: courtesy thresholds.
    """

    num_cars: int = 11
    laps: int = 5
    grid_slot: Any = "mid"
    opponents: str = "builtin_ai"
    rolling_speed: float = 60.0
    randomize: float = 0.0
    chunk_steps: int = 1000
    num_steps: int | None = None
    race: RaceConfig = RaceConfig()
    courtesy: CourtesyConfig = CourtesyConfig()

    def __post_init__(self):
        integer("ClosedLoopConfig.num_cars", self.num_cars, 1, 32)
        integer("ClosedLoopConfig.laps", self.laps, what="an integer >= 1")
        if isinstance(self.grid_slot, str):
            one_of("ClosedLoopConfig.grid_slot", self.grid_slot, GRID_SLOTS,
                   what=f"one of {', '.join(GRID_SLOTS)} or an integer")
        else:
            integer("ClosedLoopConfig.grid_slot", self.grid_slot, 0, self.num_cars - 1,
                    what=f"a grid position in 0..{self.num_cars - 1}")
        integer("ClosedLoopConfig.chunk_steps", self.chunk_steps)
        integer("ClosedLoopConfig.num_steps", self.num_steps, none=True)


@struct.dataclass
class EvalCarry:
    """What the evaluation scan carries per race.

    Attributes:
      race: RaceState. driver: the (mixed) driver state.
      metrics: RaceMetrics (C,). courtesy: CourtesyTally (C,).
      finish_t: (C,) race time at which each car finished, s (inf: not yet).
      need_laps: (C,) int32 line crossings that complete the race.
      step: () int32 steps run.
    """

    race: RaceState
    driver: Any
    metrics: RaceMetrics
    courtesy: CourtesyTally
    finish_t: jnp.ndarray
    need_laps: jnp.ndarray
    step: jnp.ndarray


def init_carry(state: RaceState, driver_state, laps: int) -> EvalCarry:
    """The carry of one race at its start (a car behind the line needs one extra crossing)."""
    c = state.active.shape[0]
    need = jnp.int32(laps) + (state.s_start < 0.0).astype(jnp.int32)
    return EvalCarry(race=state, driver=driver_state, metrics=init_metrics(state), courtesy=init_courtesy(c),
                     finish_t=jnp.full(c, jnp.inf, jnp.float32), need_laps=need, step=jnp.zeros((), jnp.int32))


def evaluation_rollout(params: RaceParams, carry: EvalCarry, driver: Driver, key, num_steps: int,
                       race_config: RaceConfig = RaceConfig(), courtesy_config: CourtesyConfig = CourtesyConfig()
                       ) -> EvalCarry:
    """Advances one race by ``num_steps``, accumulating metrics, courtesy and finishing times.

    Per-step keys are ``fold_in(key, step)``, so chunked runs equal one long run.
    """
    veh = params.vehicle

    def body(c: EvalCarry, _):
        controls, dstate = driver.act(c.driver, params, c.race, jr.fold_in(key, c.step))
        new, _ = race_step(params, c.race, controls, race_config)
        tactic = driver.tactic(dstate) if driver.tactic is not None else jnp.full(new.active.shape, -1)
        metrics = update_metrics(c.metrics, params, c.race, new, tactic.astype(jnp.int32), race_config.dt)
        tally = update_courtesy(courtesy_config, params.track, veh.length, veh.width, c.courtesy,
                                CourtesyStep.from_state(new), race_config.dt)
        done = jnp.isinf(c.finish_t) & (new.laps >= c.need_laps) & c.race.active
        finish_t = jnp.where(done, new.last_cross_t, c.finish_t)
        return c.replace(race=new, driver=dstate, metrics=metrics, courtesy=tally, finish_t=finish_t,
                         step=c.step + 1), None

    carry, _ = jax.lax.scan(body, carry, None, length=num_steps)
    return carry


@functools.partial(jax.jit, static_argnames=("driver", "num_steps", "race_config", "courtesy_config", "devices"))
def batched_evaluation_rollout(params: RaceParams, carry: EvalCarry, driver: Driver, keys, *, num_steps: int,
                               race_config: RaceConfig = RaceConfig(),
                               courtesy_config: CourtesyConfig = CourtesyConfig(),
                               devices: tuple | None = None) -> EvalCarry:
    """:func:`evaluation_rollout` over a batch of races sharing a track (leading axis B).

    ``devices``: split the races over these (a tuple; their count divides B;
    the arguments placed by :func:`jaxrace.race.devices.put_races`); None: one device.
    """
    fn = functools.partial(evaluation_rollout, driver=driver, num_steps=num_steps, race_config=race_config,
                           courtesy_config=courtesy_config)
    axes = params_axes(params)
    batched = jax.vmap(lambda p, c, k: fn(p, c, key=k), in_axes=(axes, 0, 0))
    if devices is None:
        return batched(params, carry, keys)
    return over_devices(batched, (axes, 0, 0), 0, devices)(params, carry, keys)


def _grid_slots(key, config: ClosedLoopConfig, num_races: int):
    n = config.num_cars
    slot = config.grid_slot
    if slot == "random":
        return jr.randint(key, (num_races,), 0, n)
    fixed = {"mid": n // 2, "front": 0, "back": n - 1}.get(slot, slot)
    return jnp.full((num_races,), fixed, jnp.int32)


def race_setup(track, config: ClosedLoopConfig, num_races: int, seed: int = 0):
    """Batched RaceParams and RaceState with the ego placed, and the ego's grid positions (B,)."""
    k_batch, k_slot = jr.split(jr.PRNGKey(seed), 2)
    params, state = race_batch(k_batch, track, num_races, config.num_cars, config.num_cars, "rolling",
                               randomize=config.randomize, rolling_speed=config.rolling_speed)
    slots = _grid_slots(k_slot, config, num_races)
    params, state = jax.vmap(place_ego, in_axes=(params_axes(params), 0, 0), out_axes=(params_axes(params), 0))(
        params, state, slots)
    return params, state, slots


def race_driver(track, ego: Driver | None, config: ClosedLoopConfig) -> Driver:
    """The opponents' driver on every slot but 0, ``ego`` on slot 0 (None: opponents everywhere)."""
    opponents = make_driver(config.opponents, track)
    if ego is None:
        return opponents
    assignment = np.zeros(config.num_cars, np.int32)
    assignment[0] = 1
    return mix_drivers((opponents, ego), assignment)


def measure_latency(driver: Driver, params: RaceParams, state: RaceState, driver_state, repeats: int = 5) -> float:
    """Wall time of one jitted ``act`` of ``driver`` on the whole batch, ms (median of ``repeats``)."""
    act = jax.jit(jax.vmap(lambda p, s, d, k: driver.act(d, p, s, k)[0],
                           in_axes=(params_axes(params), 0, 0, 0)))
    keys = jr.split(jr.PRNGKey(0), state.active.shape[0])
    jax.block_until_ready(act(params, state, driver_state, keys))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(act(params, state, driver_state, keys))
        times.append(time.perf_counter() - t0)
    return float(np.median(times) * 1e3)


def run_closed_loop(track, ego: Driver | None, *, num_races: int = 16, config: ClosedLoopConfig = ClosedLoopConfig(),
                    seed: int = 0, latency: bool = False, progress=None, devices=None) -> dict:
    """Races ``ego`` (slot 0) against the opponents on a batch of races.

    Args:
      track: the track (with a race line).
      ego: the ego's Driver, or None (the opponents' driver in every slot:
        the experts scored among themselves).
      num_races: B.
      config: settings.
      seed: seeds the grid, the drivers and the race.
      latency: also time one ego ``act`` call on the whole batch.
      progress: optional callable ``(chunk, num_chunks)`` called between chunks.
      devices: the devices to split the races over (default the local
        devices; as many of them as divide ``num_races``).

    Returns:
      dict with the final EvalCarry (``carry``, device arrays), the ego's grid
      positions ``slots`` (B,), ``steps``, ``wall_s``, ``first_chunk_s``,
      ``latency_ms`` (or None) and ``devices`` (the count used).
    """
    integer("num_races", num_races)
    require_raceline(track)
    if ego is not None and not isinstance(ego, Driver):
        raise JaxraceError(f"ego must be a jaxrace Driver (init, act), got {type(ego).__name__}")
    driver = race_driver(track, ego, config)

    def setup():
        params, state, _ = race_setup(track, config, num_races, seed)
        dstate = jax.vmap(lambda k, p, s: driver.init(k, p, s), in_axes=(0, params_axes(params), 0))(
            jr.split(jr.PRNGKey(0), num_races), params, state)
        return params, state, dstate

    resources.check_arrays_fit(f"num_races {num_races} x ClosedLoopConfig.num_cars {config.num_cars} (the race "
                               "and driver states)", setup)
    params, state, slots = race_setup(track, config, num_races, seed)
    steps = config.num_steps or race_steps(track, config.laps, config.race.dt)
    chunk = min(config.chunk_steps, steps)
    num_chunks = math.ceil(steps / chunk)
    k_drv, k_run = jr.split(jr.fold_in(jr.PRNGKey(seed), 1))
    dstate = jax.vmap(lambda k, p, s: driver.init(k, p, s), in_axes=(0, params_axes(params), 0))(
        jr.split(k_drv, num_races), params, state)
    latency_ms = None
    if latency and ego is not None:
        latency_ms = measure_latency(ego, params, state, dstate[1])
    carry = jax.vmap(lambda s, d: init_carry(s, d, config.laps))(state, dstate)
    keys = jr.split(k_run, num_races)
    devices = split_devices(num_races, devices)
    split = devices if len(devices) > 1 else None
    if split:
        params, carry, keys = put_races((params, carry, keys), (params_axes(params), 0, 0), devices)
    t0 = time.perf_counter()
    first = None
    for i in range(num_chunks):
        carry = batched_evaluation_rollout(params, carry, driver, keys, num_steps=chunk, race_config=config.race,
                                           courtesy_config=config.courtesy, devices=split)
        if i == 0:
            jax.block_until_ready(carry)
            first = time.perf_counter() - t0
        if progress is not None:
            progress(i + 1, num_chunks)
    jax.block_until_ready(carry)
    return {"carry": carry, "slots": slots, "steps": num_chunks * chunk, "wall_s": time.perf_counter() - t0,
            "first_chunk_s": first, "latency_ms": latency_ms, "config": config, "devices": len(devices)}


def finishing_positions(carry: EvalCarry) -> np.ndarray:
    """(B, C) finishing position (0 = winner): by finishing time, then progress (host side)."""
    finish = np.asarray(carry.finish_t)
    s = np.asarray(carry.race.s)
    active = np.asarray(carry.race.active) | np.isfinite(finish)
    out = np.zeros(finish.shape, np.int32)
    for b in range(finish.shape[0]):
        # unfinished cars after finished ones; retired (inactive, unfinished) cars last
        order = np.lexsort((-s[b], finish[b], ~active[b]))
        out[b, order] = np.arange(order.size)
    return out


def per_car(result: dict) -> dict[str, np.ndarray]:
    """(B, C) per-car arrays of a :func:`run_closed_loop` result (host side)."""
    carry: EvalCarry = result["carry"]
    m = jax.tree_util.tree_map(np.asarray, carry.metrics)
    t = jax.tree_util.tree_map(np.asarray, carry.courtesy)
    config: ClosedLoopConfig = result["config"]
    b, c = m.steps.shape
    # grid position: slot k started at position k, except the ego's swap partner
    grid = np.tile(np.arange(c), (b, 1))
    slots = np.asarray(result["slots"])
    grid[np.arange(b), 0] = slots
    grid[np.arange(b), slots] = 0
    finish = finishing_positions(carry)
    finished = np.isfinite(np.asarray(carry.finish_t))
    lap_mean = np.where(m.lap_count > 0, m.lap_time_sum / np.maximum(m.lap_count, 1), np.nan)
    return {
        "grid": grid, "finish": finish, "gain": grid - finish, "finished": finished,
        "finish_time": np.asarray(carry.finish_t), "lap_mean": lap_mean, "best_lap": m.best_lap,
        "laps_timed": m.lap_count, "overtakes_made": m.overtakes_made, "overtakes_suffered": m.overtakes_suffered,
        "contacts": t.contacts, "contacts_caused": t.contacts_caused, "contacts_suffered": t.contacts_suffered,
        "metric_contacts_caused": m.contacts_caused, "off_track_s": m.wall_time, "spins": m.spins,
        "courtesy": np.asarray(courtesy_score(carry.courtesy, config.courtesy)),
        "crowding": t.crowding, "weaves": t.weaves, "blue_flag_failures": t.blue_flag_failures,
        "unsafe_rejoins": t.unsafe_rejoins, "non_finite": m.non_finite,
    }


RULE_COUNTS = ("contacts_caused", "crowding", "weaves", "blue_flag_failures", "unsafe_rejoins")


def _row(cars: dict[str, np.ndarray], sel: np.ndarray, label: str, num_races: int) -> dict:
    def mean(name):
        v = cars[name][sel].astype(np.float64)
        v = v[np.isfinite(v)]
        return float(v.mean()) if v.size else float("nan")

    def per_car_race(name):  # total over the selected cars, per race, per selected car in a race
        return float(cars[name][sel].sum()) / max(num_races, 1) / max(sel.sum() / num_races, 1)

    finished = cars["finished"][sel]
    clean = finished & (cars["contacts_caused"][sel] == 0)
    best = cars["best_lap"][sel]
    best = best[np.isfinite(best)]
    return {
        "driver": label, "races": num_races, "cars": int(sel.sum()),
        "finish_rate": round(float(finished.mean()), 4),
        "clean_finish_rate": round(float(clean.mean()), 4),
        "lap_mean_s": round(mean("lap_mean"), 3), "best_lap_s": round(float(best.min()), 3) if best.size else None,
        "position_change": round(mean("gain"), 3),
        "overtakes_made": round(per_car_race("overtakes_made"), 3),
        "overtakes_suffered": round(per_car_race("overtakes_suffered"), 3),
        "contacts_caused": round(per_car_race("contacts_caused"), 4),
        "contacts_suffered": round(per_car_race("contacts_suffered"), 4),
        "off_track_s": round(per_car_race("off_track_s"), 3),
        "spins": round(per_car_race("spins"), 4),
        "courtesy": round(mean("courtesy"), 2),
        # what the courtesy score charged, per car per race (see jaxrace.eval.courtesy)
        **{f"courtesy_{name}": round(per_car_race(name), 4) for name in RULE_COUNTS},
    }


def report_rows(result: dict, ego_label: str = "ego") -> list[dict]:
    """Rows per driver: the ego (slot 0) and the opponents pooled (per car per race averages).

    The counts (overtakes, contacts, off-track seconds, spins) are per car per race;
    so are the ``courtesy_<rule>`` counts of what the courtesy score charged
    (:data:`RULE_COUNTS`: contacts caused, crowding, weaves, blue-flag failures,
    unsafe rejoins).
    """
    cars = per_car(result)
    b, c = cars["grid"].shape
    config: ClosedLoopConfig = result["config"]
    ego = np.zeros((b, c), bool)
    ego[:, 0] = True
    rows = [_row(cars, ego, ego_label, b)]
    if c > 1:
        rows.append(_row(cars, ~ego, f"{config.opponents} (opponents)", b))
    for r in rows:
        r["latency_ms"] = None
    rows[0]["latency_ms"] = None if result["latency_ms"] is None else round(result["latency_ms"], 3)
    rows[0]["quality_bar_met"] = bool(rows[0]["clean_finish_rate"] >= 0.99 and rows[0]["position_change"] > 0)
    return rows


COLUMNS = ("driver", "races", "finish_rate", "clean_finish_rate", "lap_mean_s", "best_lap_s", "position_change",
           "overtakes_made", "overtakes_suffered", "contacts_caused", "contacts_suffered", "off_track_s", "courtesy",
           "latency_ms")


def markdown_table(rows: list[dict], columns=COLUMNS) -> str:
    """A markdown table of report rows."""
    fmt = lambda v: "-" if v is None else (f"{v:g}" if isinstance(v, float) else str(v))  # noqa: E731
    lines = ["| " + " | ".join(columns) + " |", "|" + "|".join("---" for _ in columns) + "|"]
    lines += ["| " + " | ".join(fmt(r.get(k)) for k in columns) + " |" for r in rows]
    return "\n".join(lines)


def json_rows(rows: list[dict], **conditions) -> str:
    """JSON lines of report rows, each with the given conditions (track, device, ...)."""
    return "\n".join(json.dumps({**r, **conditions}) for r in rows)


def score_drivers(track: Track, *, driver: str = "expert", num_races: int = 16, num_cars: int = 11, laps: int = 5,
                  seed: int = 0, config: CourtesyConfig = CourtesyConfig(), race_config: RaceConfig = RaceConfig(),
                  chunk_steps: int = 1000, num_steps: int | None = None) -> tuple[dict, CourtesyTally]:
    """Courtesy of a registered driver in every car of a batch of rolling-start races.

    Runs the closed-loop evaluation scan (:func:`run_closed_loop` with no ego), so the tally streams inside the rollout and no records are kept.

    Args:
      track: the track (with a race line).
      driver: registry name (``expert``, ``builtin_ai``, ...).
      num_races, num_cars, laps, seed: the batch.
      config: courtesy thresholds.
      race_config: static race settings.
      chunk_steps: steps per jitted chunk.
      num_steps: override the race length (default: ``laps`` laps plus a margin).

    Returns:
      (summary dict of :func:`summarize_courtesy` plus timing, the (B, C) tally).
    """
    cl = ClosedLoopConfig(num_cars=num_cars, laps=laps, grid_slot="front", opponents=driver,
                          chunk_steps=chunk_steps, num_steps=num_steps, race=race_config, courtesy=config)
    result = run_closed_loop(track, None, num_races=num_races, config=cl, seed=seed)
    tally = result["carry"].courtesy
    out = summarize_courtesy(tally, np.ones((num_races, num_cars), bool), config, label=driver)
    out.update({"track": track.name, "races": num_races, "laps": laps, "steps": result["steps"],
                "wall_s": round(result["wall_s"], 2)})
    return out, tally

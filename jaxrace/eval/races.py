"""Batches of races with metrics: what ``jaxrace race`` runs.

The race runs in jitted chunks of ``chunk_steps`` (the metrics and states
carried between them, the buffers donated), so the progress bar
(:mod:`jaxrace.progress`) moves between chunks without any host callback
inside the scan.
"""

from __future__ import annotations

import math
import time

import jax
import jax.numpy as jnp
import jax.random as jr

from jaxrace import resources
from jaxrace.config import number
from jaxrace.drivers.registry import make_driver
from jaxrace.errors import JaxraceError
from jaxrace.eval.race_metrics import batched_metrics_rollout, summarize
from jaxrace.progress import bar as progress_bar
from jaxrace.race.grid import race_batch
from jaxrace.race.state import RaceConfig
from jaxrace.race.tracks import require_raceline

START_MARGIN_S = 8.0  # time allowed beyond laps x lap-time estimate


def race_steps(track, laps: int, dt: float) -> int:
    """Steps that fit ``laps`` laps at the race line's pace, plus a start margin."""
    lap = track.lap_time_estimate()
    return int(math.ceil((laps * lap * 1.08 + START_MARGIN_S) / dt))


def run_races(track, *, driver: str = "expert", num_races: int = 256, num_cars: int = 11, laps: int = 5,
              start: str = "rolling", seed: int = 0, config: RaceConfig = RaceConfig(),
              chunk_steps: int = 500, randomize: float = 0.0, progress: bool = False) -> dict:
    """Runs a batch of races and returns the summary dict of :func:`summarize` plus timing."""
    if num_races < 1:
        raise JaxraceError(f"--races must be at least 1, got {num_races}")
    if not 1 <= num_cars <= 32:
        raise JaxraceError(f"--cars must be between 1 and 32, got {num_cars}")
    if laps < 1:
        raise JaxraceError(f"--laps must be at least 1, got {laps}")
    require_raceline(track)
    number("--randomize", randomize, 0.0, 1.0, high_open=True)
    num_steps = race_steps(track, laps, config.dt)
    chunk = min(chunk_steps, num_steps)
    num_chunks = math.ceil(num_steps / chunk)
    key = jr.PRNGKey(seed)
    k_batch, k_drv, k_run = jr.split(key, 3)
    drv = make_driver(driver, track)

    def setup():
        params, state = race_batch(k_batch, track, num_races, num_cars, num_cars, start, randomize=randomize)
        dstate = jax.vmap(lambda k, s: drv.init(k, params, s))(jr.split(k_drv, num_races), state)
        return params, state, dstate

    resources.check_arrays_fit(f"--races {num_races} x --cars {num_cars} (the race and driver states)", setup)
    params, state, dstate = setup()
    keys = jr.split(k_run, num_races)
    metrics = None
    t0 = time.perf_counter()
    compile_s = None
    bar = progress_bar(num_chunks * chunk, "racing", enabled=progress, unit="step")
    for i in range(num_chunks):
        state, dstate, metrics = batched_metrics_rollout(params, state, drv, dstate, keys, metrics,
                                                         jnp.int32(i * chunk), num_steps=chunk, config=config)
        if i == 0:
            jax.block_until_ready(metrics)
            compile_s = time.perf_counter() - t0
        bar.update(chunk)
    jax.block_until_ready(metrics)
    wall = time.perf_counter() - t0
    bar.close()
    out = summarize(metrics, state, config.dt)
    out.update({"track": track.name, "driver": driver, "laps": laps, "start": start, "seed": seed,
                "steps": num_chunks * chunk, "wall_s": round(wall, 2), "first_chunk_s": round(compile_s, 2),
                "car_steps_per_s": round(num_races * num_cars * num_chunks * chunk / wall, 1),
                "device": jax.devices()[0].platform})
    return out, (params, state)

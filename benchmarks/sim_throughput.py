"""Simulator throughput: car-steps per second of the full race step, JAX vs NumPy.

One car-step is one car advanced by one 0.01 s step of the whole model on the
LVMS oval: road lookup, slipstream, the vehicle model, car-car collisions,
the Frenet update, walls, laps and ranks. For each configuration (B races of
C cars) the program builds a random pack (grid.race_batch, start "pack": cars
side by side and nose to tail) and gives every car its own constant steer and
throttle, so that cars draft, touch each other and scrape the walls. It then

* compiles one jitted ``lax.scan`` of ``--steps`` vmapped race steps with the
  race state donated (``compile_s``, timed apart), the races split over the
  CPU's cores, one device each (:mod:`jaxrace.race.devices`; ``devices``,
  ``--devices 1`` for one device), and each device's races run in blocks
  that keep the pair kernels' arrays in its core's cache
  (:func:`jaxrace.race.devices.block_races`; ``block``, races per block or
  null; ``--block N`` or ``--block none``),
* runs it ``--repeats`` times from the same start after ``block_until_ready``
  and keeps the best time (``car_steps_per_s``; the median is reported too),
* with ``--one-device``, also compiles the same races on one device and times
  it after each of those runs (``one_device_car_steps_per_s``, its median, and
  ``devices_speedup_median``, the ratio of the medians): the host's speed
  drifts between processes, so the split is judged within one; with
  ``--unblocked`` likewise the same split without blocks
  (``unblocked_car_steps_per_s``, ``unblocked_median_car_steps_per_s``,
  ``blocks_speedup_median``),
* runs the same start through the NumPy reference
  (:func:`jaxrace.race.reference.reference_race_step`, float64) for a few steps
  (``numpy_car_steps_per_s``) and reports ``ratio`` = JAX / NumPy.

Prints one JSON line per configuration with at least ``races``, ``cars``,
``steps``, ``car_steps_per_s``, ``compile_s``, ``numpy_car_steps_per_s``,
``ratio``, ``device``, ``devices``, ``block``, ``dt``, ``substeps``; also ``ns_per_car_step``,
``median_car_steps_per_s``, ``cpu_ns_per_car_step`` (process CPU time, all
threads, of the best run), ``contact_frac`` / ``wall_frac`` (share of car
slots in a car-car / wall contact in the last step), ``numpy_steps``, the
host's ``cpu_count`` and its ``loadavg_1min`` when the timing started.
Absolute numbers on a shared CPU drift with the load; compare within one
run.

Usage:
  python benchmarks/sim_throughput.py                     # races 64..8192 x cars 1, 4, 11
  python benchmarks/sim_throughput.py --races 4096 --cars 11
  python benchmarks/sim_throughput.py --quick             # a small set
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

import jax
import jax.numpy as jnp
import jax.random as jr

from jaxrace.race import grid
from jaxrace.race import reference as ref
from jaxrace.race.devices import block_races, in_blocks, over_devices, put_races, split_devices
from jaxrace.race.rollout import params_axes
from jaxrace.race.state import RaceConfig
from jaxrace.race.step import race_step
from jaxrace.race.tracks import race_track
from jaxrace.results import Rows, add_save_option, run_program
from jaxrace.vehicle.dynamics import Controls

FULL_RACES = (64, 256, 1024, 4096, 8192)
FULL_CARS = (1, 4, 11)
QUICK = ((64, 11), (1024, 4), (1024, 11))


def workload(track, num_races: int, num_cars: int, seed: int = 0):
    """Batched params, a random-pack start and per-car constant controls (B, C)."""
    key, k_steer, k_accel = jr.split(jr.PRNGKey(seed), 3)
    params, state = grid.race_batch(key, track, num_races, num_cars, num_cars, start="pack")
    controls = Controls(
        steer=jr.uniform(k_steer, (num_races, num_cars), minval=-0.004, maxval=0.004),
        accel=jr.uniform(k_accel, (num_races, num_cars), minval=0.0, maxval=4.0),
    )
    return params, state, controls


def make_run(params, num_steps: int, config: RaceConfig, devices=None, block=None):
    """The jitted scan of ``num_steps`` race steps, its races split over ``devices`` (default all local)
    and run in blocks of ``block`` races on each (None: one block)."""
    axes = params_axes(params)
    step = jax.vmap(race_step, in_axes=(axes, 0, 0, None))

    def run(params, state, controls):
        def body(state, _):
            state, _ = step(params, state, controls, config)
            return state, None
        return jax.lax.scan(body, state, None, length=num_steps)[0]

    run = in_blocks(run, (axes, 0, 0), 0, block)
    return jax.jit(over_devices(run, (axes, 0, 0), 0, devices), donate_argnums=(1,))


def default_block(num_races: int, num_cars: int, devices) -> int | None:
    """Races per block on each device: :func:`jaxrace.race.devices.block_races`."""
    return block_races(num_races // len(devices), num_cars, len(devices), devices[0].platform)


def pick_devices(num_races: int, count: int | None = None):
    """The first ``count`` local devices (default all), fewer until they split the races evenly."""
    devices = jax.local_devices()
    return list(split_devices(num_races, devices if count is None else devices[:count]))


def _compiled(params, state0, controls, num_steps, config, devices, block):
    """(compiled run, params, start state, controls) with the races on ``devices``; compile seconds."""
    axes = params_axes(params)
    params, state0, controls = put_races((params, state0, controls), (axes, 0, 0), devices)
    run = make_run(params, num_steps, config, devices, block)
    t0 = time.perf_counter()
    compiled = run.lower(params, state0, controls).compile()
    return (compiled, params, state0, controls), time.perf_counter() - t0


def _timed(setup):
    """One timed run from the start state: (seconds, process CPU seconds, final state)."""
    compiled, params, state0, controls = setup
    state = jax.block_until_ready(jax.tree.map(jnp.copy, state0))
    t0, c0 = time.perf_counter(), time.process_time()
    final = jax.block_until_ready(compiled(params, state, controls))
    return time.perf_counter() - t0, time.process_time() - c0, final


def measure(track, num_races: int, num_cars: int, num_steps: int, repeats: int, numpy_steps: int,
            config: RaceConfig = RaceConfig(), num_devices: int | None = None, one_device: bool = False,
            block: int | str | None = "auto", unblocked: bool = False) -> dict:
    params, state0, controls = workload(track, num_races, num_cars)
    devices = pick_devices(num_races, num_devices)
    if block == "auto":
        block = default_block(num_races, num_cars, devices)
    if block is not None and (num_races // len(devices)) % block:
        raise ValueError(f"--block {block} does not divide the {num_races // len(devices)} races per device "
                         f"({num_races} races over {len(devices)} devices)")
    split, compile_s = _compiled(params, state0, controls, num_steps, config, devices, block)
    final = _timed(split)[2]  # warm-up
    # References timed alternately with the main runs in this process: the
    # same races on one device, and the same split without blocks.
    refs = {}
    if one_device:
        refs["one_device"] = _compiled(params, state0, controls, num_steps, config, devices[:1],
                                       default_block(num_races, num_cars, devices[:1]))[0]
    if unblocked and block is not None:
        refs["unblocked"] = _compiled(params, state0, controls, num_steps, config, devices, None)[0]
    for setup in refs.values():
        _timed(setup)
    times, cpu_times = [], []
    ref_times = {name: [] for name in refs}
    load = os.getloadavg()[0]
    for _ in range(repeats):
        seconds, cpu, final = _timed(split)
        times.append(seconds)
        cpu_times.append(cpu)
        for name, setup in refs.items():
            ref_times[name].append(_timed(setup)[0])
    car_steps = num_races * num_cars * num_steps
    best, median = min(times), statistics.median(times)

    rec = {
        "races": num_races, "cars": num_cars, "steps": num_steps,
        "car_steps_per_s": car_steps / best,
        "median_car_steps_per_s": car_steps / median,
        "ns_per_car_step": 1e9 * best / car_steps,
        "cpu_ns_per_car_step": 1e9 * min(cpu_times) / car_steps,
        "loadavg_1min": load,
        "glibc_tunables": os.environ.get("GLIBC_TUNABLES", ""),  # (huge pages: jaxrace._runtime)
        "compile_s": compile_s,
        "repeats": repeats,
        "contact_frac": float(jnp.mean(final.contact.in_contact)),
        "wall_frac": float(jnp.mean(final.wall_contact)),
    }
    for name, speedup in (("one_device", "devices_speedup_median"), ("unblocked", "blocks_speedup_median")):
        if name in ref_times:
            rec[f"{name}_car_steps_per_s"] = car_steps / min(ref_times[name])
            rec[f"{name}_median_car_steps_per_s"] = car_steps / statistics.median(ref_times[name])
            rec[speedup] = statistics.median(ref_times[name]) / median
    if numpy_steps > 0:
        state = ref.to_numpy(state0)
        ref.reference_race_step(params, state, controls, config)  # first call (imports, caches)
        t0 = time.perf_counter()
        for _ in range(numpy_steps):
            state, _ = ref.reference_race_step(params, state, controls, config)
        numpy_s = time.perf_counter() - t0
        rec["numpy_car_steps_per_s"] = num_races * num_cars * numpy_steps / numpy_s
        rec["ratio"] = rec["car_steps_per_s"] / rec["numpy_car_steps_per_s"]
    else:
        rec["numpy_car_steps_per_s"] = None
        rec["ratio"] = None
    rec.update(numpy_steps=numpy_steps, device=jax.devices()[0].device_kind, devices=len(devices), block=block,
               platform=jax.default_backend(),
               cpu_count=os.cpu_count(), dt=config.dt, substeps=config.substeps, track=track.name,
               jax=jax.__version__)
    return rec


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--races", type=int, help="one configuration: number of races B")
    ap.add_argument("--cars", type=int, help="one configuration: cars per race C")
    ap.add_argument("--quick", action="store_true", help=f"a small set {QUICK}")
    ap.add_argument("--steps", type=int, default=200, help="steps per jitted scan")
    ap.add_argument("--repeats", type=int, default=5, help="timed runs per configuration (best is reported)")
    ap.add_argument("--numpy-steps", type=int, default=None,
                    help="NumPy reference steps per configuration (default: 3, 1 above 2e4 cars; 0 skips)")
    ap.add_argument("--track", default="lvms")
    ap.add_argument("--devices", type=int, default=None,
                    help="devices to split the races over (default: all local devices, one per CPU core)")
    ap.add_argument("--block", default="auto",
                    help="races per block on each device: auto (jaxrace.race.devices.block_races), "
                         "none, or a count that divides the races per device")
    ap.add_argument("--unblocked", action="store_true",
                    help="also time the same split without blocks, alternating with the main runs")
    ap.add_argument("--one-device", action="store_true",
                    help="also time the same races on one device, alternating with the split runs")
    add_save_option(ap, "sim_throughput")
    args = ap.parse_args()
    if (args.races is None) != (args.cars is None):
        ap.error("--races and --cars go together")
    if args.devices is not None and args.devices < 1:
        ap.error(f"--devices must be >= 1, got {args.devices}")
    block = {"auto": "auto", "none": None}.get(args.block, args.block)
    if isinstance(block, str) and block != "auto":
        if not block.isdigit() or int(block) < 1:
            ap.error(f"--block must be auto, none or a positive count of races, got {args.block!r}")
        block = int(block)
    for name in ("steps", "repeats"):
        if getattr(args, name) < 1:
            ap.error(f"--{name} must be >= 1, got {getattr(args, name)}")
    if args.races is not None:
        if args.races < 1 or args.cars < 1:
            ap.error(f"--races and --cars must be >= 1, got {args.races} and {args.cars}")
        configs = [(args.races, args.cars)]
    elif args.quick:
        configs = list(QUICK)
    else:
        configs = [(b, c) for c in FULL_CARS for b in FULL_RACES]
    results = Rows("sim_throughput", args.save)
    track = race_track(args.track)
    for num_races, num_cars in configs:
        numpy_steps = args.numpy_steps
        if numpy_steps is None:
            numpy_steps = 3 if num_races * num_cars <= 20000 else 1
        try:
            rec = measure(track, num_races, num_cars, args.steps, args.repeats, numpy_steps,
                          num_devices=args.devices, one_device=args.one_device, block=block,
                          unblocked=args.unblocked)
        except ValueError as e:
            ap.error(str(e))
        results.emit(rec)


if __name__ == "__main__":
    from jaxrace._runtime import use_cpu_cores, use_huge_pages

    use_huge_pages()  # (starts the program again once; jaxrace._runtime)
    use_cpu_cores()  # one device per core (jaxrace._runtime)
    sys.exit(run_program(main))

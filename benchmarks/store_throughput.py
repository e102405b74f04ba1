"""Dataset shard write/read throughput and size on synthetic racing trajectories.

Builds R races x T steps x C cars of racing-like records (a closed 2.6 km
track at km-scale coordinates, speed set by curvature, a weaving lateral
offset, float32 like the simulator's output, small noise on the commands,
occasional contacts and wall touches), writes them as one shard with
:func:`jaxrace.data.store.write_shard`, reads them back through
:class:`~jaxrace.data.store.Dataset`, and prints JSON lines:

    {"bench": "store_write", races, steps, cars, samples, raw_bytes_per_sample,
     bytes_per_sample, file_bytes, write_s, write_raw_MBps, write_file_MBps,
     write_samples_per_s, zstd_level, projected_60h_GB, projected_60h_write_s, ...}
    {"bench": "store_read", read_s (first open: sha256 + decode), read_raw_MBps,
     read_file_MBps, read_samples_per_s, race_first_s, race_cached_s}
    {"bench": "zstd_level", level, ratio, MBps}   (same messages, levels side by side)
    {"bench": "codec", codec, encode_MBps, decode_MBps, same_bytes}   (the NumPy
     wire codec against google.protobuf's on the same messages)
    {"bench": "write_in_thread", write_s_alone, write_s_with_jax,
     write_thread_cpu_s_with_jax, jax_iters_per_s_alone,
     jax_iters_per_s_with_writer}   (unless --no-jax; jitted matmuls on all cores)

"raw" bytes are the records in their storage dtypes (70 B per sample); a
sample is one active car at one step; 60 car-hours = 21.6 M samples.

Usage: python benchmarks/store_throughput.py [--races 512] [--steps 1000] [--cars 11] [--quick] [--no-jax]
"""

from __future__ import annotations

import argparse
import gc
import os
import pathlib
import shutil
import sys
import tempfile
import threading
import time

import numpy as np
import zstandard

from jaxrace.data import format as F
from jaxrace.data import store as S
from jaxrace.results import Rows, add_save_option, run_program

DT = 0.01
SAMPLES_60H = 60 * F.SAMPLES_PER_CAR_HOUR
WHEELBASE_M = 3.0
AY_MAX = 25.0  # m/s^2, sets the corner speeds
LOOK_AHEAD_M = np.array([4.0, 10.0, 15.0, 24.0])


def synthetic_track(num_points: int = 2600):
    """A closed, wavy track centred at (1500, 1000) m: xy, s, heading, curvature, length."""
    th = np.linspace(0.0, 2 * np.pi, num_points, endpoint=False)
    r = 330 + 60 * np.cos(2 * th) + 25 * np.sin(3 * th + 1.0) + 10 * np.cos(7 * th)
    xy = np.stack([1500 + 1.5 * r * np.cos(th), 1000 + r * np.sin(th)], axis=-1)
    d = np.roll(xy, -1, axis=0) - xy
    seg = np.hypot(d[:, 0], d[:, 1])
    s = np.concatenate([[0.0], np.cumsum(seg)[:-1]])
    heading = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
    kappa = np.gradient(heading) / seg
    return {"xy": xy, "s": s, "heading": heading, "kappa": kappa, "length": float(seg.sum())}


def _smooth(rng, shape, scale, period_steps):
    """Sum of a few random sinusoids along axis 1: smooth per-car signals."""
    t = np.arange(shape[1])[None, :, None]
    out = np.zeros(shape)
    for _ in range(3):
        f = rng.uniform(0.5, 1.5, (shape[0], 1, shape[2])) / period_steps
        out += np.sin(2 * np.pi * f * t + rng.uniform(0, 2 * np.pi, (shape[0], 1, shape[2])))
    return scale * out / 3


def synthetic_records(num_races, num_steps, num_cars, seed=0, mixed_cars=False, block=32):
    """Racing-like records: float fields float32 (as JAX gives them), ints in their dtype."""
    tr = synthetic_track()
    L, ts = tr["length"], tr["s"]
    # Speed limit along the track, smoothed (braking before corners).
    v_lim = np.minimum(88.0, np.sqrt(AY_MAX / np.maximum(np.abs(tr["kappa"]), 1e-4)))
    v_lim = np.convolve(np.tile(v_lim, 3), np.ones(60) / 60, "same")[len(v_lim):2 * len(v_lim)]
    out = {n: np.empty((num_races, num_steps, num_cars) + f.shape,
                       np.float32 if f.np_dtype.kind == "f" else f.np_dtype)
           for n, f in F.CAR_FIELDS.items()}
    rng = np.random.default_rng(seed)
    for r0 in range(0, num_races, block):
        r1 = min(r0 + block, num_races)
        shape = (r1 - r0, num_steps, num_cars)
        s = np.empty(shape)
        s[:, 0] = rng.uniform(0, 150, (shape[0], num_cars))
        pace = rng.uniform(0.9, 1.0, (shape[0], num_cars))
        v = np.empty(shape)
        for t in range(num_steps):  # integrate progress with the local speed limit
            v[:, t] = pace * np.interp(np.mod(s[:, t], L), ts, v_lim, period=L)
            if t + 1 < num_steps:
                s[:, t + 1] = s[:, t] + v[:, t] * DT
        v += _smooth(rng, shape, 0.5, 200)
        sm = np.mod(s, L)
        kap = np.interp(sm, ts, tr["kappa"], period=L)
        hd = np.interp(sm, ts, tr["heading"], period=L)
        ey = -4.0 * np.tanh(40 * kap) + _smooth(rng, shape, 2.0, 500)
        epsi = np.gradient(ey, axis=1) / np.maximum(v * DT, 1e-3)
        x = np.interp(sm, ts, tr["xy"][:, 0], period=L) - np.sin(hd) * ey
        y = np.interp(sm, ts, tr["xy"][:, 1], period=L) + np.cos(hd) * ey
        steer = WHEELBASE_M * kap + _smooth(rng, shape, 0.002, 50)
        ax = np.gradient(v, axis=1) / DT + _smooth(rng, shape, 0.3, 30)
        noise = rng.standard_normal
        fields = {
            "x": x, "y": y, "yaw": np.mod(hd + epsi + np.pi, 2 * np.pi) - np.pi,
            "vx": v, "vy": 0.05 * v * v * kap + _smooth(rng, shape, 0.1, 60),
            "r": v * kap + _smooth(rng, shape, 0.01, 60), "steer": steer, "ax": ax,
            "steer_cmd": steer + 0.0005 * noise(shape), "accel_cmd": ax + 0.2 * noise(shape),
            "fwd_steer": WHEELBASE_M * np.interp(np.mod(sm[..., None] + LOOK_AHEAD_M, L), ts, tr["kappa"], period=L)
            - 0.02 * ey[..., None] / LOOK_AHEAD_M,
            "fwd_accel": ax + 0.3 * noise(shape), "s": s, "ey": ey, "epsi": epsi,
            "laps": np.floor(s / L),
        }
        contact = np.full(shape, -1, np.int8)
        contact_speed = np.zeros(shape)
        wall = np.zeros(shape, np.uint8)
        for k in range(shape[0]):
            for _ in range(3):
                c, t0 = rng.integers(num_cars), rng.integers(num_steps - 30)
                n = rng.integers(2, 30)
                contact[k, t0:t0 + n, c] = (c + 1) % num_cars
                contact_speed[k, t0:t0 + n, c] = rng.uniform(0.1, 6.0)
            c, t0 = rng.integers(num_cars), rng.integers(num_steps - 50)
            wall[k, t0:t0 + 50, c] = 1
        active = np.ones(shape, np.uint8)
        if mixed_cars:
            n_active = rng.integers(2, num_cars + 1, shape[0])
            active = (np.arange(num_cars)[None, None, :] < n_active[:, None, None]).astype(np.uint8) * active
        tactic = np.repeat(rng.integers(0, 4, (shape[0], num_steps // 200 + 1, num_cars)), 200, axis=1)[:, :num_steps]
        fields.update(contact=contact, contact_speed=contact_speed, wall=wall, tactic=tactic, active=active)
        for n, a in fields.items():
            if mixed_cars and n != "active":
                a = np.where(active.reshape(active.shape + (1,) * (a.ndim - 3)) != 0, a, 0 if n != "contact" else -1)
            out[n][r0:r1] = a
    shared = {"name": "synthetic", "length": tr["length"], "xy": tr["xy"].astype(np.float32)}
    for n in ("w_left", "w_right"):
        shared[n] = np.full(len(ts), 7.5, np.float32)
    shared.update(bank=np.zeros(len(ts), np.float32), raceline_ey=np.zeros(len(ts), np.float32),
                  raceline_v=v_lim.astype(np.float32))
    return out, shared


def race_meta(num_races, seed):
    return [{"track": "synthetic", "seed": seed * 100000 + k, "num_active_cars": 11,
             "vehicle": {"mass_kg": [690.0] * 11, "cornering_stiffness": [1.2e5] * 11},
             "driver": {"aggression": list(np.linspace(0, 1, 11))},
             "metrics": {"laps": 2, "contacts": 3, "mean_speed_mps": 71.5}} for k in range(num_races)]


def raw_bytes(records) -> int:
    return sum(a.size * F.CAR_FIELDS[n].np_dtype.itemsize for n, a in records.items())


def bench_levels(records, num_races=32, rounds=3) -> list[dict]:
    """zstd levels 1-3 on the same CarSteps payloads (best of `rounds`, round robin): one row per level."""
    payloads = []
    for k in range(min(num_races, records["x"].shape[0])):
        race = {n: np.asarray(a[k], F.CAR_FIELDS[n].np_dtype) for n, a in records.items()}
        payloads.append(F.encode_car_steps(k, 0, DT, race))
    total = sum(len(p) for p in payloads)
    best = {lvl: float("inf") for lvl in (1, 2, 3)}
    size = {}
    for _ in range(rounds):
        for lvl in best:
            t = time.perf_counter()
            size[lvl] = sum(len(zstandard.compress(p, lvl)) for p in payloads)
            best[lvl] = min(best[lvl], time.perf_counter() - t)
    return [{"bench": "zstd_level", "level": lvl, "ratio": round(total / size[lvl], 4),
             "bytes_per_sample": round(size[lvl] / (total / F.RAW_BYTES_PER_SAMPLE), 2),
             "MBps": round(total / best[lvl] / 1e6, 1), "used_by_writer": lvl == S.ZSTD_LEVEL} for lvl in best]


def bench_codecs(records, num_races=16, rounds=3) -> list[dict]:
    """The NumPy wire codec against protobuf's own (google.protobuf) on the same CarSteps messages.

    Encode: :func:`~jaxrace.data.format.encode_car_steps` against filling a
    message class built from the shards' descriptor (packed floats through
    ``extend``, the other dtypes as bytes) and ``SerializeToString``. Decode:
    :func:`~jaxrace.data.format.decode_car_steps` against ``FromString`` and
    NumPy arrays from the fields. Best of ``rounds``, raw record MB/s; one
    row per codec, ``same_bytes``: both wrote identical messages.
    """
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    pool = descriptor_pool.DescriptorPool()
    for fdp in descriptor_pb2.FileDescriptorSet.FromString(F.descriptor_set()).file:
        pool.Add(fdp)
    cls = message_factory.GetMessageClass(pool.FindMessageTypeByName(F.CAR_STEPS_SCHEMA))
    races = [{n: np.ascontiguousarray(a[k], F.CAR_FIELDS[n].np_dtype) for n, a in records.items()}
             for k in range(min(num_races, records["x"].shape[0]))]
    raw = sum(a.nbytes for race in races for a in race.values())

    def pb_encode(k, race):
        msg = cls(race=k, step_start=0, num_steps=race["x"].shape[0], num_cars=race["x"].shape[1], dt=DT)
        for name, spec in F.CAR_FIELDS.items():
            a = race[name]
            msg.arrays.add(name=name, dtype=spec.dtype, shape=a.shape, unit=spec.unit, field_number=spec.number)
            if spec.dtype in ("<f4",):
                getattr(msg, name).extend(a.ravel().tolist())
            else:
                setattr(msg, name, a.tobytes())
        return msg.SerializeToString(deterministic=True)

    def pb_decode(data):
        msg = cls.FromString(data)
        out = {}
        for info in msg.arrays:
            value = getattr(msg, info.name)
            a = np.frombuffer(value, info.dtype) if isinstance(value, bytes) else np.asarray(value, info.dtype)
            out[info.name] = a.reshape(tuple(info.shape))
        return out

    codecs = {"numpy": (lambda k, r: F.encode_car_steps(k, 0, DT, r), F.decode_car_steps),
              "protobuf": (pb_encode, pb_decode)}
    best = {(c, op): float("inf") for c in codecs for op in ("encode", "decode")}
    wire = {}
    for _ in range(rounds):
        for name, (encode, decode) in codecs.items():
            gc.collect()  # (a collection inside one timing and not the other is noise)
            t = time.perf_counter()
            wire[name] = [encode(k, race) for k, race in enumerate(races)]
            best[name, "encode"] = min(best[name, "encode"], time.perf_counter() - t)
            gc.collect()
            t = time.perf_counter()
            decoded = [decode(data) for data in wire[name]]
            best[name, "decode"] = min(best[name, "decode"], time.perf_counter() - t)
            del decoded
    same = wire["numpy"] == wire["protobuf"]
    return [{"bench": "codec", "codec": name, "messages": len(races), "raw_MB": round(raw / 1e6, 2),
             "encode_MBps": round(raw / best[name, "encode"] / 1e6, 1),
             "decode_MBps": round(raw / best[name, "decode"] / 1e6, 1),
             "same_bytes": same, "used_by_store": name == "numpy"} for name in codecs]


def bench_thread_with_jax(records, shared, meta, folder, seconds=3.0) -> dict:
    """Writer in a background thread while the main thread runs jitted JAX work: one row."""
    import jax
    import jax.numpy as jnp

    @jax.jit
    def work(x):
        for _ in range(4):
            x = jnp.tanh(x @ x) * 0.5
        return x

    x = jnp.ones((512, 512), jnp.float32) * 0.01
    work(x).block_until_ready()

    def jax_rate(until):
        n, t0 = 0, time.perf_counter()
        while not until(n, time.perf_counter() - t0):
            work(x).block_until_ready()
            n += 1
        return n / (time.perf_counter() - t0)

    alone = jax_rate(lambda n, dt: dt > seconds)
    path = S.shard_path(folder, 1)
    t = time.perf_counter()
    S.write_shard(path, records, meta, shared)
    write_alone = time.perf_counter() - t
    done = {}

    def writer():
        t0, c0 = time.perf_counter(), time.thread_time()
        S.write_shard(path, records, meta, shared)
        done["s"], done["cpu_s"] = time.perf_counter() - t0, time.thread_time() - c0

    th = threading.Thread(target=writer)
    th.start()
    with_writer = jax_rate(lambda n, dt: not th.is_alive())
    th.join()
    return {"bench": "write_in_thread", "samples": int(records["x"].size),
            "write_s_alone": round(write_alone, 3), "write_s_with_jax": round(done["s"], 3),
            "write_thread_cpu_s_with_jax": round(done["cpu_s"], 3),
            "jax_iters_per_s_alone": round(alone, 1),
            "jax_iters_per_s_with_writer": round(with_writer, 1),
            "device": str(jax.devices()[0]), "cpu_count": os.cpu_count()}


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--races", type=int, default=512)
    parser.add_argument("--steps", type=int, default=1000)
    parser.add_argument("--cars", type=int, default=11)
    parser.add_argument("--mixed-cars", action="store_true", help="2..cars active cars per race")
    parser.add_argument("--quick", action="store_true", help="64 races")
    parser.add_argument("--no-jax", action="store_true", help="skip the background-thread run")
    parser.add_argument("--dir", default=None, help="folder to write (default: a temporary one)")
    add_save_option(parser, "store_throughput")
    args = parser.parse_args()
    results = Rows("store_throughput", args.save)  # (the rows of one run, saved together at the end)
    num_races = 64 if args.quick else args.races

    t = time.perf_counter()
    records, shared = synthetic_records(num_races, args.steps, args.cars, mixed_cars=args.mixed_cars)
    meta = race_meta(num_races, 0)
    gen_s = time.perf_counter() - t
    folder = pathlib.Path(args.dir or tempfile.mkdtemp(prefix="jaxrace-store-"))
    folder.mkdir(parents=True, exist_ok=True)
    try:
        raw = raw_bytes(records)
        t = time.perf_counter()
        info = S.write_shard(S.shard_path(folder, 0), records, meta, shared, dt=DT)
        write_s = time.perf_counter() - t
        S.write_manifest(folder, {"bench": "store_throughput", "races": num_races}, [info])
        per_sample = info.bytes / info.samples
        results.print({
            "bench": "store_write", "races": num_races, "steps": args.steps, "cars": args.cars,
            "samples": info.samples, "raw_bytes_per_sample": round(raw / info.samples, 2),
            "bytes_per_sample": round(per_sample, 2), "file_bytes": info.bytes,
            "write_s": round(write_s, 3), "write_raw_MBps": round(raw / write_s / 1e6, 1),
            "write_file_MBps": round(info.bytes / write_s / 1e6, 1),
            "write_samples_per_s": round(info.samples / write_s),
            "zstd_level": S.ZSTD_LEVEL, "chunk_bytes": S.CHUNK_SIZE, "message_bytes": S.MESSAGE_BYTES,
            "projected_60h_GB": round(per_sample * SAMPLES_60H / 1e9, 3),
            "projected_60h_write_s": round(SAMPLES_60H / (info.samples / write_s), 1),
            "synth_s": round(gen_s, 1), "cpu_count": os.cpu_count(),
        })
        del info

        t = time.perf_counter()
        ds = S.Dataset(folder)
        slots = sum(sh.records["x"].size for sh in ds.iter_shards())
        read_s = time.perf_counter() - t
        file_bytes, n = ds.manifest["totals"]["bytes"], ds.manifest["totals"]["samples"]
        del ds
        ds = S.Dataset(folder)
        t = time.perf_counter()
        ds.race(num_races // 2)
        race_first = time.perf_counter() - t
        t = time.perf_counter()
        ds.race(num_races // 2 + 1)
        race_cached = time.perf_counter() - t
        del ds
        results.print({
            "bench": "store_read", "samples": n, "car_slot_steps": slots, "read_s": round(read_s, 3),
            "read_raw_MBps": round(raw / read_s / 1e6, 1), "read_file_MBps": round(file_bytes / read_s / 1e6, 1),
            "read_samples_per_s": round(n / read_s), "race_first_s": round(race_first, 3),
            "race_cached_s": round(race_cached, 5),
        })

        results.print(*bench_levels(records))
        results.print(*bench_codecs(records))
        if not args.no_jax:
            sub = min(num_races, 128)
            results.print(bench_thread_with_jax({k: v[:sub] for k, v in records.items()}, shared, meta[:sub],
                                                folder))
        results.save()
    finally:
        if args.dir is None:
            shutil.rmtree(folder, ignore_errors=True)


if __name__ == "__main__":
    from jaxrace._runtime import use_huge_pages

    use_huge_pages()  # (starts the program again once; jaxrace._runtime)
    sys.exit(run_program(main))

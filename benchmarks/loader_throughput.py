"""Training loader throughput: TPP (and RCP) feature batches per second.

Opens a dataset, takes the training side of :func:`jaxrace.data.split`,
builds a :class:`~jaxrace.data.loader.Loader` per configuration and prints a
JSON line per configuration:

    {"bench": "loader", device, kind, batch, past_interval_s, motion_dropout,
     races, samples (valid, per epoch), device_MB (race arrays), build_s,
     compile_s (first batch, compile + run), batches, samples_per_s (steady
     state, after block_until_ready on the last batch), ms_per_batch}

followed by one summary line {"bench": "loader_summary", min_samples_per_s,
target_samples_per_s, ok}. The steady state is the median of ``--repeats``
timed runs of ``--batches`` batches each (a shared CPU drifts).

Usage:
  python benchmarks/loader_throughput.py --data /tmp/feat_ds [--batch 512] [--batches 200]
  python benchmarks/loader_throughput.py            # generates 0.3 car-h in a temp folder first
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time

import jax

from jaxrace.data import Dataset, split
from jaxrace.data.features import PAST_INTERVALS_S, FeatureConfig
from jaxrace.data.loader import Loader
from jaxrace.results import Rows, add_save_option, run_program

TARGET_SAMPLES_PER_S = 50_000


def _dataset(path: str | None) -> Dataset:
    if path:
        return Dataset(path)
    from jaxrace.data.generate import GenerateConfig, generate

    out = tempfile.mkdtemp(prefix="jaxrace-loader-bench-")
    generate(out, GenerateConfig(hours=0.3, races_per_shard=64), progress=False)
    return Dataset(out)


def run(ds: Dataset, ids, config: FeatureConfig, kind: str, batch: int, batches: int, repeats: int) -> dict:
    t0 = time.perf_counter()
    loader = Loader(ds, ids, config, batch_size=batch, seed=0, kind=kind)
    build_s = time.perf_counter() - t0
    stream = loader.stream()
    t0 = time.perf_counter()
    jax.block_until_ready(next(stream))
    compile_s = time.perf_counter() - t0
    for _ in range(3):  # warm up the prefetch pipeline
        jax.block_until_ready(next(stream))
    rates = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(batches):
            b = next(stream)
        jax.block_until_ready(b)
        rates.append(batches * batch / (time.perf_counter() - t0))
    rate = statistics.median(rates)
    return {"bench": "loader", "device": str(jax.devices()[0]), "platform": jax.default_backend(),
            "kind": kind, "batch": batch, "past_interval_s": config.past_interval_s,
            "motion_dropout": config.motion_dropout, "use_raceline": config.use_raceline,
            "races": len(ids), "samples": loader.num_samples, "device_MB": round(loader.device_bytes / 2**20, 1),
            "build_s": round(build_s, 3), "compile_s": round(compile_s, 3), "batches": batches * repeats,
            "samples_per_s": round(rate), "samples_per_s_runs": [round(r) for r in rates],
            "ms_per_batch": round(1e3 * batch / rate, 3)}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", help="dataset folder (default: generate 0.3 car-hours in a temp folder)")
    ap.add_argument("--batch", type=int, default=512)
    ap.add_argument("--batches", type=int, default=100, help="batches per timed run")
    ap.add_argument("--repeats", type=int, default=3, help="timed runs per configuration (median reported)")
    ap.add_argument("--dropout", type=float, default=0.1, help="motion dropout probability")
    ap.add_argument("--kinds", default="tpp,both", help="comma-separated loader kinds")
    add_save_option(ap, "loader_throughput")
    args = ap.parse_args(argv)
    out = Rows("loader_throughput", args.save)
    ds = _dataset(args.data)
    train, _ = split(ds)
    results = []
    for kind in args.kinds.split(","):
        for interval in PAST_INTERVALS_S:
            config = FeatureConfig(past_interval_s=interval, motion_dropout=args.dropout)
            r = run(ds, train, config, kind, args.batch, args.batches, args.repeats)
            results.append(r)
            out.emit(r)
    low = min(r["samples_per_s"] for r in results if r["kind"] == "tpp") if any(
        r["kind"] == "tpp" for r in results) else min(r["samples_per_s"] for r in results)
    out.emit({"bench": "loader_summary", "min_tpp_samples_per_s": low,
              "target_samples_per_s": TARGET_SAMPLES_PER_S, "ok": low >= TARGET_SAMPLES_PER_S})


if __name__ == "__main__":
    from jaxrace._runtime import use_huge_pages

    use_huge_pages()  # (starts the program again once; jaxrace._runtime)
    sys.exit(run_program(main))

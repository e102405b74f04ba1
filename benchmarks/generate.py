"""Times `jaxrace generate` end to end from a cold start and prints one JSON line.

    python benchmarks/generate.py --hours 60 --out /tmp/jaxrace-60h

Runs the CLI in a fresh process (imports, track and race line, compile,
simulation, compression and writing all included; the install excluded) with
the persistent compilation cache disabled, so the compile counts too. The
folder is deleted first. ``devices``: the devices the command split its
worlds over (JAX's local devices: on a CPU one per core, or ``--cpu-devices
N``, which sets ``JAXRACE_CPU_DEVICES``; ``jaxrace._runtime``).
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import platform
import shutil
import subprocess
import sys
import time

from jaxrace.results import Rows, add_save_option, run_program


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--hours", type=float, default=60.0)
    parser.add_argument("--out", default="/tmp/jaxrace-bench-generate")
    parser.add_argument("--races-per-shard", type=int, default=512)
    parser.add_argument("--episode-steps", type=int, default=1000)
    parser.add_argument("--keep", action="store_true", help="keep the dataset folder")
    parser.add_argument("--warm-cache", action="store_true", help="allow the persistent compilation cache")
    parser.add_argument("--cpu-devices", type=int, default=None,
                        help="JAX CPU devices for the command (default: one per core; 1: no split)")
    add_save_option(parser, "generate")
    args = parser.parse_args()
    results = Rows("generate", args.save)
    out = pathlib.Path(args.out)
    shutil.rmtree(out, ignore_errors=True)
    env = dict(os.environ)
    if not args.warm_cache:
        env["JAXRACE_CACHE_DIR"] = "off"
    if args.cpu_devices is not None:
        env["JAXRACE_CPU_DEVICES"] = str(args.cpu_devices)
    cmd = [sys.executable, "-m", "jaxrace.cli", "generate", "--hours", str(args.hours), "--out", str(out),
           "--races-per-shard", str(args.races_per_shard), "--episode-steps", str(args.episode_steps), "--quiet"]
    t0 = time.perf_counter()
    subprocess.run(cmd, env=env, check=True, stdout=subprocess.DEVNULL)
    seconds = time.perf_counter() - t0
    manifest = json.loads((out / "manifest.json").read_text())
    totals = manifest["totals"]
    size = sum(p.stat().st_size for p in out.iterdir())
    import jax

    results.emit({
        "benchmark": "generate", "hours_requested": args.hours, "seconds": round(seconds, 2),
        "glibc_tunables": env.get("GLIBC_TUNABLES", ""),  # (huge pages: jaxrace._runtime)
        "bytes": size, "samples": totals["samples"], "car_hours": round(totals["car_hours"], 3),
        "car_hours_per_s": round(totals["car_hours"] / seconds, 4), "races": totals["races"],
        "shards": totals["shards"], "devices": manifest["extra"]["devices_per_process"],
        "races_per_shard": args.races_per_shard, "episode_steps": args.episode_steps,
        "cold_cache": not args.warm_cache, "device": jax.devices()[0].platform, "cpu_count": os.cpu_count(),
        "machine": platform.machine()})
    if not args.keep:
        shutil.rmtree(out, ignore_errors=True)


if __name__ == "__main__":
    from jaxrace._runtime import use_huge_pages

    use_huge_pages()  # (starts the program again once; jaxrace._runtime)
    sys.exit(run_program(main))

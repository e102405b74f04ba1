"""Times `jaxrace generate` end to end from a cold start and prints one JSON line.

    python benchmarks/generate.py --hours 60 --out /tmp/jaxrace-60h
    python benchmarks/generate.py --hours 60 --race-races 256 --save
    python benchmarks/generate.py --hours 60 --track lvms --track $TRACKS/Monza.csv --reference --save

Runs the CLI in a fresh process (imports, track and race line, compile,
simulation, compression and writing all included; the install excluded) with
the persistent compilation cache disabled, so the compile counts too. The
folder is deleted first. ``devices``: the devices the command split its
worlds over (JAX's local devices: on a CPU one per core, or ``--cpu-devices
N``, which sets ``JAXRACE_CPU_DEVICES``; ``jaxrace._runtime``).

The row also holds the racing in the dataset, as ``jaxrace inspect`` counts
it (the counts the writer stored, :mod:`jaxrace.data.interactions`): each
interaction's count, per car-hour and per car per 10 laps. With
``--race-races N`` it then runs ``jaxrace race`` on the same track with the
same experts (``--cars`` the dataset's most cars, 5 laps, N races) and adds
its rates (``race_*``) and the dataset's rate over the race command's
(``*_vs_race``): whether the demonstrations hold the racing of full races.

Mixed tracks: ``--track`` repeated (and ``--track-share``, one per track) is
passed to the command as it is; the row's ``tracks`` lists each track's
share, races and car-hours from the manifest, and ``racing`` each track's
counts. ``--reference`` then also times the LVMS-only run of the same hours
and settings, in this process right after (same machine, same conditions),
and reports its seconds and ``time_ratio`` (mixed over LVMS-only). With
``--save`` the rows of a mixed dataset go to ``generate_mixed.jsonl``.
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
    parser.add_argument("--track", action="append", default=None,
                        help="track of the dataset (default lvms); repeat it for a mixed dataset")
    parser.add_argument("--track-share", action="append", type=float, default=None,
                        help="share of the hours of each --track, in the same order (default equal)")
    parser.add_argument("--reference", action="store_true",
                        help="also time the LVMS-only run of the same hours and report time_ratio")
    parser.add_argument("--races-per-shard", type=int, default=512)
    parser.add_argument("--episode-steps", type=int, default=1000)
    parser.add_argument("--episodes-per-start", type=int, default=None,
                        help="races recorded from each start (default: the command's)")
    parser.add_argument("--race-races", type=int, default=0,
                        help="also race N full races of the same experts and compare the rates (0: no)")
    parser.add_argument("--keep", action="store_true", help="keep the dataset folder")
    parser.add_argument("--warm-cache", action="store_true", help="allow the persistent compilation cache")
    parser.add_argument("--cpu-devices", type=int, default=None,
                        help="JAX CPU devices for the command (default: one per core; 1: no split)")
    add_save_option(parser, "generate")
    args = parser.parse_args()
    tracks = args.track or ["lvms"]
    if args.race_races and len(tracks) > 1:
        parser.error("--race-races compares the racing of one track: give one --track")
    # A mixed dataset's rows go to their own results file: the LVMS figures and targets read generate.jsonl.
    results = Rows("generate" if len(tracks) == 1 else "generate_mixed", args.save)
    out = pathlib.Path(args.out)
    env = dict(os.environ)
    if not args.warm_cache:
        env["JAXRACE_CACHE_DIR"] = "off"
    if args.cpu_devices is not None:
        env["JAXRACE_CPU_DEVICES"] = str(args.cpu_devices)
    seconds = _timed_run(args, env, out, tracks, args.track_share)
    manifest = json.loads((out / "manifest.json").read_text())
    totals = manifest["totals"]
    size = sum(p.stat().st_size for p in out.iterdir())
    import jax

    from jaxrace.data import Dataset

    config = manifest["config"]
    row = {
        "benchmark": "generate", "hours_requested": args.hours, "seconds": round(seconds, 2),
        "glibc_tunables": env.get("GLIBC_TUNABLES", ""),  # (huge pages: jaxrace._runtime)
        "bytes": size, "samples": totals["samples"], "car_hours": round(totals["car_hours"], 3),
        "car_hours_per_s": round(totals["car_hours"] / seconds, 4), "races": totals["races"],
        "shards": totals["shards"], "devices": manifest["extra"]["devices_per_process"],
        "races_per_shard": args.races_per_shard, "episode_steps": args.episode_steps,
        "episodes_per_start": config.get("episodes_per_start", 1), "track": config["track"],
        "tracks": manifest["extra"].get("tracks") or [{"track": config["track"], "share": 1.0,
                                                        "races": totals["races"], "car_hours": totals["car_hours"]}],
        "cold_cache": not args.warm_cache, "device": jax.devices()[0].platform, "cpu_count": os.cpu_count(),
        "machine": platform.machine(),
        # the command's own seconds per phase (setup, compile, simulate, write; jaxrace.data.generate);
        # the rest of "seconds" is the process's start-up, imports and the manifest
        "phases_s": manifest["extra"].get("phases_s")}
    summary = Dataset(out).summary()
    row["starts"] = summary["starts"]
    if len(tracks) == 1:
        row.update(_racing(next(iter(summary["interactions"].values()))))
    else:
        row["racing"] = {track: _racing(racing) for track, racing in summary["interactions"].items()}
    if not args.keep:
        shutil.rmtree(out, ignore_errors=True)
    if args.race_races:
        row.update(_race_comparison(env, config["track"], config["max_cars"], args.race_races, row))
    if args.reference:
        ref = out.with_name(out.name + "-reference")
        row["reference_track"] = "lvms"
        row["reference_seconds"] = round(_timed_run(args, env, ref, ["lvms"], None), 2)
        row["time_ratio"] = round(seconds / row["reference_seconds"], 4)
        shutil.rmtree(ref, ignore_errors=True)
    results.emit(row)


def _timed_run(args, env, out: pathlib.Path, tracks, shares) -> float:
    """Seconds of one ``jaxrace generate`` of ``tracks`` into a fresh ``out``, in its own process."""
    shutil.rmtree(out, ignore_errors=True)
    cmd = [sys.executable, "-m", "jaxrace.cli", "generate", "--hours", str(args.hours), "--out", str(out),
           "--races-per-shard", str(args.races_per_shard), "--episode-steps", str(args.episode_steps), "--quiet"]
    for track in tracks:
        cmd += ["--track", track]
    for share in shares or ():
        cmd += ["--track-share", str(share)]
    if args.episodes_per_start is not None:
        cmd += ["--episodes-per-start", str(args.episodes_per_start)]
    t0 = time.perf_counter()
    subprocess.run(cmd, env=env, check=True, stdout=subprocess.DEVNULL)
    return time.perf_counter() - t0


def _racing(racing: dict) -> dict:
    """One track's racing as ``jaxrace inspect`` counts it: laps, counts, rates and shares, flat."""
    row = {"laps": racing["laps"]}
    for key, value in racing.items():
        if isinstance(value, dict):
            row[key] = value["count"]
            row[f"{key}_per_car_hour"] = value["per_car_hour"]
            row[f"{key}_per_car_per_10_laps"] = value["per_car_per_10_laps"]
        elif key.endswith("_share"):
            row[key] = value
    return row


RACE_COUNTS = ("overtakes", "overtake_attempts", "drafts", "defends", "yields", "contacts")


def _race_comparison(env, track: str, cars: int, races: int, row: dict) -> dict:
    """``jaxrace race`` with the same experts on the same track: its rates and the dataset's over them."""
    cmd = [sys.executable, "-m", "jaxrace.cli", "race", "--track", track, "--cars", str(cars), "--laps", "5",
           "--races", str(races), "--json"]
    race = json.loads(subprocess.run(cmd, env=env, check=True, capture_output=True, text=True).stdout)
    hours, laps = race["car_hours"], race["laps_completed"]
    out = {"race_command": " ".join(["jaxrace"] + cmd[3:]), "race_car_hours": hours, "race_laps": laps}
    for key in RACE_COUNTS:
        per_hour = race[key] / hours if hours else None
        per_10 = 10 * race[key] / laps if laps else None
        out[f"race_{key}_per_car_hour"] = None if per_hour is None else round(per_hour, 3)
        out[f"race_{key}_per_car_per_10_laps"] = None if per_10 is None else round(per_10, 3)
        for unit in ("per_car_hour", "per_car_per_10_laps"):
            mine, theirs = row.get(f"{key}_{unit}"), out[f"race_{key}_{unit}"]
            out[f"{key}_{unit}_vs_race"] = round(mine / theirs, 3) if mine is not None and theirs else None
    return out


if __name__ == "__main__":
    from jaxrace._runtime import use_huge_pages

    use_huge_pages()  # (starts the program again once; jaxrace._runtime)
    sys.exit(run_program(main))

"""Solo laps on every road course: the expert and the forward controller alone; one JSON line per track and driver.

    python benchmarks/tracks.py                          # the 25 TUMFTM tracks and procedural:0-4
    python benchmarks/tracks.py --tracks Monza,procedural:1 --drivers forward
    python benchmarks/tracks.py --save                   # append to benchmarks/results/tracks.jsonl

Each row is ``jaxrace race --cars 1 --start solo`` (``--races`` races of
``--laps`` laps, each car starting at a random point of the race line) on one
track: the laps completed of those asked, the spins, the time touching a
wall, the mean distance from the race line, the mean lap against the race
line's own lap-time estimate, and whether the row meets issue 33's bars
(expert: every lap, no spin, no wall, tracking error <= 0.3 m, mean lap
within 3 % of the estimate; forward controller: every lap, no spin).

The TUMFTM track files are third-party data kept outside the repository:
``$JAXRACE_TRACKS_DIR/tracks/*.csv``, by default ``../shared/tracks`` beside
the checkout (as the tests find them). ``--tracks`` takes a comma-separated
list of names (a TUMFTM file's stem such as ``Monza``, ``procedural:<seed>``,
``lvms``) or track file paths. A track that does not load is a row with its
error, not a stopped run.
"""

from __future__ import annotations

import argparse
import math
import os
import pathlib
import sys
import time

from jaxrace.results import Rows, add_save_option, run_program

REPO_ROOT = pathlib.Path(__file__).resolve().parents[1]
DEFAULT_TRACKS_DIR = REPO_ROOT.parent / "shared" / "tracks"
PROCEDURAL = tuple(f"procedural:{k}" for k in range(5))
CROSSOVER_TRACKS = ("Suzuka",)  # figures of eight with a bridge (declared, as --allow-crossover does)
DRIVERS = ("expert", "forward")
# Issue 33's bars for a solo row.
MAX_TRACKING_ERROR_M = 0.3
MAX_LAP_EXCESS_PCT = 3.0


def tracks_dir() -> pathlib.Path:
    return pathlib.Path(os.environ.get("JAXRACE_TRACKS_DIR", DEFAULT_TRACKS_DIR)) / "tracks"


def default_tracks() -> list[str]:
    folder = tracks_dir()
    files = sorted(folder.glob("*.csv")) if folder.is_dir() else []
    if not files:
        print(f"tracks.py: no TUMFTM tracks at {folder} (set JAXRACE_TRACKS_DIR); running the procedural ones",
              file=sys.stderr)
    return [str(f) for f in files] + list(PROCEDURAL)


def resolve(name: str) -> str:
    """A track argument: a built-in name, a path, or a TUMFTM stem found in the tracks folder."""
    if name.startswith("procedural:") or name == "lvms" or os.path.exists(name):
        return name
    candidate = tracks_dir() / f"{name}.csv"
    return str(candidate) if candidate.exists() else name


def meets_bars(driver: str, row: dict) -> bool:
    every_lap = row["laps_completed"] >= row["laps_asked"]
    if driver == "forward":
        return bool(every_lap and row["spins"] == 0)
    excess = row["lap_vs_estimate_pct"]
    return bool(every_lap and row["spins"] == 0 and row["off_track_s"] == 0.0
                and row["tracking_error_m"] <= MAX_TRACKING_ERROR_M
                and excess is not None and excess <= MAX_LAP_EXCESS_PCT)


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tracks", default=None,
                        help="comma-separated tracks (default: every TUMFTM track and procedural:0-4)")
    parser.add_argument("--drivers", default=",".join(DRIVERS), help="comma-separated drivers (default %(default)s)")
    parser.add_argument("--races", type=int, default=4)
    parser.add_argument("--laps", type=int, default=2)
    parser.add_argument("--seed", type=int, default=0)
    add_save_option(parser, "tracks")
    args = parser.parse_args()
    results = Rows("tracks", args.save)

    import jax

    from jaxrace._cache import enable_compilation_cache
    from jaxrace.errors import JaxraceError
    from jaxrace.eval.races import run_races
    from jaxrace.race.tracks import race_track

    enable_compilation_cache()
    names = default_tracks() if args.tracks is None else [resolve(t.strip()) for t in args.tracks.split(",") if t]
    drivers = [d.strip() for d in args.drivers.split(",") if d.strip()]
    for name in names:
        stem = pathlib.Path(name).stem if name.endswith(".csv") else name
        try:
            t0 = time.perf_counter()
            track = race_track(name, crossover=stem in CROSSOVER_TRACKS)
            line_s = time.perf_counter() - t0
        except JaxraceError as e:
            results.emit({"benchmark": "tracks", "track": stem, "error": str(e)})
            continue
        estimate = float(track.lap_time_estimate())
        for driver in drivers:
            out, _ = run_races(track, driver=driver, num_races=args.races, num_cars=1, laps=args.laps,
                               start="solo", seed=args.seed)
            lap = out["mean_lap_s"]
            row = {
                "benchmark": "tracks", "track": stem, "driver": driver, "races": args.races, "laps": args.laps,
                "length_m": round(float(track.length), 1),
                "laps_asked": args.races * args.laps, "laps_completed": out["laps_completed"],
                "spins": out["spins"], "off_track_s": out["off_track_s"],
                "tracking_error_m": out["tracking_error_m"], "mean_lap_s": lap if math.isfinite(lap) else None,
                "lap_estimate_s": round(estimate, 3),
                "lap_vs_estimate_pct": round(100.0 * (lap / estimate - 1.0), 2) if math.isfinite(lap) else None,
                "non_finite": out["non_finite"], "seed": args.seed,
                "race_line_s": round(line_s, 1), "wall_s": out["wall_s"], "device": jax.devices()[0].platform,
            }
            row["meets_bars"] = meets_bars(driver, row)
            results.emit(row)
        # Each track compiles its own race programs (its tables are constants
        # of them); dropping them keeps thirty tracks within the host's memory.
        jax.clear_caches()


if __name__ == "__main__":
    sys.exit(run_program(main))

"""Soak test of the expert drivers: many 11-car races with random personalities; one JSON line.

    python benchmarks/race_soak.py                       # 1000 races x 11 cars x 5 laps
    python benchmarks/race_soak.py --races 64 --laps 2   # a quick look

Runs the races in batches of ``--batch`` (rolling starts on ``lvms``, every
car an expert with a freshly drawn personality) and reports the race metrics
of all of them together, plus what the soak is for: the count of non-finite
states (must be 0) and whether any car ever left the track (the largest
excursion of a car's centre beyond the track edges, checked at the end of
every batch, and the time spent touching a wall).
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time

import numpy as np

from jaxrace.results import Rows, add_save_option, run_program


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--races", type=int, default=1000)
    parser.add_argument("--batch", type=int, default=250)
    parser.add_argument("--cars", type=int, default=11)
    parser.add_argument("--laps", type=int, default=5)
    parser.add_argument("--track", default="lvms")
    parser.add_argument("--driver", default="expert")
    parser.add_argument("--seed", type=int, default=0)
    add_save_option(parser, "race_soak")
    args = parser.parse_args()
    results = Rows("race_soak", args.save)

    import jax

    from jaxrace._cache import enable_compilation_cache
    from jaxrace.eval.races import run_races
    from jaxrace.race.tracks import race_track
    from jaxrace.track.frenet import interp_periodic

    enable_compilation_cache()
    track = race_track(args.track)
    t0 = time.perf_counter()
    summaries, excess = [], []
    done = 0
    k = 0
    while done < args.races:
        n = min(args.batch, args.races - done)
        out, (_, state) = run_races(track, driver=args.driver, num_races=n, num_cars=args.cars, laps=args.laps,
                                    seed=args.seed + k)
        s, ey = np.asarray(state.s), np.asarray(state.ey)
        w_left = np.asarray(interp_periodic(track, track.w_left, state.s))
        w_right = np.asarray(interp_periodic(track, track.w_right, state.s))
        excess.append(float(np.max(np.maximum(ey - w_left, -ey - w_right))))
        summaries.append(out)
        done += n
        k += 1
    wall = time.perf_counter() - t0

    def total(key):
        return sum(o[key] for o in summaries)

    car_hours = total("car_hours")
    laps = total("laps_completed")
    contacts = total("contacts")
    results.emit({
        "benchmark": "race_soak", "track": args.track, "driver": args.driver, "races": done, "cars": args.cars,
        "laps": args.laps, "batches": len(summaries), "car_hours": round(car_hours, 3),
        "laps_completed": laps,
        "mean_lap_s": round(float(np.average([o["mean_lap_s"] for o in summaries],
                                             weights=[o["laps_completed"] for o in summaries])), 3),
        "overtakes_per_car_per_10_laps": round(total("overtakes") * 10.0 / max(laps, 1e-9), 3),
        "contacts": contacts, "contacts_caused": total("contacts_caused"),
        "contacts_caused_per_car_hour": round(total("contacts_caused") / max(car_hours, 1e-9), 3),
        "contact_speed_mean_mps": round(sum(o["contact_speed_mean_mps"] * o["contacts"] for o in summaries)
                                        / max(contacts, 1), 3),
        "contact_speed_max_mps": max(o["contact_speed_max_mps"] for o in summaries),
        "drafts": total("drafts"), "overtake_attempts": total("overtake_attempts"), "defends": total("defends"),
        "yields": total("yields"), "avoids": total("avoids"), "spins": total("spins"),
        "off_track_s": round(total("off_track_s"), 3),
        "max_edge_excess_m": round(max(excess), 4), "left_track": bool(max(excess) > 1e-3),
        "non_finite": total("non_finite"),
        "wall_s": round(wall, 1), "device": jax.devices()[0].platform, "cpu_count": os.cpu_count(),
        "machine": platform.machine(),
    })


if __name__ == "__main__":
    from jaxrace._runtime import use_huge_pages

    use_huge_pages()  # (starts the program again once; jaxrace._runtime)
    sys.exit(run_program(main))

"""Closed-loop table: an ego driver in slot 0 against expert opponents on lvms.

Prints one JSON line per row (the ego and the pooled opponents) and a
markdown table. Example (CPU, reduced scale):

    python benchmarks/closed_loop.py --races 8 --laps 5 --ego expert forward
"""

from __future__ import annotations

import argparse
import sys

import jax

from jaxrace._cache import enable_compilation_cache
from jaxrace.drivers import make_driver
from jaxrace.eval.closed_loop import ClosedLoopConfig, markdown_table, report_rows, run_closed_loop
from jaxrace.race.tracks import race_track
from jaxrace.results import Rows, add_save_option, run_program


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--track", default="lvms")
    ap.add_argument("--races", type=int, default=8)
    ap.add_argument("--laps", type=int, default=5)
    ap.add_argument("--cars", type=int, default=11)
    ap.add_argument("--opponents", default="builtin_ai")
    ap.add_argument("--grid-slot", default="mid")
    ap.add_argument("--ego", nargs="+", default=["expert", "forward"], help="registered driver names")
    ap.add_argument("--seed", type=int, default=0)
    add_save_option(ap, "closed_loop")
    args = ap.parse_args(argv)
    results = Rows("closed_loop", args.save)
    enable_compilation_cache()
    track = race_track(args.track)
    slot = int(args.grid_slot) if args.grid_slot.isdigit() else args.grid_slot
    config = ClosedLoopConfig(num_cars=args.cars, laps=args.laps, grid_slot=slot, opponents=args.opponents)
    rows = []
    for name in args.ego:
        result = run_closed_loop(track, make_driver(name, track), num_races=args.races, config=config,
                                 seed=args.seed, latency=True)
        out = report_rows(result, ego_label=name)
        cond = {"ego": name, "track": args.track, "laps": args.laps, "cars": args.cars, "grid_slot": args.grid_slot,
                "steps": result["steps"], "wall_s": round(result["wall_s"], 2),
                "first_chunk_s": round(result["first_chunk_s"], 2), "device": jax.devices()[0].platform}
        results.emit(*({**r, **cond} for r in out))
        rows += out
    print(markdown_table(rows), file=sys.stderr)


if __name__ == "__main__":
    from jaxrace._runtime import use_huge_pages

    use_huge_pages()  # (starts the program again once; jaxrace._runtime)
    sys.exit(run_program(main))

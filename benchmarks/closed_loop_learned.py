"""Closed-loop table of the learned driver: each planner with the forward controller (and RCP) against experts.

Every planner given (a registry planner folder or a TPP run folder), plus the
constant-velocity planner and the forward controller on the race line as
reference rows, drives car slot 0 of a batch of races against ten expert
opponents on lvms (:func:`jaxrace.eval.closed_loop.run_closed_loop`). Prints
one JSON line per row (the ego and the pooled opponents, with the planning
latency: one ``act`` on the whole batch at a planning step, ms) and a
markdown table with the quality bar of the learned driver (at least 99 % of
races finished with no contact it caused, positions gained on average).
Example (CPU, reduced scale):

    python benchmarks/closed_loop_learned.py --races 16 --laps 3 \\
        --planner tpp=/path/to/tpp_run --planner bc=/path/to/bc/planner --rcp /path/to/rcp_policy
"""

from __future__ import annotations

import argparse
import sys
import time

import jax

from jaxrace._cache import enable_compilation_cache
from jaxrace.control.forward import forward_driver
from jaxrace.data.features import FeatureConfig
from jaxrace.errors import JaxraceError
from jaxrace.eval.closed_loop import ClosedLoopConfig, markdown_table, report_rows, run_closed_loop
from jaxrace.models.planner import ConstantVelocity
from jaxrace.policies.learned import load_planner_checkpoint, planner_driver, planner_function, with_plan_settings
from jaxrace.race.tracks import race_track
from jaxrace.results import Rows, add_save_option, run_program


def _planner_arg(text: str) -> tuple[str, str]:
    label, sep, path = text.partition("=")
    if not sep or not label or not path:
        raise argparse.ArgumentTypeError(f"--planner takes LABEL=FOLDER, got {text!r}")
    return label, path


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--track", default="lvms")
    ap.add_argument("--races", type=int, default=16)
    ap.add_argument("--laps", type=int, default=3)
    ap.add_argument("--cars", type=int, default=11)
    ap.add_argument("--opponents", default="builtin_ai")
    ap.add_argument("--grid-slot", default="mid")
    ap.add_argument("--planner", type=_planner_arg, action="append", default=[],
                    help="LABEL=FOLDER, a planner folder or TPP run folder (repeat)")
    ap.add_argument("--rcp", default=None, help="RCP policy folder (default: the forward controller alone)")
    ap.add_argument("--plan-every", type=int, default=10, help="steps between plans (10: 10 Hz)")
    ap.add_argument("--plan-method", choices=("lattice", "ascent"), default=None,
                    help="the TPP's most-likely-path search (default the model's)")
    ap.add_argument("--plan-steps", type=int, default=None,
                    help="Adam steps of the TPP's path search: the ascent's, or the lattice's refinement")
    ap.add_argument("--consistency-weight", type=float, default=None,
                    help="the lattice's consistency prior, nats per m^2 (default the model's; 0: none)")
    ap.add_argument("--speed", default="plan", choices=("plan", "profile"))
    ap.add_argument("--keep-distance", action=argparse.BooleanOptionalAction, default=True,
                    help="the driver's keep-distance layer: cap its acceleration by the experts' following-distance "
                         "rule (default on; --no-keep-distance measures the driver without it)")
    ap.add_argument("--no-references", action="store_true", help="skip the constant-velocity and forward rows")
    ap.add_argument("--seed", type=int, default=0)
    add_save_option(ap, "closed_loop_learned")
    args = ap.parse_args(argv)
    results = Rows("closed_loop_learned", args.save)
    enable_compilation_cache()
    track = race_track(args.track)
    slot = int(args.grid_slot) if args.grid_slot.isdigit() else args.grid_slot
    config = ClosedLoopConfig(num_cars=args.cars, laps=args.laps, grid_slot=slot, opponents=args.opponents)
    egos = []  # (label, driver, planner name)
    features = FeatureConfig()  # of the constant-velocity row: the first planner's, else the defaults
    for i, (label, path) in enumerate(args.planner):
        name, planner = load_planner_checkpoint(path)
        if name == "tpp" and any(v is not None for v in (args.plan_method, args.plan_steps, args.consistency_weight)):
            planner = with_plan_settings(planner, method=args.plan_method, steps=args.plan_steps,
                                         consistency_weight=args.consistency_weight)
        if i == 0:
            features = planner_function(planner)[1]
        egos.append((label, planner_driver(track, planner, rcp_policy=args.rcp, plan_every_steps=args.plan_every,
                                           speed=args.speed, keep_distance=args.keep_distance), name))
    if not args.no_references:
        egos.append(("constant_velocity", planner_driver(track, ConstantVelocity(features), rcp_policy=args.rcp,
                                                         plan_every_steps=args.plan_every, speed=args.speed,
                                                         keep_distance=args.keep_distance),
                     "constant_velocity"))
        egos.append(("forward (race line)", forward_driver(track), "-"))
    if not egos:
        raise JaxraceError("nothing to race: give --planner LABEL=FOLDER or leave out --no-references")

    rows = []
    for label, driver, name in egos:
        t0 = time.perf_counter()
        result = run_closed_loop(track, driver, num_races=args.races, config=config, seed=args.seed, latency=True)
        out = report_rows(result, ego_label=label)
        cond = {"ego": label, "planner": name, "plan_method": args.plan_method, "plan_steps": args.plan_steps,
                "consistency_weight": args.consistency_weight, "track": args.track, "laps": args.laps,
                "cars": args.cars,
                "grid_slot": args.grid_slot, "plan_every_steps": args.plan_every, "speed": args.speed,
                "keep_distance": args.keep_distance, "rcp": args.rcp, "steps": result["steps"],
                "wall_s": round(result["wall_s"], 2),
                "first_chunk_s": round(result["first_chunk_s"], 2), "total_s": round(time.perf_counter() - t0, 2),
                "device": jax.devices()[0].platform}
        results.emit(*({**r, **cond} for r in out))
        rows += out
    print(markdown_table(rows))
    print("\nquality bar (learned driver): clean_finish_rate >= 0.99 (finished, no contact caused) and "
          "position_change > 0 (places gained on average)")
    for r in rows:
        if "quality_bar_met" in r:
            print(f"- {r['driver']}: clean finishes {r['clean_finish_rate']:.1%} (bar 99%), position change "
                  f"{r['position_change']:+.2f} (bar > 0): {'met' if r['quality_bar_met'] else 'not met'}")
    sys.stdout.flush()


if __name__ == "__main__":
    from jaxrace._runtime import use_huge_pages

    use_huge_pages()  # (starts the program again once; jaxrace._runtime)
    sys.exit(run_program(main))

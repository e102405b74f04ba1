"""The ``jaxrace`` command.

Subcommands are registered in :data:`COMMANDS`; each adds its arguments and a
handler that returns an exit code. A user mistake, a
:class:`~jaxrace.errors.JaxraceError` or an argument argparse refuses, prints
one line, ``jaxrace: error: ...``, and exits 2; no traceback, and nothing
written: every argument is checked before any work starts (numbers finite and
in range, seeds within 64 bits, output paths writable: :mod:`jaxrace.paths`),
and sizes that cannot fit the machine are refused before they are allocated
(:mod:`jaxrace.resources`). A message from a configuration names the flag the
user typed, not the field (:data:`CONFIG_FLAGS`). SIGTERM stops a command as
Ctrl-C does (exit 130; a shard being written is finished or removed). The JAX
persistent compilation cache is on unless ``JAXRACE_CACHE_DIR=off``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys

from jaxrace.config import ArgumentParser, run_command
from jaxrace.errors import JaxraceError
from jaxrace.paths import input_folder, made_folder, output_file, output_folder
from jaxrace.results import add_save_option, check_writable, save

SEED_MAX = 2**63 - 1  # seeds are int64 (jax.random.PRNGKey)

# Configuration fields as the user types them, per command: a JaxraceError
# from a configuration names its field ("ClosedLoopConfig.laps must be ...",
# or the bare field), the command's message names the flag instead.
CONFIG_FLAGS: dict[str, dict[str, str]] = {
    "generate": {"GenerateConfig.hours": "--hours", "GenerateConfig.max_cars": "--cars",
                 "GenerateConfig.seed": "--seed", "GenerateConfig.races_per_shard": "--races-per-shard",
                 "GenerateConfig.episode_steps": "--episode-steps", "GenerateConfig.randomize": "--randomize",
                 "GenerateConfig.track": "--track", "GenerateConfig.track_shares": "--track-share",
                 "GenerateConfig.episodes_per_start": "--episodes-per-start"},
    "evaluate rcp": {"LapConfig.num_laps": "--laps", "hours": "--hours", "references": "--reference"},
    "evaluate tables": {"hours": "--hours", "seed": "--seed", "tpp_steps": "--tpp-steps",
                        "baseline_steps": "--baseline-steps", "ablation_steps": "--ablation-steps",
                        "eval_batches": "--eval-batches", "rcp_laps": "--rcp-laps", "tables": "--table",
                        "LapConfig.num_laps": "--rcp-laps", "GenerateConfig.hours": "--hours",
                        "GenerateConfig.seed": "--seed"},
    "evaluate closed-loop": {"ClosedLoopConfig.num_cars": "--cars", "ClosedLoopConfig.laps": "--laps",
                             "ClosedLoopConfig.grid_slot": "--grid-slot", "num_races": "--races"},
}


def _type(name: str, parse):
    """An argparse type: ``parse(text)`` with its ValueError / JaxraceError as argparse's message."""
    def convert(text):
        try:
            return parse(text)
        except ValueError as e:  # (JaxraceError is one)
            raise argparse.ArgumentTypeError(str(e)) from None

    convert.__name__ = name
    return convert


def _finite(text):
    try:
        value = float(text)
    except ValueError:
        raise ValueError(f"expected a number, got {text!r}") from None
    if not math.isfinite(value):
        raise ValueError(f"must be a finite number, got {text!r}")
    return value


# A float flag: a finite number (its range is the library's to check, and its message names the flag).
FINITE = _type("number", _finite)


def integer(low: int | None = None, high: int | None = None):
    """An int flag: a whole number within the bounds given (inclusive)."""
    def parse(text):
        try:
            value = int(text)
        except ValueError:
            raise ValueError(f"expected a whole number, got {text!r}") from None
        if (low is not None and value < low) or (high is not None and value > high):
            what = (f"in {low}..{high}" if low is not None and high is not None
                    else f">= {low}" if low is not None else f"<= {high}")
            raise ValueError(f"must be {what}, got {text!r}")
        return value

    return _type("integer", parse)


SEED = integer(0, SEED_MAX)


def out_file(suffix: str):
    """An output file flag, checked writable before any work (:func:`jaxrace.paths.output_file`)."""
    return _type("path", lambda text: str(output_file(text, suffix=suffix)))


OUT_FOLDER = _type("folder", lambda text: str(output_folder(text)))
IN_FOLDER = _type("folder", lambda text: str(input_folder(text)))


def _add_save(parser, name: str) -> None:
    """``--save``: the command's rows also go to ``benchmarks/results/<name>.jsonl`` (:mod:`jaxrace.results`)."""
    add_save_option(parser, name)
    parser.set_defaults(results_name=name)


def _save(args, rows) -> None:
    """Appends the command's rows to its results file when ``--save`` was given (checked in :func:`main`)."""
    if getattr(args, "save", False):
        save(args.results_name, rows, argv=args.command_line)


def _track_files(paths) -> list[str]:
    """The track files named on the command line: files as given, folders as their *.csv files."""
    import pathlib

    files = []
    for text in paths:
        path = pathlib.Path(text)
        if path.is_dir():
            found = sorted(str(f) for f in path.glob("*.csv"))
            if not found:
                raise JaxraceError(f"{text}: no .csv track files in this folder")
            files.extend(found)
        else:
            files.append(text)
    return files


def _cmd_tracks_list(args) -> int:
    import dataclasses

    from jaxrace.race.tracks import race_track

    names = _track_files(args.files) if args.files else ["lvms"] + [f"procedural:{k}" for k in range(args.procedural)]
    rows = []
    for name in names:
        track = race_track(name, crossover=args.allow_crossover)
        rows.append({"name": track.name if args.files else name, "length_m": round(float(track.length), 1),
                     "lap_time_s": round(track.lap_time_estimate(), 2),
                     "direction": "CCW" if track.direction() > 0 else "CW",
                     "max_bank_deg": round(float(abs(track.bank).max()) * 57.29578, 1),
                     "preparation": dataclasses.asdict(track.preparation),
                     "prepared": track.preparation.summary()})
    if args.json:
        print(json.dumps(rows))
        return 0
    print(f"{'track':<16} {'length m':>9} {'lap s':>7} {'dir':>4} {'bank deg':>9}  prepared")
    for r in rows:
        print(f"{r['name']:<16} {r['length_m']:>9.1f} {r['lap_time_s']:>7.2f} {r['direction']:>4} "
              f"{r['max_bank_deg']:>9.1f}  {r['prepared']}")
    if not args.files:
        print("procedural:<seed> gives a road course for any non-negative integer seed; "
              "a path to a TUMFTM or TUM trajectory CSV loads a track file")
    return 0


def _cmd_tracks_show(args) -> int:
    from jaxrace.race.tracks import race_track
    from jaxrace.viz.track_plot import save_track_png

    track = race_track(args.track, crossover=args.allow_crossover)
    path = save_track_png(track, args.out)
    print(f"wrote {path} ({track.name}: {float(track.length):.0f} m, "
          f"race line lap {track.lap_time_estimate():.2f} s)")
    print(f"prepared: {track.preparation.summary()}")
    return 0


def _cmd_tracks_export(args) -> int:
    from jaxrace.race.tracks import race_track
    from jaxrace.track.io import export_track

    track = race_track(args.track, crossover=args.allow_crossover)
    track_path, line_path = export_track(track, args.out)
    print(f"wrote {track_path}")
    if line_path is not None:
        print(f"wrote {line_path}")
    return 0


_CROSSOVER_HELP = "the track file's centre line crosses itself at a bridge (a figure of eight, e.g. Suzuka)"


def _add_tracks(sub):
    p = sub.add_parser("tracks", help="list, draw and export tracks")
    tsub = p.add_subparsers(dest="tracks_cmd", metavar="{list,show,export}", required=True)
    p_list = tsub.add_parser("list", help="tracks with length, lap-time estimate and what their preparation changed")
    p_list.add_argument("files", nargs="*", help="track files or folders of them (default: the built-in tracks)")
    p_list.add_argument("--procedural", type=integer(0, 1000), default=3,
                        help="how many procedural seeds to list (up to 1000)")
    p_list.add_argument("--allow-crossover", action="store_true", help=_CROSSOVER_HELP)
    p_list.add_argument("--json", action="store_true", help="print JSON")
    p_list.set_defaults(func=_cmd_tracks_list)
    p_show = tsub.add_parser("show", help="draw a track to a PNG")
    p_show.add_argument("track", help="lvms, procedural:<seed> or a track CSV file")
    p_show.add_argument("--out", required=True, type=out_file(".png"), help="output .png path")
    p_show.add_argument("--allow-crossover", action="store_true", help=_CROSSOVER_HELP)
    p_show.set_defaults(func=_cmd_tracks_show)
    p_exp = tsub.add_parser("export", help="write a track and its race line as TUMFTM CSV files")
    p_exp.add_argument("track", help="lvms, procedural:<seed> or a track CSV file")
    p_exp.add_argument("--out", required=True, type=OUT_FOLDER, help="output folder")
    p_exp.add_argument("--allow-crossover", action="store_true", help=_CROSSOVER_HELP)
    p_exp.set_defaults(func=_cmd_tracks_export)


def _race_table(out: dict) -> str:
    rows = [
        ("races x cars", f"{out['races']} x {out['cars']}"),
        ("driver / track", f"{out['driver']} / {out['track']}"),
        ("car-hours simulated", f"{out['car_hours']:.3f}"),
        ("laps completed", f"{out['laps_completed']:.0f}"),
        ("mean / best lap (s)", f"{out['mean_lap_s']:.3f} / {out['best_lap_s']:.3f}"),
        ("tracking error to race line (m)", f"{out['tracking_error_m']:.3f}"),
        ("overtakes per car per 10 laps", f"{out['overtakes_per_car_per_10_laps']:.3f}"),
        ("contacts (caused) / car-hour caused", f"{out['contacts']} ({out['contacts_caused']}) / "
                                                f"{out['contacts_caused_per_car_hour']:.2f}"),
        ("contact speed mean / max (m/s)", f"{out['contact_speed_mean_mps']:.2f} / {out['contact_speed_max_mps']:.2f}"),
        ("drafts / overtake attempts / defends / yields / avoids",
         f"{out['drafts']} / {out['overtake_attempts']} / {out['defends']} / {out['yields']} / {out['avoids']}"),
        ("off track (wall contact) s / spins", f"{out['off_track_s']:.2f} / {out['spins']}"),
        ("non-finite states", f"{out['non_finite']}"),
        ("wall clock (s) / car-steps per s", f"{out['wall_s']:.1f} / {out['car_steps_per_s']:.0f}"),
    ]
    width = max(len(k) for k, _ in rows)
    return "\n".join(f"{k:<{width}}  {v}" for k, v in rows)


def _cmd_race(args) -> int:
    from jaxrace.eval.races import run_races
    from jaxrace.race.tracks import race_track

    track = race_track(args.track, crossover=args.allow_crossover)
    out, _ = run_races(track, driver=args.driver, num_races=args.races, num_cars=args.cars, laps=args.laps,
                       start=args.start, seed=args.seed, randomize=args.randomize,
                       progress=not (args.json or args.quiet))
    if args.png:
        _race_picture(track, args, out)
    if args.json:
        print(json.dumps(out, sort_keys=True))
    else:
        print(_race_table(out))
        if args.png:
            print(f"wrote {args.png}")
    _save(args, [out])
    return 0


def _race_picture(track, args, out):
    import jax
    import jax.random as jr

    from jaxrace.drivers.registry import make_driver
    from jaxrace.eval.races import race_steps
    from jaxrace.race.grid import race_batch
    from jaxrace.race.rollout import rollout
    from jaxrace.viz.race_plot import save_race_png

    params, state = race_batch(jr.PRNGKey(args.seed), track, 1, args.cars, args.cars, args.start)
    params = params.replace(vehicle=jax.tree_util.tree_map(lambda a: a[0], params.vehicle), mu_scale=params.mu_scale[0])
    state = jax.tree_util.tree_map(lambda a: a[0], state)
    drv = make_driver(args.driver, track)
    dstate = drv.init(jr.fold_in(jr.PRNGKey(args.seed), 1), params, state)
    steps = min(race_steps(track, args.laps, 0.01), 6000)
    _, rec = jax.jit(lambda p, s, d, k: rollout(p, s, drv, d, k, steps))(params, state, dstate, jr.PRNGKey(2))
    save_race_png(track, rec, args.png, title=f"{track.name}: {args.cars} x {args.driver}, first {steps // 100} s")


def _add_race(sub):
    from jaxrace.drivers.registry import names
    from jaxrace.race.grid import START_KINDS

    p = sub.add_parser("race", help="race batches of cars and print race metrics")
    p.add_argument("--track", default="lvms", help="lvms (default), procedural:<seed> or a track CSV")
    p.add_argument("--allow-crossover", action="store_true", help=_CROSSOVER_HELP)
    p.add_argument("--cars", type=integer(), default=11, help="cars per race (default 11)")
    p.add_argument("--laps", type=integer(), default=5, help="laps to race (default 5)")
    p.add_argument("--races", type=integer(), default=256, help="races run in parallel (default 256)")
    p.add_argument("--driver", default="expert", choices=names(), help="driver for every car (default expert)")
    p.add_argument("--start", default="rolling", choices=START_KINDS, help="race start (default rolling)")
    p.add_argument("--randomize", type=FINITE, default=0.0, help="relative jitter of vehicle parameters, in [0, 1)")
    p.add_argument("--seed", type=SEED, default=0)
    p.add_argument("--png", type=out_file(".png"), help="also save a picture of one race here")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    _add_save(p, "race")
    p.set_defaults(func=_cmd_race)


def _cmd_generate(args) -> int:
    import pathlib

    from jaxrace._runtime import use_cpu_cores

    try:
        use_cpu_cores()  # on a CPU, one JAX device per core, the worlds split between them (jaxrace._runtime)
    except ValueError as e:  # (a bad JAXRACE_CPU_DEVICES)
        raise JaxraceError(str(e)) from None
    from jaxrace.data.generate import GenerateConfig, generate

    tracks = args.track or ["lvms"]
    config = GenerateConfig(hours=args.hours, track=tracks[0] if len(tracks) == 1 else tuple(tracks),
                            track_shares=None if args.track_share is None else tuple(args.track_share),
                            max_cars=args.cars, seed=args.seed,
                            races_per_shard=args.races_per_shard, episode_steps=args.episode_steps,
                            episodes_per_start=args.episodes_per_start, randomize=args.randomize)
    manifest = generate(args.out, config, progress=not args.quiet)
    totals = manifest["totals"]
    print(f"wrote {pathlib.Path(args.out).resolve()}: {totals['shards']} shards, {totals['races']} races, "
          f"{totals['samples']} samples = {totals['car_hours']:.3f} car-hours, {totals['bytes'] / 1e6:.1f} MB "
          f"({manifest['extra']['generation_s']:.1f} s)")
    print(_inspect_text(args.out))
    return 0


def _inspect_text(folder) -> str:
    from jaxrace.data.store import Dataset

    ds = Dataset(folder)
    summary = ds.summary()
    lines = [f"dataset {folder}"]
    for key, value in summary.items():
        if key == "interactions":
            lines += _interaction_lines(value)
        elif key == "tracks":
            lines.append(f"  tracks: {_track_shares(summary)}")
        elif isinstance(value, dict):
            inner = ", ".join(f"{k}: {v}" for k, v in value.items())
            lines.append(f"  {key}: {inner}")
        elif isinstance(value, float):
            lines.append(f"  {key}: {value:.4g}")
        else:
            lines.append(f"  {key}: {value}")
    return "\n".join(lines)


def _track_shares(summary: dict) -> str:
    """Races and car-hours of each track, and its share of the car-hours."""
    total = summary["car_hours"] or 1.0
    parts = []
    for track, races in summary["tracks"].items():
        hours = summary["interactions"].get(track, {}).get("car_hours", 0.0)
        parts.append(f"{track}: {races} races, {hours:.4g} car-hours ({100 * hours / total:.1f} %)")
    return "; ".join(parts)


def _figure(v) -> str:
    """A count or rate for a table: integers whole, other numbers to 4 significant digits, no exponent."""
    if v is None:
        return "-"
    if isinstance(v, int) or abs(v) >= 1000:
        return f"{v:,.0f}"
    return f"{v:.4g}"


def _interaction_lines(per_track: dict) -> list[str]:
    """The racing of each track as a table: counts, per car-hour, per car per 10 laps."""
    lines = []
    for track, row in per_track.items():
        lines.append(f"  racing on {track}: {row['races']} races, {row['car_hours']:.4g} car-hours, "
                     f"{row['laps']} laps")
        lines.append(f"    {'':<18}{'count':>10}{'per car-hour':>14}{'per car per 10 laps':>21}")
        for key, value in row.items():
            if isinstance(value, dict):
                lines.append(f"    {key:<18}{_figure(value['count']):>10}{_figure(value['per_car_hour']):>14}"
                             f"{_figure(value['per_car_per_10_laps']):>21}")
        shares = [f"{key} {row[key]:.3f}" for key in row if key.endswith("_share") and row[key] is not None]
        if shares:
            lines.append(f"    shares of the samples: {', '.join(shares)}")
    return lines


def _cmd_inspect(args) -> int:
    from jaxrace.data.store import Dataset

    ds = Dataset(args.folder)
    verified = ds.verify() if args.verify else None  # checksums, configuration, totals, every race counted again
    if args.json:
        print(json.dumps(ds.summary() | ({"verified": verified} if verified else {}), sort_keys=True, default=str))
    else:
        print(_inspect_text(args.folder))
        if verified:
            print(f"  verified: {verified['shards']} shards read back; checksums, configuration and the totals "
                  f"({verified['races']} races, {verified['samples']} samples) match the manifest")
    return 0


def _add_data(sub):
    p = sub.add_parser("generate", help="generate a demonstration dataset from batched expert races")
    p.add_argument("--hours", type=FINITE, default=0.5,
                   help="car-hours of 100 Hz driving (default 0.5)")
    p.add_argument("--out", default="data/lvms", type=OUT_FOLDER, help="dataset folder (default data/lvms)")
    p.add_argument("--track", action="append", metavar="TRACK",
                   help="lvms (default), procedural:<seed> or a track CSV; repeat it for a mixed dataset "
                        "(--track lvms --track Monza.csv): the hours are split between the tracks and each "
                        "shard holds races of one")
    p.add_argument("--track-share", action="append", type=FINITE, metavar="SHARE",
                   help="share of the hours of each --track, one per --track in the same order (relative "
                        "weights: 0.7 and 0.3, or 7 and 3; default equal shares)")
    p.add_argument("--cars", type=integer(), default=11, help="most cars per race (default 11)")
    p.add_argument("--seed", type=SEED, default=0)
    p.add_argument("--races-per-shard", type=integer(), default=512,
                   help="most races per jitted chunk and shard (default 512; the plan may use fewer)")
    p.add_argument("--episode-steps", type=integer(), default=1000, help="steps per race (100 Hz)")
    p.add_argument("--episodes-per-start", type=integer(), default=16,
                   help="races recorded from each rolling start: the first is the start, each later one "
                        "continues the race under way (default %(default)s; 1: every race a fresh start)")
    p.add_argument("--randomize", type=FINITE, default=0.0, help="relative jitter of vehicle parameters, in [0, 1)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_generate, flags=CONFIG_FLAGS["generate"])
    q = sub.add_parser("inspect", help="summarise a dataset folder")
    q.add_argument("folder", type=IN_FOLDER)
    q.add_argument("--verify", action="store_true",
                   help="read every shard: checksums, the configuration each was made with, the totals, and "
                        "every race's stats counted again from its records")
    q.add_argument("--json", action="store_true")
    q.set_defaults(func=_cmd_inspect)


def _cmd_replay(args) -> int:
    from jaxrace.data.features import track_from_shared
    from jaxrace.data.store import Dataset
    from jaxrace.viz.race_plot import save_race_png
    from jaxrace.viz.replay import write_replay_gif, write_replay_mcap

    if not (args.out or args.png or args.gif):
        raise JaxraceError("give --out RACE.mcap, --png PATH.png and/or --gif PATH.gif")
    ds = Dataset(args.folder)
    if not 0 <= args.race < ds.num_races:
        raise JaxraceError(f"--race must be in 0..{ds.num_races - 1}, got {args.race}")
    race = ds.race(args.race)
    shared = ds.track(args.race)  # (the race's own track: a mixed dataset holds several)
    if args.out:
        if not args.out.endswith(".mcap"):
            raise JaxraceError(f"--out must name a .mcap file, got {args.out!r}")
        print(f"wrote {write_replay_mcap(race, shared, args.out, rate_hz=args.rate)}")
    if args.png:
        from types import SimpleNamespace

        rec = SimpleNamespace(x=race["x"], y=race["y"], active=race["active"].astype(bool),
                              contact=race["contact"])
        save_race_png(track_from_shared(shared), rec, args.png,
                      title=f"{args.folder} race {args.race}: {race['x'].shape[0] / 100:.0f} s, x = contact")
        print(f"wrote {args.png}")
    if args.gif:
        print(f"wrote {write_replay_gif(race, shared, args.gif)}")
    return 0


def _add_replay(sub):
    p = sub.add_parser("replay", help="replay a dataset race as Foxglove MCAP, PNG or GIF")
    p.add_argument("folder", type=IN_FOLDER)
    p.add_argument("--race", type=integer(), default=0)
    p.add_argument("--out", type=out_file(".mcap"), help="Foxglove replay .mcap")
    p.add_argument("--rate", type=FINITE, default=25.0, help="replay rate, Hz, 1 to 100 (default 25)")
    p.add_argument("--png", type=out_file(".png"), help="picture of the race")
    p.add_argument("--gif", type=out_file(".gif"), help="animated GIF of the race")
    p.set_defaults(func=_cmd_replay)


# --- evaluate: closed-loop evaluation tables (sub-commands) -----------------


def _cmd_evaluate_rcp(args) -> int:
    import os

    from jaxrace.control.laps import LapConfig
    from jaxrace.eval.rcp_eval import TableConfig, rcp_table, to_markdown

    checkpoints = None
    if args.checkpoint:
        checkpoints = {}
        for item in args.checkpoint:
            name, sep, path = item.partition("=")
            name, path = (name, path) if sep else ("rcp", item)
            if not name or not os.path.isdir(path):
                raise JaxraceError(f"--checkpoint {item!r}: {path or 'nothing'} is not a policy folder")
            checkpoints[name] = path
    if args.laps < 1:
        raise JaxraceError(f"--laps must be >= 1, got {args.laps}")
    work = args.work or os.path.join("out", "rcp", args.track.replace(":", "_").replace("/", "_"))
    output_folder(work, "--work")
    config = TableConfig(hours=args.hours, seed=args.seed, laps=LapConfig(num_laps=args.laps, seed=args.seed),
                         references=tuple(args.reference) if args.reference else ("raceline", "centerline"))
    log = (lambda *a, **k: print(*a, file=sys.stderr, **k)) if not args.quiet else (lambda *a, **k: None)
    with made_folder(work):  # (removed again if the run stops before it writes anything)
        rows = rcp_table(args.track, work, config, checkpoints=checkpoints, progress=not args.quiet, log=log)
    print(json.dumps(rows, indent=1) if args.json else to_markdown(rows))
    _save(args, rows)
    log(f"saved {os.path.join(work, 'rcp_table.json')} and .md")
    return 0


def _add_evaluate(sub) -> None:
    p = sub.add_parser("evaluate", help="closed-loop evaluation tables")
    esub = p.add_subparsers(dest="table", metavar="TABLE", required=True)
    r = esub.add_parser("rcp", help="tracking error and lap time of the forward controller, the residual "
                                    "policy (supervised, fine-tuned) and learned Q/R (Table II)")
    r.add_argument("--track", default="lvms", help="lvms (default), procedural:<seed> or a track CSV")
    r.add_argument("--work", type=OUT_FOLDER, help="work folder for data, runs and the table (default out/rcp/<track>)")
    r.add_argument("--checkpoint", action="append", metavar="[NAME=]FOLDER",
                   help="evaluate this policy folder instead of training (repeatable; default name rcp)")
    r.add_argument("--reference", action="append", choices=("raceline", "centerline"),
                   help="reference(s) to track (default both)")
    r.add_argument("--laps", type=integer(), default=8, help="laps per controller and reference (default 8)")
    r.add_argument("--hours", type=FINITE, default=0.3,
                   help="car-hours of demonstrations generated (default 0.3)")
    r.add_argument("--seed", type=SEED, default=0)
    r.add_argument("--json", action="store_true", help="print the rows as JSON instead of markdown")
    r.add_argument("--quiet", action="store_true", help="no progress output")
    _add_save(r, "rcp_table")
    r.set_defaults(func=_cmd_evaluate_rcp, flags=CONFIG_FLAGS["evaluate rcp"])

    t = esub.add_parser("tables", help="the original study's Tables I-III from a dataset and trained models "
                                       "(makes what is missing under --work)")
    t.add_argument("--work", default=os.path.join("out", "tables"), type=OUT_FOLDER,
                   help="work folder (default out/tables)")
    t.add_argument("--data", type=IN_FOLDER, help="dataset folder (default: generate --hours into WORK/data)")
    t.add_argument("--preset", choices=("cpu", "full"), default="cpu",
                   help="cpu: reduced models and steps (default); full: the paper's sizes, for a GPU")
    t.add_argument("--hours", type=FINITE, default=2.0,
                   help="car-hours generated when --data is not given")
    t.add_argument("--table", type=integer(), action="append", choices=(1, 2, 3), help="make only these (repeatable)")
    t.add_argument("--tpp-steps", type=integer(), default=0, help="TPP steps (0: the preset's)")
    t.add_argument("--baseline-steps", type=integer(), default=0, help="steps of each baseline (0: the preset's)")
    t.add_argument("--ablation-steps", type=integer(), default=0,
                   help="steps of each ablation TPP (0: half the TPP's)")
    t.add_argument("--eval-batches", type=integer(), default=8,
                   help="evaluation batches per scene and model (0: all)")
    t.add_argument("--rcp-laps", type=integer(), default=8, help="laps per controller and reference in Table II")
    t.add_argument("--seed", type=SEED, default=0)
    t.add_argument("--json", action="store_true", help="print the result as JSON instead of markdown")
    t.add_argument("--quiet", action="store_true", help="no progress output")
    t.add_argument("--png", action="store_true",
                   help="also draw Table I and the training curves to WORK/table1.png and WORK/training_curves.png")
    _add_save(t, "tables")
    t.set_defaults(func=_cmd_evaluate_tables, flags=CONFIG_FLAGS["evaluate tables"])
    c = esub.add_parser("closed-loop", help="an ego driver racing ten expert opponents: positions, overtakes, "
                                            "contacts, off-track time, courtesy")
    c.add_argument("--track", default="lvms")
    c.add_argument("--ego", default="expert", help="registered driver of the ego (default expert); see "
                                                   "`jaxrace race --help` for names")
    c.add_argument("--ego-option", action="append", default=[], metavar="KEY=VALUE",
                   help="option of the ego driver (repeatable), e.g. checkpoint=DIR")
    c.add_argument("--races", type=integer(), default=16)
    c.add_argument("--laps", type=integer(), default=5)
    c.add_argument("--cars", type=integer(), default=11, help="cars per race, the ego included (default 11)")
    c.add_argument("--grid-slot", default="mid", help="mid (default), random, front, back or a number")
    c.add_argument("--seed", type=SEED, default=0)
    c.add_argument("--json", action="store_true", help="print JSON lines instead of markdown")
    c.add_argument("--quiet", action="store_true", help="no progress bar")
    c.add_argument("--png", type=out_file(".png"), help="also draw the results per driver to this .png file")
    _add_save(c, "closed_loop")
    c.set_defaults(func=_cmd_evaluate_closed_loop, flags=CONFIG_FLAGS["evaluate closed-loop"])


def _cmd_evaluate_tables(args) -> int:
    from jaxrace.eval.tables import TablesConfig, make_tables, to_markdown, training_curves

    if args.save:  # (the training curves go to their own results file)
        check_writable("training_curves")
    cfg = TablesConfig(preset=args.preset, hours=args.hours, seed=args.seed, tpp_steps=args.tpp_steps,
                       baseline_steps=args.baseline_steps, ablation_steps=args.ablation_steps,
                       eval_batches=args.eval_batches, rcp_laps=args.rcp_laps,
                       tables=tuple(sorted(set(args.table))) if args.table else (1, 2, 3))
    log = (lambda *a, **k: None) if args.quiet else (lambda *a, **k: print(*a, file=sys.stderr, **k))
    result = make_tables(args.work, cfg, data_dir=args.data, progress=not args.quiet, log=log)
    print(json.dumps(result, indent=1, default=str) if args.json else to_markdown(result))
    rows, curves = _tables_rows(result), training_curves(args.work, args.preset)
    _save(args, rows)
    if args.save and curves:
        save("training_curves", curves, argv=args.command_line)
    log(f"saved {os.path.join(args.work, 'tables.json')} and tables.md ({result['seconds']:.0f} s)")
    if args.png:
        from jaxrace.viz import results_plots as P

        for name, data, plot in (("table1", P.table1_data(rows), P.plot_table1),
                                 ("training_curves", P.training_curves_data(curves), P.plot_training_curves)):
            if data is not None:
                log(f"wrote {plot(data, os.path.join(args.work, name + '.png'))}")
    return 0


def _tables_rows(result: dict) -> list[dict]:
    """One results row per table row: its table, the preset, the dataset's identity and the run's seconds."""
    ident = {"preset": result["config"]["preset"], "hours": result["config"]["hours"],
             "dataset_sha256": result["dataset"]["manifest_sha256"], "dataset_races": result["dataset"]["races"],
             "seconds": result["seconds"]}
    return [{"table": name, **row, **ident} for name in ("table1", "table2", "table3") for row in result.get(name, ())]


def _cmd_evaluate_closed_loop(args) -> int:
    from jaxrace.drivers.registry import make_driver, parse_options
    from jaxrace.eval.closed_loop import ClosedLoopConfig, json_rows, markdown_table, report_rows, run_closed_loop
    from jaxrace.progress import bar as progress_bar
    from jaxrace.race.tracks import race_track

    options = parse_options(args.ego, args.ego_option, "--ego-option")
    if args.races < 1:
        raise JaxraceError(f"--races must be >= 1, got {args.races}")
    slot = int(args.grid_slot) if args.grid_slot.isdigit() else args.grid_slot
    config = ClosedLoopConfig(num_cars=args.cars, laps=args.laps, grid_slot=slot)
    track = race_track(args.track)
    ego = make_driver(args.ego, track, **options)
    with progress_bar(1, "racing", enabled=not args.quiet, unit="chunk") as bar:
        def moved(done, total):  # (between jitted chunks)
            bar.total = total
            bar.update(done - bar.n)

        result = run_closed_loop(track, ego, num_races=args.races, config=config, seed=args.seed, latency=True,
                                 progress=moved)
    rows = report_rows(result, ego_label=args.ego)
    # (the ego's name on every row: the pooled opponents' row says whose race it was)
    context = {"ego": args.ego, "ego_options": " ".join(args.ego_option) or "-", "track": track.name,
               "races": args.races, "laps": args.laps, "cars": args.cars}
    print(json_rows(rows, **context) if args.json else markdown_table(rows))
    _save(args, [{**r, **context} for r in rows])
    if args.png:
        from jaxrace.viz import results_plots as P

        path = P.plot_closed_loop(P.closed_loop_data([{**r, **context} for r in rows]), args.png)
        print(f"wrote {path}", file=sys.stderr)
    return 0


# --- end of evaluate ---------------------------------------------------------


COMMANDS = [_add_tracks, _add_race, _add_data, _add_replay, _add_evaluate]


def build_parser() -> argparse.ArgumentParser:
    from jaxrace import __version__

    parser = ArgumentParser(
        prog="jaxrace",
        description="JAX-accelerated batched racing simulator, demonstrations and learned racing policies.")
    parser.add_argument("--version", action="version", version=f"jaxrace {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for add in COMMANDS:
        add(sub)
    return parser


def main(argv=None) -> int:
    if argv is None:  # the program itself, not a call from Python: huge pages for XLA's buffers
        from jaxrace._runtime import use_huge_pages

        use_huge_pages()  # (starts the program again once where it helps)
    command_line = ["jaxrace", *(sys.argv[1:] if argv is None else argv)]

    def run(args) -> int:
        from jaxrace._cache import enable_compilation_cache

        args.command_line = command_line
        if getattr(args, "save", False):  # (a broken results folder fails now, not after the work)
            check_writable(args.results_name)
        enable_compilation_cache()
        return args.func(args)

    return run_command(build_parser(), run, argv)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())

"""The ``jaxrace`` command.

Subcommands are registered in :data:`COMMANDS`; each adds its arguments and a
handler that returns an exit code. A :class:`~jaxrace.errors.JaxraceError`
(a user mistake) prints one line, ``jaxrace: error: ...``, and exits 2; no
traceback. The JAX persistent compilation cache is on unless
``JAXRACE_CACHE_DIR=off``.
"""

from __future__ import annotations

import argparse
import json
import sys

from jaxrace.errors import JaxraceError


def _cmd_tracks_list(args) -> int:
    from jaxrace.track.builtin import builtin_track

    names = ["lvms"] + [f"procedural:{k}" for k in range(args.procedural)]
    rows = []
    for name in names:
        track = builtin_track(name)
        rows.append({"name": name, "length_m": round(float(track.length), 1),
                     "lap_time_s": round(track.lap_time_estimate(), 2),
                     "direction": "CCW" if track.direction() > 0 else "CW",
                     "max_bank_deg": round(float(abs(track.bank).max()) * 57.29578, 1)})
    if args.json:
        print(json.dumps(rows))
        return 0
    print(f"{'track':<16} {'length m':>9} {'lap s':>7} {'dir':>4} {'bank deg':>9}")
    for r in rows:
        print(f"{r['name']:<16} {r['length_m']:>9.1f} {r['lap_time_s']:>7.2f} {r['direction']:>4} "
              f"{r['max_bank_deg']:>9.1f}")
    print("procedural:<seed> gives a road course for any non-negative integer seed; "
          "a path to a TUMFTM or TUM trajectory CSV loads a track file")
    return 0


def _cmd_tracks_show(args) -> int:
    from jaxrace.track.io import get_track
    from jaxrace.viz.track_plot import save_track_png

    if not args.out.lower().endswith(".png"):
        raise JaxraceError(f"--out must name a .png file, got {args.out!r}")
    track = get_track(args.track)
    path = save_track_png(track, args.out)
    print(f"wrote {path} ({track.name}: {float(track.length):.0f} m, "
          f"race line lap {track.lap_time_estimate():.2f} s)")
    return 0


def _cmd_tracks_export(args) -> int:
    from jaxrace.track.io import export_track, get_track

    track = get_track(args.track)
    track_path, line_path = export_track(track, args.out)
    print(f"wrote {track_path}")
    if line_path is not None:
        print(f"wrote {line_path}")
    return 0


def _add_tracks(sub):
    p = sub.add_parser("tracks", help="list, draw and export tracks")
    tsub = p.add_subparsers(dest="tracks_cmd", metavar="{list,show,export}", required=True)
    p_list = tsub.add_parser("list", help="built-in tracks with length and lap-time estimate")
    p_list.add_argument("--procedural", type=int, default=3, help="how many procedural seeds to list")
    p_list.add_argument("--json", action="store_true", help="print JSON")
    p_list.set_defaults(func=_cmd_tracks_list)
    p_show = tsub.add_parser("show", help="draw a track to a PNG")
    p_show.add_argument("track", help="lvms, procedural:<seed> or a track CSV file")
    p_show.add_argument("--out", required=True, help="output .png path")
    p_show.set_defaults(func=_cmd_tracks_show)
    p_exp = tsub.add_parser("export", help="write a track and its race line as TUMFTM CSV files")
    p_exp.add_argument("track", help="lvms, procedural:<seed> or a track CSV file")
    p_exp.add_argument("--out", required=True, help="output folder")
    p_exp.set_defaults(func=_cmd_tracks_export)


COMMANDS = [_add_tracks]


def build_parser() -> argparse.ArgumentParser:
    from jaxrace import __version__

    parser = argparse.ArgumentParser(
        prog="jaxrace",
        description="JAX-accelerated batched racing simulator, demonstrations and learned racing policies.")
    parser.add_argument("--version", action="version", version=f"jaxrace {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for add in COMMANDS:
        add(sub)
    return parser



def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    from jaxrace._cache import enable_compilation_cache

    try:
        enable_compilation_cache()
        return int(args.func(args) or 0)
    except JaxraceError as exc:
        print(f"jaxrace: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("jaxrace: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())

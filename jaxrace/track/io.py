"""Track files: loaders for the TUMFTM formats and an exporter.

Two formats are read:

* TUMFTM racetrack-database CSV: header ``# x_m,y_m,w_tr_right_m,w_tr_left_m``,
  comma separated, one point per row in driving order, the loop closing from
  the last row to the first. (x, y) is the centre line; the widths run along
  the normal to the right / left edge.
* TUM trajectory ("LTPL") CSV: ``;`` separated with ``#`` comment lines, the
  last one naming the columns (``x_ref_m; y_ref_m; width_right_m;
  width_left_m; x_normvec_m; y_normvec_m; alpha_m; ...; banking_rad; ...``),
  the last row repeating the first. The unit normal points right; the
  geometric centre line is ref + n (w_right - w_left) / 2 and each half width
  is (w_right + w_left) / 2. TUM's banking is negative in a banked turn; its
  magnitude is the angle, and jaxrace's sign (> 0 with the left side low)
  follows from the track's direction.

Both go through :func:`~jaxrace.track.track.make_track`, which checks,
smooths and clips the outline (:mod:`jaxrace.track.prepare`); its keywords
(``crossover=True`` for a figure of eight with a bridge, ``smoothing_m``,
``spacing``) pass through every loader. The loaders build geometry only;
:func:`jaxrace.race.tracks.race_track` adds a car's race line.

:func:`export_track` writes a track back in the racetrack-database format and
its race line as ``racelines/<name>.csv`` (``# x_m,y_m`` plus the speed
profile in extra columns), so other tools can use them.
"""

from __future__ import annotations

import os
import pathlib

import numpy as np

from jaxrace.errors import JaxraceError
from jaxrace.paths import atomic_file
from jaxrace.track.builtin import BUILTIN, PROCEDURAL_PREFIX, builtin_track
from jaxrace.track.track import Track, make_track

TUMFTM_COLUMNS = ("x_m", "y_m", "w_tr_right_m", "w_tr_left_m")
LTPL_REQUIRED = ("x_ref_m", "y_ref_m", "width_right_m", "width_left_m", "x_normvec_m", "y_normvec_m")


def _read_lines(path: pathlib.Path) -> list[str]:
    if not path.exists():
        raise JaxraceError(f"{path}: no such track file")
    if not path.is_file():
        raise JaxraceError(f"{path}: not a file")
    try:
        return path.read_text(encoding="utf-8").splitlines()
    except UnicodeDecodeError as exc:
        raise JaxraceError(f"{path}: not a text track file ({exc.reason} at byte {exc.start})") from None


def _parse_rows(path, lines, sep, first_line, ncols):
    rows = []
    for lineno, line in enumerate(lines, start=1):
        text = line.strip()
        if lineno < first_line or not text or text.startswith("#"):
            continue
        parts = [p.strip() for p in text.split(sep)]
        if len(parts) != ncols:
            raise JaxraceError(f"{path}:{lineno}: expected {ncols} values separated by {sep!r}, "
                               f"got {len(parts)}")
        try:
            values = [float(p) for p in parts]
        except ValueError:
            bad = next(p for p in parts if not _is_float(p))
            raise JaxraceError(f"{path}:{lineno}: {bad!r} is not a number") from None
        if not all(np.isfinite(values)):
            raise JaxraceError(f"{path}:{lineno}: non-finite value in {text!r}")
        rows.append((lineno, values))
    return rows


def _is_float(text):
    try:
        float(text)
        return True
    except ValueError:
        return False


def _check_widths(path, rows, columns, names):
    for lineno, values in rows:
        for c, name in zip(columns, names):
            if values[c] <= 0:
                raise JaxraceError(f"{path}:{lineno}: {name} = {values[c]:g} m; widths must be > 0")


def load_tumftm_csv(path, *, name: str | None = None, **kwargs) -> Track:
    """Loads a TUMFTM racetrack-database track file."""
    path = pathlib.Path(path)
    lines = _read_lines(path)
    header = next((ln for ln in lines if ln.strip()), "")
    cols = tuple(c.strip() for c in header.lstrip("#").split(","))
    if not header.strip().startswith("#") or cols != TUMFTM_COLUMNS:
        raise JaxraceError(f"{path}:1: expected the header '# {','.join(TUMFTM_COLUMNS)}', "
                           f"got {header.strip()!r}")
    rows = _parse_rows(path, lines, ",", 2, 4)
    _check_widths(path, rows, (2, 3), ("w_tr_right_m", "w_tr_left_m"))
    if len(rows) < 8:
        raise JaxraceError(f"{path}: a closed track needs at least 8 points, got {len(rows)}")
    data = np.array([v for _, v in rows], np.float64)
    if np.allclose(data[0, :2], data[-1, :2]):
        data = data[:-1]
    return make_track(data[:, :2], data[:, 3], data[:, 2], None, name=name or path.stem,
                      source=str(path), **kwargs)


def load_tum_trajectory(path, *, name: str | None = None, **kwargs) -> Track:
    """Loads a TUM trajectory (LTPL) CSV, with banking."""
    path = pathlib.Path(path)
    lines = _read_lines(path)
    header_idx = None
    for i, line in enumerate(lines):
        if not line.strip().startswith("#"):
            break
        header_idx = i
    if header_idx is None:
        raise JaxraceError(f"{path}:1: expected '#' comment lines naming the ';'-separated columns")
    cols = [c.strip() for c in lines[header_idx].lstrip("#").split(";")]
    missing = [c for c in LTPL_REQUIRED if c not in cols]
    if missing:
        raise JaxraceError(f"{path}:{header_idx + 1}: missing column(s) {', '.join(missing)} in the "
                           "TUM trajectory header")
    rows = _parse_rows(path, lines, ";", header_idx + 2, len(cols))
    idx = {c: cols.index(c) for c in cols}
    _check_widths(path, rows, (idx["width_right_m"], idx["width_left_m"]), ("width_right_m", "width_left_m"))
    if len(rows) < 8:
        raise JaxraceError(f"{path}: a closed track needs at least 8 points, got {len(rows)}")
    data = np.array([v for _, v in rows], np.float64)
    if np.allclose(data[0, [idx["x_ref_m"], idx["y_ref_m"]]], data[-1, [idx["x_ref_m"], idx["y_ref_m"]]]):
        data = data[:-1]
    ref = data[:, [idx["x_ref_m"], idx["y_ref_m"]]]
    normal = data[:, [idx["x_normvec_m"], idx["y_normvec_m"]]]
    w_r, w_l = data[:, idx["width_right_m"]], data[:, idx["width_left_m"]]
    centre = ref + normal * ((w_r - w_l) / 2)[:, None]
    half = (w_r + w_l) / 2
    bank = None
    if "banking_rad" in idx:
        area = 0.5 * np.sum(centre[:, 0] * np.roll(centre[:, 1], -1) - np.roll(centre[:, 0], -1) * centre[:, 1])
        bank = np.abs(data[:, idx["banking_rad"]]) * (1.0 if area > 0 else -1.0)
    return make_track(centre, half, half.copy(), bank, name=name or path.stem, source=str(path),
                      **kwargs)


def load_track_file(path, **kwargs) -> Track:
    """Loads a track file of either format, chosen by its first line."""
    path = pathlib.Path(path)
    lines = _read_lines(path)
    first = next((ln for ln in lines if ln.strip()), "")
    if ";" in first or (first.startswith("#") and "x_m" not in first):
        return load_tum_trajectory(path, **kwargs)
    return load_tumftm_csv(path, **kwargs)


def get_track(name_or_path: str, **kwargs) -> Track:
    """A built-in track by name, or a track file by path (its geometry, without a race line;
    ``kwargs`` go to the file loaders)."""
    text = str(name_or_path)
    if text in BUILTIN or text.startswith(PROCEDURAL_PREFIX):
        return builtin_track(text)
    if os.sep in text or text.endswith(".csv") or pathlib.Path(text).exists():
        return load_track_file(text, **kwargs)
    return builtin_track(text)


def _atomic_write(path: pathlib.Path, text: str):
    with atomic_file(path) as tmp:
        tmp.write_text(text, encoding="utf-8")


def export_track(track: Track, out_dir) -> tuple[pathlib.Path, pathlib.Path | None]:
    """Writes ``<name>.csv`` (racetrack-database format) and ``racelines/<name>.csv``.

    Returns:
      (track file, race line file or None when the track has no race line).
    """
    out = pathlib.Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    safe = track.name.replace(":", "_").replace(os.sep, "_")
    xy = np.asarray(track.xy, np.float64)
    rows = [f"# {','.join(TUMFTM_COLUMNS)}"]
    for (x, y), wr, wl in zip(xy, np.asarray(track.w_right), np.asarray(track.w_left)):
        rows.append(f"{x:.6f},{y:.6f},{wr:.4f},{wl:.4f}")
    track_path = out / f"{safe}.csv"
    _atomic_write(track_path, "\n".join(rows) + "\n")
    if not track.has_raceline:
        return track_path, None
    (out / "racelines").mkdir(exist_ok=True)
    rl = np.asarray(track.raceline_xy(), np.float64)
    seg = np.linalg.norm(np.diff(rl, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    rows = ["# x_m,y_m,s_m,vx_mps,ax_mps2"]
    for (x, y), si, v, a in zip(rl, s, np.asarray(track.raceline_v), np.asarray(track.raceline_ax)):
        rows.append(f"{x:.6f},{y:.6f},{si:.3f},{v:.4f},{a:.4f}")
    line_path = out / "racelines" / f"{safe}.csv"
    _atomic_write(line_path, "\n".join(rows) + "\n")
    return track_path, line_path

"""Tracks ready to race: a track's geometry with the race line and speed profile of a car.

The track layer builds geometry only (:func:`jaxrace.track.make_track`, the
built-in tracks and the file loaders); the race line depends on the car
(its half width and its g-g-v envelope,
:func:`jaxrace.vehicle.params.ggv_from_vehicle`), so it is composed here,
where both are known:

    track = race_track("lvms")              # built-in, AV-21 race line (computed once per process)
    track = race_track("path/to/Monza.csv")  # a track file
    track = race_track(make_track(xy, wl, wr), vehicle=my_car)
"""

from __future__ import annotations

import functools
import os

import numpy as np

from jaxrace.errors import JaxraceError
from jaxrace.track.builtin import BUILTIN, PROCEDURAL_PREFIX
from jaxrace.track.io import get_track
from jaxrace.track.lines import PROFILE_GRIP_MARGIN, RACELINE_MARGIN_M, with_raceline
from jaxrace.track.track import Track
from jaxrace.vehicle.params import VehicleParams, av21, ggv_from_vehicle


def profile_limits(vehicle: VehicleParams | None = None):
    """The g-g-v limits a tracked speed profile is planned on: the car's, less ``PROFILE_GRIP_MARGIN``."""
    return ggv_from_vehicle(vehicle)._replace(grip_margin=PROFILE_GRIP_MARGIN)


def _with_raceline(track: Track, vehicle: VehicleParams, margin: float) -> Track:
    return with_raceline(track, profile_limits(vehicle), float(np.asarray(vehicle.width)) / 2, margin)


@functools.lru_cache(maxsize=16)
def _builtin_race_track(name: str) -> Track:
    return _with_raceline(get_track(name), av21(), RACELINE_MARGIN_M)


def race_track(track: Track | str | os.PathLike, vehicle: VehicleParams | None = None, *,
               margin: float = RACELINE_MARGIN_M, **load_options) -> Track:
    """A track with the minimum-curvature race line and speed profile of ``vehicle``.

    Args:
      track: a :class:`~jaxrace.track.track.Track`, a built-in name
        (``lvms``, ``procedural:<seed>``) or a track file
        (:func:`jaxrace.track.io.get_track`).
      vehicle: the car the line is for (AV-21 defaults).
      margin: kept between the car's side and each edge, m.
      load_options: passed to the file loader (``name``, ``spacing``,
        ``crossover``, ``smoothing_m``).

    Returns:
      the track with ``raceline_ey``, ``raceline_v`` and ``raceline_ax``.
      A built-in track with the default car and margin is computed once per
      process.

    Raises:
      JaxraceError: an unknown name, or a track file that does not load.
    """
    if isinstance(track, Track):
        return _with_raceline(track, av21() if vehicle is None else vehicle, margin)
    text = os.fspath(track)
    builtin = text in BUILTIN or text.startswith(PROCEDURAL_PREFIX)
    if builtin and vehicle is None and margin == RACELINE_MARGIN_M:  # (the loader options concern files only)
        return _builtin_race_track(get_track(text).name)
    return _with_raceline(get_track(text, **load_options), av21() if vehicle is None else vehicle, margin)


def require_raceline(track: Track) -> Track:
    """``track`` if it has a race line, else a JaxraceError that says how to add one."""
    if not track.has_raceline:
        raise JaxraceError(f"track {track.name!r} has no race line (jaxrace.race.tracks.race_track adds one)")
    return track

"""Tracks: geometry, Frenet coordinates, built-in tracks, file formats, race lines."""

from jaxrace.track.builtin import ProceduralConfig, builtin_track, lvms_outline, procedural_outline
from jaxrace.track.frenet import (
    frenet_global,
    frenet_local,
    from_frenet,
    interp_periodic,
    periodic_rows,
    to_frenet,
    wrap_angle,
    wrap_progress,
)
from jaxrace.track.io import export_track, get_track, load_track_file, load_tum_trajectory, load_tumftm_csv
from jaxrace.track.track import Track, make_track, stack_tracks

__all__ = [
    "ProceduralConfig", "Track", "builtin_track", "export_track", "frenet_global", "frenet_local",
    "from_frenet", "get_track", "interp_periodic", "load_track_file", "load_tum_trajectory",
    "load_tumftm_csv", "lvms_outline", "make_track", "periodic_rows", "procedural_outline", "stack_tracks",
    "to_frenet", "wrap_angle", "wrap_progress",
]

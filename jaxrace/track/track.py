"""The track: a closed centre line at uniform arc length, with widths and banking.

A :class:`Track` holds N points c_i of the closed centre line at arc length
s_i = i * ds (ds = length / N, about 1 m), their heading psi_i (rad, CCW from
+x), curvature kappa_i (1/m, > 0 for a left turn), the distances to the left
and right edges along the normal, the banking angle (rad, > 0 when the left
side of the road is lower, as in the left-hand turns of a counter-clockwise
oval) and, when it has been computed, the race line as a lateral offset
``raceline_ey`` (m, left positive) with its speed profile.

Building (host side, NumPy float64, :mod:`jaxrace.track.prepare`): the input
outline is checked, resampled at uniform arc length with a periodic cubic
spline (heading and curvature from the spline's derivatives,
kappa = (x' y'' - y' x'') / (x'^2 + y'^2)^(3/2)), its centre line smoothed and
its inner width clipped where an edge would fold; what that changed is the
Track's ``preparation``. Bad input raises :class:`~jaxrace.errors.JaxraceError`
naming the source and the place: non-finite values, too few points,
non-positive widths, an implausible size, a centre line that meets itself
(unless declared as a crossover).
"""

from __future__ import annotations

import dataclasses
from typing import Sequence

import jax.numpy as jnp
import numpy as np
from flax import struct

from jaxrace.errors import JaxraceError
from jaxrace.track.prepare import Preparation, prepare_outline

DEFAULT_SPACING_M = 1.0


@struct.dataclass
class Track:
    """A closed track, fixed-size arrays (N points at uniform arc length).

    Attributes:
      xy: (N, 2) centre line points, m, world frame.
      heading: (N,) centre line heading, rad, CCW from +x.
      curvature: (N,) centre line curvature, 1/m, > 0 turning left.
      w_left: (N,) distance from the centre line to the left edge, m.
      w_right: (N,) distance from the centre line to the right edge, m.
      bank: (N,) banking angle, rad, > 0 when the left side is lower.
      raceline_ey: (N,) race line offset from the centre line, m, left positive
        (zeros until a race line is computed).
      raceline_v: (N,) race line speed profile, m/s (zeros if none).
      raceline_ax: (N,) race line longitudinal acceleration, m/s^2.
      length: () lap length along the centre line, m.
      ds: () spacing of the points, m.
      name: static name, used in reports.
      preparation: static record of what construction changed in the input
        (smoothing, clipped widths, declared crossovers).
    """

    xy: jnp.ndarray
    heading: jnp.ndarray
    curvature: jnp.ndarray
    w_left: jnp.ndarray
    w_right: jnp.ndarray
    bank: jnp.ndarray
    raceline_ey: jnp.ndarray
    raceline_v: jnp.ndarray
    raceline_ax: jnp.ndarray
    length: jnp.ndarray
    ds: jnp.ndarray
    name: str = struct.field(pytree_node=False, default="track")
    preparation: Preparation = struct.field(pytree_node=False, default=Preparation())

    @property
    def num_points(self) -> int:
        return int(self.xy.shape[0])

    @property
    def has_raceline(self) -> bool:
        return bool(np.any(np.asarray(self.raceline_v) > 0))

    def normals(self) -> jnp.ndarray:
        """(N, 2) unit normals pointing to the left of the driving direction."""
        return jnp.stack([-jnp.sin(self.heading), jnp.cos(self.heading)], axis=-1)

    def left_edge(self) -> jnp.ndarray:
        return self.xy + self.w_left[:, None] * self.normals()

    def right_edge(self) -> jnp.ndarray:
        return self.xy - self.w_right[:, None] * self.normals()

    def raceline_xy(self) -> jnp.ndarray:
        return self.xy + self.raceline_ey[:, None] * self.normals()

    def lap_time_estimate(self) -> float:
        """Lap time of the race line's speed profile, s (nan without one)."""
        if not self.has_raceline:
            return float("nan")
        v = np.asarray(self.raceline_v, np.float64)
        seg = np.linalg.norm(np.roll(np.asarray(self.raceline_xy(), np.float64), -1, 0)
                             - np.asarray(self.raceline_xy(), np.float64), axis=1)
        return float(np.sum(2.0 * seg / (v + np.roll(v, -1))))

    def direction(self) -> int:
        """+1 for a counter-clockwise track, -1 for clockwise."""
        xy = np.asarray(self.xy, np.float64)
        area = 0.5 * np.sum(xy[:, 0] * np.roll(xy[:, 1], -1) - np.roll(xy[:, 0], -1) * xy[:, 1])
        return 1 if area > 0 else -1


def make_track(
    xy,
    w_left,
    w_right,
    bank=None,
    *,
    name: str = "track",
    source: str | None = None,
    spacing: float = DEFAULT_SPACING_M,
    smoothing_m: float | None = None,
    crossover: bool = False,
) -> Track:
    """Builds a :class:`Track` from a closed outline (the last point not repeated).

    The race line is left empty (zeros, ``has_raceline`` False): it depends on
    the car, so :func:`jaxrace.race.tracks.race_track` adds it.

    Args:
      xy: (M, 2) centre line, m, in driving order.
      w_left, w_right: (M,) distances to the left / right edge, m.
      bank: (M,) banking, rad (> 0 left side lower), or None for flat.
      name: short name for reports.
      source: what to name in error messages (a file path, say); default ``name``.
      spacing: resampling step, m.
      smoothing_m: cutoff wavelength of the centre-line smoothing, m (None:
        twice the input's median point spacing; 0: none).
      crossover: the centre line may cross itself at a bridge
        (:mod:`jaxrace.track.prepare` says what a crossover must look like).
    """
    source = source or name
    min_spacing = 0.3  # m
    if not (isinstance(spacing, (int, float)) and spacing >= min_spacing):
        raise JaxraceError(f"{source}: spacing must be at least {min_spacing} m, got {spacing!r} (the race step's "
                           "local Frenet search looks 5 points ahead, which must exceed a step at 100 m/s plus "
                           "collision corrections)")
    p, heading, curvature, wl, wr, bk, length, report = prepare_outline(
        source, xy, w_left, w_right, bank, spacing=spacing, smoothing_m=smoothing_m, crossover=crossover)
    n = len(p)
    return Track(
        xy=jnp.asarray(p, jnp.float32),
        heading=jnp.asarray(heading, jnp.float32),
        curvature=jnp.asarray(curvature, jnp.float32),
        w_left=jnp.asarray(wl, jnp.float32),
        w_right=jnp.asarray(wr, jnp.float32),
        bank=jnp.asarray(bk, jnp.float32),
        raceline_ey=jnp.zeros(n, jnp.float32),
        raceline_v=jnp.zeros(n, jnp.float32),
        raceline_ax=jnp.zeros(n, jnp.float32),
        length=jnp.asarray(length, jnp.float32),
        ds=jnp.asarray(length / n, jnp.float32),
        name=name,
        preparation=report,
    )


def track_arrays64(track: Track) -> dict[str, np.ndarray]:
    """The track's arrays as float64 NumPy (host-side helpers)."""
    return {f.name: np.asarray(getattr(track, f.name), np.float64)
            for f in dataclasses.fields(track) if f.metadata.get("pytree_node", True)}


def stack_tracks(tracks: Sequence[Track]) -> Track:
    """K tracks as one :class:`Track` whose per-point arrays are stacked, (K, N, ...), for lookups
    that pick a track per sample (:func:`jaxrace.track.frenet.periodic_rows` with ``which``).

    N is the most points of any track; a track of n < N points is repeated cyclically (point m
    holds point m mod n), so the rows periodic_rows finds modulo N (i = floor(s / ds) and i + 1)
    hold the points that modulo n finds on the track alone: the lookups of track k give its own
    values. ``length`` and ``ds`` are (K,); the name joins the tracks' names with "+".
    """
    if not tracks:
        raise JaxraceError("stack_tracks needs at least one track")
    n_max = max(t.num_points for t in tracks)
    fields = [f.name for f in dataclasses.fields(Track) if f.metadata.get("pytree_node", True)]

    def leaf(t: Track, name: str):
        a = np.asarray(getattr(t, name))
        if name in ("length", "ds"):
            return a
        return a[np.arange(n_max) % a.shape[0]]

    arrays = {name: jnp.asarray(np.stack([leaf(t, name) for t in tracks])) for name in fields}
    return Track(**arrays, name="+".join(t.name for t in tracks))

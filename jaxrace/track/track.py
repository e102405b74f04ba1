"""The track: a closed centre line at uniform arc length, with widths and banking.

A :class:`Track` holds N points c_i of the closed centre line at arc length
s_i = i * ds (ds = length / N, about 1 m), their heading psi_i (rad, CCW from
+x), curvature kappa_i (1/m, > 0 for a left turn), the distances to the left
and right edges along the normal, the banking angle (rad, > 0 when the left
side of the road is lower, as in the left-hand turns of a counter-clockwise
oval) and, when it has been computed, the race line as a lateral offset
``raceline_ey`` (m, left positive) with its speed profile.

Building (host side, NumPy float64): the input polyline is fitted with a
periodic cubic spline in chord length, its arc length is integrated densely,
and the spline is resampled at uniform arc length. Heading and curvature come
from the spline's derivatives: kappa = (x' y'' - y' x'') / (x'^2 + y'^2)^(3/2).

Validation raises :class:`~jaxrace.errors.JaxraceError` naming the source and
the bad value: non-finite coordinates, too few points, non-positive widths,
a self-intersecting centre line, or edges that fold (width beyond the radius
of curvature).
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np
from flax import struct
from scipy.interpolate import CubicSpline

from jaxrace.errors import JaxraceError

MIN_POINTS = 8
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


def _closed(points: np.ndarray) -> np.ndarray:
    return np.concatenate([points, points[:1]], axis=0)


def segments_intersect(xy: np.ndarray) -> tuple[int, int] | None:
    """First pair (i, j), i < j, of non-adjacent segments of a closed polyline that cross, else None.

    Sort and sweep: with the segments sorted by the low end of their x
    range, those whose x ranges overlap segment a's are the ones after it
    that start before its x range ends (one ``searchsorted``), so only those
    pairs get the y-range and orientation tests (a few candidates per
    segment on a race track, where an all-pairs test is quadratic in the
    number of points).
    """
    p = np.asarray(xy, np.float64)
    q = np.roll(p, -1, axis=0)
    n = len(p)
    lo = np.minimum(p, q)
    hi = np.maximum(p, q)
    order = np.argsort(lo[:, 0], kind="stable")
    ends = np.searchsorted(lo[order, 0], hi[order, 0], side="right")
    counts = np.maximum(ends - np.arange(n) - 1, 0)
    first = np.repeat(np.arange(n), counts)
    second = first + 1 + np.arange(first.size) - np.repeat(np.cumsum(counts) - counts, counts)
    a, b = order[first], order[second]
    i, j = np.minimum(a, b), np.maximum(a, b)
    gap = j - i
    keep = (gap > 1) & (gap < n - 1) & (lo[i, 1] <= hi[j, 1]) & (lo[j, 1] <= hi[i, 1])
    i, j = i[keep], j[keep]

    def orient(u, v, w):
        return np.sign((v[:, 0] - u[:, 0]) * (w[:, 1] - u[:, 1]) - (v[:, 1] - u[:, 1]) * (w[:, 0] - u[:, 0]))

    cross = (orient(p[i], q[i], p[j]) * orient(p[i], q[i], q[j]) < 0) & \
        (orient(p[j], q[j], p[i]) * orient(p[j], q[j], q[i]) < 0)
    if not np.any(cross):
        return None
    k = np.lexsort((j[cross], i[cross]))[0]
    return int(i[cross][k]), int(j[cross][k])


def validate_outline(source: str, xy, w_left, w_right, bank=None) -> tuple[np.ndarray, ...]:
    """Checks raw track arrays; returns them as float64 NumPy arrays.

    Raises:
      JaxraceError: naming ``source`` and the first bad point (0-based index).
    """
    xy = np.asarray(xy, np.float64)
    w_left = np.asarray(w_left, np.float64)
    w_right = np.asarray(w_right, np.float64)
    if xy.ndim != 2 or xy.shape[1] != 2:
        raise JaxraceError(f"{source}: centre line must have shape (N, 2), got {xy.shape}")
    n = xy.shape[0]
    if n < MIN_POINTS:
        raise JaxraceError(f"{source}: a closed track needs at least {MIN_POINTS} points, got {n}")
    bank = np.zeros(n) if bank is None else np.asarray(bank, np.float64)
    for label, arr in (("w_left", w_left), ("w_right", w_right), ("bank", bank)):
        if arr.shape != (n,):
            raise JaxraceError(f"{source}: {label} must have shape ({n},), got {arr.shape}")
    for label, arr in (("x/y", xy), ("w_left", w_left), ("w_right", w_right), ("bank", bank)):
        bad = ~np.isfinite(arr.reshape(n, -1)).all(axis=1)
        if bad.any():
            k = int(np.argmax(bad))
            raise JaxraceError(f"{source}: point {k} has a non-finite {label} value")
    for label, arr in (("w_left", w_left), ("w_right", w_right)):
        if (arr <= 0).any():
            k = int(np.argmax(arr <= 0))
            raise JaxraceError(f"{source}: point {k} has {label} = {arr[k]:g} m; widths must be > 0")
    if np.any(np.abs(bank) >= np.pi / 3):
        k = int(np.argmax(np.abs(bank) >= np.pi / 3))
        raise JaxraceError(f"{source}: point {k} has banking {bank[k]:g} rad; expected |bank| < pi/3")
    step = np.linalg.norm(np.roll(xy, -1, 0) - xy, axis=1)
    if (step < 1e-6).any():
        k = int(np.argmax(step < 1e-6))
        raise JaxraceError(f"{source}: points {k} and {(k + 1) % n} coincide; a closed track "
                           "lists each point once")
    hit = segments_intersect(xy)
    if hit is not None:
        raise JaxraceError(f"{source}: the centre line intersects itself (segments {hit[0]} and {hit[1]})")
    return xy, w_left, w_right, bank


def resample_closed(xy, w_left, w_right, bank, spacing: float):
    """Uniform-arc-length resampling of a closed outline with a periodic cubic spline.

    Returns:
      xy (N,2), heading (N,), curvature (N,), w_left, w_right, bank (N,), length.
    """
    pts = _closed(xy)
    chord = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    u = np.concatenate([[0.0], np.cumsum(chord)])
    spline = CubicSpline(u, pts, bc_type="periodic")
    # Arc length of the spline by dense integration (10 samples per input segment).
    dense = np.linspace(0.0, u[-1], 10 * len(u) + 1)
    speed = np.linalg.norm(spline(dense, 1), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(0.5 * (speed[1:] + speed[:-1]) * np.diff(dense))])
    length = float(arc[-1])
    num = max(MIN_POINTS, int(round(length / spacing)))
    s_new = np.arange(num) * (length / num)
    u_new = np.interp(s_new, arc, dense)
    p = spline(u_new)
    d1 = spline(u_new, 1)
    d2 = spline(u_new, 2)
    heading = np.arctan2(d1[:, 1], d1[:, 0])
    curvature = (d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]) / np.linalg.norm(d1, axis=1) ** 3

    def periodic(values):
        return np.interp(u_new, u, np.concatenate([values, values[:1]]))

    return p, heading, curvature, periodic(w_left), periodic(w_right), periodic(bank), length


def make_track(
    xy,
    w_left,
    w_right,
    bank=None,
    *,
    name: str = "track",
    source: str | None = None,
    spacing: float = DEFAULT_SPACING_M,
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
    """
    source = source or name
    min_spacing = 0.3  # m
    if not (isinstance(spacing, (int, float)) and spacing >= min_spacing):
        raise JaxraceError(f"{source}: spacing must be at least {min_spacing} m, got {spacing!r} (the race step's "
                           "local Frenet search looks 5 points ahead, which must exceed a step at 100 m/s plus "
                           "collision corrections)")
    xy, w_left, w_right, bank = validate_outline(source, xy, w_left, w_right, bank)
    p, heading, curvature, wl, wr, bk, length = resample_closed(xy, w_left, w_right, bank, spacing)
    fold = np.maximum(wl, wr) * np.abs(curvature)
    if np.any(fold >= 1.0):
        k = int(np.argmax(fold >= 1.0))
        raise JaxraceError(
            f"{source}: the edges fold over at s = {k * length / len(p):.1f} m: radius of curvature "
            f"{1.0 / max(abs(curvature[k]), 1e-12):.1f} m is smaller than the half width "
            f"{max(wl[k], wr[k]):.1f} m")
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
    )


def track_arrays64(track: Track) -> dict[str, np.ndarray]:
    """The track's arrays as float64 NumPy (host-side helpers)."""
    return {f.name: np.asarray(getattr(track, f.name), np.float64)
            for f in dataclasses.fields(track) if f.name != "name"}

"""Track preparation: checks and resampling of a raw outline (host side, NumPy float64)."""

from __future__ import annotations

import numpy as np
from scipy.interpolate import CubicSpline

from jaxrace.errors import JaxraceError

MIN_POINTS = 8


def _closed(points: np.ndarray) -> np.ndarray:
    return np.concatenate([points, points[:1]], axis=0)


def segments_intersect(xy: np.ndarray) -> tuple[int, int] | None:
    """First pair (i, j), i < j, of non-adjacent segments of a closed polyline that cross, else None.

    Sort and sweep: with the segments sorted by the low end of their x
    range, those whose x ranges overlap segment a's are the ones after it
    that start before its x range ends (one ``searchsorted``), so only those
    pairs get the y-range and orientation tests (about 3 candidates per
    segment on a race track, where the boxed all-pairs test took 0.4 s for
    the built-in oval's 2,462 points).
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

"""Track preparation: from a raw outline to a reference line the simulator can drive.

Host side, NumPy float64. :func:`prepare_outline` runs these steps in order;
each refuses what is really broken with a
:class:`~jaxrace.errors.JaxraceError` that names the source and the place.

1. Check the raw arrays (:func:`validate_outline`): shapes, finite values,
   widths > 0, |bank| < pi/3, no point repeated, and a size that a race track
   can have (:func:`check_size`), measured on the raw polyline before anything
   of the track's size is allocated: a centre line 200 m to 100 km long, no
   edge more than 50 m from it, at least 3 m of road in all. A file in
   millimetres (Monza would be 5.8e6 m long and 6,100 m wide) or scaled by
   10^6 is refused with its figures instead of filling the memory.
2. Self-contact (:func:`self_contacts`, :func:`crossing_sites`): two
   non-adjacent segments of the closed polyline that cross, touch (a vertex on
   the other segment, two vertices at one place) or overlap along each other,
   all as closed segments within ``TOUCH_TOL_M``, and a line that doubles back
   onto itself. Each is an error unless the track declares a crossover and the
   contact is a bridge (below).
3. Resample at uniform arc length (:func:`resample_closed`): a periodic cubic
   spline in chord length through the points, its arc length integrated
   densely; heading and curvature kappa = (x' y'' - y' x'') / (x'^2 + y'^2)^1.5
   from its derivatives.
4. Smooth the reference line (:func:`smooth_closed`), then resample again. On
   the uniformly spaced points p_i (spacing h) the line q minimises
   sum |q_i - p_i|^2 + lam sum |q_{i+1} - 2 q_i + q_{i-1}|^2, the discrete form
   of the cubic smoothing spline's bending penalty. On a closed loop the system
   is circulant, so in the Fourier basis q_k = p_k / (1 + lam (2 - 2 cos(2 pi
   k / N))^2), with lam = (2 - 2 cos(2 pi h / lambda_c))^-2 so that a wiggle of
   wavelength lambda_c (``smoothing_m``) is halved and longer ones pass. The
   default lambda_c is twice the median spacing of the input points, their
   Nyquist wavelength: anything shorter is interpolation between survey points,
   not road. For the TUMFTM files (5 m spacing) that is 10 m, which moves their
   centre lines by centimetres (``Preparation.shift_max_m``). TUM's own
   preparation (``spline_approximation`` in trajectory_planning_helpers,
   called by ``prep_track`` of global_racetrajectory_optimization) fits a
   smoothing B-spline of a similar strength: its default factor allows a
   squared residual of 10 m^2 summed over points 1 m apart, a few centimetres
   rms on a 5 km track. A cutoff at or below twice the output spacing leaves
   the line as it is, and the built-in tracks, analytic, are not smoothed. The
   widths are measured again from the smoothed line so that the edges stay
   where they were: with p_i = q_i + d_i n_i, w_left += d_i and w_right -= d_i
   (TUM moves its widths the same way).
5. Clip the inner width where the edge would fold (:func:`clip_inner_widths`).
   An edge at offset w along the left normal n is the curve c + w n, whose
   tangent is (1 - kappa w) t + w' n: where kappa w >= 1 on the inner side of
   a bend (the left edge when kappa > 0, the right edge when kappa < 0) it
   runs backwards and folds into a loop, and the Frenet map (s, ey) -> xy,
   whose Jacobian is 1 - kappa ey, stops being one-to-one. The TUMFTM widths
   come from satellite images, one per point, and at some hairpins the inner
   one exceeds the radius of the centre line. The inner width is clipped to
   (1 - FOLD_MARGIN) / kappa_in, kappa_in the larger of the spline's curvature
   at the point and the turn per metre of the two segments beside it (the race
   step's Frenet map and walls work on the segments): the Jacobian stays at
   least FOLD_MARGIN - FOLD_SLACK across the road and the inner edge keeps a
   radius of about FOLD_MARGIN times the centre line's. The cut fades in and
   out over ``CLIP_SPREAD_M`` either side (a running maximum, then a running
   mean), so the edge leaves and rejoins its surveyed line gradually instead
   of in a notch where the curvature peaks. A width within ``FOLD_SLACK`` of
   the limit (in kappa w) is left as it is, so a track exported and loaded
   again is not cut a second time by the rounding of its file. TUM's
   ``prep_track`` can only refuse such a track (its optional check that the
   normals do not cross within the widths); the clip keeps the road that
   exists. Where the clip leaves less than 3 m of road the bend is too tight
   for a race track and the track is refused.

What changed is kept in a :class:`Preparation` on the Track (the numbers
``jaxrace tracks show`` and ``tracks list`` report).

Crossovers. A figure of eight with a bridge (Suzuka) has a centre line that
crosses itself; so does a file with a wrong column order, two loops in one
file, or a far point moved by a typing slip. Only the user knows which, so a
crossover is declared: ``crossover=True`` for :func:`prepare_outline`,
``make_track``, the loaders and ``get_track``; ``--allow-crossover`` on the
command line. A declared crossing must still look like a bridge: the branches
pass through each other (each goes from one side of the other to its other
side), at an angle of at least ``CROSSING_MIN_ANGLE_DEG`` and at least
``CROSSING_MIN_GAP_M`` apart along the track; a touch, an overlap along each
other, or a shallow crossing is refused even when declared. The gap in
progress is what keeps the two levels apart in the simulator: the race step's
Frenet update searches a few points around each car's previous progress, so a
car on the bridge stays on its branch, and on a track with crossings the
race step has the collision broad phase ignore pairs whose progress differs
by more than ``CollisionConfig.max_progress_gap_m`` (50 m) modulo the lap.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import numpy as np
from scipy.interpolate import CubicSpline
from scipy.ndimage import maximum_filter1d, uniform_filter1d

from jaxrace.errors import JaxraceError

MIN_POINTS = 8
MIN_LENGTH_M = 200.0  # shortest closed course accepted (short ovals are about 400 m)
MAX_LENGTH_M = 100_000.0  # longest (road circuits reach about 25 km, a motorcycle course 61 km)
MAX_WIDTH_M = 50.0  # farthest an edge may be from the centre line (race tracks: 4-15 m)
MIN_TOTAL_WIDTH_M = 3.0  # least road from edge to edge (a car is about 2 m wide)
FOLD_MARGIN = 0.2  # least Jacobian 1 - kappa * ey of the Frenet map across the road ...
FOLD_SLACK = 5e-3  # ... less this before a width is clipped (a re-loaded export is not cut again)
CROSSING_MIN_ANGLE_DEG = 30.0  # a declared crossover's branches cross at least this steeply
CROSSING_MIN_GAP_M = 200.0  # ... and at least this far apart along the track
TOUCH_TOL_M = 1e-6  # segments closer than this touch (float rounding of the coordinates)
SIDE_PROBE_M = 5.0  # how far along each branch the crossing test looks for the other side
CLIP_SPREAD_M = 10.0  # a width cut fades in and out over this distance either side


@dataclasses.dataclass(frozen=True)
class Crossing:
    """A declared crossover of the prepared centre line (a bridge).

    Attributes:
      xy: (x, y) where the branches cross, m.
      s: (s_first, s_second), s_first < s_second: progress of the two branches
        at the crossing, m from the start line.
      angle_deg: angle between the branches, deg, in (0, 90].
    """

    xy: tuple[float, float]
    s: tuple[float, float]
    angle_deg: float


@dataclasses.dataclass(frozen=True)
class Preparation:
    """What construction changed in a track's input (hashable: a static Track field).

    Attributes:
      smoothing_m: cutoff wavelength of the reference-line smoothing, m
        (0: the line was not smoothed).
      shift_max_m: largest lateral move of the centre line by the smoothing, m.
      clip_places: stretches of track where an inner width was clipped.
      clip_max_m: largest cut of a width, m.
      clip_length_m: length of track with a clipped width, m.
      crossings: the declared crossovers, in order of their first branch.
    """

    smoothing_m: float = 0.0
    shift_max_m: float = 0.0
    clip_places: int = 0
    clip_max_m: float = 0.0
    clip_length_m: float = 0.0
    crossings: tuple[Crossing, ...] = ()

    def summary(self) -> str:
        """One line for reports, e.g. "inner width clipped at 2 places, at most 1.8 m, over 14 m of track"."""
        parts = []
        if self.smoothing_m > 0:
            parts.append(f"centre line smoothed below {self.smoothing_m:.2g} m wavelength "
                         f"(moved at most {self.shift_max_m:.2f} m)")
        if self.clip_places:
            places = "place" if self.clip_places == 1 else "places"
            cut = f"{self.clip_max_m:.1f}" if self.clip_max_m >= 0.095 else f"{self.clip_max_m:.2f}"
            parts.append(f"inner width clipped at {self.clip_places} {places}, at most {cut} m, "
                         f"over {self.clip_length_m:.0f} m of track")
        else:
            parts.append("no width clipped")
        for c in self.crossings:
            parts.append(f"crossover at s = {c.s[0]:.0f} m and {c.s[1]:.0f} m ({c.angle_deg:.0f} deg)")
        return "; ".join(parts)


class PreparedOutline(NamedTuple):
    """A prepared track at uniform arc length (N points, float64)."""

    xy: np.ndarray  # (N, 2) m
    heading: np.ndarray  # (N,) rad
    curvature: np.ndarray  # (N,) 1/m, > 0 turning left
    w_left: np.ndarray  # (N,) m
    w_right: np.ndarray  # (N,) m
    bank: np.ndarray  # (N,) rad
    length: float  # m
    report: Preparation


def _closed(points: np.ndarray) -> np.ndarray:
    return np.concatenate([points, points[:1]], axis=0)


def _dot(a, b):
    return np.einsum("ij,ij->i", a, b)


def _cross(a, b):
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def _point_segment_d2(x, a, b):
    """Squared distance from points x to segments [a, b] (all (K, 2)) and the foot."""
    ab = b - a
    t = np.clip(_dot(x - a, ab) / np.maximum(_dot(ab, ab), 1e-300), 0.0, 1.0)
    foot = a + t[:, None] * ab
    d = x - foot
    return _dot(d, d), foot


def _candidate_pairs(p, q, tol):
    """Pairs (i, j), i < j, of non-adjacent segments [p, q] whose boxes (grown by tol) overlap.

    Sort and sweep: with the segments sorted by the low end of their x range,
    those whose x ranges overlap segment a's are the ones after it that start
    before its x range ends (one ``searchsorted``), so only those pairs get
    the y-range test (a few candidates per segment on a race track, where an
    all-pairs test is quadratic in the number of points).
    """
    n = len(p)
    lo = np.minimum(p, q) - tol
    hi = np.maximum(p, q) + tol
    order = np.argsort(lo[:, 0], kind="stable")
    ends = np.searchsorted(lo[order, 0], hi[order, 0], side="right")
    counts = np.maximum(ends - np.arange(n) - 1, 0)
    first = np.repeat(np.arange(n), counts)
    second = first + 1 + np.arange(first.size) - np.repeat(np.cumsum(counts) - counts, counts)
    a, b = order[first], order[second]
    i, j = np.minimum(a, b), np.maximum(a, b)
    gap = j - i
    keep = (gap > 1) & (gap < n - 1) & (lo[i, 1] <= hi[j, 1]) & (lo[j, 1] <= hi[i, 1])
    return i[keep], j[keep]


def self_contacts(xy, tol: float = TOUCH_TOL_M) -> tuple[np.ndarray, np.ndarray]:
    """Where a closed polyline meets itself.

    Segment i runs from point i to point i + 1 (mod N). Two non-adjacent
    segments are in contact when they cross (the orientation test: each
    segment's end points lie strictly on opposite sides of the other's line)
    or when some end point lies within ``tol`` of the other segment, which
    takes in a vertex on the other segment, two vertices at one place and
    collinear segments that overlap (adjacent segments that overlap, a line
    doubling back, are :func:`validate_outline`'s concern).

    Returns:
      (i, j): int arrays, the pairs i < j in lexicographic order.
    """
    p = np.asarray(xy, np.float64)
    q = np.roll(p, -1, axis=0)
    i, j = _candidate_pairs(p, q, tol)

    def orient(u, v, w):
        return np.sign(_cross(v - u, w - u))

    proper = (orient(p[i], q[i], p[j]) * orient(p[i], q[i], q[j]) < 0) & \
        (orient(p[j], q[j], p[i]) * orient(p[j], q[j], q[i]) < 0)
    near = np.minimum.reduce([_point_segment_d2(p[j], p[i], q[i])[0], _point_segment_d2(q[j], p[i], q[i])[0],
                              _point_segment_d2(p[i], p[j], q[j])[0], _point_segment_d2(q[i], p[j], q[j])[0]])
    hit = proper | (near <= tol * tol)
    i, j = i[hit], j[hit]
    order = np.lexsort((j, i))
    return i[order], j[order]


def segments_intersect(xy: np.ndarray) -> tuple[int, int] | None:
    """First pair (i, j), i < j, of non-adjacent segments of a closed polyline that cross or touch, else None."""
    i, j = self_contacts(xy)
    return (int(i[0]), int(j[0])) if len(i) else None


@dataclasses.dataclass(frozen=True)
class Site:
    """One place where a closed polyline meets itself (several segment pairs can make one site).

    Attributes:
      segments: (i, j) the first pair of segments in contact, i < j.
      xy: (2,) the meeting point, m.
      s: (s_i, s_j) arc length of the polyline at the meeting point on each branch, m.
      angle_deg: angle between the two segments' directions, deg in [0, 90].
      crosses: each branch passes from one side of the other to its other side.
      gap_m: distance between the branches along the track (the shorter way round), m.
    """

    segments: tuple[int, int]
    xy: tuple[float, float]
    s: tuple[float, float]
    angle_deg: float
    crosses: bool
    gap_m: float

    def where(self) -> str:
        return (f"at (x, y) = ({self.xy[0]:.1f}, {self.xy[1]:.1f}) m, s = {self.s[0]:.0f} m and "
                f"{self.s[1]:.0f} m (segments {self.segments[0]} and {self.segments[1]})")


def _point_at(pts, cum, s):
    """Point at arc length s (any lap) of the closed polyline pts with cumulative lengths cum (N + 1,)."""
    s = s % cum[-1]
    k = min(int(np.searchsorted(cum, s, side="right")) - 1, len(pts) - 1)
    t = (s - cum[k]) / max(cum[k + 1] - cum[k], 1e-300)
    return pts[k] + t * (pts[(k + 1) % len(pts)] - pts[k])


def crossing_sites(xy, tol: float = TOUCH_TOL_M) -> list[Site]:
    """The places where a closed polyline meets itself, one :class:`Site` each.

    Contacts (:func:`self_contacts`) whose segment indices are both within
    two of another contact's belong to the same site (a crossing through a
    vertex touches up to four segment pairs).
    """
    p = np.asarray(xy, np.float64)
    n = len(p)
    i_all, j_all = self_contacts(p, tol)
    q = np.roll(p, -1, axis=0)
    seg = np.linalg.norm(q - p, axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    length = cum[-1]
    sites, taken = [], []

    def near(a, b):
        d = abs(a - b) % n
        return min(d, n - d) <= 2

    for i, j in zip(i_all.tolist(), j_all.tolist()):
        if any(near(i, a) and near(j, b) for a, b in taken):
            continue
        taken.append((i, j))
        a0, a1, b0, b1 = p[i], q[i], p[j], q[j]
        ta, tb = (a1 - a0) / seg[i], (b1 - b0) / seg[j]
        den = _cross(ta, tb)
        if abs(den) > 1e-12:  # lines meet: the crossing point, clamped to the segments
            u = np.clip(_cross(b0 - a0, tb) / den, 0.0, seg[i])
            x = a0 + u * ta
        else:  # parallel: the closest end point to the other segment
            cands = [(_point_segment_d2(e[None], s0[None], s1[None]), e) for e, s0, s1 in
                     ((b0, a0, a1), (b1, a0, a1), (a0, b0, b1), (a1, b0, b1))]
            (_, foot), e = min(cands, key=lambda c: c[0][0][0])
            x = 0.5 * (e + foot[0])
        s_i = cum[i] + float(np.clip(np.dot(x - a0, ta), 0.0, seg[i]))
        s_j = cum[j] + float(np.clip(np.dot(x - b0, tb), 0.0, seg[j]))
        angle = float(np.degrees(np.arccos(np.clip(abs(np.dot(ta, tb)), 0.0, 1.0))))

        def sides(s_other, t_self):
            before = _cross(t_self, _point_at(p, cum, s_other - SIDE_PROBE_M) - x)
            after = _cross(t_self, _point_at(p, cum, s_other + SIDE_PROBE_M) - x)
            return before * after < 0

        gap = abs(s_j - s_i) % length
        sites.append(Site(segments=(i, j), xy=(float(x[0]), float(x[1])), s=(s_i, s_j), angle_deg=angle,
                          crosses=bool(sides(s_j, ta) and sides(s_i, tb)), gap_m=min(gap, length - gap)))
    return sites


def check_crossings(source: str, sites: list[Site], crossover: bool) -> None:
    """Refuses every site unless ``crossover`` and the site is a bridge (module docstring)."""
    declare = ("; if the track really crosses over itself (a bridge), declare it: crossover=True, "
               "or --allow-crossover on the command line")
    for site in sites:
        if not crossover:
            verb = "crosses" if site.crosses else ("runs along" if site.angle_deg < 1.0 else "touches")
            raise JaxraceError(f"{source}: the centre line {verb} itself {site.where()}"
                               + (declare if site.crosses else ""))
        if not site.crosses:
            verb = "runs along" if site.angle_deg < 1.0 else "touches"
            raise JaxraceError(f"{source}: the centre line {verb} itself {site.where()}; a declared crossover "
                               "must cross, as a bridge does")
        if site.angle_deg < CROSSING_MIN_ANGLE_DEG:
            raise JaxraceError(f"{source}: the centre line crosses itself {site.where()} at {site.angle_deg:.0f} "
                               f"deg; a crossover must cross at {CROSSING_MIN_ANGLE_DEG:.0f} deg or more, as a "
                               "bridge does, not run along itself")
        if site.gap_m < CROSSING_MIN_GAP_M:
            raise JaxraceError(f"{source}: the centre line crosses itself {site.where()}, only {site.gap_m:.0f} m "
                               f"apart along the track; a crossover's branches must be at least "
                               f"{CROSSING_MIN_GAP_M:.0f} m apart, so that cars on the two levels are told "
                               "apart by their progress")


def validate_outline(source: str, xy, w_left, w_right, bank=None) -> tuple[np.ndarray, ...]:
    """Checks raw track arrays; returns them as float64 NumPy arrays.

    Shapes, finite values, widths > 0, |bank| < pi/3, no point repeated and
    no point where the line doubles back onto itself (point k + 1 within
    ``TOUCH_TOL_M`` of segment k - 1, or point k - 1 of segment k); the size
    and the other self-contacts are checked by :func:`check_size` and
    :func:`check_crossings`.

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
    nxt, prev = np.roll(xy, -1, axis=0), np.roll(xy, 1, axis=0)
    tol2 = TOUCH_TOL_M ** 2
    back = (_point_segment_d2(nxt, prev, xy)[0] <= tol2) | (_point_segment_d2(prev, xy, nxt)[0] <= tol2)
    if back.any():
        k = int(np.argmax(back))
        raise JaxraceError(f"{source}: the centre line doubles back onto itself at point {k} "
                           f"({xy[k, 0]:.1f}, {xy[k, 1]:.1f}) m")
    return xy, w_left, w_right, bank


def check_size(source: str, xy, w_left, w_right) -> None:
    """Refuses a raw outline whose length or widths no race track has (wrong units, a scaled file)."""
    length = float(np.sum(np.linalg.norm(np.roll(xy, -1, 0) - xy, axis=1)))
    widest = float(max(np.max(w_left), np.max(w_right)))
    total = w_left + w_right
    if not (MIN_LENGTH_M <= length <= MAX_LENGTH_M) or widest > MAX_WIDTH_M:
        raise JaxraceError(
            f"{source}: not the size of a race track: the centre line is {length:.4g} m long (a race track is "
            f"{MIN_LENGTH_M:.0f} m to {MAX_LENGTH_M / 1000:.0f} km) and its edges are up to {widest:.4g} m from it "
            f"(at most {MAX_WIDTH_M:.0f} m); are the coordinates in metres?")
    if np.min(total) < MIN_TOTAL_WIDTH_M:
        k = int(np.argmin(total))
        raise JaxraceError(f"{source}: point {k} has {total[k]:.3g} m from edge to edge; a race track has at least "
                           f"{MIN_TOTAL_WIDTH_M:.0f} m")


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


def smooth_closed(xy, spacing: float, cutoff_m: float) -> np.ndarray:
    """The periodic second-difference smoother of step 4 (module docstring) on uniformly spaced points.

    Args:
      xy: (N, 2) closed line, points ``spacing`` m apart.
      cutoff_m: wavelength whose oscillation is halved, m; longer ones pass.

    Returns:
      (N, 2) the smoothed line.
    """
    n = len(xy)
    lam = 1.0 / (2.0 - 2.0 * np.cos(2.0 * np.pi * spacing / cutoff_m)) ** 2
    gain = 1.0 / (1.0 + lam * (2.0 - 2.0 * np.cos(2.0 * np.pi * np.arange(n) / n)) ** 2)
    return np.real(np.fft.ifft(np.fft.fft(xy, axis=0) * gain[:, None], axis=0))


def clip_inner_widths(source: str, heading, curvature, w_left, w_right, length: float):
    """Clips the inner width where the edge would fold (step 5 of the module docstring).

    Returns:
      (w_left, w_right, places, largest cut m, clipped length m).
    """
    n = len(heading)
    ds = length / n
    turn = (np.angle(np.exp(1j * (np.roll(heading, -1) - heading)))) / ds  # segment i -> i + 1, 1/m
    left_rate = np.maximum.reduce([curvature, turn, np.roll(turn, 1), np.zeros(n)])
    right_rate = np.maximum.reduce([-curvature, -turn, -np.roll(turn, 1), np.zeros(n)])
    keep = 1.0 - FOLD_MARGIN
    # Double where: the limit keep / rate is only formed where the rate is large enough to bind.
    over_l = left_rate * w_left > keep + FOLD_SLACK
    over_r = right_rate * w_right > keep + FOLD_SLACK
    limit_l = np.where(over_l, keep / np.where(over_l, left_rate, 1.0), np.inf)
    limit_r = np.where(over_r, keep / np.where(over_r, right_rate, 1.0), np.inf)
    half = int(np.ceil(CLIP_SPREAD_M / ds))

    def spread(cut):
        # The mean over +-half points of the running maximum over +-half points
        # is at least the cut at the centre (every maximum in the window covers
        # it), so the spread cut still clears the limit, and it changes by at
        # most max(cut) / (2 half + 1) per point: no notch in the edge.
        if not cut.any():
            return cut
        mean = uniform_filter1d(maximum_filter1d(cut, 2 * half + 1, mode="wrap"), 2 * half + 1, mode="wrap")
        return np.where(mean > 1e-9, mean, 0.0)  # the running sum leaves rounding dust elsewhere

    wl = np.minimum(w_left - spread(np.maximum(w_left - limit_l, 0.0)), limit_l)
    wr = np.minimum(w_right - spread(np.maximum(w_right - limit_r, 0.0)), limit_r)
    total = wl + wr
    if np.min(total) < MIN_TOTAL_WIDTH_M:
        k = int(np.argmin(total))
        radius = 1.0 / max(left_rate[k], right_rate[k], 1e-12)
        raise JaxraceError(f"{source}: the bend at s = {k * ds:.1f} m is too tight for a race track: its radius of "
                           f"curvature {radius:.2f} m leaves {total[k]:.2f} m of road (at least "
                           f"{MIN_TOTAL_WIDTH_M:.0f} m needed)")
    cut = np.maximum(w_left - wl, w_right - wr)
    clipped = cut > 0
    places = int(np.sum(clipped & ~np.roll(clipped, 1))) or int(clipped.all())
    return wl, wr, places, float(cut.max(initial=0.0)), float(np.sum(clipped) * ds)


def prepare_outline(source: str, xy, w_left, w_right, bank=None, *, spacing: float,
                    smoothing_m: float | None = None, crossover: bool = False) -> PreparedOutline:
    """Checks, resamples, smooths and clips a raw closed outline (the steps of the module docstring).

    Args:
      source: what to name in error messages (a file path, say).
      xy: (M, 2) centre line, m, in driving order, the last point not repeated.
      w_left, w_right: (M,) distances to the left / right edge, m.
      bank: (M,) banking, rad, or None for flat.
      spacing: output spacing along the centre line, m.
      smoothing_m: cutoff wavelength of the smoothing, m; None: twice the
        median spacing of the input points; 0: no smoothing.
      crossover: the centre line may cross itself where the track is a bridge.

    Returns:
      PreparedOutline.
    """
    xy, w_left, w_right, bank = validate_outline(source, xy, w_left, w_right, bank)
    check_size(source, xy, w_left, w_right)
    sites = crossing_sites(xy)
    check_crossings(source, sites, crossover)
    if smoothing_m is None:
        smoothing_m = 2.0 * float(np.median(np.linalg.norm(np.roll(xy, -1, 0) - xy, axis=1)))
    if not (isinstance(smoothing_m, (int, float)) and np.isfinite(smoothing_m) and smoothing_m >= 0):
        raise JaxraceError(f"{source}: smoothing_m must be a finite wavelength >= 0 m, got {smoothing_m!r}")
    p, heading, curvature, wl, wr, bk, length = resample_closed(xy, w_left, w_right, bank, spacing)
    shift_max = 0.0
    if smoothing_m > 2.0 * length / len(p):
        q = smooth_closed(p, length / len(p), smoothing_m)
        tangent = np.roll(q, -1, axis=0) - np.roll(q, 1, axis=0)
        normal = np.stack([-tangent[:, 1], tangent[:, 0]], axis=1) / np.linalg.norm(tangent, axis=1)[:, None]
        shift = _dot(p - q, normal)  # p = q + shift * n
        shift_max = float(np.max(np.abs(shift)))
        wl, wr = wl + shift, wr - shift
        if min(wl.min(), wr.min()) <= 0:
            k = int(np.argmin(np.minimum(wl, wr)))
            raise JaxraceError(f"{source}: smoothing below {smoothing_m:g} m wavelength moves the centre line off "
                               f"the road at s = {k * length / len(p):.1f} m; use a shorter smoothing_m")
        p, heading, curvature, wl, wr, bk, length = resample_closed(q, wl, wr, bk, spacing)
    else:
        smoothing_m = 0.0
    wl, wr, places, cut_max, cut_length = clip_inner_widths(source, heading, curvature, wl, wr, length)
    final = crossing_sites(p)
    check_crossings(source, final, crossover)
    if len(final) != len(sites):
        raise JaxraceError(f"{source}: the prepared centre line meets itself at {len(final)} places where the "
                           f"input did at {len(sites)}; use a shorter smoothing_m")
    crossings = tuple(Crossing(xy=site.xy, s=(min(site.s), max(site.s)), angle_deg=round(site.angle_deg, 1))
                      for site in final)
    report = Preparation(smoothing_m=float(smoothing_m), shift_max_m=shift_max, clip_places=places,
                         clip_max_m=cut_max, clip_length_m=cut_length, crossings=crossings)
    return PreparedOutline(p, heading, curvature, wl, wr, bk, length, report)

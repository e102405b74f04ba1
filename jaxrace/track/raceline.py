"""Minimum-curvature race line over lateral offsets (host side, NumPy/SciPy float64).

The race line is the closed curve p = c + ey n (c the centre line, n its unit
left normal, ey the lateral offset, > 0 to the left) that keeps
-(w_right - d) <= ey <= w_left - d, d = half_width + margin the clearance from
each edge, and bends as little as possible: sum_i kappa_i^2 ds_i.

Method (iterated QP, after Heilmeier et al. 2019, in our own formulation):

1. Resample the centre line at uniform arc length ``step`` (periodic cubic
   spline): knots r_j with fixed unit left normals n_j. Each knot's bounds are
   the tightest of the input points' within half a step.
2. Linearise the curvature around the current line q_j = r_j + ey_j n_j with
   its first derivatives frozen: the unit tangent t_j = (q_{j+1} - q_{j-1}) /
   |q_{j+1} - q_{j-1}| and the chords h_j = |q_{j+1} - q_j| are held and the
   second derivative is the three-point difference, so that

       kappa_j ~= 2 / (h_{j-1} + h_j) * t_j x ((p_{j+1} - p_j) / h_j
                                              - (p_j - p_{j-1}) / h_{j-1})

   is affine in the new offsets (x the planar cross product).
3. Minimise sum_j w_j kappa_j^2 (w_j = (h_{j-1} + h_j) / 2) under the box
   bounds: a convex QP with a periodic pentadiagonal Hessian, solved by
   projected Newton with sparse LU (exact once the active set settles).
4. Rebuild the line, recompute its curvature and repeat until the largest gap
   between the linearised and the recomputed curvature is below ``tol``; the
   first ``DAMPED_ITERS`` steps are scaled by k / DAMPED_ITERS.
5. Map back: each input point's offset is where its normal meets the periodic
   cubic spline through the optimised knots. Where that puts an input point
   past its bound, the two knots beside it are tightened by the overshoot and
   the QP is solved again (once is usually enough); a last clip removes what
   is left (at most BOUND_SLACK_M unless the passes run out).

Frozen derivatives make each QP prefer the line that bends less per
reference step, which is the shorter one where the two differ: a ring of
constant width comes out on its inner edge (also the quicker lap), as with
TUM's optimiser, although the bending energy alone would pick the outer edge.

Curvature of any closed polyline (:func:`closed_curvature`) comes from a
periodic cubic spline in chord length, kappa = (x' y'' - y' x'') /
(x'^2 + y'^2)^(3/2), so lines from different sources are scored alike.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import scipy.sparse as sp
from scipy.interpolate import CubicSpline
from scipy.sparse.linalg import spsolve

from jaxrace.errors import JaxraceError

MIN_POINTS = 8
DEFAULT_STEP_M = 3.0
DEFAULT_TOL = 1e-4  # 1/m, largest linearisation error of the curvature at convergence
DEFAULT_MAX_ITERS = 30
DAMPED_ITERS = 3  # the first iterations take the step scaled by k / DAMPED_ITERS
BOUND_PASSES = 4  # solves with tightened knot bounds until the input points clear the edges
BOUND_SLACK_M = 1e-4  # overshoot at an input point that the final clip may remove, m
BOUND_PAD_M = 2e-3  # extra tightening of an offending knot bound, m


class RacelineResult(NamedTuple):
    """The minimum-curvature race line as offsets from the centre line.

    Attributes:
      ey: (N,) lateral offset of the race line at each input point, m, > 0 left.
      iterations: number of QP solves done.
      kappa2_integral: sum_i kappa_i^2 ds_i of the final line at the input
        points (by :func:`closed_curvature`), 1/m.
      converged: the linearisation error fell below ``tol`` within ``max_iters``.
    """

    ey: np.ndarray
    iterations: int
    kappa2_integral: float
    converged: bool


# ----------------------------------------------------------------------------
# Closed-curve geometry.


def _as_closed_xy(xy, name: str = "xy") -> np.ndarray:
    xy = np.asarray(xy, np.float64)
    if xy.ndim != 2 or xy.shape[1] != 2:
        raise JaxraceError(f"{name} must have shape (N, 2), got {xy.shape}")
    if xy.shape[0] < MIN_POINTS:
        raise JaxraceError(f"{name} needs at least {MIN_POINTS} points, got {xy.shape[0]}")
    bad = ~np.isfinite(xy).all(axis=1)
    if bad.any():
        k = int(np.argmax(bad))
        raise JaxraceError(f"{name} has a non-finite point at row {k}: {xy[k]}")
    seg = np.linalg.norm(np.roll(xy, -1, axis=0) - xy, axis=1)
    if np.any(seg <= 1e-9):
        k = int(np.argmax(seg <= 1e-9))
        raise JaxraceError(
            f"{name} repeats a point at rows {k} and {(k + 1) % len(xy)} "
            "(a closed line must not repeat its first point at the end)")
    return xy


def _closed_spline(xy: np.ndarray) -> tuple[CubicSpline, np.ndarray]:
    """Periodic cubic spline through a closed polyline, chord-length parameter.

    Returns the spline and the knot parameters u (N + 1,), u[-1] the closed length.
    """
    seg = np.linalg.norm(np.roll(xy, -1, axis=0) - xy, axis=1)
    u = np.concatenate([[0.0], np.cumsum(seg)])
    return CubicSpline(u, np.vstack([xy, xy[:1]]), bc_type="periodic"), u


def _curvature_of(d1: np.ndarray, d2: np.ndarray) -> np.ndarray:
    return (d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]) / np.linalg.norm(d1, axis=1) ** 3


def closed_curvature(xy) -> tuple[np.ndarray, np.ndarray]:
    """Curvature and segment lengths of a closed polyline.

    Args:
      xy: (N, 2) points in driving order, the last not repeating the first.

    Returns:
      kappa: (N,) curvature at the points, 1/m, > 0 turning left, from a
        periodic cubic spline in chord length.
      ds: (N,) length of the segment from point i to point i + 1 (the last one
        closes the loop), m.
    """
    xy = _as_closed_xy(xy)
    spline, u = _closed_spline(xy)
    kappa = _curvature_of(spline(u[:-1], 1), spline(u[:-1], 2))
    return kappa, np.diff(u)


def left_normals(xy) -> np.ndarray:
    """(N, 2) unit left normals of a closed polyline (periodic cubic spline tangent)."""
    xy = _as_closed_xy(xy)
    spline, u = _closed_spline(xy)
    d1 = spline(u[:-1], 1)
    t = d1 / np.linalg.norm(d1, axis=1, keepdims=True)
    return np.stack([-t[:, 1], t[:, 0]], axis=1)


def _point_normals(xy: np.ndarray, normals) -> np.ndarray:
    if normals is None:
        return left_normals(xy)
    nrm = np.asarray(normals, np.float64)
    if nrm.shape != xy.shape:
        raise JaxraceError(f"normals must have shape {xy.shape}, got {nrm.shape}")
    norm = np.linalg.norm(nrm, axis=1, keepdims=True)
    bad = ~(np.isfinite(norm[:, 0]) & (norm[:, 0] > 0.5) & (norm[:, 0] < 2.0))
    if bad.any():
        k = int(np.argmax(bad))
        raise JaxraceError(f"normals must be unit vectors, got {nrm[k]} at row {k}")
    return nrm / norm


def race_line_xy(xy, ey, normals=None) -> np.ndarray:
    """Race line points xy + ey * n_left.

    Args:
      xy: (N, 2) closed centre line.
      ey: (N,) lateral offsets, m, > 0 left.
      normals: (N, 2) unit left normals to use; None for :func:`left_normals`.

    Returns:
      (N, 2) race line points.
    """
    xy = _as_closed_xy(xy)
    ey = np.asarray(ey, np.float64)
    if ey.shape != (xy.shape[0],):
        raise JaxraceError(f"ey must have shape ({xy.shape[0]},), got {ey.shape}")
    return xy + ey[:, None] * _point_normals(xy, normals)


def kappa2_integral(xy) -> float:
    """sum_i kappa_i^2 ds_i of a closed polyline, with :func:`closed_curvature`, 1/m."""
    kappa, ds = closed_curvature(xy)
    return float(np.sum(kappa**2 * ds))


def resample_closed(xy, spacing: float, *columns) -> tuple[np.ndarray, ...]:
    """Resamples a closed polyline at uniform arc length with a periodic cubic spline.

    The arc length is the spline's (integrated on 8 sub-samples per input
    segment); ``columns`` (each (N,)) are interpolated linearly in it.

    Args:
      xy: (N, 2) closed polyline.
      spacing: target spacing, m; the output spacing is length / round(length / spacing).
      *columns: per-point values to carry along (widths, banking, ...).

    Returns:
      (xy_new (M, 2), *columns_new (M,)).
    """
    xy = _as_closed_xy(xy)
    if not np.isfinite(spacing) or spacing <= 0:
        raise JaxraceError(f"spacing must be a positive number of metres, got {spacing}")
    spline, u = _closed_spline(xy)
    dense = np.linspace(0.0, u[-1], 8 * len(xy) + 1)
    speed = np.linalg.norm(spline(dense, 1), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(0.5 * (speed[1:] + speed[:-1]) * np.diff(dense))])
    num = max(MIN_POINTS, int(round(arc[-1] / spacing)))
    u_new = np.interp(np.arange(num) * (arc[-1] / num), arc, dense)
    out = [spline(u_new)]
    for col in columns:
        col = np.asarray(col, np.float64)
        if col.shape != (len(xy),):
            raise JaxraceError(f"a resampled column must have shape ({len(xy)},), got {col.shape}")
        out.append(np.interp(u_new, u, np.concatenate([col, col[:1]])))
    return tuple(out)


# ----------------------------------------------------------------------------
# The iterated QP.


def _chord_frame(q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Frozen first derivatives of a closed polyline: unit tangents t (M, 2),
    forward chords h (M,) (h_j = |q_{j+1} - q_j|) and backward chords (M,)."""
    fwd = np.roll(q, -1, axis=0) - q
    h = np.linalg.norm(fwd, axis=1)
    cen = np.roll(q, -1, axis=0) - np.roll(q, 1, axis=0)
    t = cen / np.linalg.norm(cen, axis=1, keepdims=True)
    return t, h, np.roll(h, 1)


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def _three_point_curvature(q: np.ndarray) -> np.ndarray:
    """Discrete curvature of a closed polyline, the estimator the QP linearises."""
    t, hf, hb = _chord_frame(q)
    d2 = (np.roll(q, -1, axis=0) - q) / hf[:, None] - (q - np.roll(q, 1, axis=0)) / hb[:, None]
    return 2.0 / (hf + hb) * _cross(t, d2)


def _linear_curvature(ref: np.ndarray, nrm: np.ndarray, q: np.ndarray):
    """kappa(ey) ~= K @ ey + k0 around the line q, first derivatives frozen.

    Returns the sparse (M, M) matrix K, k0 (M,) and the weights w (M,) (the
    length each point stands for).
    """
    m = len(ref)
    t, hf, hb = _chord_frame(q)
    c = 2.0 / (hf + hb)
    idx = np.arange(m)
    nxt, prv = np.roll(idx, -1), np.roll(idx, 1)
    a_next = c * _cross(t, nrm[nxt]) / hf
    a_prev = c * _cross(t, nrm[prv]) / hb
    a_self = -c * _cross(t, nrm) * (1.0 / hf + 1.0 / hb)
    k_mat = sp.csr_matrix(
        (np.concatenate([a_prev, a_self, a_next]),
         (np.concatenate([idx, idx, idx]), np.concatenate([prv, idx, nxt]))),
        shape=(m, m))
    d2 = (ref[nxt] - ref) / hf[:, None] - (ref - ref[prv]) / hb[:, None]
    k0 = c * _cross(t, d2)
    return k_mat, k0, 0.5 * (hf + hb)


def _solve_box_qp(h_mat, g, lo, hi, x0, max_iter: int = 200, tol: float = 1e-10):
    """min 1/2 x^T H x + g^T x subject to lo <= x <= hi, H sparse positive semidefinite.

    Projected Newton (Bertsekas 1982): the variables held at a bound by their
    gradient are fixed, the rest take an exact Newton step (sparse LU), and a
    backtracking search along the projection arc makes every pass descend.
    Warm-started from ``x0``; exact in finitely many passes once the active set
    settles. Returns (x, solved): solved is False when the passes ran out
    before the projected gradient fell below ``tol``.
    """
    x = np.clip(x0, lo, hi)
    diag = h_mat.diagonal()
    reg = 1e-12 * float(np.mean(diag))
    eye = sp.identity(len(x), format="csr")
    h_reg = (h_mat + reg * eye).tocsr()
    f = lambda z: 0.5 * z @ (h_mat @ z) + g @ z
    fx = f(x)
    for k in range(1, max_iter + 1):
        grad = h_mat @ x + g
        pg = x - np.clip(x - grad, lo, hi)
        pg_norm = float(np.max(np.abs(pg)))
        if pg_norm <= tol:
            return x, True
        eps = min(1e-6, pg_norm)
        fixed = ((x <= lo + eps) & (grad > 0)) | ((x >= hi - eps) & (grad < 0))
        free = ~fixed
        d = np.zeros_like(x)
        d[fixed] = -grad[fixed] / diag[fixed]
        if free.any():
            d[free] = spsolve(h_reg[free][:, free].tocsc(), -grad[free])
        alpha = 1.0
        for _ in range(40):
            x_new = np.clip(x + alpha * d, lo, hi)
            f_new = f(x_new)
            # Armijo on the projection arc (Bertsekas' condition).
            step = x - x_new
            decrease = grad[free] @ step[free] + grad[fixed] @ step[fixed]
            if fx - f_new >= 1e-4 * decrease:
                break
            alpha *= 0.5
        else:  # no descent left at rounding level: as good as it gets
            return x, pg_norm <= 1e3 * tol
        x, fx = x_new, f_new
    return x, False


def _map_to_points(line_knots: np.ndarray, ey_guess: np.ndarray, xy: np.ndarray,
                   nrm: np.ndarray, s_frac: np.ndarray, iters: int = 4) -> np.ndarray:
    """Offsets at which the input points' normals meet the closed spline through the knots.

    s_frac (N,) is each input point's position along the loop as a fraction of
    the lap (it seeds the spline parameter).
    """
    spline, u = _closed_spline(line_knots)
    period = u[-1]
    m = len(line_knots)
    sigma = np.interp(s_frac * m, np.arange(m + 1), u)
    ey = ey_guess.copy()
    for _ in range(iters):
        p = xy + ey[:, None] * nrm
        for _ in range(2):  # nearest point on the spline (Newton on the tangent condition)
            sm = np.mod(sigma, period)
            c0, c1, c2 = spline(sm), spline(sm, 1), spline(sm, 2)
            r = p - c0
            g = np.einsum("ij,ij->i", r, c1)
            hess = np.einsum("ij,ij->i", c1, c1) - np.einsum("ij,ij->i", r, c2)
            sigma = sigma + g / np.maximum(hess, 1e-9)
        sm = np.mod(sigma, period)
        c0, c1 = spline(sm), spline(sm, 1)
        tl = c1 / np.linalg.norm(c1, axis=1, keepdims=True)
        n_line = np.stack([-tl[:, 1], tl[:, 0]], axis=1)
        dist = np.einsum("ij,ij->i", p - c0, n_line)
        cosang = np.einsum("ij,ij->i", nrm, n_line)
        ey = ey - dist / np.maximum(cosang, 0.2)
    return ey


def _window_min(s_pts, values, s_knots, length, half_window):
    """Per knot, the smallest of the input points' values within +-half_window
    of arc length (periodic); a knot with no point in reach takes the
    interpolated value."""
    n = len(s_pts)
    s_ext = np.concatenate([s_pts - length, s_pts, s_pts + length])
    i0 = np.searchsorted(s_ext, s_knots - half_window - 1e-9, side="left")
    i1 = np.searchsorted(s_ext, s_knots + half_window + 1e-9, side="right")
    out = np.interp(s_knots, s_pts, values, period=length)
    out = np.where(i1 > i0, np.inf, out)
    for off in range(int(np.max(i1 - i0, initial=0))):
        out = np.where(i0 + off < i1, np.minimum(out, values[np.mod(i0 + off, n)]), out)
    return out


def _ordered(lo, hi):
    """Where a lower bound passed the upper one, both become their midpoint."""
    mid = 0.5 * (lo + hi)
    return np.minimum(lo, mid), np.maximum(hi, mid)


def _iterate_qp(ref, nrm, lo, hi, ey, max_iters, tol, damped):
    """The IQP loop on the knots. Returns (ey, iterations, converged)."""
    min_iters = DAMPED_ITERS if damped else 1
    for it in range(1, max_iters + 1):
        q = ref + ey[:, None] * nrm
        k_mat, k0, w = _linear_curvature(ref, nrm, q)
        # sum_j w_j kappa_j^2 = x^T (K^T W K) x + 2 (K^T W k0)^T x + const.
        kw = (sp.diags(w) @ k_mat).tocsr()
        sol, solved = _solve_box_qp((k_mat.T @ kw).tocsr(), kw.T @ k0, lo, hi, ey)
        frac = min(1.0, it / DAMPED_ITERS) if damped else 1.0
        ey_new = ey + frac * (sol - ey)
        err = float(np.max(np.abs((k_mat @ ey_new + k0)
                                  - _three_point_curvature(ref + ey_new[:, None] * nrm))))
        ey = ey_new
        if it >= min_iters and err < tol and solved:
            return ey, it, True
    return ey, max_iters, False


def _validate_widths(n: int, w_left, w_right, half_width, margin):
    wl = np.asarray(w_left, np.float64)
    wr = np.asarray(w_right, np.float64)
    for name, w in (("w_left", wl), ("w_right", wr)):
        if w.shape != (n,):
            raise JaxraceError(f"{name} must have shape ({n},), got {w.shape}")
        if not np.isfinite(w).all():
            k = int(np.argmax(~np.isfinite(w)))
            raise JaxraceError(f"{name} has a non-finite value at index {k}")
    for name, v in (("half_width", half_width), ("margin", margin)):
        if not np.isfinite(v) or v < 0:
            raise JaxraceError(f"{name} must be a non-negative number of metres, got {v}")
    clearance = float(half_width) + float(margin)
    lo, hi = -(wr - clearance), wl - clearance
    if np.any(lo > hi):
        k = int(np.argmax(lo > hi))
        raise JaxraceError(
            f"the track is too narrow for the car at index {k}: width "
            f"{wl[k] + wr[k]:.2f} m < 2 * (half_width + margin) = {2 * clearance:.2f} m")
    return lo, hi


def min_curvature_offsets(
    xy,
    w_left,
    w_right,
    half_width: float,
    margin: float,
    step: float = DEFAULT_STEP_M,
    max_iters: int = DEFAULT_MAX_ITERS,
    tol: float = DEFAULT_TOL,
    *,
    normals=None,
) -> RacelineResult:
    """Minimum-curvature race line of a closed track, as lateral offsets.

    Args:
      xy: (N, 2) closed centre line in driving order (last point not repeated),
        roughly uniform spacing, m.
      w_left, w_right: (N,) distances from xy to the left / right edge along
        the normal, m.
      half_width: half the car's width, m.
      margin: extra clearance from each edge, m.
      step: spacing of the optimisation points, m.
      max_iters: most QP solves.
      tol: stop once the largest linearisation error of the curvature is
        below this, 1/m.
      normals: (N, 2) unit left normals of xy along which the widths were
        measured and ey is wanted (a Track's own); None for :func:`left_normals`.

    Returns:
      :class:`RacelineResult`; the line is ``race_line_xy(xy, result.ey, normals)``.
    """
    xy = _as_closed_xy(xy)
    n = len(xy)
    lo_pts, hi_pts = _validate_widths(n, w_left, w_right, half_width, margin)
    if not np.isfinite(step) or step <= 0:
        raise JaxraceError(f"step must be a positive number of metres, got {step}")
    if int(max_iters) < 1:
        raise JaxraceError(f"max_iters must be at least 1, got {max_iters}")

    # Reference at uniform arc length `step`.
    spline, u = _closed_spline(xy)
    length = u[-1]
    m = max(MIN_POINTS, int(round(length / step)))
    u_ref = np.arange(m) * (length / m)
    ref = spline(u_ref)
    d1 = spline(u_ref, 1)
    t_ref = d1 / np.linalg.norm(d1, axis=1, keepdims=True)
    nrm_ref = np.stack([-t_ref[:, 1], t_ref[:, 0]], axis=1)
    # Knot bounds: the tightest input-point bound within half a step either
    # side, so that the curve between knots also clears the edges there.
    s_pts = u[:-1]
    half = 0.5 * length / m
    lo, hi = _ordered(-_window_min(s_pts, -lo_pts, u_ref, length, half),
                      _window_min(s_pts, hi_pts, u_ref, length, half))

    nrm_pts = _point_normals(xy, normals)
    s_frac = s_pts / length
    ey = np.clip(np.zeros(m), lo, hi)
    iterations, converged = 0, False
    for attempt in range(BOUND_PASSES):
        ey, its, conv = _iterate_qp(ref, nrm_ref, lo, hi, ey, int(max_iters), float(tol),
                                    damped=attempt == 0)
        iterations += its
        converged = conv if attempt == 0 else (converged and conv)
        # Back to the input points: where each point's normal meets the
        # periodic spline through the optimised knots.
        ey_guess = np.interp(s_pts, u_ref, ey, period=length)
        ey_pts = _map_to_points(ref + ey[:, None] * nrm_ref, ey_guess, xy, nrm_pts, s_frac)
        over = np.maximum(ey_pts - hi_pts, 0.0)
        under = np.maximum(lo_pts - ey_pts, 0.0)
        if max(over.max(), under.max()) <= BOUND_SLACK_M:
            break
        # Tighten the two knots either side of an offending point by its
        # overshoot (and a little more) and solve again from where we are.
        over_k = -_window_min(s_pts, -over, u_ref, length, 1.01 * length / m)
        under_k = -_window_min(s_pts, -under, u_ref, length, 1.01 * length / m)
        lo, hi = _ordered(lo + under_k + BOUND_PAD_M * (under_k > 0),
                          hi - over_k - BOUND_PAD_M * (over_k > 0))
    ey_pts = np.clip(ey_pts, lo_pts, hi_pts)
    return RacelineResult(
        ey=ey_pts,
        iterations=iterations,
        kappa2_integral=kappa2_integral(xy + ey_pts[:, None] * nrm_pts),
        converged=converged,
    )



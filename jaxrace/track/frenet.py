"""Frenet coordinates on a :class:`~jaxrace.track.track.Track`, jit- and vmap-able.

Geometry. Between points i and i+1 the centre line is the straight segment
c(t) = c_i + t e_i (e_i = c_{i+1} - c_i, t in [0, 1]), and the normal is the
interpolated n(t) = n_i + t (n_{i+1} - n_i) of the unit left normals at the
points, so that the normal field is continuous and (s, ey) -> world is

    p(s, ey) = c(t) + ey * n(t) / |n(t)|,   s = (i + t) * ds.

World -> Frenet inverts this exactly: p - c(t) must be parallel to n(t), i.e.

    cross(w - t e, n_i + t dn) = 0,   w = p - c_i,

a quadratic in t whose root nearest the straight-segment projection is taken
in the cancellation-free form t = -2c / (b + sign(b) sqrt(b^2 - 4ac)). The
heading is interpolated the same way, and epsi = wrap(yaw - heading(s)).

Search. :func:`frenet_local` looks only at a window of points around a
previous progress ``s_hint`` (cost independent of the track length): it is
exact as long as the point moved less than the window since the hint, which a
car at 100 m/s and 100 Hz (1 m per step) always does. :func:`to_frenet` with
no hint searches every point; with a hint it searches locally and falls back
to the global search when the local answer is off the track.

Progress counts laps: the returned ``s`` is the progress nearest to the hint
(``s_hint + wrap(s_local - s_hint mod L)``), so it grows without bound over
laps and stays continuous across the start/finish seam.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxrace.track.track import Track

WINDOW_BACK = 3  # points behind the hint searched by the local search
WINDOW_AHEAD = 5  # points ahead


def wrap_angle(a):
    """Wraps angles to [-pi, pi)."""
    return (a + jnp.pi) % (2.0 * jnp.pi) - jnp.pi


def wrap_progress(ds_, length):
    """Wraps a progress difference to [-length/2, length/2)."""
    return (ds_ + 0.5 * length) % length - 0.5 * length


def _normals(track: Track):
    return jnp.stack([-jnp.sin(track.heading), jnp.cos(track.heading)], axis=-1)


def _cross(a, b):
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def _on_segment(track: Track, i, p):
    """Exact (t, ey, squared distance to the segment's footprint) for segment i."""
    n_pts = track.xy.shape[0]
    j = (i + 1) % n_pts
    c_i, c_j = track.xy[i], track.xy[j]
    normals = _normals(track)
    n_i, n_j = normals[i], normals[j]
    e = c_j - c_i
    dn = n_j - n_i
    w = p - c_i
    a = -_cross(e, dn)
    b = _cross(w, dn) - _cross(e, n_i)
    c = _cross(w, n_i)
    disc = jnp.maximum(b * b - 4.0 * a * c, 0.0)
    # b is close to -|e| (never 0 on a valid track), so the denominator is safe.
    den = b + jnp.where(b >= 0, 1.0, -1.0) * jnp.sqrt(disc)
    t_raw = -2.0 * c / den
    t = jnp.clip(t_raw, 0.0, 1.0)
    n_t = n_i + t * dn
    n_hat = n_t / jnp.linalg.norm(n_t)
    d = w - t * e
    ey = jnp.dot(d, n_hat)
    # Off-segment footprint: distance beyond the clamped end counts as error.
    resid = d - ey * n_hat
    return t, ey, jnp.dot(resid, resid)


def _project_near(track: Track, p, k):
    """Frenet (s_local, ey) of p given its nearest point index k (both adjacent segments)."""
    n_pts = track.xy.shape[0]
    km1 = (k - 1) % n_pts
    t0, ey0, r0 = _on_segment(track, km1, p)
    t1, ey1, r1 = _on_segment(track, k, p)
    first = r0 < r1
    seg = jnp.where(first, km1, k)
    t = jnp.where(first, t0, t1)
    ey = jnp.where(first, ey0, ey1)
    return seg, t, ey


def _finish(track: Track, seg, t, ey, yaw, s_hint):
    n_pts = track.xy.shape[0]
    s_local = (seg.astype(jnp.float32) + t) * track.ds
    j = (seg + 1) % n_pts
    heading = track.heading[seg] + t * wrap_angle(track.heading[j] - track.heading[seg])
    epsi = wrap_angle(yaw - heading)
    if s_hint is None:
        s = s_local
    else:
        s = s_hint + wrap_progress(s_local - jnp.mod(s_hint, track.length), track.length)
    return s, ey, epsi


def frenet_global(track: Track, xy, yaw):
    """World -> Frenet by a search over every point. One point: xy (2,), yaw ().

    Returns:
      (s, ey, epsi): s in [0, length), m; ey m left positive; epsi rad.
    """
    xy = jnp.asarray(xy, jnp.float32)
    d2 = jnp.sum((track.xy - xy) ** 2, axis=-1)
    k = jnp.argmin(d2)
    seg, t, ey = _project_near(track, xy, k)
    return _finish(track, seg, t, ey, yaw, None)


def frenet_local(track: Track, xy, yaw, s_hint):
    """World -> Frenet searching a window around the progress ``s_hint`` (m, counts laps).

    Cost is independent of the track length. Returns (s, ey, epsi) with s the
    progress nearest to ``s_hint``.
    """
    xy = jnp.asarray(xy, jnp.float32)
    n_pts = track.xy.shape[0]
    i0 = jnp.floor(jnp.mod(s_hint, track.length) / track.ds).astype(jnp.int32)
    idx = (i0 + jnp.arange(-WINDOW_BACK, WINDOW_AHEAD + 1)) % n_pts
    d2 = jnp.sum((track.xy[idx] - xy) ** 2, axis=-1)
    k = idx[jnp.argmin(d2)]
    seg, t, ey = _project_near(track, xy, k)
    return _finish(track, seg, t, ey, yaw, s_hint)


def to_frenet(track: Track, xy, yaw=0.0, s_hint=None):
    """World (x, y, yaw) -> Frenet (s, ey, epsi) for one point.

    With ``s_hint`` (the previous progress), a local search with a global
    fallback when the local answer lies off the track (under vmap both
    branches run, as for any ``lax.cond``); without it, a global search.
    """
    yaw = jnp.asarray(yaw, jnp.float32)
    if s_hint is None:
        return frenet_global(track, xy, yaw)
    s_hint = jnp.asarray(s_hint, jnp.float32)
    local = frenet_local(track, xy, yaw, s_hint)
    limit = jnp.maximum(jnp.max(track.w_left), jnp.max(track.w_right)) + 5.0

    def fallback(_):
        s, ey, epsi = frenet_global(track, xy, yaw)
        return (s_hint + wrap_progress(s - jnp.mod(s_hint, track.length), track.length), ey, epsi)

    return jax.lax.cond(jnp.abs(local[1]) > limit, fallback, lambda _: local, None)


def periodic_rows(track: Track, s, which=None):
    """Rows (i, j) of the two track points around progress s (any lap) and the fraction t between them.

    Args:
      track: one track, or K tracks stacked by :func:`~jaxrace.track.track.stack_tracks`
        (per-point arrays (K, N, ...), ``length`` and ``ds`` (K,)).
      s: progress, m (any shape).
      which: None for one track; for stacked tracks the track of each s (its shape, int), and the
        rows then index the per-point arrays flattened to (K * N, ...).

    Returns:
      (i, j, t): int32 rows and the fraction, each of s's shape.
    """
    n_pts = track.xy.shape[-2]
    length, ds = track.length, track.ds
    if which is not None:
        length, ds = length[which], ds[which]
    u = jnp.mod(s, length) / ds
    i = jnp.floor(u).astype(jnp.int32) % n_pts
    t = u - jnp.floor(u)
    j = (i + 1) % n_pts
    if which is not None:
        base = jnp.asarray(which, jnp.int32) * n_pts
        i, j = base + i, base + j
    return i, j, t


def interp_periodic(track: Track, values, s, which=None):
    """Linear interpolation of a per-point array (N, ...) at progress s (any lap).

    With stacked tracks (:func:`periodic_rows`' ``which``), ``values`` is (K, N, ...).
    """
    i, j, t = periodic_rows(track, s, which)
    if which is not None:
        values = values.reshape((-1,) + values.shape[2:])
    t = t.reshape(t.shape + (1,) * (values.ndim - 1))
    return values[i] * (1.0 - t) + values[j] * t


def from_frenet(track: Track, s, ey):
    """Frenet (s, ey) -> world (x, y) and centre line heading, for one point.

    Returns:
      (xy (2,), heading ()).
    """
    n_pts = track.xy.shape[0]
    u = jnp.mod(jnp.asarray(s, jnp.float32), track.length) / track.ds
    i = jnp.floor(u).astype(jnp.int32) % n_pts
    t = u - jnp.floor(u)
    j = (i + 1) % n_pts
    normals = _normals(track)
    c = track.xy[i] + t * (track.xy[j] - track.xy[i])
    n_t = normals[i] + t * (normals[j] - normals[i])
    n_hat = n_t / jnp.linalg.norm(n_t)
    heading = track.heading[i] + t * wrap_angle(track.heading[j] - track.heading[i])
    return c + ey * n_hat, wrap_angle(heading)

"""Race line and speed profile for a :class:`~jaxrace.track.track.Track`.

Glue between the track and the host-side solvers: the minimum-curvature
offsets (:mod:`jaxrace.track.raceline`) are computed on the resampled centre
line with the car's half width plus a safety margin kept from each edge, then
the speed profile (:mod:`jaxrace.track.speed`) runs over the race line's own
curvature with the vehicle's g-g-v limits and the track's banking.
"""

from __future__ import annotations

import numpy as np
import jax.numpy as jnp

from jaxrace.track.raceline import closed_curvature, min_curvature_offsets
from jaxrace.track.speed import GGVLimits, speed_profile
from jaxrace.track.track import Track

RACELINE_MARGIN_M = 0.75  # kept between the car's side and the track edge
GRAVITY = 9.81


def ggv_from_vehicle(params=None) -> GGVLimits:
    """g-g-v limits of one car (AV-21 defaults when ``params`` is None)."""
    from jaxrace.vehicle.params import av21, ggv_limits

    params = av21() if params is None else params
    return ggv_limits(params)


def with_raceline(track: Track, vehicle=None, margin: float = RACELINE_MARGIN_M) -> Track:
    """Returns the track with ``raceline_ey``, ``raceline_v`` and ``raceline_ax`` filled in."""
    limits = ggv_from_vehicle(vehicle)
    half_width = float(np.asarray(vehicle.width if vehicle is not None else _default_width())) / 2
    xy = np.asarray(track.xy, np.float64)
    result = min_curvature_offsets(xy, np.asarray(track.w_left, np.float64),
                                   np.asarray(track.w_right, np.float64), half_width, margin)
    ey = np.asarray(result.ey, np.float64)
    normals = np.stack([-np.sin(np.asarray(track.heading, np.float64)),
                        np.cos(np.asarray(track.heading, np.float64))], axis=1)
    line = xy + ey[:, None] * normals
    kappa, ds = closed_curvature(line)
    profile = speed_profile(kappa, ds, limits, bank=np.asarray(track.bank, np.float64))
    return track.replace(
        raceline_ey=jnp.asarray(ey, jnp.float32),
        raceline_v=jnp.asarray(profile.v, jnp.float32),
        raceline_ax=jnp.asarray(profile.ax, jnp.float32),
    )


def _default_width():
    from jaxrace.vehicle.params import av21

    return av21().width

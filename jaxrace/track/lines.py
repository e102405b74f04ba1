"""Race line and speed profile for a :class:`~jaxrace.track.track.Track`.

Glue between the track and the host-side solvers: the minimum-curvature
offsets (:mod:`jaxrace.track.raceline`) are computed on the resampled centre
line along the track's own normals, keeping the car's half width plus
``RACELINE_MARGIN_M`` from each edge, then the speed profile
(:mod:`jaxrace.track.speed`) runs over the race line's own curvature with a
car's g-g-v limits and the track's banking. The car enters only through its
limits and half width: the track layer does not know the vehicle model
(:func:`jaxrace.race.tracks.race_track` supplies them from a
:class:`~jaxrace.vehicle.params.VehicleParams`).
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from jaxrace.track.raceline import closed_curvature, min_curvature_offsets, race_line_xy
from jaxrace.track.speed import GGVLimits, speed_profile
from jaxrace.track.track import Track

RACELINE_MARGIN_M = 1.0  # kept between the car's side and the track edge (walls are hard)
# Grip (m/s^2) a race line's speed profile leaves for the tracking controller's
# corrections (`jaxrace.track.speed.GGVLimits.grip_margin`): a lateral loop of
# bandwidth w ~ 3-4 rad/s correcting e ~ 0.2 m needs about w^2 e ~ 2-3 m/s^2.
# Planned at the limit, the forward controller runs wide on road courses (it
# enters corners with no grip left to correct); power-limited ovals never
# reach the margin, so their profiles do not change.
PROFILE_GRIP_MARGIN = 2.5


def with_raceline(track: Track, limits: GGVLimits, half_width: float, margin: float = RACELINE_MARGIN_M) -> Track:
    """Returns the track with ``raceline_ey``, ``raceline_v`` and ``raceline_ax`` filled in.

    Args:
      track: the track (its geometry).
      limits: the car's point-mass g-g-v limits.
      half_width: half the car's width, m.
      margin: kept between the car's side and each edge, m.
    """
    xy = np.asarray(track.xy, np.float64)
    heading = np.asarray(track.heading, np.float64)
    normals = np.stack([-np.sin(heading), np.cos(heading)], axis=1)
    result = min_curvature_offsets(xy, np.asarray(track.w_left, np.float64),
                                   np.asarray(track.w_right, np.float64), half_width, margin,
                                   normals=normals)
    ey = np.asarray(result.ey, np.float64)
    kappa, ds = closed_curvature(race_line_xy(xy, ey, normals))
    profile = speed_profile(kappa, ds, limits, bank=np.asarray(track.bank, np.float64))
    return track.replace(
        raceline_ey=jnp.asarray(ey, jnp.float32),
        raceline_v=jnp.asarray(profile.v, jnp.float32),
        raceline_ax=jnp.asarray(profile.ax, jnp.float32),
    )

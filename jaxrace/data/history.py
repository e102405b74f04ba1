"""The pose history of every car: what a driver that plans from past paths keeps in its state.

A :class:`History` holds the last R = ``past_steps + 1`` poses of every car
of one race, oldest first, in the channels of
:class:`~jaxrace.data.features.RaceArrays` (x, y, yaw, vx, active) with
the progress s beside them. :func:`history_features` computes the TPP
features of one car from it exactly as :func:`~jaxrace.data.features.tpp_features`
computes them from the dataset's records at the newest row, so a planner
sees in closed loop what it saw in training.
"""

from __future__ import annotations

import jax.numpy as jnp
from flax import struct

from jaxrace.data.features import FeatureConfig, RaceArrays, TPPFeatures, tpp_features
from jaxrace.race.state import RaceState
from jaxrace.track.track import Track


@struct.dataclass
class History:
    """The last R = past_steps + 1 poses of every car, oldest first.

    Attributes:
      pose: (R, C, 5) world x, y (m), yaw (rad), vx (m/s), active (0/1).
      s: (R, C) progress, m.
    """

    pose: jnp.ndarray
    s: jnp.ndarray


def _pose(state: RaceState):
    cars = state.cars
    return jnp.stack([cars.x, cars.y, cars.yaw, cars.vx, state.active.astype(jnp.float32)], axis=-1)


def init_history(features: FeatureConfig, state: RaceState) -> History:
    """A history holding the current pose at every row."""
    rows = features.past_steps + 1
    return History(pose=jnp.broadcast_to(_pose(state), (rows,) + _pose(state).shape),
                   s=jnp.broadcast_to(state.s, (rows,) + state.s.shape))


def push_history(hist: History, state: RaceState) -> History:
    """Drops the oldest row and appends the current pose."""
    return History(pose=jnp.concatenate([hist.pose[1:], _pose(state)[None]]),
                   s=jnp.concatenate([hist.s[1:], state.s[None]]))


def history_features(features: FeatureConfig, track: Track, hist: History, car) -> TPPFeatures:
    """The TPP features of ``car`` at the newest row of ``hist`` (jit-able, one race).

    The feature extractor also reads the future rows of its window; they are
    padded with the current pose (the future path it returns is not used).
    """
    pad = features.future_steps
    pose = jnp.concatenate([hist.pose, jnp.broadcast_to(hist.pose[-1], (pad,) + hist.pose.shape[1:])])
    s = jnp.concatenate([hist.s, jnp.broadcast_to(hist.s[-1], (pad,) + hist.s.shape[1:])])
    return tpp_features(features, track, RaceArrays(pose=pose, s=s), features.past_steps, car)

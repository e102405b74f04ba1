"""Model inputs computed in JAX from the raw dataset records (DESIGN.md section 6).

Everything is written for one sample, (time row ``t``, ego car slot ``car``)
of a :class:`RaceArrays`, and vmapped over a batch by :func:`batch_features`.
All positions are in the ego frame at time t: origin at the ego car's centre
of gravity, x forward along its heading, y to the left,

    p_ego = R(-yaw_0) (p_world - p_0),    yaw_ego = wrap(yaw - yaw_0).

TPP inputs (:class:`TPPFeatures`), with P = past_s / past_interval_s points,
stride k = past_interval_s * 100 steps:

* ``ego_past`` (P, 4): the ego car at steps t - P k, ..., t - k (oldest
  first; the current pose is the origin), channels :data:`PAST_CHANNELS`
  (x, y, relative yaw, longitudinal speed). Motion dropout (ChauffeurNet, as
  in the original study) replaces it by zeros with probability
  ``motion_dropout`` and sets ``past_dropped``.
* ``env`` (A, 6): with s_0 the ego's progress, the points at s_0 + j * step
  (j = 1..A, A = ahead_m / ahead_step_m) of the race line
  (ey = raceline_ey(s)), the left edge (ey = w_left(s)) and the right edge
  (ey = -w_right(s)), each the map of :func:`jaxrace.track.frenet.from_frenet`
  (evaluated by :func:`lines_ahead`); channels :data:`ENV_CHANNELS`. Without
  the race line (``use_raceline=False``, the ablation) the first two channels
  are left out: (A, 4).
* ``opponents`` (K, P, 4): the K nearest other active cars whose centre is
  within ``opponent_range_m`` of the ego at time t, nearest first, over the
  same past steps and channels as ``ego_past``; ``opponents_mask`` (K,) is 1
  for a present opponent. Absent opponents, and past steps at which an
  opponent was inactive, are zeros.
* ``future`` (H, 2): the ego path at t + f, t + 2f, ..., f = 100 /
  future_rate_hz steps, up to the largest horizon (the density model's
  target); ``future_by_horizon`` holds the first round(h * rate) points for
  each horizon h of ``horizons_s``.
* ``speed`` (): the ego's longitudinal speed at t, m/s.

RCP inputs (:class:`RCPFeatures`), all at step t: cross-track error to the
race line e = ey - raceline_ey(s), longitudinal speed, actual steering angle,
the forward controller's steering at look-ahead 4, 10, 15, 24 m and its
acceleration; target = (steer_cmd - fwd_steer[10 m], accel_cmd - fwd_accel),
the residual the RCP learns (its loss is lambda * steer error^2 +
(1 - lambda) * accel error^2 on this target).

A sample is valid (:func:`valid_samples`) when the ego is active at every
step from t - P k to t + H f, so the full past and future lie inside the
episode. Scene selectors (:func:`solo_mask`, :func:`four_player_mask`) pick
the evaluation scenes of the original study.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Mapping, Sequence

import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
from flax import struct

from jaxrace.config import flag, integer, number
from jaxrace.control.forward import RCP_LOOKAHEADS_M, ForwardConfig
from jaxrace.data.format import SAMPLE_RATE_HZ
from jaxrace.errors import JaxraceError
from jaxrace.race import events
from jaxrace.track.frenet import interp_periodic, periodic_rows, wrap_angle
from jaxrace.track.track import Track

PAST_INTERVALS_S = (0.01, 0.02, 0.05)  # the original study's ablation
PAST_CHANNELS = ("x", "y", "yaw", "vx")  # m, m, rad (relative to the ego's yaw), m/s
ENV_CHANNELS = ("raceline_x", "raceline_y", "left_x", "left_y", "right_x", "right_y")  # m, ego frame
RCP_CHANNELS = ("ey", "steer", "fwd_steer_4", "fwd_steer_10", "fwd_steer_15", "fwd_steer_24",
                "fwd_accel", "steer_cmd", "accel_cmd")  # RaceArrays.rcp
RCP_INPUTS = ("cross_track", "speed", "steer", "fwd_steer_4", "fwd_steer_10", "fwd_steer_15",
              "fwd_steer_24", "fwd_accel")  # RCPFeatures.inputs
DEFAULT_LOOKAHEAD_INDEX = RCP_LOOKAHEADS_M.index(ForwardConfig.lookahead_m)  # 10 m
SOLO_RADIUS_M = 60.0  # no other active car this close: a solo scene
FOUR_PLAYER_RADIUS_M = 50.0  # at least three others this close: a four-player scene
_TOL = 1e-6


def _is_multiple(a: float, b: float) -> bool:
    q = a / b
    return abs(q - round(q)) < _TOL * max(1.0, abs(q))


def _real(name: str, value) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise JaxraceError(f"FeatureConfig.{name} must be a number, got {value!r}")
    value = float(value)
    if not math.isfinite(value):
        raise JaxraceError(f"FeatureConfig.{name} must be finite, got {value!r}")
    return value


@dataclasses.dataclass(frozen=True)
class FeatureConfig:
    """What the feature extractor computes (static, hashable).

    Attributes:
      past_s: length of the past windows (ego and opponents), s.
      past_interval_s: their sampling interval, s: 0.01, 0.02 or 0.05.
      ahead_m: how far ahead the race line and edges reach, m.
      ahead_step_m: their spacing, m.
      num_opponents: K, the nearest opponents kept.
      opponent_range_m: perception range for opponents, m (centre distance).
      horizons_s: planning horizons, s, increasing; the future path reaches
        the largest.
      future_rate_hz: sampling rate of the future path, Hz (divides 100).
      motion_dropout: probability of replacing the ego past by zeros.
      use_raceline: give the race line as an input (False: the ablation).
    """

    past_s: float = 0.5
    past_interval_s: float = 0.02
    ahead_m: float = 100.0
    ahead_step_m: float = 1.0
    num_opponents: int = 3
    opponent_range_m: float = 60.0
    horizons_s: tuple[float, ...] = (1.0, 1.5)
    future_rate_hz: float = 10.0
    motion_dropout: float = 0.0
    use_raceline: bool = True

    def __post_init__(self):
        set_ = lambda name, v: object.__setattr__(self, name, v)  # noqa: E731 (frozen)
        interval = _real("past_interval_s", self.past_interval_s)
        if not any(abs(interval - c) < 1e-9 for c in PAST_INTERVALS_S):
            raise JaxraceError(f"FeatureConfig.past_interval_s must be one of "
                               f"{', '.join(map(str, PAST_INTERVALS_S))} s, got {self.past_interval_s!r}")
        set_("past_interval_s", interval)
        past = _real("past_s", self.past_s)
        if not past > 0 or not _is_multiple(past, interval) or round(past / interval) < 1:
            raise JaxraceError(f"FeatureConfig.past_s must be a positive multiple of past_interval_s "
                               f"= {interval} s, got {self.past_s!r}")
        set_("past_s", past)
        step = _real("ahead_step_m", self.ahead_step_m)
        if not step > 0:
            raise JaxraceError(f"FeatureConfig.ahead_step_m must be positive, got {self.ahead_step_m!r}")
        ahead = _real("ahead_m", self.ahead_m)
        if not ahead > 0 or not _is_multiple(ahead, step):
            raise JaxraceError(f"FeatureConfig.ahead_m must be a positive multiple of ahead_step_m "
                               f"= {step} m, got {self.ahead_m!r}")
        set_("ahead_step_m", step)
        set_("ahead_m", ahead)
        set_("num_opponents", integer("FeatureConfig.num_opponents", self.num_opponents, what="an integer >= 1"))
        rng = _real("opponent_range_m", self.opponent_range_m)
        if not rng > 0:
            raise JaxraceError(f"FeatureConfig.opponent_range_m must be positive, got {self.opponent_range_m!r}")
        set_("opponent_range_m", rng)
        rate = _real("future_rate_hz", self.future_rate_hz)
        if not rate > 0 or not _is_multiple(SAMPLE_RATE_HZ, rate):
            raise JaxraceError(f"FeatureConfig.future_rate_hz must divide the {SAMPLE_RATE_HZ} Hz record "
                               f"rate, got {self.future_rate_hz!r}")
        set_("future_rate_hz", rate)
        hs = self.horizons_s
        if isinstance(hs, (int, float)):
            hs = (hs,)
        try:
            hs = tuple(_real("horizons_s", h) for h in hs)
        except TypeError:
            raise JaxraceError(f"FeatureConfig.horizons_s must be a sequence of seconds, got {hs!r}") from None
        if not hs:
            raise JaxraceError("FeatureConfig.horizons_s must name at least one horizon, got ()")
        for h in hs:
            if not h > 0 or not _is_multiple(h * rate, 1.0):
                raise JaxraceError(f"FeatureConfig.horizons_s: horizon {h!r} s is not a positive multiple "
                                   f"of the future sampling period 1/{rate:g} s")
        if any(b <= a for a, b in zip(hs, hs[1:])):
            raise JaxraceError(f"FeatureConfig.horizons_s must be increasing, got {hs!r}")
        set_("horizons_s", hs)
        set_("motion_dropout", number("FeatureConfig.motion_dropout", self.motion_dropout, 0.0, 1.0,
                                      what="a probability in [0, 1]"))
        set_("use_raceline", flag("FeatureConfig.use_raceline", self.use_raceline))

    # Derived sizes (all static).

    @property
    def past_stride(self) -> int:
        """Record steps between past points."""
        return int(round(self.past_interval_s * SAMPLE_RATE_HZ))

    @property
    def num_past(self) -> int:
        """P, points of a past window."""
        return int(round(self.past_s / self.past_interval_s))

    @property
    def past_steps(self) -> int:
        """Record steps a sample needs before t."""
        return self.num_past * self.past_stride

    @property
    def num_ahead(self) -> int:
        """A, points of the race line and of each edge."""
        return int(round(self.ahead_m / self.ahead_step_m))

    @property
    def env_channels(self) -> tuple[str, ...]:
        return ENV_CHANNELS if self.use_raceline else ENV_CHANNELS[2:]

    @property
    def future_stride(self) -> int:
        """Record steps between future points."""
        return int(round(SAMPLE_RATE_HZ / self.future_rate_hz))

    @property
    def horizon_points(self) -> tuple[int, ...]:
        """Future points of each horizon."""
        return tuple(int(round(h * self.future_rate_hz)) for h in self.horizons_s)

    @property
    def num_future(self) -> int:
        """H, future points up to the largest horizon."""
        return self.horizon_points[-1]

    @property
    def future_steps(self) -> int:
        """Record steps a sample needs after t."""
        return self.num_future * self.future_stride


# ---------------------------------------------------------------------------
# Data classes.


@struct.dataclass
class RaceArrays:
    """The record fields the features read, one or several races stacked in time.

    Several races are concatenated along the time axis (rows); a sample's
    windows never cross into a neighbour because :func:`valid_samples` keeps
    them inside its own race.

    Attributes:
      pose: (T, C, 5) float32 world x, y (m), yaw (rad), vx (m/s), active (0/1).
      s: (T, C) float32 progress along the centre line, m, counting laps.
      rcp: (T, C, 9) float32 :data:`RCP_CHANNELS` (ey m, steer rad,
        fwd_steer at 4/10/15/24 m rad, fwd_accel m/s^2, steer_cmd rad,
        accel_cmd m/s^2), or None when only TPP features are needed.
    """

    pose: jnp.ndarray
    s: jnp.ndarray
    rcp: jnp.ndarray | None = None

    @property
    def num_rows(self) -> int:
        return int(self.pose.shape[0])

    @property
    def num_cars(self) -> int:
        return int(self.pose.shape[1])


@struct.dataclass
class TPPFeatures:
    """Trajectory planning policy inputs and target of one sample (batched: a leading B axis).

    Attributes:
      ego_past: (P, 4) ego positions x, y (m), yaw (rad), vx (m/s) at
        t - P k .. t - k, ego frame; zeros when dropped.
      past_dropped: () float32, 1.0 when motion dropout removed ``ego_past``.
      env: (A, 6) race line, left edge, right edge x, y (m) ahead, ego frame;
        (A, 4) without the race line.
      opponents: (K, P, 4) the K nearest opponents' past, same channels, nearest first.
      opponents_mask: (K,) float32, 1.0 for a present opponent.
      future: (H, 2) ego future x, y (m) at the future rate, ego frame.
      future_by_horizon: one (H_h, 2) array per horizon of ``horizons_s``.
      speed: () ego longitudinal speed at t, m/s.
    """

    ego_past: jnp.ndarray
    past_dropped: jnp.ndarray
    env: jnp.ndarray
    opponents: jnp.ndarray
    opponents_mask: jnp.ndarray
    future: jnp.ndarray
    future_by_horizon: tuple[jnp.ndarray, ...]
    speed: jnp.ndarray


@struct.dataclass
class RCPFeatures:
    """Residual control policy inputs and target of one sample (batched: a leading B axis).

    Attributes:
      cross_track: () ey - raceline_ey(s), m.
      speed: () longitudinal speed, m/s.
      steer: () actual road-wheel angle, rad.
      fwd_steer: (4,) forward controller steering at look-ahead 4, 10, 15, 24 m, rad.
      fwd_accel: () forward controller acceleration, m/s^2.
      inputs: (8,) the above stacked, :data:`RCP_INPUTS`.
      forward: (2,) forward command at the default look-ahead (10 m): steer rad, accel m/s^2.
      expert: (2,) the expert's command: steer_cmd rad, accel_cmd m/s^2.
      target: (2,) expert - forward, the residual to learn.
    """

    cross_track: jnp.ndarray
    speed: jnp.ndarray
    steer: jnp.ndarray
    fwd_steer: jnp.ndarray
    fwd_accel: jnp.ndarray
    inputs: jnp.ndarray
    forward: jnp.ndarray
    expert: jnp.ndarray
    target: jnp.ndarray


# ---------------------------------------------------------------------------
# Host side: records -> arrays.


def track_from_shared(shared: Mapping[str, Any]) -> Track:
    """The :class:`Track` of a dataset's shared geometry (``Dataset.track()``).

    Args:
      shared: xy (N, 2), w_left, w_right, bank, heading, curvature,
        raceline_ey, raceline_v (N,), length_m, name.
    """
    need = ("xy", "w_left", "w_right", "heading", "raceline_ey", "length_m")
    missing = [k for k in need if k not in shared]
    if missing:
        raise JaxraceError(f"track geometry lacks {missing} (have {sorted(shared)})")
    xy = np.asarray(shared["xy"], np.float32)
    n = xy.shape[0]
    if xy.ndim != 2 or xy.shape[1] != 2 or n < 2:
        raise JaxraceError(f"track geometry: xy must have shape (N, 2), got {xy.shape}")
    length = float(shared["length_m"])
    if not length > 0:
        raise JaxraceError(f"track geometry: length_m must be positive, got {shared['length_m']!r}")

    def arr(name):
        a = np.asarray(shared.get(name, np.zeros(n)), np.float32)
        if a.shape != (n,):
            raise JaxraceError(f"track geometry: {name} must have shape ({n},), got {a.shape}")
        return jnp.asarray(a)

    return Track(xy=jnp.asarray(xy), heading=arr("heading"), curvature=arr("curvature"),
                 w_left=arr("w_left"), w_right=arr("w_right"), bank=arr("bank"),
                 raceline_ey=arr("raceline_ey"), raceline_v=arr("raceline_v"),
                 raceline_ax=arr("raceline_ax"), length=jnp.asarray(length, jnp.float32),
                 ds=jnp.asarray(length / n, jnp.float32), name=str(shared.get("name", "track")))


def same_track(a: Mapping[str, Any], b: Mapping[str, Any]) -> bool:
    """Whether two shards' shared geometries (``Dataset.track()``) are the same track: name,
    centre line and race line equal."""
    if a.get("name") != b.get("name") or np.shape(a.get("xy")) != np.shape(b.get("xy")):
        return False
    return bool(np.array_equal(np.asarray(a["xy"]), np.asarray(b["xy"]))
                and np.array_equal(np.asarray(a.get("raceline_ey")), np.asarray(b.get("raceline_ey"))))


def _check_race(race: Mapping[str, Any], fields: Sequence[str]) -> tuple[int, int]:
    missing = [f for f in fields if f not in race]
    if missing:
        raise JaxraceError(f"race records lack fields {missing}")
    shape = np.shape(race[fields[0]])[:2]
    if len(shape) != 2:
        raise JaxraceError(f"race field {fields[0]!r} must have shape (T, C), got {np.shape(race[fields[0]])}")
    for f in fields:
        if np.shape(race[f])[:2] != shape:
            raise JaxraceError(f"race field {f!r} has shape {np.shape(race[f])}, "
                               f"field {fields[0]!r} has (T, C) = {shape}")
    return shape


_POSE_FIELDS = ("x", "y", "yaw", "vx", "active")
_RCP_FIELDS = ("ey", "steer", "fwd_steer", "fwd_accel", "steer_cmd", "accel_cmd")


def host_race_arrays(race: Mapping[str, Any], rcp: bool = True, num_cars: int | None = None
                     ) -> dict[str, np.ndarray | None]:
    """NumPy float32 ``pose``, ``s`` and ``rcp`` arrays of one race's records.

    Args:
      race: field -> (T, C, ...) array, as ``Dataset.race(k)`` gives.
      rcp: also pack the RCP fields.
      num_cars: pad the car axis with inactive slots to this many.
    """
    t_len, c = _check_race(race, _POSE_FIELDS + ("s",) + (_RCP_FIELDS if rcp else ()))
    pose = np.stack([np.asarray(race[f], np.float32) for f in _POSE_FIELDS], axis=-1)
    pose[..., 4] = np.asarray(race["active"]) != 0
    s = np.asarray(race["s"], np.float32)
    out = None
    if rcp:
        fwd = np.asarray(race["fwd_steer"], np.float32)
        if fwd.shape != (t_len, c, len(RCP_LOOKAHEADS_M)):
            raise JaxraceError(f"race field 'fwd_steer' must have shape (T, C, {len(RCP_LOOKAHEADS_M)}), "
                               f"got {fwd.shape}")
        cols = [np.asarray(race[f], np.float32)[..., None] for f in ("ey", "steer")]
        cols += [fwd] + [np.asarray(race[f], np.float32)[..., None] for f in ("fwd_accel", "steer_cmd", "accel_cmd")]
        out = np.concatenate(cols, axis=-1)
    if num_cars is not None and num_cars > c:
        pad = num_cars - c
        pose = np.pad(pose, ((0, 0), (0, pad), (0, 0)))
        s = np.pad(s, ((0, 0), (0, pad)))
        out = None if out is None else np.pad(out, ((0, 0), (0, pad), (0, 0)))
    return {"pose": pose, "s": s, "rcp": out}


def race_arrays(race: Mapping[str, Any], rcp: bool = True) -> RaceArrays:
    """Device :class:`RaceArrays` of one race (``Dataset.race(k)``), rows = steps."""
    h = host_race_arrays(race, rcp=rcp)
    return RaceArrays(pose=jnp.asarray(h["pose"]), s=jnp.asarray(h["s"]),
                      rcp=None if h["rcp"] is None else jnp.asarray(h["rcp"]))


def _active(race) -> np.ndarray:
    if isinstance(race, RaceArrays):
        return np.asarray(race.pose[..., 4]) > 0.5
    return np.asarray(race["active"]) != 0


def valid_mask(race, config: FeatureConfig) -> np.ndarray:
    """(T, C) bool: the ego is active at every step of [t - past_steps, t + future_steps].

    Args:
      race: one race's records (``Dataset.race(k)``) or its :class:`RaceArrays`.
      config: sets the window lengths.
    """
    active = _active(race)
    t_len = active.shape[0]
    lo, hi = config.past_steps, config.future_steps
    out = np.zeros_like(active)
    if t_len <= lo + hi:
        return out
    csum = np.concatenate([np.zeros((1,) + active.shape[1:], np.int64), np.cumsum(active, axis=0)], axis=0)
    width = lo + hi + 1
    window = csum[width:] - csum[:-width]  # active steps in [t - lo, t + hi] for t = lo .. T-1-hi
    out[lo:t_len - hi] = window == width
    return out


def valid_samples(race, config: FeatureConfig) -> tuple[np.ndarray, np.ndarray]:
    """Index arrays (t, car) of the valid TPP samples of one race, ordered by t then car.

    Args:
      race: one race's records (``Dataset.race(k)``) or its :class:`RaceArrays`.
      config: sets the window lengths.

    Returns:
      (t (M,), car (M,)) int32.
    """
    t, c = np.nonzero(valid_mask(race, config))
    return t.astype(np.int32), c.astype(np.int32)


def neighbour_count(race, radius_m: float) -> np.ndarray:
    """(T, C) int: other active cars whose centre is within ``radius_m`` of each car.

    Args:
      race: records with x, y, active (T, C), or a :class:`RaceArrays`.
      radius_m: distance, m (inclusive).
    """
    radius_m = float(radius_m)
    if not radius_m > 0:
        raise JaxraceError(f"scene radius must be positive, got {radius_m!r} m")
    # In the records' float32: a distance is off by about 1e-5 m, at several
    # times the speed of float64 arithmetic.
    if isinstance(race, RaceArrays):
        xy = np.asarray(race.pose[..., :2], np.float32)
    else:
        _check_race(race, ("x", "y", "active"))
        xy = np.stack([np.asarray(race["x"], np.float32), np.asarray(race["y"], np.float32)], -1)
    active = _active(race)
    out = np.zeros(active.shape, np.int64)
    for t0 in range(0, active.shape[0], 4096):  # (rows, C, C) pair distances, bounded memory
        p = xy[t0:t0 + 4096]
        out[t0:t0 + 4096] = events.within(p[..., 0], p[..., 1], active[t0:t0 + 4096], radius_m).sum(axis=-1)
    return out


def solo_mask(race, radius_m: float = SOLO_RADIUS_M) -> np.ndarray:
    """(T, C) bool: an active car with no other active car within ``radius_m`` (a solo scene)."""
    return _active(race) & (neighbour_count(race, radius_m) == 0)


def four_player_mask(race, radius_m: float = FOUR_PLAYER_RADIUS_M, min_others: int = 3) -> np.ndarray:
    """(T, C) bool: an active car with at least ``min_others`` other active cars within
    ``radius_m`` (the study's four-player scenes: four cars within 50 m)."""
    integer("min_others", min_others, what="an integer >= 1")
    return _active(race) & (neighbour_count(race, radius_m) >= min_others)


SCENES = {"solo": solo_mask, "four_player": four_player_mask}


def scene_mask(race, scene: str | None) -> np.ndarray:
    """(T, C) bool mask of ``scene`` ("solo", "four_player"), all True for None."""
    if scene is None:
        return np.ones(_active(race).shape, bool)
    if scene not in SCENES:
        raise JaxraceError(f"unknown scene {scene!r}; choose one of {sorted(SCENES)}")
    return SCENES[scene](race)


# ---------------------------------------------------------------------------
# One sample.


def _ego_frame(origin, xy):
    """World xy (..., 2) -> ego frame of origin (x, y, yaw)."""
    c, s = jnp.cos(origin[2]), jnp.sin(origin[2])
    d = xy - origin[:2]
    return jnp.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], axis=-1)


def _window(origin, pose):
    """Pose rows (..., 5) -> ego-frame PAST_CHANNELS (..., 4)."""
    xy = _ego_frame(origin, pose[..., :2])
    yaw = wrap_angle(pose[..., 2] - origin[2])
    return jnp.concatenate([xy, yaw[..., None], pose[..., 3:4]], axis=-1)


def _line_table(track: Track, use_raceline: bool):
    """(N, 4 + L) per track point: centre x, y, unit left normal, then the offsets
    ey of the L lines (race line, left edge, right edge); (K * N, 4 + L) for stacked tracks."""
    normals = jnp.stack([-jnp.sin(track.heading), jnp.cos(track.heading)], axis=-1)
    offsets = [track.w_left, -track.w_right]
    if use_raceline:
        offsets.insert(0, track.raceline_ey)
    table = jnp.concatenate([track.xy, normals, jnp.stack(offsets, axis=-1)], axis=-1)
    return table.reshape(-1, table.shape[-1])


def lines_ahead(track: Track, s, use_raceline: bool = True, which=None):
    """World xy of the race line and both edges at progress ``s`` (any lap).

    The same map as :func:`jaxrace.track.frenet.from_frenet` with ey from
    :func:`~jaxrace.track.frenet.interp_periodic` (centre point and normal
    interpolated between the two neighbouring track points, the normal then
    normalised), evaluated for all lines from one gather of a packed per-point
    table at each neighbour: twice as fast as three from_frenet and three
    interp_periodic calls, whose separate scalar gathers dominate the
    feature cost on CPU.

    Args:
      track: the track, or tracks stacked by :func:`~jaxrace.track.track.stack_tracks`.
      s: (A,) progress, m.
      use_raceline: include the race line (first).
      which: None for one track; for stacked tracks, () int, the track s is on.

    Returns:
      (A, L, 2): L = 3 lines (race line, left edge, right edge), or 2 (edges).
    """
    table = _line_table(track, use_raceline)
    i, j, frac = periodic_rows(track, jnp.asarray(s, jnp.float32), which)
    frac = frac[..., None]
    a, b = table[i], table[j]
    v = a + frac * (b - a)
    n_hat = v[..., 2:4] / jnp.linalg.norm(v[..., 2:4], axis=-1, keepdims=True)
    return v[..., None, 0:2] + v[..., 4:, None] * n_hat[..., None, :]


def tpp_features(config: FeatureConfig, track: Track, race: RaceArrays, t, car, key=None, which=None
                 ) -> TPPFeatures:
    """TPP features of one sample (jit- and vmap-able).

    Args:
      config: static settings.
      track: the race's track, or tracks stacked by :func:`~jaxrace.track.track.stack_tracks`.
      race: its records (rows = steps).
      t: () int row of the current step; needs past_steps rows before and
        future_steps after it (:func:`valid_samples`).
      car: () int ego car slot.
      key: PRNG key for motion dropout; None (or motion_dropout 0) keeps the past.
      which: None for one track; for stacked tracks, () int, the sample's track.

    Returns:
      TPPFeatures (shapes in its docstring).
    """
    t = jnp.asarray(t, jnp.int32)
    car = jnp.asarray(car, jnp.int32)
    num_cars = race.pose.shape[1]
    k_opp = config.num_opponents
    p, stride = config.num_past, config.past_stride

    now = race.pose[t]  # (C, 5)
    origin = now[car, :3]

    # Opponents: the K nearest other active cars within range at time t.
    d2 = jnp.sum((now[:, :2] - origin[:2]) ** 2, axis=-1)
    other = (jnp.arange(num_cars) != car) & (now[:, 4] > 0.5) & (d2 <= config.opponent_range_m ** 2)
    score = jnp.where(other, -d2, -jnp.inf)
    if num_cars < k_opp:  # fewer slots than opponents asked for: pad with absent ones
        score = jnp.concatenate([score, jnp.full((k_opp - num_cars,), -jnp.inf)])
    top, opp = jax.lax.top_k(score, k_opp)
    opp_mask = top > -jnp.inf
    opp = jnp.where(opp_mask, opp, 0)

    # Past windows of the ego and the opponents, one gather.
    rows = t - stride * p + stride * jnp.arange(p)
    cars = jnp.concatenate([car[None], opp])
    win = race.pose[rows[:, None], cars[None, :]]  # (P, 1 + K, 5)
    rel = _window(origin, win)
    ego_past = rel[:, 0]
    keep = opp_mask[None, :] & (win[:, 1:, 4] > 0.5)  # (P, K)
    opponents = jnp.where(keep[..., None], rel[:, 1:], 0.0).transpose(1, 0, 2)

    dropped = jnp.zeros((), jnp.float32)
    if key is not None and config.motion_dropout > 0:
        drop = jr.uniform(key) < config.motion_dropout
        ego_past = jnp.where(drop, 0.0, ego_past)
        dropped = drop.astype(jnp.float32)

    # Future path.
    f_rows = t + config.future_stride * jnp.arange(1, config.num_future + 1)
    future = _ego_frame(origin, race.pose[f_rows, car, :2])

    # Race line and edges ahead, on the centre line's arc length.
    s_pts = race.s[t, car] + config.ahead_step_m * jnp.arange(1, config.num_ahead + 1, dtype=jnp.float32)
    lines = lines_ahead(track, s_pts, config.use_raceline, which)  # (A, L, 2)
    env = _ego_frame(origin, lines).reshape(config.num_ahead, -1)

    return TPPFeatures(
        ego_past=ego_past, past_dropped=dropped, env=env, opponents=opponents,
        opponents_mask=opp_mask.astype(jnp.float32), future=future,
        future_by_horizon=tuple(future[:n] for n in config.horizon_points), speed=now[car, 3])


def rcp_features(track: Track, race: RaceArrays, t, car, which=None) -> RCPFeatures:
    """RCP inputs and target of one sample (jit- and vmap-able; needs ``race.rcp``).

    Args:
      track: the race's track (its race line gives the cross-track error), or stacked tracks.
      race: records with the rcp channels.
      t: () int row; car: () int car slot.
      which: None for one track; for stacked tracks, () int, the sample's track.
    """
    if race.rcp is None:
        raise JaxraceError("RCP features need RaceArrays built with rcp=True")
    rec = race.rcp[t, car]  # RCP_CHANNELS
    cross = rec[0] - interp_periodic(track, track.raceline_ey, race.s[t, car], which)
    speed = race.pose[t, car, 3]
    fwd_steer, fwd_accel = rec[2:6], rec[6]
    forward = jnp.stack([fwd_steer[DEFAULT_LOOKAHEAD_INDEX], fwd_accel])
    expert = rec[7:9]
    return RCPFeatures(
        cross_track=cross, speed=speed, steer=rec[1], fwd_steer=fwd_steer, fwd_accel=fwd_accel,
        inputs=jnp.concatenate([jnp.stack([cross, speed, rec[1]]), fwd_steer, fwd_accel[None]]),
        forward=forward, expert=expert, target=expert - forward)


# ---------------------------------------------------------------------------
# Batches.


def _batch(config, kind, dropout, track, race, t, car, key, which):
    # ``which`` None (one track) is a pytree without leaves: vmap passes it through as None.
    tpp = rcp = None
    if kind in ("tpp", "both"):
        if dropout and config.motion_dropout > 0:
            keys = key if key.ndim == 2 else jr.split(key, t.shape[0])
            tpp = jax.vmap(lambda ti, ci, ki, wi: tpp_features(config, track, race, ti, ci, ki, wi))(
                t, car, keys, which)
        else:
            tpp = jax.vmap(lambda ti, ci, wi: tpp_features(config, track, race, ti, ci, which=wi))(t, car, which)
    if kind in ("rcp", "both"):
        rcp = jax.vmap(lambda ti, ci, wi: rcp_features(track, race, ti, ci, wi))(t, car, which)
    return tpp, rcp


_batch_jit = jax.jit(_batch, static_argnums=(0, 1, 2))
KINDS = ("tpp", "rcp", "both")


def batch_features(config: FeatureConfig, track: Track, race: RaceArrays, t, car, key=None, kind: str = "tpp",
                   which=None) -> tuple[TPPFeatures | None, RCPFeatures | None]:
    """Features of a batch of samples in one jitted call.

    Args:
      config: static settings.
      track: the track of every sample, or the tracks of a mixed batch stacked by
        :func:`~jaxrace.track.track.stack_tracks` (then ``which`` says each sample's).
      race: records, rows = steps (several races stacked in time).
      t: (B,) int rows; car: (B,) int car slots.
      key: PRNG key for motion dropout (split per sample), or (B, 2) keys,
        one per sample (a process's rows of a larger batch draw what the
        whole batch would: ``jr.split(key, size)[rows]``); None: no dropout.
      kind: "tpp", "rcp" or "both".
      which: (B,) int, the track of each sample among stacked tracks; None for one track.

    Returns:
      (TPPFeatures with a leading B axis or None, RCPFeatures (B, ...) or None).
    """
    if kind not in KINDS:
        raise JaxraceError(f"kind must be one of {KINDS}, got {kind!r}")
    if kind != "tpp" and race.rcp is None:
        raise JaxraceError(f"kind {kind!r} needs RaceArrays built with rcp=True")
    # Host indices go straight into the jitted call (one transfer each, no extra dispatch).
    t = t.astype(jnp.int32) if isinstance(t, jax.Array) else np.asarray(t, np.int32)
    car = car.astype(jnp.int32) if isinstance(car, jax.Array) else np.asarray(car, np.int32)
    if t.ndim != 1 or t.shape != car.shape:
        raise JaxraceError(f"t and car must be equal-length 1-D index arrays, got {t.shape} and {car.shape}")
    num_tracks = np.shape(track.length)[0] if np.ndim(track.length) == 1 else None  # stacked: (K,)
    if (num_tracks is None) != (which is None):
        raise JaxraceError("which (each sample's track) goes with stacked tracks (stack_tracks), and only with them")
    if which is not None:
        which = which.astype(jnp.int32) if isinstance(which, jax.Array) else np.asarray(which, np.int32)
        if which.shape != t.shape:
            raise JaxraceError(f"which must give the track of each of the {t.shape[0]} samples, "
                               f"got shape {which.shape}")
        if isinstance(which, np.ndarray) and which.size and not 0 <= which.min() <= which.max() < num_tracks:
            raise JaxraceError(f"which must be in 0..{num_tracks - 1} (the stacked tracks), "
                               f"got {which.min()}..{which.max()}")
    dropout = key is not None
    if key is None:
        key = jr.PRNGKey(0)
    if jnp.ndim(key) == 2 and jnp.shape(key)[0] != t.shape[0]:
        raise JaxraceError(f"{jnp.shape(key)[0]} per-sample keys for {t.shape[0]} samples")
    return _batch_jit(config, kind, dropout, track, race, t, car, key, which)

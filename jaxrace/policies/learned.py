"""The learned closed-loop driver: a trajectory planner at a low rate, the forward controller (and RCP) at 100 Hz.

Per driven car slot, every step (0.01 s):

1. the pose history of every car is pushed
   (:func:`jaxrace.data.history.push_history`);
2. every ``plan_every_steps`` steps the car's
   :class:`~jaxrace.data.features.TPPFeatures` are built from that history,
   the planner returns its ego-frame path (H, 2) and the path becomes a new
   :class:`~jaxrace.control.forward.Reference` (below); between plans the
   last reference is kept. The state keeps the last plan and the pose it was
   made at; the next planning step hands it to the planner advanced by the
   time since (:func:`advance_plan`: the old path from t = dt on, in the new
   ego frame), with a flag that is False before the first plan. The TPP's
   lattice search takes it as a candidate and as the centre of its
   consistency prior (:mod:`jaxrace.models.lattice`), so the plan changes
   only where the density says so; planners without a ``previous`` argument
   ignore it;
3. the forward controller tracks the reference, plus the RCP residual when a
   policy is given (:func:`jaxrace.policies.rcp.policy_controls`, its inputs
   taken relative to the planned reference);
4. the keep-distance layer (``keep_distance``, on by default): the
   acceleration command is capped by :func:`following_accel_cap`, the
   experts' own following-distance rule behind the nearest car ahead in the
   lane, v <= v_lead + k (gap - g_min). It is a safety layer of this driver
   outside the learned policies (the plans are not collision-free at racing
   speed); ``keep_distance=False`` (``--ego-option keep_distance=false`` of
   ``jaxrace evaluate closed-loop``) measures the driver without it;
5. the one-move layer (``one_move``, on by default; :func:`hold_line`):
   while the car defends (:func:`is_defending`) a new plan moves the
   lateral reference only back toward the race line, so the car never
   weaves in front of an attacker; ``one_move=False`` measures the plans
   as they are.

Path -> reference (a lane offset from the race line, on the track's points).
The planned points p_1..p_H (ego frame) go to the world frame,
``P_n = p_0 + R(yaw_0) p_n``, and to Frenet coordinates (s_n, ey_n) (a local
search hinted by the previous point's progress). Their offsets from the race
line, delta_n = ey_n - raceline_ey(s_n), are interpolated linearly in the
progress d = s - s_0 (held constant before the first and beyond the last
point) and smoothed over a few track points (a triangular kernel of
:data:`SMOOTH_POINTS` half-width, so that the curvature stays bounded at the
knots), so that

    ey_ref(s) = clip(raceline_ey(s) + delta(s - s_0), -w_right + m, w_left - m)

with m = ``edge_margin_m``. The car itself is not a knot: a plan that does
not start where the car is (a new plan, a planner error) leaves a lateral
error that the LQR feedback removes, as it does on any reference. A plan on
the race line gives the race line itself (its heading and curvature
included), so the planned reference differs from the fixed one only where
the planner deviates from it; the slope and curvature follow from ey_ref by
the finite differences of :func:`jaxrace.control.forward.make_reference`.
Speed (``speed``): ``"plan"`` takes the planner's timing,
v_n = |P_n - P_{n-1}| * rate (P_0 the car) placed at the segment's middle
progress (held at the ends, smoothed like the offset) and ax = v dv/ds;
``"profile"`` keeps the race line's speed profile and takes only the
lateral path from the planner. The grid is unrolled from
:data:`BEHIND_M` behind the car to one lap ahead; only the stretch the car
reaches before the next plan (plus the controller's look-ahead) is read.

Planning rate. A step counter in the driver state decides when a plan is
due (``step % plan_every_steps == 0``). ``lax.cond`` alone would run the
planner every step under ``vmap`` (a batched predicate turns it into a
select), so the update is a custom-batched function (:func:`gated_update`)
whose vmap rule plans the whole batch only when any member is due and keeps
the others' references (``where``): one jitted scan with fixed shapes, the
planner's cost paid once every ``plan_every_steps`` steps when the races
step together (as in :func:`jaxrace.eval.closed_loop.run_closed_loop`).
``LearnedState.num_plans`` counts the plans each car received.

Any :class:`~jaxrace.models.planner.Planner` plugs in: the registry's models
(TPP, BC, MTP, CSP, DIRL, their jitted wrappers), a raw
:class:`~jaxrace.models.tpp.TPP`, :class:`~jaxrace.models.planner.ConstantVelocity`,
or anything with ``feature_config`` and a pure ``plan(features) -> (B, H, 2)``.
Registered as ``"learned"`` (:func:`learned_from_options`).
"""

from __future__ import annotations

import dataclasses
import inspect
import os
from typing import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx, struct

from jaxrace import pretrained
from jaxrace.config import integer, number
from jaxrace.control.forward import ForwardConfig, Reference, make_forward_controller, raceline_reference
from jaxrace.data.features import FeatureConfig
from jaxrace.data.format import SAMPLE_RATE_HZ
from jaxrace.data.history import History, history_features, init_history, push_history
from jaxrace.errors import JaxraceError
from jaxrace.models import rcp as M
from jaxrace.models.planner import ConstantVelocity
from jaxrace.models.registry import PLANNER_FILE, load_planner
from jaxrace.models.tpp import TPP, TPPPlanner, is_run_folder, load_run_model
from jaxrace.policies.rcp import Policy, load_policy, policy_controls, residual_fn
from jaxrace.race.rollout import Driver
from jaxrace.race.tracks import require_raceline
from jaxrace.track.frenet import interp_periodic, to_frenet
from jaxrace.track.track import Track
from jaxrace.vehicle.dynamics import Controls
from jaxrace.vehicle.params import VehicleParams, av21, resistance_accel

SPEEDS = ("plan", "profile")
BEHIND_M = 50.0  # the reference keeps the car's own offset this far behind the plan's start, m
MIN_SEGMENT_M = 1e-3  # planned progress is made strictly increasing by at least this, m
SMOOTH_POINTS = 4  # half-width of the smoothing of the planned offset, track points (about 1 m each on lvms)
DEFEND_M = 30.0  # a car this close behind puts the driver on the defence (hold_line), m
LEAD_M = 40.0  # ... unless a car is this close ahead (then it is attacking), m
# The shipped TPP's lateral path with the race line's speed profile (capped by the keep-distance layer):
# its own timing (speed="plan"), the mode of the demonstrations' speeds, accelerates more gently than the
# car can, so the ego laps slower and drops back (`--ego-option speed=plan` measures it).
SHIPPED_SPEED = "profile"
# Following distance (``keep_distance``): the experts' traffic rule, v <= v_lead + k (gap - g_min).
FOLLOW_GAP_M = 4.0  # g_min = FOLLOW_GAP_M + FOLLOW_GAP_S * v, bumper to bumper
FOLLOW_GAP_S = 0.15
FOLLOW_GAIN = 0.6  # k, 1/s
FOLLOW_SPEED_GAIN = 3.0  # 1/s, of the acceleration cap toward the capped speed
FOLLOW_LANE_M = 0.8  # a car ahead is in my lane when |dey| < my width + this
FOLLOW_RANGE_M = 120.0  # cars further ahead are not looked at


def _gaps(params, state, car):
    """Progress of every car past car ``car`` (one race), wrapped to the nearest lap, m (> 0: ahead)."""
    raw = state.s - state.s[car]
    return raw - jnp.floor(raw / params.track.length + 0.5) * params.track.length


def following_accel_cap(params, state, car):
    """The acceleration the following-distance rule allows car ``car`` (one race), m/s^2.

    The nearest active car physically ahead (progress gap wrapped to the
    nearest lap, so a car being lapped counts) in the car's lane
    (|ey_j - ey_i| < width_i + :data:`FOLLOW_LANE_M`, within
    :data:`FOLLOW_RANGE_M`) caps the speed at
    ``v_j + FOLLOW_GAIN * (bumper gap - FOLLOW_GAP_M - FOLLOW_GAP_S * v_i)``
    (the experts' traffic distance, :mod:`jaxrace.drivers.expert`), and the
    acceleration at ``FOLLOW_SPEED_GAIN * (v_cap - v_i)`` plus what holds the
    speed against drag and rolling resistance. +inf with no such car.
    """
    c = state.active.shape[0]
    take = lambda x: x[car]  # noqa: E731
    veh = jax.tree.map(take, params.vehicle)
    gap = _gaps(params, state, car)
    v = state.cars.vx
    lane = jnp.abs(state.ey - state.ey[car]) < veh.width + FOLLOW_LANE_M
    ahead = state.active & (jnp.arange(c) != car) & (gap > 0.0) & (gap < FOLLOW_RANGE_M) & lane
    bumper = jnp.where(ahead, gap - 0.5 * (veh.length + params.vehicle.length), jnp.inf)
    j = jnp.argmin(bumper)
    v_i = v[car]
    v_cap = v[j] + FOLLOW_GAIN * (bumper[j] - (FOLLOW_GAP_M + FOLLOW_GAP_S * v_i))
    cap = FOLLOW_SPEED_GAIN * (v_cap - v_i) + resistance_accel(veh, v_i)
    return jnp.where(jnp.any(ahead), cap, jnp.inf)


def is_defending(params, state, car):
    """Whether car ``car`` (one race) is defending: an active car within :data:`DEFEND_M` behind it
    (past half a car length) and none within :data:`LEAD_M` ahead (a car racing the one ahead is
    attacking, not defending). Progress gaps are wrapped to the nearest lap."""
    c = state.active.shape[0]
    gap = _gaps(params, state, car)
    other = state.active & (jnp.arange(c) != car)
    behind = other & (gap < -0.5 * params.vehicle.length[car]) & (gap > -DEFEND_M)
    ahead = other & (gap > 0.0) & (gap < LEAD_M)
    return jnp.any(behind) & ~jnp.any(ahead)


def hold_line(track: Track, ref: Reference, off_car, defending) -> Reference:
    """The one-move layer: while defending, the reference moves only back toward the race line.

    The planned offset from the race line, o(s) = ey_ref(s) - raceline_ey(s),
    is clipped to the interval between 0 and the car's own offset ``off_car``
    (a car on the race line stays on it; one off it may return, or hold its
    line). The rulebook allows one change of direction in defence
    (:mod:`jaxrace.eval.courtesy`'s weaves); the flow's most likely path, a
    fresh guess at the experts' next move every plan, makes several, so the
    layer makes none.
    """
    off = ref.ey - track.raceline_ey
    held = jnp.clip(off, jnp.minimum(0.0, off_car), jnp.maximum(0.0, off_car))
    clipped = reference_from_offsets(track, track.raceline_ey + held, ref.v, ref.ax)
    return jax.tree.map(lambda a, b: jnp.where(defending, a, b), clipped, ref)


# ---------------------------------------------------------------------------
# Planners.


def _takes_previous(fn) -> bool:
    try:
        return "previous" in inspect.signature(fn).parameters
    except (TypeError, ValueError):
        return False


def planner_function(planner) -> tuple[Callable[..., jax.Array], FeatureConfig]:
    """A pure batched ``plan(features (B, ...), previous=None, previous_valid=None) -> (B, H, 2)`` and the
    feature settings of ``planner``.

    Accepts a :class:`~jaxrace.models.planner.Planner` (``feature_config`` and
    ``plan``), a Flax NNX planner model (split once; merged inside the trace so
    the traced plan never mutates the caller's module) or a raw TPP
    (``features``; its ``plan`` returns ``(paths, score)``). ``previous``
    (B, H, 2), the previous plans advanced to now, and ``previous_valid`` (B,)
    reach planners whose ``plan`` takes a ``previous`` argument (the TPP's
    lattice search); the others ignore them.

    Raises:
      JaxraceError: ``planner`` is none of these.
    """
    features = getattr(planner, "feature_config", None)
    if features is None:
        features = getattr(planner, "features", None)
    if not isinstance(features, FeatureConfig) or not callable(getattr(planner, "plan", None)):
        raise JaxraceError(f"planner must have a FeatureConfig feature_config and a plan method, got "
                           f"{type(planner).__name__}")
    takes_previous = _takes_previous(planner.plan)
    if isinstance(planner, nnx.Module):
        graphdef, state = nnx.split(planner)

        def plan(f, **kw):
            return nnx.merge(graphdef, state).plan(f, **kw)
    else:
        plan = planner.plan

    def paths(f, previous=None, previous_valid=None):
        kw = dict(previous=previous, previous_valid=previous_valid) if takes_previous else {}
        out = plan(f, **kw)
        return out[0] if isinstance(out, tuple) else out

    return paths, features


def load_planner_checkpoint(path: str, plan_config=None):
    """A planner from a folder: a registry planner folder (``planner.json``,
    :func:`jaxrace.models.registry.save_planner`) or a TPP run folder
    (``config.json`` and ``model/``, :func:`jaxrace.learn.tpp.train`).

    Args:
      path: the folder.
      plan_config: a :class:`~jaxrace.models.tpp.PlanConfig` for a TPP's
        most-likely-path search (None: the model's own).

    Returns:
      (name, planner): its registry name and a Planner.

    Raises:
      JaxraceError: ``path`` is neither kind of folder.
    """
    if not isinstance(path, (str, os.PathLike)) or not os.path.isdir(path):
        raise JaxraceError(f"planner checkpoint {path!r} is not a folder")
    if os.path.isfile(os.path.join(path, PLANNER_FILE)):
        name, model = load_planner(str(path))
        if plan_config is not None and name == "tpp":
            return name, TPPPlanner(model, plan_config)
        return name, model
    if is_run_folder(path):
        return "tpp", TPPPlanner(load_run_model(str(path)), plan_config)
    raise JaxraceError(f"{path}: not a planner folder (no {PLANNER_FILE}) nor a TPP run folder "
                       f"(config.json and model/)")


def with_plan_settings(planner, *, method: str | None = None, steps: int | None = None,
                       consistency_weight: float | None = None, vehicle: VehicleParams | None = None):
    """A TPP planner with other most-likely-path search settings (None keeps the model's).

    Args:
      planner: a :class:`~jaxrace.models.tpp.TPPPlanner` or a raw TPP.
      method: "lattice" or "ascent".
      steps: Adam steps of the search: the ascent's ``steps`` or the lattice's ``refine_steps``.
      consistency_weight: the lattice's consistency prior, nats per m^2.
      vehicle: the car of the lattice's g-g envelope.

    Returns:
      a :class:`~jaxrace.models.tpp.TPPPlanner`.

    Raises:
      JaxraceError: ``planner`` is not a TPP, or a bad setting.
    """
    if isinstance(planner, TPP):
        planner = TPPPlanner(planner)
    if not isinstance(planner, TPPPlanner):
        raise JaxraceError(f"plan_method, plan_steps and consistency_weight apply to a TPP, got a "
                           f"{type(planner).__name__}")
    cfg = planner.plan_config
    if method is not None:
        cfg = dataclasses.replace(cfg, method=method)
    if consistency_weight is not None:
        cfg = dataclasses.replace(cfg, consistency_weight=consistency_weight)
    if steps is not None:
        cfg = dataclasses.replace(cfg, **{"steps" if cfg.method == "ascent" else "refine_steps": steps})
    return TPPPlanner(planner.model, cfg, planner.vehicle if vehicle is None else vehicle)


# ---------------------------------------------------------------------------
# The gated update: run an expensive batched function only when due.


def _gated_core(fn_batch, treedef, num_due, num_per, num_shared, *leaves):
    due, per, shared, old = _split_leaves(treedef, num_due, num_per, num_shared, leaves)

    def update(_):
        new = fn_batch(per, shared)
        keep = lambda n, o: jnp.where(due.reshape(due.shape + (1,) * (n.ndim - 1)), n, o)  # noqa: E731
        return jax.tree.map(keep, new, old)

    return jax.lax.cond(jnp.any(due), update, lambda _: old, None)


def _split_leaves(treedef, num_due, num_per, num_shared, leaves):
    a, b, c = num_due, num_due + num_per, num_due + num_per + num_shared
    due = leaves[0]
    per = jax.tree.unflatten(treedef[0], leaves[a:b])
    shared = jax.tree.unflatten(treedef[1], leaves[b:c])
    old = jax.tree.unflatten(treedef[2], leaves[c:])
    return due, per, shared, old


def _gated_batch(fn_batch, due, per, shared, old):
    """``where(due, fn_batch(per, shared), old)`` computed only when ``any(due)``.

    ``due`` (N,) bool, ``per`` and ``old`` leaves with a leading N axis,
    ``shared`` unbatched. Under ``vmap`` the mapped axis is merged into N (so
    the cond stays a cond); a mapped ``shared`` leaf falls back to the plain
    batching of the cond (correct, the function then runs on every call).
    """
    per_leaves, per_def = jax.tree.flatten(per)
    shared_leaves, shared_def = jax.tree.flatten(shared)
    old_leaves, old_def = jax.tree.flatten(old)
    treedef = (per_def, shared_def, old_def)
    n_per, n_shared = len(per_leaves), len(shared_leaves)
    core = lambda *xs: _gated_core(fn_batch, treedef, 1, n_per, n_shared, *xs)  # noqa: E731
    gated = jax.custom_batching.custom_vmap(core)

    @gated.def_vmap
    def rule(axis_size, in_batched, *xs):
        shared_batched = in_batched[1 + n_per:1 + n_per + n_shared]
        if any(shared_batched):
            axes = [0 if b else None for b in in_batched]
            out = jax.vmap(core, in_axes=axes)(*xs)
            return out, jax.tree.map(lambda _: True, out)
        n = xs[0].shape[-1] if not in_batched[0] else xs[0].shape[1]

        def merge(x, b):
            x = x if b else jnp.broadcast_to(x[None], (axis_size,) + x.shape)
            return x.reshape((axis_size * n,) + x.shape[2:])

        merged = list(xs)
        for i, b in enumerate(in_batched):
            if not (1 + n_per <= i < 1 + n_per + n_shared):
                merged[i] = merge(xs[i], b)
        d, p, sh, o = _split_leaves(treedef, 1, n_per, n_shared, merged)
        out = _gated_batch(fn_batch, d, p, sh, o)
        out = jax.tree.map(lambda y: y.reshape((axis_size, n) + y.shape[1:]), out)
        return out, jax.tree.map(lambda _: True, out)

    return gated(due, *per_leaves, *shared_leaves, *old_leaves)


def gated_update(fn_batch: Callable, due, per, shared, old):
    """``fn(per, shared) if due else old`` for one sample, with a cheap batching rule.

    Args:
      fn_batch: ``(per with a leading M axis, shared) -> new (M, ...)``, a
        pytree shaped like ``old`` with the leading axis.
      due: () bool.
      per: pytree of the sample's inputs.
      shared: pytree of inputs common to every sample (the track).
      old: pytree returned when not due.

    Returns:
      the new or the old pytree. Under (nested) ``vmap`` the batch runs
      ``fn_batch`` once on all its members when any is due (see module
      docstring), else not at all.
    """
    add = lambda x: jnp.asarray(x)[None]  # noqa: E731
    out = _gated_batch(fn_batch, add(due).astype(bool), jax.tree.map(add, per), shared, jax.tree.map(add, old))
    return jax.tree.map(lambda y: y[0], out)


# ---------------------------------------------------------------------------
# Path -> reference.


def reference_from_offsets(track: Track, ey, v, ax) -> Reference:
    """:func:`jaxrace.control.forward.make_reference` in JAX (traced offsets (N,))."""
    ds = track.ds
    dey = (jnp.roll(ey, -1) - jnp.roll(ey, 1)) / (2 * ds)
    slope = jnp.arctan(dey)
    dslope = (jnp.roll(slope, -1) - jnp.roll(slope, 1)) / (2 * ds)
    kc = track.curvature
    kappa = (kc + dslope) / (jnp.cos(slope) * (1 - kc * ey))
    return Reference(ey=ey, slope=slope, kappa=kappa, v=v, ax=ax)


def advance_plan(path, then, now, dt_s: float, rate_hz: float):
    """The plan made at pose ``then``, ``dt_s`` later, in the ego frame of pose ``now``.

    Point n of the result is the old plan at time dt_s + n / rate: linear
    between its points (its point 0 is ``then`` itself), extrapolated beyond
    its last point along its last segment. With dt_s = 0 and ``now`` =
    ``then`` it is the plan itself.

    Args:
      path: (H, 2) the plan, ego frame of ``then``, m, at ``rate_hz``.
      then, now: (3,) world x, y (m), yaw (rad).
      dt_s: time since the plan was made, s.
      rate_hz: the plan's sampling rate, Hz.

    Returns:
      (H, 2) m.
    """
    h = path.shape[0]
    c, sn = jnp.cos(then[2]), jnp.sin(then[2])
    world = then[:2] + jnp.stack([c * path[:, 0] - sn * path[:, 1], sn * path[:, 0] + c * path[:, 1]], -1)
    pts = jnp.concatenate([then[None, :2], world])  # (H + 1, 2) at t = 0, 1 / rate, ...
    q = dt_s * rate_hz + jnp.arange(1, h + 1, dtype=jnp.float32)
    i = jnp.clip(jnp.floor(q).astype(jnp.int32), 0, h - 1)
    frac = (q - i)[:, None]
    p = pts[i] + frac * (pts[i + 1] - pts[i])
    d = p - now[:2]
    c, sn = jnp.cos(now[2]), jnp.sin(now[2])
    return jnp.stack([c * d[:, 0] + sn * d[:, 1], -sn * d[:, 0] + c * d[:, 1]], -1)


def path_frenet(track: Track, path, origin, s0):
    """Frenet (s (H,), ey (H,)) of an ego-frame path (H, 2) of a car at world pose
    ``origin`` (x, y, yaw) and progress ``s0`` (m, counts laps).

    Each point is searched near the previous point's progress plus the
    distance between them (global fallback off the track).
    """
    c, sn = jnp.cos(origin[2]), jnp.sin(origin[2])
    world = origin[:2] + jnp.stack([c * path[:, 0] - sn * path[:, 1], sn * path[:, 0] + c * path[:, 1]], -1)

    def step(carry, p):
        s_prev, p_prev = carry
        hint = s_prev + jnp.linalg.norm(p - p_prev)
        s, ey, _ = to_frenet(track, p, 0.0, hint)
        return (s, p), (s, ey)

    _, (s, ey) = jax.lax.scan(step, (s0, origin[:2]), world)
    return s, ey


def _smooth_periodic(x, half_width: int, passes: int = 2):
    """Moving average over 2 half_width + 1 neighbouring points of a periodic (N,) array, ``passes`` times
    (two passes: a triangular kernel)."""
    if half_width <= 0:
        return x
    n = x.shape[0]
    for _ in range(passes):
        padded = jnp.concatenate([x[n - half_width - 1:], x, x[:half_width]])
        c = jnp.cumsum(padded)
        x = (c[2 * half_width + 1:] - c[:n]) / (2 * half_width + 1)
    return x


def plan_reference(track: Track, path, origin, s0, speed: str = "plan", rate_hz: float = 10.0,
                   edge_margin_m: float = 1.5, smooth_points: int = SMOOTH_POINTS) -> Reference:
    """The Reference the forward controller tracks for a planned path (module docstring).

    Args:
      track: the track (with a race line).
      path: (H, 2) planned ego-frame path, m, at ``rate_hz``.
      origin: (3,) the car's world x, y (m) and yaw (rad) at planning time.
      s0: its progress, m (counts laps).
      speed: "plan" or "profile".
      rate_hz: the path's sampling rate, Hz.
      edge_margin_m: the reference stays this far inside the track edges, m.
      smooth_points: half-width, in track points, of the smoothing of the offset.

    Returns:
      Reference with (N,) leaves on the track's points.
    """
    s_pts, ey_pts = path_frenet(track, path, origin, s0)
    d = s_pts - s0
    delta = ey_pts - interp_periodic(track, track.raceline_ey, s_pts)
    # jnp.interp needs increasing knots: a plan that stops or backs up is pinned just ahead.
    d = jax.lax.associative_scan(jnp.maximum, d) + MIN_SEGMENT_M * jnp.arange(d.shape[0])
    n_pts = track.xy.shape[0]
    s_grid = jnp.arange(n_pts, dtype=jnp.float32) * track.ds
    rel = jnp.mod(s_grid - s0 + BEHIND_M, track.length) - BEHIND_M  # progress of each point past the car
    offset = _smooth_periodic(jnp.interp(rel, d, delta), smooth_points)
    ey = jnp.clip(track.raceline_ey + offset, -track.w_right + edge_margin_m, track.w_left - edge_margin_m)
    if speed == "profile":
        v, ax = track.raceline_v, track.raceline_ax
    else:
        seg = jnp.linalg.norm(jnp.diff(jnp.concatenate([jnp.zeros((1, 2)), path]), axis=0), axis=-1) * rate_hz
        mid = 0.5 * (jnp.concatenate([jnp.zeros((1,)), d[:-1]]) + d)
        v = _smooth_periodic(jnp.interp(rel, mid, seg), smooth_points)
        dv = (jnp.roll(v, -1) - jnp.roll(v, 1)) / (2 * track.ds)
        ax = v * dv
    return reference_from_offsets(track, ey, v.astype(jnp.float32), ax.astype(jnp.float32))


# ---------------------------------------------------------------------------
# The driver.


@struct.dataclass
class LearnedState:
    """Driver state of the learned driver (per race; K driven cars).

    Attributes:
      history: pose history of every car (:class:`~jaxrace.data.history.History`).
      ref: Reference with (K, N) leaves: each driven car's current planned reference.
      plan: (K, H, 2) the last planned ego-frame paths, m.
      plan_origin: (K, 3) world x, y (m) and yaw (rad) of each car when ``plan`` was made.
      step: () int32 steps acted.
      num_plans: (K,) int32 plans made for each driven car (0: ``plan`` is not a plan yet).
    """

    history: History
    ref: Reference
    plan: jnp.ndarray
    plan_origin: jnp.ndarray
    step: jnp.ndarray
    num_plans: jnp.ndarray


def _policy(rcp_policy):
    if rcp_policy is None or isinstance(rcp_policy, Policy):
        return rcp_policy
    if isinstance(rcp_policy, (str, os.PathLike)):
        return load_policy(str(rcp_policy))
    raise JaxraceError(f"rcp_policy must be a policy folder path or a jaxrace.policies.rcp.Policy, got "
                       f"{type(rcp_policy).__name__}")


def _car_slots(cars) -> tuple[int, ...]:
    slots = (cars,) if isinstance(cars, (int, np.integer)) and not isinstance(cars, bool) else cars
    try:
        slots = tuple(slots)
    except TypeError:
        slots = None
    if (not slots or any(isinstance(c, bool) or not isinstance(c, (int, np.integer)) or c < 0 for c in slots)
            or len(set(slots)) != len(slots)):
        raise JaxraceError(f"cars must be a car slot or distinct car slots (integers >= 0), got {cars!r}")
    return tuple(int(c) for c in slots)


def planner_driver(track: Track, planner, *, rcp_policy=None, plan_every_steps: int = 10,
                   features: FeatureConfig | None = None, cars: int | Sequence[int] = 0, speed: str = "plan",
                   vehicle: VehicleParams | None = None, forward_config: ForwardConfig | None = None,
                   edge_margin_m: float = 1.5, keep_distance: bool = True, one_move: bool = True) -> Driver:
    """A trajectory planner plus the forward controller (and RCP residual) as a Driver.

    Args:
      track: the track (with a race line).
      planner: any planner (see :func:`planner_function`).
      rcp_policy: None (forward controller alone), a policy folder path or a
        :class:`jaxrace.policies.rcp.Policy` (residual and/or learned Q/R).
      plan_every_steps: steps between plans (10: 10 Hz at dt = 0.01 s).
      features: the planner's feature settings (default its own; if given it
        must equal them).
      cars: the car slot(s) it drives (static); other slots get zero commands
        (:func:`jaxrace.race.rollout.mix_drivers` gives them to another driver).
      speed: "plan" (the planner's timing) or "profile" (race line speed profile).
      vehicle: parameters the LQR gains are designed for (AV-21 defaults).
      forward_config: the forward controller's tuning. Default: ``ForwardConfig()``
        with ``speed="profile"``; with ``speed="plan"`` the same with
        ``speed_scale=1`` (a plan's speed is already the target: a scale below
        one would compound over replans, each plan starting from the speed the
        last one left). Pass the tuning the RCP was trained with when it matters.
      edge_margin_m: m the reference keeps inside the track edges.
      keep_distance: the keep-distance layer (module docstring): cap the
        acceleration by the experts' following-distance rule behind the
        nearest car in the lane (:func:`following_accel_cap`). On by
        default; False measures the planner and controller alone (the
        study's driver had no such layer).
      one_move: the one-move layer (:func:`hold_line`): while defending, a
        plan moves the lateral reference only back toward the race line. On
        by default; False measures the plans as they are.

    Returns:
      Driver(init, act) with :class:`LearnedState` as its state.

    Raises:
      JaxraceError: a bad option, a track without a race line, or mismatched features.
    """
    if not isinstance(track, Track):
        raise JaxraceError(f"track must be a jaxrace Track, got {type(track).__name__}")
    require_raceline(track)
    plan_fn, own = planner_function(planner)
    if features is not None and features != own:
        raise JaxraceError(f"features {features} differ from the planner's feature_config {own}")
    features = own
    plan_every_steps = integer("plan_every_steps", plan_every_steps, what="an integer >= 1")
    if speed not in SPEEDS:
        raise JaxraceError(f"speed must be one of {', '.join(SPEEDS)}, got {speed!r}")
    if not isinstance(edge_margin_m, (int, float)) or isinstance(edge_margin_m, bool) or edge_margin_m < 0:
        raise JaxraceError(f"edge_margin_m must be a number >= 0, got {edge_margin_m!r}")
    for name, flag in (("keep_distance", keep_distance), ("one_move", one_move)):
        if not isinstance(flag, (bool, np.bool_)):
            raise JaxraceError(f"{name} must be True or False, got {flag!r}")
    if forward_config is None:
        forward_config = ForwardConfig(speed_scale=1.0) if speed == "plan" else ForwardConfig()
    if not isinstance(forward_config, ForwardConfig):
        raise JaxraceError(f"forward_config must be a ForwardConfig, got {type(forward_config).__name__}")
    slots = _car_slots(cars)
    policy = _policy(rcp_policy)
    vehicle = av21() if vehicle is None else vehicle
    ctrl = make_forward_controller(vehicle, forward_config, q=None if policy is None else policy.q,
                                   r=None if policy is None else policy.r)
    residual = None
    if policy is not None and policy.model is not None:
        residual = residual_fn(*M.split_model(policy.model))
    rate = float(features.future_rate_hz)
    num_future = features.num_future
    car_idx = jnp.asarray(slots, jnp.int32)
    ref0 = raceline_reference(track)
    plan_dt_s = plan_every_steps / SAMPLE_RATE_HZ  # time between plans

    def plan_batch(per, trk):
        hist, car, old_plan, old_origin, has_plan, off_car, defending = per

        f = jax.vmap(lambda h, c: history_features(features, trk, h, c))(hist, car)
        origin = jax.vmap(lambda h, c: h.pose[-1, c, :3])(hist, car)
        previous = jax.vmap(lambda p, o, n: advance_plan(p, o, n, plan_dt_s, rate))(old_plan, old_origin, origin)
        paths = plan_fn(f, previous, has_plan).astype(jnp.float32)

        def one_ref(h, c, path, off, dfd):
            ref = plan_reference(trk, path, h.pose[-1, c, :3], h.s[-1, c], speed, rate, edge_margin_m)
            return hold_line(trk, ref, off, dfd) if one_move else ref

        return jax.vmap(one_ref)(hist, car, paths, off_car, defending), paths, origin

    def init(key, params, state) -> LearnedState:
        if state.active.shape[0] <= max(slots):
            raise JaxraceError(f"car slot {max(slots)} does not exist in a race of {state.active.shape[0]} cars")
        k = len(slots)
        ref = jax.tree.map(lambda x: jnp.broadcast_to(x, (k,) + x.shape), ref0)
        return LearnedState(history=init_history(features, state), ref=ref,
                            plan=jnp.zeros((k, num_future, 2), jnp.float32),
                            plan_origin=jnp.zeros((k, 3), jnp.float32), step=jnp.zeros((), jnp.int32),
                            num_plans=jnp.zeros((k,), jnp.int32))

    def act(ds: LearnedState, params, state, key):
        hist = push_history(ds.history, state)
        due = ds.step % plan_every_steps == 0

        def update(car, ref, plan, origin, count):
            off_car = state.ey[car] - interp_periodic(params.track, params.track.raceline_ey, state.s[car])
            defending = is_defending(params, state, car)
            return gated_update(plan_batch, due, (hist, car, plan, origin, count > 0, off_car, defending),
                                params.track, (ref, plan, origin))

        ref, plan, origin = jax.vmap(update)(car_idx, ds.ref, ds.plan, ds.plan_origin, ds.num_plans)

        def control(car, r):
            take = lambda x: x[car]  # noqa: E731
            veh = jax.tree.map(take, params.vehicle)
            return policy_controls(residual, ctrl, forward_config, veh, params.track, r,
                                   jax.tree.map(take, state.cars), state.s[car], state.ey[car], state.epsi[car])

        u = jax.vmap(control)(car_idx, ref)
        if keep_distance:
            cap = jax.vmap(lambda car: following_accel_cap(params, state, car))(car_idx)
            u = u.replace(accel=jnp.minimum(u.accel, cap))
        c = state.active.shape[0]
        zeros = jnp.zeros(c, jnp.float32)
        controls = Controls(steer=zeros.at[car_idx].set(u.steer), accel=zeros.at[car_idx].set(u.accel))
        new = LearnedState(history=hist, ref=ref, plan=plan, plan_origin=origin, step=ds.step + 1,
                           num_plans=ds.num_plans + due.astype(jnp.int32))
        return controls, new

    return Driver(init, act)


# ---------------------------------------------------------------------------
# Registry.


def _plan_steps(plan_every_steps, plan_hz) -> int:
    if plan_hz is None:
        return plan_every_steps
    number("plan_hz", plan_hz, 0, low_open=True, what="a positive number")
    steps = SAMPLE_RATE_HZ / float(plan_hz)
    if abs(steps - round(steps)) > 1e-6 or round(steps) < 1:
        raise JaxraceError(f"plan_hz must divide {SAMPLE_RATE_HZ:g} Hz (a whole number of steps), got {plan_hz!r}")
    return int(round(steps))


def learned_from_options(track, vehicle=None, *, planner: str | None = None, rcp: str | None = None,
                         plan_every_steps: int = 10, plan_hz: float | None = None, features: FeatureConfig | None = None,
                         plan_method: str | None = None, plan_steps: int | None = None,
                         consistency_weight: float | None = None, **options) -> Driver:
    """The ``"learned"`` registry factory.

    Options:
      planner: a planner folder or TPP run folder (:func:`load_planner_checkpoint`),
        ``"constant_velocity"`` (needs ``features``, default FeatureConfig()), or
        ``"pretrained"``/None: the TPP shipped for ``track`` (:mod:`jaxrace.pretrained`),
        driven with ``speed`` :data:`SHIPPED_SPEED` unless ``speed`` is given.
      rcp: an RCP policy folder, ``"pretrained"`` (the RCP shipped for ``track``) or
        ``"forward"`` (the forward controller alone). None: the shipped RCP with the
        shipped TPP, the forward controller alone with any other planner.
      plan_every_steps / plan_hz: the planning rate (plan_hz must divide 100 Hz).
      plan_method: a TPP's most-likely-path search, "lattice" or "ascent"
        (:class:`~jaxrace.models.tpp.PlanConfig`; None: the model's).
      plan_steps: Adam steps of that search: the ascent's steps, or the
        lattice's refinement steps (None: the model's).
      consistency_weight: the lattice's consistency prior, nats per m^2 (None: the model's).
      keep_distance: the keep-distance layer (default True; False: the planner and controller alone).
      the rest: :func:`planner_driver`'s keywords (cars, speed, forward_config, edge_margin_m).
    """
    shipped = planner is None or planner == pretrained.DEFAULT
    if shipped:
        planner = pretrained.folder(track.name, "tpp")
        options.setdefault("speed", SHIPPED_SPEED)
    if rcp == pretrained.DEFAULT or (rcp is None and shipped):
        rcp = pretrained.folder(track.name, "rcp")
    elif rcp == "forward":
        rcp = None
    integer("plan_steps", plan_steps, 0, none=True)
    steps = _plan_steps(plan_every_steps, plan_hz)
    if planner == "constant_velocity":
        model = ConstantVelocity(FeatureConfig() if features is None else features)
    else:
        name, model = load_planner_checkpoint(planner)
        search = plan_method is not None or plan_steps is not None or consistency_weight is not None
        if search or (vehicle is not None and name == "tpp"):  # the TPP's g-g envelope is the driven car's
            model = with_plan_settings(model, method=plan_method, steps=plan_steps,
                                       consistency_weight=consistency_weight, vehicle=vehicle)
    return planner_driver(track, model, rcp_policy=rcp, plan_every_steps=steps, features=features, vehicle=vehicle,
                          **options)

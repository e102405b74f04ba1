"""Trajectory planning policy (TPP): three 1-D MobileNetV3 encoders and a conditional NAF.

Context. Three encoder branches (:class:`~jaxrace.models.mobilenet.MobileNet1D`)
read the ego-frame features (:class:`~jaxrace.data.features.TPPFeatures`):

* ego past (P, 4): x, y, yaw, vx;
* environment (A, 6): race line and both edges ahead (A, 4 without the race line);
* opponents: the K nearest opponents' past as one sequence (P, 5 K), channels
  (x, y, yaw, vx) of each opponent times its mask, then the K masks.

Positions and speeds are divided by :data:`POSITION_SCALE_M` and
:data:`SPEED_SCALE_MPS` on the way in. The three 128-d outputs concatenate
into a 384-d context c.

Density. The future path (H, 2) is standardised per coordinate around a
base path b: z = (future - b - mean) / std with mean and std (H, 2) of
future - b measured on the training set (:meth:`TPP.set_standardization`).
The base is the constant-velocity path of the ego's current speed
(:func:`~jaxrace.models.planner.constant_velocity_path`) when
``TPPModelConfig.relative_to_cv`` (the default), so the flow models the
departure from straight-line motion, else zero. The map is affine with a
shift that depends on the features only (the current speed), so q stays a
density of the path given the observation and its log-determinant is
-sum log std either way. z is flattened in time order (x_1, y_1, x_2, y_2,
...) and scored by a :class:`~jaxrace.models.naf.ConditionalNAF` on c. The
flow is autoregressive in that order, so the per-step log-densities

    log q(z_n | z_<n, c) = sum of the flow's terms of x_n and y_n

exist exactly, and in metres

    log q(future_n | future_<n, c) = log q(z_n | z_<n, c) - log std_xn - log std_yn.

Training loss (weighted maximum likelihood, per sample, on the standardised
target):

    L = -(1 / N) sum_{n=1}^{N} n log q(z_n | z_<n, c),    N = H.

Planning (:meth:`TPP.plan`): the most likely path argmax log q(path | c).
The encoders and the flow's context terms (:meth:`ConditionalNAF.condition`)
run once per scene and are shared by every path scored for it. Two searches
(:class:`PlanConfig` ``method``):

* ``lattice`` (default): the flow's log q of a lattice of smooth candidate
  paths in the track frame, the constant-velocity, race-line and mean paths
  and the previous plan advanced, in one batched pass; the best feasible one
  (inside the edges and the car's g-g envelope) under a consistency prior
  towards the previous plan, refined by a few Adam steps
  (:mod:`jaxrace.models.lattice`);
* ``ascent``: a batched multi-start Adam ascent in standardised space (start
  0 at the constant-velocity path, start 1 at the mean path, the others drawn
  from N(0, init_scale^2)); the start with the highest final log q wins.
"""

from __future__ import annotations

import dataclasses
import os

import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
from flax import nnx

from jaxrace.data.features import FeatureConfig, TPPFeatures
from jaxrace.config import flag, instance, integer, number, one_of
from jaxrace.errors import JaxraceError
from jaxrace.models.checkpoint import built_from, load_params, read_json_object
from jaxrace.models.lattice import adam_ascent, plan_lattice
from jaxrace.models.mobilenet import MobileNet1D, MobileNetConfig
from jaxrace.models.naf import ConditionalNAF, NAFConfig
from jaxrace.models.planner import constant_velocity_path, horizon_means
from jaxrace.models.registry import config_from_dict, register_planner
from jaxrace.vehicle.params import VehicleParams

POSITION_SCALE_M = 50.0  # input positions are divided by this
SPEED_SCALE_MPS = 50.0  # input speeds are divided by this
MIN_STD_M = 1e-3  # floor of the target standard deviation, m
_PAST_SCALE = np.array([1 / POSITION_SCALE_M, 1 / POSITION_SCALE_M, 1.0, 1 / SPEED_SCALE_MPS], np.float32)


METHODS = ("lattice", "ascent")


@dataclasses.dataclass(frozen=True)
class PlanConfig:
    """Most-likely-path search (static, hashable).

    ``method="lattice"`` (the default): the best feasible path of a candidate
    lattice scored in one batched pass of the flow, refined by a few Adam
    steps, with a consistency prior towards the previous plan
    (:mod:`jaxrace.models.lattice`). ``method="ascent"``: parallel Adam
    ascents from the constant-velocity path, the mean path and random starts
    (module docstring), the study's search. The ascent converges slowly: it
    takes a few hundred steps at lr 0.03 before the path stops moving (the
    flow is very peaked near its mode, so the gradient is a poor guide far
    from it), hence the default 400.

    Attributes:
      method: "lattice" or "ascent".
      num_starts: ascent: parallel Adam ascents per scene.
      steps: ascent: Adam steps.
      lr: ascent: Adam learning rate, standardised units.
      init_scale: ascent: standard deviation of the random starts, standardised units.
      seed: ascent: key of the random starts.
      num_offsets: lattice: end offsets evenly across the track.
      num_speeds: lattice: speed profiles (constant accelerations around the current one).
      accel_step_mps2: lattice: spacing of the speed profiles' accelerations, m/s^2.
      blend_s: lattice: a lateral profile reaches its end offset at v_0 blend_s metres ahead, s.
      edge_margin_m: lattice: the car's centre stays this far inside the edges (end offsets and
        feasibility), m.
      gg_margin: lattice: the g-g envelope is this times the flat-road limits
        (:mod:`jaxrace.models.lattice` says why it exceeds 1).
      max_speed_mps: lattice: the track frame reaches far enough for this speed, m/s.
      refine_steps: lattice: Adam steps refining the best candidate (0: none).
      refine_lr: lattice: their learning rate, standardised units.
      refine_min_gain: lattice: the refined path replaces the candidate when it raises the
        objective by more than this, nats.
      consistency_weight: lattice: lambda of the consistency prior, nats per m^2 per point
        (0: none; used when a previous plan is given).
    """

    method: str = "lattice"
    num_starts: int = 5
    steps: int = 400
    lr: float = 0.03
    init_scale: float = 1.0
    seed: int = 0
    num_offsets: int = 7
    num_speeds: int = 5
    accel_step_mps2: float = 0.75
    blend_s: float = 1.5
    edge_margin_m: float = 0.5
    gg_margin: float = 2.0
    max_speed_mps: float = 100.0
    refine_steps: int = 5
    refine_lr: float = 0.03
    refine_min_gain: float = 0.01
    consistency_weight: float = 0.5

    def __post_init__(self):
        one_of("PlanConfig.method", self.method, METHODS)
        for name in ("num_starts", "steps", "num_offsets", "num_speeds"):
            integer(f"PlanConfig.{name}", getattr(self, name))
        integer("PlanConfig.refine_steps", self.refine_steps, 0)
        for name in ("lr", "init_scale", "accel_step_mps2", "blend_s", "edge_margin_m", "gg_margin",
                     "max_speed_mps", "refine_lr", "refine_min_gain", "consistency_weight"):
            number(f"PlanConfig.{name}", getattr(self, name), 0, what="a finite number >= 0")
        for name in ("lr", "refine_lr", "blend_s", "gg_margin", "max_speed_mps"):
            if getattr(self, name) == 0:
                raise JaxraceError(f"PlanConfig.{name} must be > 0")


@dataclasses.dataclass(frozen=True)
class TPPModelConfig:
    """Shape of the TPP (static, hashable).

    Attributes:
      encoder: the three branches' MobileNet shape (``out_features`` each).
      flow: the conditional NAF.
      plan: the most-likely-path search.
      relative_to_cv: standardise the target around the constant-velocity
        path (module docstring) instead of around zero.
    """

    encoder: MobileNetConfig = MobileNetConfig()
    flow: NAFConfig = NAFConfig()
    plan: PlanConfig = PlanConfig()
    relative_to_cv: bool = True

    def __post_init__(self):
        for name, cls in (("encoder", MobileNetConfig), ("flow", NAFConfig), ("plan", PlanConfig)):
            instance(f"TPPModelConfig.{name}", getattr(self, name), cls)
        flag("TPPModelConfig.relative_to_cv", self.relative_to_cv, what="a bool")


class Standardization(nnx.Variable):
    """Target statistics (not trained): mean or std of the future path, (H, 2) metres."""


def step_weighted_loss(step_log_prob, weight=None):
    """-(1/N) sum_n n log q(z_n), averaged over the batch.

    Args:
      step_log_prob: (B, N) per-step log-densities.
      weight: (B,) sample weights (padding 0) or None.

    Returns:
      () the weighted mean over samples.
    """
    n = step_log_prob.shape[-1]
    per_sample = -jnp.sum(jnp.arange(1, n + 1, dtype=step_log_prob.dtype) * step_log_prob, axis=-1) / n
    if weight is None:
        return jnp.mean(per_sample)
    return jnp.sum(weight * per_sample) / jnp.maximum(jnp.sum(weight), 1.0)


class TPP(nnx.Module):
    """The trajectory planning policy (module docstring).

    Args:
      features: the feature settings (input lengths, horizons, future rate).
      config: model shape.
      rngs: parameter initialisation.
    """

    def __init__(self, features: FeatureConfig, config: TPPModelConfig = TPPModelConfig(), *, rngs: nnx.Rngs):
        if not isinstance(features, FeatureConfig):
            raise JaxraceError(f"features must be a FeatureConfig, got {type(features).__name__}")
        if not isinstance(config, TPPModelConfig):
            raise JaxraceError(f"config must be a TPPModelConfig, got {type(config).__name__}")
        self.features = features
        self.config = config
        p, a, k = features.num_past, features.num_ahead, features.num_opponents
        enc = config.encoder
        self.ego_encoder = MobileNet1D(4, p, enc, rngs=rngs)
        self.env_encoder = MobileNet1D(len(features.env_channels), a, enc, rngs=rngs)
        self.opponent_encoder = MobileNet1D(5 * k, p, enc, rngs=rngs)
        self.num_future = features.num_future
        self.flow = ConditionalNAF(2 * self.num_future, 3 * enc.out_features, config.flow, rngs=rngs)
        self.target_mean = Standardization(jnp.zeros((self.num_future, 2)))
        self.target_std = Standardization(jnp.ones((self.num_future, 2)))

    # Standardisation.

    def base_path(self, f: TPPFeatures):
        """(B, H, 2) metres: the path the target is standardised around (module docstring)."""
        if self.config.relative_to_cv:
            return constant_velocity_path(f, self.features)
        return jnp.zeros_like(f.future)

    def set_standardization(self, mean, std) -> None:
        """Set the target statistics: mean and std of ``future - base_path`` (host arrays
        (H, 2), metres; std floored at 1 mm)."""
        mean, std = np.asarray(mean, np.float32), np.asarray(std, np.float32)
        shape = (self.num_future, 2)
        if mean.shape != shape or std.shape != shape:
            raise JaxraceError(f"standardisation mean and std must have shape {shape}, got {mean.shape} and "
                               f"{std.shape}")
        if not (np.all(np.isfinite(mean)) and np.all(np.isfinite(std)) and np.all(std >= 0)):
            raise JaxraceError("standardisation mean and std must be finite, std >= 0")
        self.target_mean.set_value(jnp.asarray(mean))
        self.target_std.set_value(jnp.asarray(np.maximum(std, MIN_STD_M)))

    def standardize(self, future, base=None):
        """(..., H, 2) metres -> (..., 2H) standardised, time order.

        Args:
          future: paths, metres.
          base: (..., H, 2) :meth:`base_path` of their features (None: zero).
        """
        if base is not None:
            future = future - base
        z = (future - self.target_mean[...]) / self.target_std[...]
        return z.reshape(z.shape[:-2] + (2 * self.num_future,))

    def destandardize(self, z, base=None):
        """(..., 2H) standardised -> (..., H, 2) metres (inverse of :meth:`standardize`)."""
        z = z.reshape(z.shape[:-1] + (self.num_future, 2))
        out = z * self.target_std[...] + self.target_mean[...]
        return out if base is None else out + base

    # Context.

    def context(self, f: TPPFeatures):
        """(B, 384) context of a batch of features."""
        past = f.ego_past * _PAST_SCALE
        env = f.env / POSITION_SCALE_M
        mask = f.opponents_mask
        opp = f.opponents * _PAST_SCALE * mask[..., None, None]  # (B, K, P, 4)
        b, k, p, _ = opp.shape
        opp = jnp.swapaxes(opp, -3, -2).reshape(b, p, 4 * k)
        opp = jnp.concatenate([opp, jnp.broadcast_to(mask[:, None, :], (b, p, k))], axis=-1)
        return jnp.concatenate([self.ego_encoder(past), self.env_encoder(env), self.opponent_encoder(opp)], axis=-1)

    # Densities.

    def step_log_prob_std(self, z, cond):
        """(..., H) per-step log q(z_n | z_<n, c) of standardised paths z (..., 2H)."""
        dims = self.flow.log_prob_dims(z, cond)
        return dims.reshape(dims.shape[:-1] + (self.num_future, 2)).sum(-1)

    def step_log_prob(self, f: TPPFeatures, context=None):
        """(B, H) per-step log-densities of ``f.future`` in standardised units (the training loss's terms)."""
        c = self.context(f) if context is None else context
        return self.step_log_prob_std(self.standardize(f.future, self.base_path(f)), self.flow.condition(c))

    def step_log_prob_m(self, f: TPPFeatures, context=None):
        """(B, H) per-step log-densities of ``f.future`` in metres: the standardised
        ones minus the log-scale of the standardisation."""
        return self.step_log_prob(f, context) - jnp.sum(jnp.log(self.target_std[...]), axis=-1)

    def log_prob(self, f: TPPFeatures, context=None):
        """(B, num_horizons): log q of ``f.future`` up to each horizon, nats per 2-D point (metres)."""
        return horizon_means(self.step_log_prob_m(f, context), self.features.horizon_points)

    def loss(self, f: TPPFeatures, weight=None):
        """The step-weighted loss :func:`step_weighted_loss` and the per-step log-densities (B, H)."""
        step = self.step_log_prob(f)
        return step_weighted_loss(step, weight), step

    # Planning.

    def plan(self, f: TPPFeatures, config: PlanConfig | None = None, context=None, *, previous=None,
             previous_valid=None, vehicle: VehicleParams | None = None):
        """Most likely future paths.

        Args:
          f: features (B, ...).
          config: search settings (default ``self.config.plan``).
          context: (B, 384) :meth:`context` of ``f`` if already computed.
          previous: lattice: (B, H, 2) the previous plan advanced to now (ego frame, m), a
            candidate and the centre of the consistency prior; None: no previous plan.
          previous_valid: lattice: (B,) bool, where ``previous`` holds a plan (default all).
          vehicle: lattice: the car of the g-g envelope (default AV-21).

        Returns:
          (paths (B, H, 2) metres ego frame, log q (B,) of each path in
          standardised units).
        """
        cfg = self.config.plan if config is None else config
        c = self.context(f) if context is None else context
        base = self.base_path(f)
        if cfg.method == "ascent":
            return self.plan_ascent(c, cfg, base=base, init=constant_velocity_path(f, self.features))
        cond = tuple(x[:, None, :] for x in self.flow.condition(c))  # shared by every candidate of a scene
        base_n = base[:, None]
        mean = self.destandardize(jnp.zeros((base.shape[0], 1, 2 * self.num_future)), base_n)
        paths, score, _ = plan_lattice(
            lambda z: jnp.sum(self.step_log_prob_std(z, cond), axis=-1),
            lambda p: self.standardize(p, base_n), lambda z: self.destandardize(z, base_n),
            f, self.features, cfg, vehicle=vehicle, extra=mean, previous=previous, previous_valid=previous_valid)
        return paths, score

    def plan_ascent(self, context, config: PlanConfig | None = None, base=None, init=None):
        """The multi-start ascent (``method="ascent"``) given the (B, 384) context: the encoders do not run.

        Args:
          context: (B, 384).
          config: search settings (default ``self.config.plan``; its ascent fields).
          base: (B, H, 2) :meth:`base_path` of the features (None: zero).
          init: (B, H, 2) metres, the first start (:meth:`plan` passes the
            constant-velocity path); None: the first start is the mean path.

        Starts: ``init`` (if given and not the mean path), the mean path
        (z = 0), then draws from N(0, init_scale^2) in standardised units,
        ``num_starts`` in all.
        """
        cfg = self.config.plan if config is None else config
        cond = self.flow.condition(context)
        cond = tuple(c[:, None, :] for c in cond)  # broadcast over starts
        b, d, s = context.shape[0], 2 * self.num_future, cfg.num_starts
        z0 = cfg.init_scale * jr.normal(jr.PRNGKey(cfg.seed), (s, d))
        fixed = [jnp.zeros((b, d))] if init is None else [self.standardize(init, base), jnp.zeros((b, d))]
        fixed = jnp.stack(fixed[:s], axis=1)  # (B, F, D)
        z0 = jnp.concatenate([fixed, jnp.broadcast_to(z0[fixed.shape[1]:], (b, s - fixed.shape[1], d))], axis=1)
        objective = lambda z: jnp.sum(self.step_log_prob_std(z, cond), axis=-1)  # noqa: E731
        z = adam_ascent(objective, z0, cfg.steps, cfg.lr)
        score = objective(z)  # (B, S)
        best = jnp.argmax(score, axis=-1)
        z_best = jnp.take_along_axis(z, best[:, None, None], axis=1)[:, 0]
        return self.destandardize(z_best, base), jnp.take_along_axis(score, best[:, None], axis=1)[:, 0]

    def sample(self, key, f: TPPFeatures, num: int):
        """(num, B, H, 2) paths drawn from q(. | c), metres."""
        cond = self.flow.condition(self.context(f))
        return self.destandardize(self.flow.sample(key, cond, (num,)), self.base_path(f))


class TPPPlanner:
    """A trained :class:`TPP` behind the :class:`~jaxrace.models.planner.Planner`
    interface.

    Three jitted pieces (one compile per batch shape each): the encoders
    (the context), the most-likely-path search given the context, and the
    demonstration's log-density given the context. ``plan`` and ``log_prob``
    share the encoder compile, and :meth:`plan_and_log_prob` runs the
    encoders once for both.

    Args:
      model: the TPP (its current parameters are captured).
      plan_config: search settings (default the model's).
      vehicle: the car of the lattice's g-g envelope (default AV-21).
    """

    def __init__(self, model: TPP, plan_config: PlanConfig | None = None, vehicle: VehicleParams | None = None):
        self.feature_config = model.features
        self.plan_config = model.config.plan if plan_config is None else plan_config
        if not isinstance(self.plan_config, PlanConfig):
            raise JaxraceError(f"plan_config must be a PlanConfig, got {type(self.plan_config).__name__}")
        if vehicle is not None and not isinstance(vehicle, VehicleParams):
            raise JaxraceError(f"vehicle must be a VehicleParams, got {type(vehicle).__name__}")
        self.vehicle = vehicle
        self.graphdef, self.state = nnx.split(model)
        cfg = self.plan_config

        def _context(state, f):
            return nnx.merge(self.graphdef, state).context(f)

        def _plan(state, f, c, previous, previous_valid, vehicle):
            return nnx.merge(self.graphdef, state).plan(f, cfg, context=c, previous=previous,
                                                        previous_valid=previous_valid, vehicle=vehicle)

        def _log_prob(state, f, c):
            return nnx.merge(self.graphdef, state).log_prob(f, c)

        self._context = jax.jit(_context)
        self._plan = jax.jit(_plan)
        self._log_prob = jax.jit(_log_prob)

    @property
    def model(self) -> TPP:
        return nnx.merge(self.graphdef, self.state)

    def context(self, features: TPPFeatures) -> jax.Array:
        """(B, 384) encoder output."""
        return self._context(self.state, features)

    def plan(self, features: TPPFeatures, previous=None, previous_valid=None) -> jax.Array:
        """(B, H, 2) most likely paths; ``previous`` (B, H, 2) and ``previous_valid`` (B,): the
        previous plans advanced to now, for the lattice's consistency prior (:meth:`TPP.plan`)."""
        return self.plan_with_score(features, previous=previous, previous_valid=previous_valid)[0]

    def plan_with_score(self, features: TPPFeatures, context=None, previous=None, previous_valid=None):
        """(paths (B, H, 2), log q (B,) standardised)."""
        c = self.context(features) if context is None else context
        return self._plan(self.state, features, c, previous, previous_valid, self.vehicle)

    def log_prob(self, features: TPPFeatures, context=None) -> jax.Array:
        return self._log_prob(self.state, features, self.context(features) if context is None else context)

    def plan_and_log_prob(self, features: TPPFeatures):
        """(:meth:`plan`, :meth:`log_prob`) with one encoder pass."""
        c = self.context(features)
        return self.plan_with_score(features, c)[0], self.log_prob(features, c)


# ---------------------------------------------------------------------------
# A TPP training run folder (jaxrace.learn.tpp.train): config.json holds the
# run's settings under "run" (features and model among them), model/ the
# trained state.

RUN_CONFIG_FILE = "config.json"
RUN_MODEL_DIR = "model"


def model_config_from_dict(raw: dict) -> TPPModelConfig:
    """A :class:`TPPModelConfig` from its ``dataclasses.asdict`` form.

    Runs written before ``relative_to_cv`` existed standardised the target
    around zero, so a missing key reads as False.
    """
    return config_from_dict(TPPModelConfig, {"relative_to_cv": False, **raw})


def is_run_folder(path) -> bool:
    """Whether ``path`` looks like a TPP run folder (``config.json`` and ``model/``)."""
    return os.path.isfile(os.path.join(path, RUN_CONFIG_FILE)) and os.path.isdir(os.path.join(path, RUN_MODEL_DIR))


def load_run_model(run_dir: str) -> TPP:
    """The trained TPP of a run folder written by :func:`jaxrace.learn.tpp.train`.

    Raises:
      JaxraceError: no ``config.json``, a malformed one or one its model was
        not saved with, or a state that is damaged or does not fit it (each
        naming the file).
    """
    path = os.path.join(run_dir, RUN_CONFIG_FILE)
    if not os.path.exists(path):
        raise JaxraceError(f"{run_dir}: no {RUN_CONFIG_FILE} (not a TPP run folder)")
    run = read_json_object(path).get("run")
    if not isinstance(run, dict):
        raise JaxraceError(f"{path}: 'run' must be the run's configuration (an object), got {run!r}")
    model = built_from(path, lambda: TPP(config_from_dict(FeatureConfig, run["features"]),
                                         model_config_from_dict(run["model"]), rngs=nnx.Rngs(0)))
    state = load_params(os.path.join(run_dir, RUN_MODEL_DIR), nnx.state(model), config=run, config_file=path)
    nnx.update(model, state)
    return model


register_planner("tpp", lambda features, config, seed: TPP(features, config, rngs=nnx.Rngs(seed)),
                 TPPModelConfig, "1-D MobileNetV3 encoders + conditional NAF (the trajectory planning policy)",
                 overwrite=True)

"""The interface every trajectory planner offers the evaluation and the drivers.

A planner sees a batch of :class:`~jaxrace.data.features.TPPFeatures` and
answers two questions, both in the ego frame at the feature's time (x
forward, y left, metres):

* ``plan(features) -> (B, H, 2)``: the path it would drive, at the future
  rate of its feature configuration, H = ``num_future`` points.
* ``log_prob(features) -> (B, num_horizons)`` or None: for each horizon h of
  ``horizons_s``, the log-density of the demonstrated path
  ``features.future[:, :H_h]`` divided by H_h, in nats per 2-D point with
  positions in metres. Dividing by the number of points and measuring in
  metres (not in a model's standardised units) makes the figure comparable
  across models, horizons and sampling rates. A planner without a density
  (behaviour cloning) returns None.

A planner may also take the previous plan: ``plan(features, previous,
previous_valid)`` with ``previous`` (B, H, 2) its last plan advanced to the
current time in the current ego frame and ``previous_valid`` (B,) False
where there is none (the TPP's lattice search uses it as a candidate and as
the centre of a consistency prior). The closed-loop driver passes it to
planners whose ``plan`` has a ``previous`` argument.

Learned models (TPP, BC, MTP, CSP, DIRL) and the simple
:class:`ConstantVelocity` baseline all satisfy :class:`Planner`;
:mod:`jaxrace.eval.open_loop` and the closed-loop driver use nothing else.
"""

from __future__ import annotations

import math
from typing import Iterable, Protocol, runtime_checkable

import jax
import jax.numpy as jnp
import numpy as np

from jaxrace.data.features import FeatureConfig, TPPFeatures
from jaxrace.errors import JaxraceError

LOG_2PI = math.log(2.0 * math.pi)


@runtime_checkable
class Planner(Protocol):
    """Anything that plans ego paths and (optionally) scores demonstrated ones.

    Attributes:
      feature_config: the feature settings the planner was built for (its
        horizons, future rate and input windows).
    """

    feature_config: FeatureConfig

    def plan(self, features: TPPFeatures) -> jax.Array:
        """(B, H, 2) planned ego-frame path, metres, at the future rate."""
        ...

    def log_prob(self, features: TPPFeatures) -> jax.Array | None:
        """(B, num_horizons) log-density of ``features.future`` up to each
        horizon, nats per 2-D point in metres; None without a density."""
        ...


def horizon_means(step_log_prob, horizon_points: tuple[int, ...]):
    """Per-horizon mean of per-step log-densities.

    Args:
      step_log_prob: (..., H) log p(z_n | z_<n) per future point n, nats (metres).
      horizon_points: H_h of each horizon (increasing, <= H).

    Returns:
      (..., num_horizons): sum_{n <= H_h} step_log_prob_n / H_h.
    """
    cum = jnp.cumsum(step_log_prob, axis=-1)
    return jnp.stack([cum[..., n - 1] / n for n in horizon_points], axis=-1)


def constant_velocity_path(features: TPPFeatures, config: FeatureConfig):
    """(B, H, 2): the ego keeps its current speed along its current heading
    (x_n = v n / rate, y_n = 0 in the ego frame)."""
    n = jnp.arange(1, config.num_future + 1, dtype=jnp.float32) / config.future_rate_hz
    x = features.speed[..., None] * n
    return jnp.stack([x, jnp.zeros_like(x)], axis=-1)


class ConstantVelocity:
    """Constant-velocity extrapolation with a Gaussian spread per point.

    The path is :func:`constant_velocity_path`; its density is independent
    Gaussians around it with a standard deviation per future point and axis,
    sigma_{n,d} = sqrt(mean squared error) on training samples
    (:meth:`fit`, the maximum-likelihood value), so the baseline has an NLL
    row too.

    Args:
      feature_config: feature settings (horizons, future rate).
      sigma: (H, 2) standard deviations, metres (default 1 m everywhere;
        call :meth:`fit`).
    """

    def __init__(self, feature_config: FeatureConfig, sigma=None):
        self.feature_config = feature_config
        h = feature_config.num_future
        sigma = np.ones((h, 2), np.float32) if sigma is None else np.asarray(sigma, np.float32)
        if sigma.shape != (h, 2) or not np.all(np.isfinite(sigma)) or not np.all(sigma > 0):
            raise JaxraceError(f"ConstantVelocity sigma must be positive and finite with shape ({h}, 2), "
                               f"got shape {sigma.shape}")
        self.sigma = jnp.asarray(sigma)

    def fit(self, feature_batches: Iterable[TPPFeatures], weights: Iterable | None = None) -> "ConstantVelocity":
        """Set sigma to the root-mean-square error of the extrapolation.

        Args:
          feature_batches: TPPFeatures batches (training samples).
          weights: matching (B,) sample weights (padding 0), or None.

        Returns:
          self.
        """
        sq, count = 0.0, 0.0
        weights = iter(weights) if weights is not None else None
        for f in feature_batches:
            err = np.asarray(f.future - constant_velocity_path(f, self.feature_config)) ** 2
            w = np.ones(err.shape[0], np.float32) if weights is None else np.asarray(next(weights), np.float32)
            sq = sq + np.einsum("b,bhd->hd", w, err)
            count += float(w.sum())
        if count == 0:
            raise JaxraceError("ConstantVelocity.fit got no samples")
        self.sigma = jnp.asarray(np.sqrt(np.maximum(sq / count, 1e-6)), jnp.float32)
        return self

    def plan(self, features: TPPFeatures) -> jax.Array:
        return constant_velocity_path(features, self.feature_config)

    def step_log_prob(self, features: TPPFeatures) -> jax.Array:
        """(B, H) log-density of each demonstrated future point, nats (metres)."""
        r = (features.future - constant_velocity_path(features, self.feature_config)) / self.sigma
        return jnp.sum(-0.5 * (r * r + LOG_2PI) - jnp.log(self.sigma), axis=-1)

    def log_prob(self, features: TPPFeatures) -> jax.Array:
        return horizon_means(self.step_log_prob(features), self.feature_config.horizon_points)

"""Conditional neural autoregressive flow (Huang et al. 2018), Flax NNX.

A density over x in R^D given a context c. The flow maps data x to a
standard normal u through L layers, each a deep sigmoidal flow (DSF)
transformer per dimension whose parameters a MADE conditioner computes from
the dimensions before it and from c:

    y_i = logit( sum_k w_ik sigmoid(a_ik x_i + b_ik) ),
    (a_i, b_i, w_i) = MADE(x_<i, c),  a = softplus(.) > 0,  w = softmax(.),

    log p(x | c) = sum_i [ log N(u_i) + sum_l log dy^l_i / dy^(l-1)_i ].

Every layer keeps the same order (no permutation), so u_<=i depends on x_<=i
only, the Jacobian of x -> u is lower triangular, and the i-th term of the
sum above is exactly log p(x_i | x_<i, c). For a path ordered in time,
(x_1, y_1, x_2, y_2, ...), summing the terms of step n gives
log p(z_n | z_<n, c) and the first m steps' terms sum to the marginal
log p(z_1..m | c) (:meth:`ConditionalNAF.log_prob_dims`).

Log-space arithmetic. With t_k = a_k x + b_k and s = sum_k w_k sigmoid(t_k),

    log s       = logsumexp_k(log w_k + log sigmoid(t_k)),
    log (1 - s) = logsumexp_k(log w_k + log sigmoid(-t_k)),
    y           = log s - log(1 - s),
    log dy/dx   = logsumexp_k(log w_k + log a_k + log sigmoid(t_k) + log sigmoid(-t_k))
                  - log s - log(1 - s),

with log sigmoid(t) = -softplus(-t): nothing is clipped and nothing
overflows for |t| in the thousands. The MADE output layer starts small with
a_k = 1, b_k = 0, so a fresh flow is close to the identity.

The inverse (:meth:`ConditionalNAF.inverse`, for sampling) solves each layer
by D Gauss-Seidel passes of per-dimension bisection (the transformer is
strictly increasing and onto R).
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from jaxrace.config import integer, number
from jaxrace.errors import JaxraceError

LOG_2PI = math.log(2.0 * math.pi)
_A_OFFSET = math.log(math.e - 1.0)  # softplus(_A_OFFSET) = 1


@dataclasses.dataclass(frozen=True)
class NAFConfig:
    """Shape of the conditional NAF (static, hashable).

    Attributes:
      num_layers: flow layers (DSF transformer + its own MADE).
      hidden: MADE hidden units per layer.
      num_hidden_layers: MADE hidden layers (>= 1).
      num_units: sigmoid units K of each DSF transformer.
      init_scale: standard deviation of the MADE output layer's initial
        weights (small: the fresh flow is near the identity).
      bisection_steps: iterations of the per-dimension bisection in the
        inverse.
      bisection_range: the inverse searches x in [-range, range].
    """

    num_layers: int = 3
    hidden: int = 256
    num_hidden_layers: int = 2
    num_units: int = 8
    init_scale: float = 0.01
    bisection_steps: int = 50
    bisection_range: float = 1000.0

    def __post_init__(self):
        for name in ("num_layers", "hidden", "num_hidden_layers", "num_units", "bisection_steps"):
            integer(f"NAFConfig.{name}", getattr(self, name))
        for name in ("init_scale", "bisection_range"):
            number(f"NAFConfig.{name}", getattr(self, name), 0, low_open=True, what="a positive number")


def made_degrees(dim: int, hidden: int) -> tuple[np.ndarray, np.ndarray]:
    """MADE degrees: inputs 1..D, hidden units cycling over 0..D - 1.

    A hidden unit of degree m sees inputs 1..m; degree 0 units see only the
    context, which is how the first dimension's parameters depend on it.
    """
    return np.arange(1, dim + 1), np.arange(hidden) % dim


def made_masks(dim: int, hidden: int, num_hidden_layers: int, out_per_dim: int) -> tuple[np.ndarray, ...]:
    """0/1 masks of the MADE: input -> hidden, hidden -> hidden (x num_hidden_layers - 1),
    hidden -> output. Output unit (i, p) sees inputs of degree < i only."""
    d_in, d_hid = made_degrees(dim, hidden)
    masks = [(d_in[:, None] <= d_hid[None, :]).astype(np.float32)]
    masks += [(d_hid[:, None] <= d_hid[None, :]).astype(np.float32)] * (num_hidden_layers - 1)
    d_out = np.repeat(d_in, out_per_dim)
    masks.append((d_hid[:, None] < d_out[None, :]).astype(np.float32))
    return tuple(masks)


def _log_softplus(x):
    """log(softplus(x)) without underflow: softplus(x) = exp(x) (1 + O(exp(x))) for x < -20."""
    safe = jnp.where(x < -20.0, 0.0, x)  # double where: keep log(0) out of the unused branch
    return jnp.where(x < -20.0, x, jnp.log(jax.nn.softplus(safe)))


def dsf(x, a_raw, b, w_raw):
    """Deep sigmoidal flow transformer, elementwise, in log space.

    Args:
      x: (...,) inputs.
      a_raw, b, w_raw: (..., K) raw slopes (softplus > 0), offsets, raw
        weights (softmax).

    Returns:
      (y, log dy/dx), each (...,).
    """
    log_w = jax.nn.log_softmax(w_raw, axis=-1)
    t = jax.nn.softplus(a_raw) * x[..., None] + b
    log_sig = -jax.nn.softplus(-t)  # log sigmoid(t)
    log_sig_neg = -jax.nn.softplus(t)  # log sigmoid(-t) = log(1 - sigmoid(t))
    log_s = jax.nn.logsumexp(log_w + log_sig, axis=-1)
    log_1ms = jax.nn.logsumexp(log_w + log_sig_neg, axis=-1)
    log_ds = jax.nn.logsumexp(log_w + _log_softplus(a_raw) + log_sig + log_sig_neg, axis=-1)
    return log_s - log_1ms, log_ds - log_s - log_1ms


class MADE(nnx.Module):
    """Masked autoencoder for distribution estimation with a context input.

    (..., D) inputs and a context -> (..., D, P) parameters, where entry i
    depends on inputs < i and on the context only. The context enters the
    first hidden layer through its own dense map (:meth:`condition`), which
    is computed once per context.
    """

    def __init__(self, dim: int, context_features: int, hidden: int, num_hidden_layers: int, out_per_dim: int,
                 init_scale: float, out_bias: np.ndarray, *, rngs: nnx.Rngs):
        self.dim, self.hidden, self.out_per_dim = dim, hidden, out_per_dim
        self.num_hidden_layers = num_hidden_layers
        glorot = jax.nn.initializers.glorot_normal()
        key = rngs.params
        self.w_in = nnx.Param(glorot(key(), (dim, hidden)))
        self.w_ctx = nnx.Param(glorot(key(), (context_features, hidden)))
        self.b_in = nnx.Param(jnp.zeros((hidden,)))
        self.w_hid = nnx.List([nnx.Param(glorot(key(), (hidden, hidden))) for _ in range(num_hidden_layers - 1)])
        self.b_hid = nnx.List([nnx.Param(jnp.zeros((hidden,))) for _ in range(num_hidden_layers - 1)])
        self.w_out = nnx.Param(init_scale * jax.random.normal(key(), (hidden, dim * out_per_dim)))
        self.b_out = nnx.Param(jnp.tile(jnp.asarray(out_bias, jnp.float32), dim))

    def condition(self, context):
        """(..., C) context -> (..., hidden) first-layer pre-activation from the context."""
        return context @ self.w_ctx[...] + self.b_in[...]

    def __call__(self, x, cond):
        """(..., D) inputs, (..., hidden) :meth:`condition` output -> (..., D, P)."""
        masks = made_masks(self.dim, self.hidden, self.num_hidden_layers, self.out_per_dim)
        h = jax.nn.gelu(x @ (self.w_in[...] * masks[0]) + cond)
        for w, b, m in zip(self.w_hid, self.b_hid, masks[1:-1]):
            h = jax.nn.gelu(h @ (w[...] * m) + b[...])
        out = h @ (self.w_out[...] * masks[-1]) + self.b_out[...]
        return out.reshape(out.shape[:-1] + (self.dim, self.out_per_dim))


class ConditionalNAF(nnx.Module):
    """Conditional NAF over R^D (module docstring).

    Args:
      dim: D.
      context_features: size of the context vector.
      config: flow shape.
      rngs: parameter initialisation.
    """

    def __init__(self, dim: int, context_features: int, config: NAFConfig = NAFConfig(), *, rngs: nnx.Rngs):
        for name, v in (("dim", dim), ("context_features", context_features)):
            integer(f"ConditionalNAF {name}", v)
        self.dim = dim
        self.context_features = context_features
        self.config = config
        k = config.num_units
        # Output layout per dimension: K raw slopes, K offsets, K raw weights.
        bias = np.concatenate([np.full(k, _A_OFFSET), np.zeros(k), np.zeros(k)]).astype(np.float32)
        self.layers = nnx.List([
            MADE(dim, context_features, config.hidden, config.num_hidden_layers, 3 * k, config.init_scale, bias,
                 rngs=rngs)
            for _ in range(config.num_layers)])

    def condition(self, context) -> tuple[jax.Array, ...]:
        """Per-layer context terms, computed once per context.

        Args:
          context: (..., C).

        Returns:
          a tuple of num_layers (..., hidden) arrays.
        """
        if context.shape[-1] != self.context_features:
            raise JaxraceError(f"ConditionalNAF expects a context of {self.context_features} features, "
                               f"got shape {tuple(context.shape)}")
        return tuple(made.condition(context) for made in self.layers)

    def _split(self, params):
        k = self.config.num_units
        return params[..., :k], params[..., k:2 * k], params[..., 2 * k:]

    def forward(self, x, cond):
        """Data -> base.

        Args:
          x: (..., D).
          cond: :meth:`condition` output, broadcastable to x's leading axes.

        Returns:
          (u (..., D), per-dimension log-determinant (..., D)).
        """
        logdet = jnp.zeros_like(x)
        for made, c in zip(self.layers, cond):
            x, ld = dsf(x, *self._split(made(x, c)))
            logdet = logdet + ld
        return x, logdet

    def log_prob_dims(self, x, cond):
        """Per-dimension terms of log p(x | c): entry i is log p(x_i | x_<i, c).

        Args:
          x: (..., D).
          cond: :meth:`condition` output.

        Returns:
          (..., D); their sum is log p(x | c).
        """
        if x.shape[-1] != self.dim:
            raise JaxraceError(f"ConditionalNAF expects inputs of {self.dim} dimensions, got shape {tuple(x.shape)}")
        u, logdet = self.forward(x, cond)
        return -0.5 * (u * u + LOG_2PI) + logdet

    def log_prob(self, x, context):
        """log p(x | context), (...,)."""
        return jnp.sum(self.log_prob_dims(x, self.condition(context)), axis=-1)

    def inverse(self, u, cond):
        """Base -> data: the x with forward(x) = u, to bisection accuracy.

        Args:
          u: (..., D).
          cond: :meth:`condition` output.

        Returns:
          x (..., D).
        """
        cfg = self.config
        for made, c in zip(reversed(self.layers), reversed(cond)):
            y = u

            def solve(params, y=y):
                a_raw, b, w_raw = self._split(params)

                def bisect(_, lo_hi):
                    lo, hi = lo_hi
                    mid = 0.5 * (lo + hi)
                    below = dsf(mid, a_raw, b, w_raw)[0] < y
                    return jnp.where(below, mid, lo), jnp.where(below, hi, mid)

                lo = jnp.full_like(y, -cfg.bisection_range)
                lo, hi = jax.lax.fori_loop(0, cfg.bisection_steps, bisect, (lo, -lo))
                return 0.5 * (lo + hi)

            # Gauss-Seidel: after pass i, dimensions <= i are final.
            x = jax.lax.fori_loop(0, self.dim, lambda _, x, made=made, c=c: solve(made(x, c)), jnp.zeros_like(y))
            u = x
        return u

    def sample(self, key, cond, shape: tuple[int, ...] = ()):
        """Samples x ~ p(. | c).

        Args:
          key: PRNG key.
          cond: :meth:`condition` output, (..., hidden) per layer.
          shape: sample shape, prepended: the result is shape + cond's leading axes + (D,).

        Returns:
          x of that shape.
        """
        lead = cond[0].shape[:-1]
        u = jax.random.normal(key, tuple(shape) + lead + (self.dim,))
        return self.inverse(u, cond)

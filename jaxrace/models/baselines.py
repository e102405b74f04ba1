"""The original study's trajectory planning baselines, Flax NNX (DESIGN.md section 7).

Four planners on the TPP's inputs (:class:`~jaxrace.data.features.TPPFeatures`),
each a :class:`~jaxrace.models.planner.Planner` (``feature_config``, ``plan``,
``log_prob`` in nats per 2-D point in metres up to each horizon) with its own
training ``loss(features, weight)``, the density models also ``prefix_log_prob``
(B, H) = log q(z_1..z_n), and registered in :mod:`jaxrace.models.registry` as
``bc``, ``mtp``, ``csp`` and ``dirl``. Notation: z_1..z_H the demonstrated future path (ego
frame, m) at times t_h = h / future_rate_hz, v the ego speed, and

    a_h = (v t_h, 0)                                (the constant-velocity path)

the anchor every regressing head adds its output to, in units of
:data:`OUT_SCALE_M`, so an untrained network already drives straight on.
Inputs are scaled to O(1): positions / :data:`POS_SCALE_M`, speeds /
:data:`SPEED_SCALE_MPS`, yaw as is.

BC (behaviour cloning). A context encoder (three 1-D MobileNetV3-small
branches as in the TPP: ego past, track ahead, opponents) and an MLP regress
the path, mu_h = a_h + OUT_SCALE_M * g_h, on the squared error
mean_h |z_h - mu_h|^2. No density: ``log_prob`` is None.

MTP (Cui et al. 2019, with the per-step uncertainty of Djuric et al. 2020).
The same encoder predicts M modes with means mu_mh, standard deviations
sigma_mh (per axis) and logits l_m. With the best mode
m* = argmin_m mean_h |z_h - mu_mh| the loss is

    L = -(1/H) sum_h log N(z_h; mu_m*h, diag sigma_m*h^2) - alpha log softmax(l)_m*,

and the density is the mixture over whole paths, exact for every prefix:

    q(z_1..z_n) = sum_m pi_m prod_{h<=n} N(z_h; mu_mh, diag sigma_mh^2).

CSP (Deo and Trivedi 2018, unimodal). One shared LSTM encodes the ego past
and each opponent's past (input embedding, leaky ReLU); the opponents'
encodings are scattered into an ego-centric social grid by their latest
position and pooled by two valid convolutions (3x3, 3x1) and a 2x1 max-pool;
the ego encoding, the pooled social tensor and a dense encoding of the track
ahead (which the original, on highways, did not have) feed an LSTM decoder
that emits a bivariate Gaussian per step (mu, sigma_x, sigma_y, rho), trained
on the NLL -(1/H) sum_h log N2(z_h). The steps are independent given the
context, so q(z_1..z_n) = prod_{h<=n} N2(z_h).

DIRL (maximum-entropy deep inverse RL, Jung et al. 2021). An ego-centric grid
of cells (size c, ``DIRLConfig.cell_m``) is the state space; one step of the
future path moves from a cell i to i + a, a in a fixed set of moves (forward
0..ceil(v_max dt / c) cells, sideways up to ceil(v_lat dt / c)). A network
gives a state reward map R(i) from per-cell features (the cell centre, its
distance to each line of the track ahead and to each opponent) and the
context, and a per-step move reward A_h(a) from the context. Finite-horizon
soft value iteration, V_H = 0,

    Q_h(i, a) = R(i + a) + A_h(a) + V_{h+1}(i + a),
    V_h(i) = log sum_a exp Q_h(i, a),    pi_h(a | i) = exp(Q_h(i, a) - V_h(i)),

(moves off the grid excluded), gives the maximum-entropy path distribution
P(c_1..c_H) = exp(sum_h R(c_h) + A_h(a_h) - V_0(c_0)), c_0 the ego's cell.
The expected state visitation frequencies D_h (D_0 = delta(c_0),
D_{h+1}(j) = sum_{i+a=j} D_h(i) pi_h(a|i)) and move counts E_h(a) give the
maximum-entropy IRL gradient of -log P of the demonstration,

    d(-log P)/dR = sum_{h>=1} D_h - demo visits,  d(-log P)/dA_h = E_h - demo moves,

which the loss applies through the reward network (it is not
back-propagated through the value iteration). Density: each cell spreads its
probability uniformly over its area c^2, and a share eps of every step's
probability goes uniformly to all N cells (so a demonstration that leaves
the move set keeps a finite likelihood),

    log q(z_1..z_n) = sum_{h<=n} log((1 - eps) pi_h(a_h | c_{h-1}) + eps / N) - n log c^2,

nats per point in metres once divided by n: the grid-area correction that
makes it comparable with the continuous densities. Points beyond the grid
count as its edge cell. ``plan`` is the most likely cell path (max-product
dynamic programming on pi) or the mean of D_h.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from jaxrace.data.features import FeatureConfig, TPPFeatures
from jaxrace.config import instance, int_tuple, integer, number, one_of
from jaxrace.errors import JaxraceError
from jaxrace.models.mobilenet import MobileNet1D, MobileNetConfig
from jaxrace.models.planner import constant_velocity_path
from jaxrace.models.registry import register_planner

POS_SCALE_M = 25.0  # input positions are divided by this, m
SPEED_SCALE_MPS = 50.0  # input speeds are divided by this, m/s
OUT_SCALE_M = 10.0  # regressed offsets from the constant-velocity path are in units of this, m
RHO_MAX = 0.99  # |correlation| bound of the bivariate Gaussian
NEG = -1e9  # log-probability of an excluded move (finite: 0 * NEG stays 0)
LOG_2PI = math.log(2.0 * math.pi)

# A reduced encoder for the CPU recipe and tests (the default is the paper's backbone).
SMALL_ENCODER = MobileNetConfig(width=0.5, num_blocks=3, head_channels=64, out_features=64)


# ---------------------------------------------------------------------------
# Shared pieces.


def _positive_real(owner: str, name: str, v, allow_zero: bool = False) -> None:
    number(f"{owner}.{name}", v, 0, low_open=not allow_zero, what=f"a finite number {'>=' if allow_zero else '>'} 0")


def _encoder_config(owner: str, v) -> MobileNetConfig:
    if isinstance(v, dict):
        try:
            v = MobileNetConfig(**v)
        except TypeError as e:
            raise JaxraceError(f"{owner}.encoder: {e}") from e
    return instance(f"{owner}.encoder", v, MobileNetConfig)


def check_features(config: FeatureConfig, f: TPPFeatures) -> int:
    """Checks that batched features have the shapes of ``config``; returns B.

    Raises:
      JaxraceError: a field of the wrong shape (named in the message).
    """
    if not isinstance(f, TPPFeatures):
        raise JaxraceError(f"planners take TPPFeatures, got {type(f).__name__}")
    if jnp.ndim(f.ego_past) != 3:
        raise JaxraceError(f"features.ego_past must be batched (B, P, 4), got shape {jnp.shape(f.ego_past)}")
    b = int(jnp.shape(f.ego_past)[0])
    p, k, a, h = config.num_past, config.num_opponents, config.num_ahead, config.num_future
    want = {"ego_past": (b, p, 4), "env": (b, a, len(config.env_channels)), "opponents": (b, k, p, 4),
            "opponents_mask": (b, k), "future": (b, h, 2), "speed": (b,), "past_dropped": (b,)}
    for name, shape in want.items():
        got = tuple(jnp.shape(getattr(f, name)))
        if got != shape:
            raise JaxraceError(f"features.{name} has shape {got}; the FeatureConfig needs {shape}")
    return b


def scale_past(x):
    """(..., 4) x, y, yaw, vx -> positions / POS_SCALE_M, yaw, vx / SPEED_SCALE_MPS."""
    return x * jnp.asarray([1 / POS_SCALE_M, 1 / POS_SCALE_M, 1.0, 1 / SPEED_SCALE_MPS], x.dtype)


def horizon_log_prob(config: FeatureConfig, prefix_log_prob):
    """The :class:`~jaxrace.models.planner.Planner` figure from prefix log-densities.

    Args:
      config: gives the points n_h of each horizon.
      prefix_log_prob: (B, H) log q(z_1..z_n), n = 1..H.

    Returns:
      (B, num_horizons): log q(z_1..z_{n_h}) / n_h, nats per 2-D point in metres.
    """
    return jnp.stack([prefix_log_prob[:, n - 1] / n for n in config.horizon_points], axis=-1)


def weighted_mean(x, weight):
    """sum(w x) / max(sum(w), 1e-9) over the batch axis."""
    w = jnp.asarray(weight, x.dtype)
    return jnp.sum(w * x) / jnp.maximum(jnp.sum(w), 1e-9)


def _weight(weight, b):
    return jnp.ones((b,), jnp.float32) if weight is None else jnp.asarray(weight, jnp.float32)


class MLP(nnx.Module):
    """Dense layers with GELU between them; the last layer starts small."""

    def __init__(self, in_features: int, hidden: tuple[int, ...], out_features: int, *, rngs: nnx.Rngs,
                 out_scale: float = 0.01):
        sizes = (in_features,) + tuple(hidden)
        self.hidden = nnx.List([nnx.Linear(a, b, rngs=rngs) for a, b in zip(sizes[:-1], sizes[1:])])
        self.out = nnx.Linear(sizes[-1], out_features, rngs=rngs,
                              kernel_init=nnx.initializers.variance_scaling(out_scale, "fan_in", "normal"))

    def __call__(self, x):
        for layer in self.hidden:
            x = jax.nn.gelu(layer(x))
        return self.out(x)


class ContextEncoder(nnx.Module):
    """The TPP's three-branch context: 1-D MobileNetV3-small over the ego past (P, 4),
    the track ahead (A, C_env) and the opponents' pasts stacked along channels with
    their mask (P, 5K); concatenated with the scaled speed and the dropout flag.

    Output: (B, 3 * out_features + 2).
    """

    def __init__(self, features: FeatureConfig, encoder: MobileNetConfig, *, rngs: nnx.Rngs):
        p, k = features.num_past, features.num_opponents
        self.ego = MobileNet1D(4, p, encoder, rngs=rngs)
        self.env = MobileNet1D(len(features.env_channels), features.num_ahead, encoder, rngs=rngs)
        self.opp = MobileNet1D(5 * k, p, encoder, rngs=rngs)
        self.out_features = 3 * encoder.out_features + 2

    def __call__(self, f: TPPFeatures):
        b, k, p = f.opponents.shape[:3]
        opp = jnp.concatenate([scale_past(f.opponents),
                               jnp.broadcast_to(f.opponents_mask[:, :, None, None], (b, k, p, 1))], axis=-1)
        opp = opp.transpose(0, 2, 1, 3).reshape(b, p, 5 * k)
        return jnp.concatenate([
            self.ego(scale_past(f.ego_past)), self.env(f.env / POS_SCALE_M), self.opp(opp),
            (f.speed / SPEED_SCALE_MPS)[:, None], f.past_dropped[:, None]], axis=-1)


# ---------------------------------------------------------------------------
# Densities (pure functions, one point or batched by broadcasting).


def diag_gaussian_log_prob(z, mu, sigma):
    """log N(z; mu, diag sigma^2) of 2-D points, summed over the last axis (..., 2) -> (...)."""
    u = (z - mu) / sigma
    return jnp.sum(-0.5 * u * u - jnp.log(sigma) - 0.5 * LOG_2PI, axis=-1)


def bivariate_gaussian_log_prob(z, mu, sigma, rho):
    """log N2(z; mu, Sigma), Sigma = [[sx^2, rho sx sy], [rho sx sy, sy^2]].

    Args:
      z, mu, sigma: (..., 2) point, mean, standard deviations (m).
      rho: (...) correlation, |rho| < 1.

    Returns:
      (...) log-density, nats per 2-D point.
    """
    u = (z - mu) / sigma
    one_m = 1.0 - rho * rho
    quad = (u[..., 0] ** 2 + u[..., 1] ** 2 - 2.0 * rho * u[..., 0] * u[..., 1]) / one_m
    return -LOG_2PI - jnp.log(sigma[..., 0]) - jnp.log(sigma[..., 1]) - 0.5 * jnp.log(one_m) - 0.5 * quad


def mixture_log_prob(z, mu, sigma, logits):
    """Prefix log-densities of a mixture of per-step diagonal Gaussian paths.

    Args:
      z: (B, H, 2) path.
      mu, sigma: (B, M, H, 2) mode means and standard deviations.
      logits: (B, M) mode logits.

    Returns:
      (B, H): log sum_m pi_m prod_{h<=n} N(z_h; mu_mh, sigma_mh) for n = 1..H.
    """
    step = diag_gaussian_log_prob(z[:, None], mu, sigma)  # (B, M, H)
    cum = jnp.cumsum(step, axis=-1) + jax.nn.log_softmax(logits, axis=-1)[..., None]
    return jax.nn.logsumexp(cum, axis=1)


def best_mode(z, mu):
    """The mode closest to the path: argmin_m mean_h |z_h - mu_mh| (B, H, 2), (B, M, H, 2) -> (B,)."""
    ade = jnp.mean(jnp.linalg.norm(z[:, None] - mu, axis=-1), axis=-1)
    return jnp.argmin(ade, axis=-1)


def mtp_loss_terms(z, mu, sigma, logits):
    """Per-sample MTP loss terms (Cui et al. 2019): regression NLL of the best mode
    per point and the classification cross-entropy, each (B,); and the best mode (B,)."""
    m = best_mode(z, mu)
    pick = lambda a: jnp.take_along_axis(a, m[:, None, None, None], axis=1)[:, 0]  # noqa: E731
    reg = -jnp.mean(diag_gaussian_log_prob(z, pick(mu), pick(sigma)), axis=-1)
    cls = -jnp.take_along_axis(jax.nn.log_softmax(logits, axis=-1), m[:, None], axis=1)[:, 0]
    return reg, cls, m


# ---------------------------------------------------------------------------
# BC.


@dataclasses.dataclass(frozen=True)
class BCConfig:
    """Behaviour cloning.

    Attributes:
      encoder: the context branches' MobileNet shape (default: the paper's).
      hidden: widths of the regression head.
    """

    encoder: MobileNetConfig = MobileNetConfig()
    hidden: tuple[int, ...] = (256,)

    def __post_init__(self):
        object.__setattr__(self, "encoder", _encoder_config("BCConfig", self.encoder))
        object.__setattr__(self, "hidden", int_tuple("BCConfig.hidden", self.hidden, empty=True))


class BCPlanner(nnx.Module):
    """Behaviour cloning: a network that regresses the future path (module docstring)."""

    has_density = False

    def __init__(self, features: FeatureConfig, config: BCConfig = BCConfig(), *, rngs: nnx.Rngs):
        self.feature_config = features
        self.config = config
        self.encoder = ContextEncoder(features, config.encoder, rngs=rngs)
        self.head = MLP(self.encoder.out_features, config.hidden, 2 * features.num_future, rngs=rngs)

    def plan(self, f: TPPFeatures):
        """(B, H, 2) regressed path, m."""
        b = check_features(self.feature_config, f)
        g = self.head(self.encoder(f)).reshape(b, self.feature_config.num_future, 2)
        return constant_velocity_path(f, self.feature_config) + OUT_SCALE_M * g

    def log_prob(self, f: TPPFeatures):
        """None: behaviour cloning has no density."""
        check_features(self.feature_config, f)
        return None

    def loss(self, f: TPPFeatures, weight=None):
        """Mean squared error per point, m^2; aux: mse, ade (m)."""
        path = self.plan(f)
        err2 = jnp.sum((path - f.future) ** 2, axis=-1)  # (B, H)
        w = _weight(weight, path.shape[0])
        mse = weighted_mean(jnp.mean(err2, axis=-1), w)
        ade = weighted_mean(jnp.mean(jnp.sqrt(err2 + 1e-12), axis=-1), w)
        return mse, {"mse": mse, "ade": ade}


# ---------------------------------------------------------------------------
# MTP.


@dataclasses.dataclass(frozen=True)
class MTPConfig:
    """Multiple-trajectory prediction.

    Attributes:
      encoder: the context branches' MobileNet shape.
      hidden: widths of the head.
      num_modes: M.
      class_weight: alpha, weight of the mode classification loss.
      min_sigma_m: floor of the per-step standard deviations, m.
    """

    encoder: MobileNetConfig = MobileNetConfig()
    hidden: tuple[int, ...] = (256,)
    num_modes: int = 3
    class_weight: float = 1.0
    min_sigma_m: float = 0.05

    def __post_init__(self):
        object.__setattr__(self, "encoder", _encoder_config("MTPConfig", self.encoder))
        object.__setattr__(self, "hidden", int_tuple("MTPConfig.hidden", self.hidden, empty=True))
        integer("MTPConfig.num_modes", self.num_modes)
        _positive_real("MTPConfig", "class_weight", self.class_weight, allow_zero=True)
        _positive_real("MTPConfig", "min_sigma_m", self.min_sigma_m)


class MTPPlanner(nnx.Module):
    """M modes with probabilities and per-step Gaussian uncertainty (module docstring)."""

    has_density = True

    def __init__(self, features: FeatureConfig, config: MTPConfig = MTPConfig(), *, rngs: nnx.Rngs):
        self.feature_config = features
        self.config = config
        self.encoder = ContextEncoder(features, config.encoder, rngs=rngs)
        m, h = config.num_modes, features.num_future
        self.head = MLP(self.encoder.out_features, config.hidden, m * (4 * h + 1), rngs=rngs, out_scale=0.1)

    def modes(self, f: TPPFeatures):
        """(mu (B, M, H, 2) m, sigma (B, M, H, 2) m, logits (B, M))."""
        b = check_features(self.feature_config, f)
        m, h = self.config.num_modes, self.feature_config.num_future
        out = self.head(self.encoder(f))
        logits = out[:, :m]
        g = out[:, m:].reshape(b, m, h, 4)
        mu = constant_velocity_path(f, self.feature_config)[:, None] + OUT_SCALE_M * g[..., :2]
        sigma = jax.nn.softplus(g[..., 2:]) + self.config.min_sigma_m
        return mu, sigma, logits

    def plan(self, f: TPPFeatures):
        """(B, H, 2) mean of the most probable mode, m."""
        mu, _, logits = self.modes(f)
        return jnp.take_along_axis(mu, jnp.argmax(logits, axis=-1)[:, None, None, None], axis=1)[:, 0]

    def prefix_log_prob(self, f: TPPFeatures):
        """(B, H) log q(z_1..z_n) of ``f.future`` under the mixture, n = 1..H."""
        mu, sigma, logits = self.modes(f)
        return mixture_log_prob(f.future, mu, sigma, logits)

    def log_prob(self, f: TPPFeatures):
        """(B, num_horizons) nats per 2-D point in metres (:class:`~jaxrace.models.planner.Planner`)."""
        return horizon_log_prob(self.feature_config, self.prefix_log_prob(f))

    def loss(self, f: TPPFeatures, weight=None):
        """Best-mode regression NLL + alpha * classification; aux: reg, cls, nll (mixture, per point)."""
        mu, sigma, logits = self.modes(f)
        reg, cls, _ = mtp_loss_terms(f.future, mu, sigma, logits)
        w = _weight(weight, mu.shape[0])
        nll = -mixture_log_prob(f.future, mu, sigma, logits)[:, -1] / self.feature_config.num_future
        loss = weighted_mean(reg + self.config.class_weight * cls, w)
        return loss, {"reg": weighted_mean(reg, w), "cls": weighted_mean(cls, w),
                      "nll": weighted_mean(jax.lax.stop_gradient(nll), w)}


# ---------------------------------------------------------------------------
# CSP.


class LSTM(nnx.Module):
    """A single-layer LSTM over (..., T, C) -> outputs (..., T, hidden) and the final (h, c).

    i, f, g, o = W x_t + U h_{t-1} + b;  c_t = sig(f + 1) c_{t-1} + sig(i) tanh(g);
    h_t = sig(o) tanh(c_t). The input projection runs for all steps at once; the
    recurrence is a ``lax.scan``.
    """

    def __init__(self, in_features: int, hidden: int, *, rngs: nnx.Rngs):
        self.hidden_features = hidden
        self.inp = nnx.Linear(in_features, 4 * hidden, rngs=rngs)
        self.rec = nnx.Linear(hidden, 4 * hidden, use_bias=False, rngs=rngs,
                              kernel_init=nnx.initializers.orthogonal())

    def __call__(self, x):
        lead = x.shape[:-2]
        gx = jnp.moveaxis(self.inp(x), -2, 0)  # (T, ..., 4h)
        u = self.rec.kernel[...]
        n = self.hidden_features

        def step(carry, g):
            h, c = carry
            z = g + h @ u
            i, fg, gg, o = z[..., :n], z[..., n:2 * n], z[..., 2 * n:3 * n], z[..., 3 * n:]
            c = jax.nn.sigmoid(fg + 1.0) * c + jax.nn.sigmoid(i) * jnp.tanh(gg)
            h = jax.nn.sigmoid(o) * jnp.tanh(c)
            return (h, c), h

        zeros = jnp.zeros(lead + (n,), x.dtype)
        (h, c), hs = jax.lax.scan(step, (zeros, zeros), gx)
        return jnp.moveaxis(hs, 0, -2), (h, c)


def social_cells(config: "CSPConfig", xy, mask):
    """One-hot social-grid cell of each opponent (B, K, nx * ny) from its position (B, K, 2) m.

    Cells run x (longitudinal, ``social_grid[0]`` cells over ``social_range_m[0]``
    either side) then y; opponents beyond the grid go to its edge cell; absent
    ones (mask 0) to none.
    """
    nx, ny = config.social_grid
    rx, ry = config.social_range_m
    i = jnp.clip(jnp.floor((xy[..., 0] + rx) / (2 * rx / nx)), 0, nx - 1).astype(jnp.int32)
    j = jnp.clip(jnp.floor((xy[..., 1] + ry) / (2 * ry / ny)), 0, ny - 1).astype(jnp.int32)
    return jax.nn.one_hot(i * ny + j, nx * ny) * mask[..., None]


@dataclasses.dataclass(frozen=True)
class CSPConfig:
    """Convolutional social pooling LSTM (Deo and Trivedi 2018 sizes by default).

    Attributes:
      embed: input embedding width.
      encoder_hidden: the shared LSTM encoder's width.
      decoder_hidden: the LSTM decoder's width.
      dyn_embed: width of the ego encoding's dense layer.
      env_hidden: width of the dense encoding of the track ahead.
      social_grid: (longitudinal, lateral) cells of the social grid.
      social_range_m: its half extents (x, y), m.
      conv_channels: channels of the 3x3 and 3x1 convolutions.
      min_sigma_m: floor of the standard deviations, m.
    """

    embed: int = 32
    encoder_hidden: int = 64
    decoder_hidden: int = 128
    dyn_embed: int = 32
    env_hidden: int = 64
    social_grid: tuple[int, int] = (13, 5)
    social_range_m: tuple[float, float] = (60.0, 10.0)
    conv_channels: tuple[int, int] = (64, 16)
    min_sigma_m: float = 0.05

    def __post_init__(self):
        for name in ("embed", "encoder_hidden", "decoder_hidden", "dyn_embed", "env_hidden"):
            integer(f"CSPConfig.{name}", getattr(self, name))
        grid = int_tuple("CSPConfig.social_grid", self.social_grid)
        if len(grid) != 2 or grid[0] < 4 or grid[1] < 3:
            raise JaxraceError(f"CSPConfig.social_grid must be (nx >= 4, ny >= 3) cells, got {self.social_grid!r}")
        object.__setattr__(self, "social_grid", grid)
        rng = self.social_range_m
        if not isinstance(rng, (list, tuple)) or len(rng) != 2:
            raise JaxraceError(f"CSPConfig.social_range_m must be (x, y) metres, got {rng!r}")
        for v in rng:
            _positive_real("CSPConfig", "social_range_m", v)
        object.__setattr__(self, "social_range_m", tuple(float(v) for v in rng))
        ch = int_tuple("CSPConfig.conv_channels", self.conv_channels)
        if len(ch) != 2:
            raise JaxraceError(f"CSPConfig.conv_channels must be two channel counts, got {self.conv_channels!r}")
        object.__setattr__(self, "conv_channels", ch)
        _positive_real("CSPConfig", "min_sigma_m", self.min_sigma_m)


class CSPPlanner(nnx.Module):
    """LSTM encoder-decoder with convolutional social pooling, unimodal (module docstring)."""

    has_density = True

    def __init__(self, features: FeatureConfig, config: CSPConfig = CSPConfig(), *, rngs: nnx.Rngs):
        self.feature_config = features
        self.config = config
        e = config.encoder_hidden
        self.embed = nnx.Linear(4, config.embed, rngs=rngs)
        self.encoder = LSTM(config.embed, e, rngs=rngs)
        self.dyn = nnx.Linear(e, config.dyn_embed, rngs=rngs)
        env_in = features.num_ahead * len(features.env_channels)
        self.env = nnx.Linear(env_in, config.env_hidden, rngs=rngs)
        c1, c2 = config.conv_channels
        self.conv1 = nnx.Conv(e, c1, (3, 3), padding="VALID", rngs=rngs)
        self.conv2 = nnx.Conv(c1, c2, (3, 1), padding="VALID", rngs=rngs)
        nx, ny = config.social_grid
        self.pooled = ((nx - 4) // 2) * (ny - 2) * c2
        ctx = config.dyn_embed + config.env_hidden + self.pooled + 2
        self.decoder = LSTM(ctx, config.decoder_hidden, rngs=rngs)
        self.out = nnx.Linear(config.decoder_hidden, 5, rngs=rngs,
                              kernel_init=nnx.initializers.variance_scaling(0.01, "fan_in", "normal"))

    def _encode(self, past):
        h = jax.nn.leaky_relu(self.embed(scale_past(past)), 0.1)
        return self.encoder(h)[1][0]  # final hidden state

    def gaussians(self, f: TPPFeatures):
        """Per-step bivariate Gaussians: mu (B, H, 2) m, sigma (B, H, 2) m, rho (B, H)."""
        b = check_features(self.feature_config, f)
        cfg = self.config
        nx, ny = cfg.social_grid
        ego = jax.nn.leaky_relu(self.dyn(self._encode(f.ego_past)), 0.1)
        opp = self._encode(f.opponents)  # (B, K, e)
        cells = social_cells(cfg, f.opponents[:, :, -1, :2], f.opponents_mask)
        grid = jnp.einsum("bkc,bke->bce", cells, opp).reshape(b, nx, ny, -1)
        s = jax.nn.leaky_relu(self.conv1(grid), 0.1)
        s = jax.nn.leaky_relu(self.conv2(s), 0.1)  # (B, nx - 4, ny - 2, c2)
        s = s[:, :2 * ((nx - 4) // 2)].reshape(b, (nx - 4) // 2, 2, ny - 2, -1).max(axis=2)
        env = jax.nn.leaky_relu(self.env((f.env / POS_SCALE_M).reshape(b, -1)), 0.1)
        ctx = jnp.concatenate([ego, env, s.reshape(b, -1), (f.speed / SPEED_SCALE_MPS)[:, None],
                               f.past_dropped[:, None]], axis=-1)
        h = self.feature_config.num_future
        dec, _ = self.decoder(jnp.broadcast_to(ctx[:, None], (b, h, ctx.shape[-1])))
        o = self.out(dec)
        mu = constant_velocity_path(f, self.feature_config) + OUT_SCALE_M * o[..., :2]
        sigma = jax.nn.softplus(o[..., 2:4]) + cfg.min_sigma_m
        rho = RHO_MAX * jnp.tanh(o[..., 4])
        return mu, sigma, rho

    def plan(self, f: TPPFeatures):
        """(B, H, 2) the per-step means, m."""
        return self.gaussians(f)[0]

    def prefix_log_prob(self, f: TPPFeatures):
        """(B, H) log q(z_1..z_n) of ``f.future``, n = 1..H."""
        mu, sigma, rho = self.gaussians(f)
        return jnp.cumsum(bivariate_gaussian_log_prob(f.future, mu, sigma, rho), axis=-1)

    def log_prob(self, f: TPPFeatures):
        """(B, num_horizons) nats per 2-D point in metres (:class:`~jaxrace.models.planner.Planner`)."""
        return horizon_log_prob(self.feature_config, self.prefix_log_prob(f))

    def loss(self, f: TPPFeatures, weight=None):
        """NLL per point of the demonstration; aux: nll, ade (m)."""
        mu, sigma, rho = self.gaussians(f)
        w = _weight(weight, mu.shape[0])
        nll = weighted_mean(-jnp.mean(bivariate_gaussian_log_prob(f.future, mu, sigma, rho), axis=-1), w)
        ade = weighted_mean(jnp.mean(jnp.linalg.norm(mu - f.future, axis=-1), axis=-1), w)
        return nll, {"nll": nll, "ade": jax.lax.stop_gradient(ade)}


# ---------------------------------------------------------------------------
# DIRL: the grid MDP (pure functions of one sample).


@dataclasses.dataclass(frozen=True)
class GridSpec:
    """The ego-centric grid and move set of the DIRL MDP (static).

    Attributes:
      x0, y0: lower corner of the grid, m (ego frame).
      cell_m: cell size c, m.
      nx, ny: cells along x (forward) and y (left).
      moves: the (dx, dy) cell offsets of one step, (0, 0) included.
    """

    x0: float
    y0: float
    cell_m: float
    nx: int
    ny: int
    moves: tuple[tuple[int, int], ...]

    @property
    def num_cells(self) -> int:
        return self.nx * self.ny

    @property
    def log_cell_area(self) -> float:
        """log c^2, nats (the grid-area correction per point)."""
        return 2.0 * math.log(self.cell_m)

    def centres(self) -> np.ndarray:
        """(nx, ny, 2) cell centres, m."""
        x = self.x0 + self.cell_m * (np.arange(self.nx) + 0.5)
        y = self.y0 + self.cell_m * (np.arange(self.ny) + 0.5)
        return np.stack(np.meshgrid(x, y, indexing="ij"), axis=-1).astype(np.float32)

    def cell_of(self, xy):
        """(..., 2) points, m -> (..., 2) int32 cell indices (clipped to the grid)."""
        i = jnp.clip(jnp.floor((xy[..., 0] - self.x0) / self.cell_m), 0, self.nx - 1)
        j = jnp.clip(jnp.floor((xy[..., 1] - self.y0) / self.cell_m), 0, self.ny - 1)
        return jnp.stack([i, j], axis=-1).astype(jnp.int32)


def _shift(a, dx: int, dy: int, fill):
    """b[i, j] = a[i + dx, j + dy] (``fill`` where that falls off the grid), for static offsets."""
    nx, ny = a.shape
    px, py = abs(dx), abs(dy)
    p = jnp.pad(a, ((px, px), (py, py)), constant_values=fill)
    return p[px + dx:px + dx + nx, py + dy:py + dy + ny]


def soft_value_iteration(grid: GridSpec, state_reward, move_reward):
    """Finite-horizon soft value iteration on the grid (module docstring).

    Args:
      grid: the MDP.
      state_reward: (nx, ny) R(i).
      move_reward: (H, A) A_h(a), A = len(grid.moves).

    Returns:
      (log_pi (H, A, nx, ny) log pi_h(a | i), NEG for moves off the grid;
       values (H + 1, nx, ny) V_0..V_H).
    """

    def back(v_next, ar):
        w = state_reward + v_next
        q = jnp.stack([_shift(w, dx, dy, NEG) for dx, dy in grid.moves]) + ar[:, None, None]
        v = jax.nn.logsumexp(q, axis=0)
        return v, (jnp.maximum(q - v, NEG), v)

    v_end = jnp.zeros_like(state_reward)
    _, (log_pi, vs) = jax.lax.scan(back, v_end, move_reward, reverse=True)
    return log_pi, jnp.concatenate([vs, v_end[None]], axis=0)


def visitation(grid: GridSpec, log_pi, start):
    """Expected state visitation frequencies and move counts under pi.

    Args:
      log_pi: (H, A, nx, ny) from :func:`soft_value_iteration`.
      start: (2,) int start cell c_0.

    Returns:
      (D (H + 1, nx, ny) with D_0 = delta(c_0), each D_h summing to 1;
       E (H, A) expected move counts per step).
    """
    d0 = jnp.zeros((grid.nx, grid.ny), log_pi.dtype).at[start[0], start[1]].set(1.0)

    def fwd(d, lp):
        m = d[None] * jnp.exp(lp)  # (A, nx, ny)
        nxt = sum(_shift(m[a], -dx, -dy, 0.0) for a, (dx, dy) in enumerate(grid.moves))
        return nxt, (nxt, jnp.sum(m, axis=(1, 2)))

    _, (ds, counts) = jax.lax.scan(fwd, d0, log_pi)
    return jnp.concatenate([d0[None], ds], axis=0), counts


def path_moves(grid: GridSpec, cells, start):
    """Move indices of a cell path.

    Args:
      cells: (H, 2) int c_1..c_H; start: (2,) int c_0.

    Returns:
      (index (H,) int32 of the move c_h - c_{h-1}, or of the nearest move when it
       is not in the set; valid (H,) bool, the move is in the set).
    """
    prev = jnp.concatenate([start[None], cells[:-1]], axis=0)
    delta = cells - prev  # (H, 2)
    moves = jnp.asarray(grid.moves, jnp.int32)  # (A, 2)
    dist = jnp.sum(jnp.abs(delta[:, None, :] - moves[None]), axis=-1)  # (H, A)
    return jnp.argmin(dist, axis=-1).astype(jnp.int32), jnp.min(dist, axis=-1) == 0


def path_log_prob(grid: GridSpec, log_pi, cells, start, eps: float):
    """Per-step log-probabilities log((1 - eps) pi_h(a_h | c_{h-1}) + eps / N) of a cell path (H,).

    With eps = 0 a move outside the set has log-probability NEG.
    """
    idx, valid = path_moves(grid, cells, start)
    prev = jnp.concatenate([start[None], cells[:-1]], axis=0)
    h = jnp.arange(cells.shape[0])
    lp = jnp.where(valid, log_pi[h, idx, prev[:, 0], prev[:, 1]], NEG)
    if eps == 0:
        return lp
    return jnp.logaddexp(math.log1p(-eps) + lp if eps < 1 else NEG, math.log(eps) - math.log(grid.num_cells))


def maxent_surrogate(grid: GridSpec, state_reward, move_reward, visits, counts, cells, start):
    """A scalar whose gradient in (R, A) is the maximum-entropy IRL gradient of -log P(demo).

    sum_i R(i) sg(sum_{h>=1} D_h(i) - demo visits(i)) + sum_{h,a} A_h(a) sg(E_h(a) - demo moves_h(a)),
    sg = stop_gradient; ``visits`` (H + 1, nx, ny) and ``counts`` (H, A) from
    :func:`visitation`, ``cells`` (H, 2) the demonstration's cells. A demonstrated
    move outside the set counts as the nearest move.
    """
    demo_visits = jnp.zeros((grid.nx, grid.ny), state_reward.dtype).at[cells[:, 0], cells[:, 1]].add(1.0)
    idx, _ = path_moves(grid, cells, start)
    demo_moves = jax.nn.one_hot(idx, len(grid.moves), dtype=move_reward.dtype)
    g_state = jax.lax.stop_gradient(jnp.sum(visits[1:], axis=0) - demo_visits)
    g_move = jax.lax.stop_gradient(counts - demo_moves)
    return jnp.sum(state_reward * g_state) + jnp.sum(move_reward * g_move)


def most_likely_cells(grid: GridSpec, log_pi, start):
    """The most probable cell path c_1..c_H under pi (max-product dynamic programming), (H, 2) int32."""
    a_num = len(grid.moves)
    moves = jnp.asarray(grid.moves, jnp.int32)

    def back(w_next, lp):
        s = jnp.stack([_shift(w_next, dx, dy, NEG) for dx, dy in grid.moves]) + lp
        return jnp.max(s, axis=0), w_next

    _, w_after = jax.lax.scan(back, jnp.zeros((grid.nx, grid.ny), log_pi.dtype), log_pi, reverse=True)
    # w_after[h] = W_{h+1}, the best log-probability of the rest of the path after step h.

    def fwd(c, inp):
        lp, w_next = inp
        nxt = c[None] + moves  # (A, 2)
        ok = (nxt[:, 0] >= 0) & (nxt[:, 0] < grid.nx) & (nxt[:, 1] >= 0) & (nxt[:, 1] < grid.ny)
        nc = jnp.stack([jnp.clip(nxt[:, 0], 0, grid.nx - 1), jnp.clip(nxt[:, 1], 0, grid.ny - 1)], axis=-1)
        score = jnp.where(ok, lp[jnp.arange(a_num), c[0], c[1]] + w_next[nc[:, 0], nc[:, 1]], 2 * NEG)
        c = nc[jnp.argmax(score)]
        return c, c

    _, cells = jax.lax.scan(fwd, start.astype(jnp.int32), (log_pi, w_after))
    return cells


# ---------------------------------------------------------------------------
# DIRL: the planner.

PLAN_MODES = ("mode", "mean")


@dataclasses.dataclass(frozen=True)
class DIRLConfig:
    """Maximum-entropy deep IRL on an ego-centric grid.

    Attributes:
      x_range_m: (min, max) of the grid along x (forward), m; contains 0.
      y_range_m: (min, max) along y (left), m; contains 0.
      cell_m: cell size, m; divides both ranges.
      max_speed_mps: fastest forward motion one step can make, m/s.
      max_lateral_mps: fastest sideways motion in the ego frame, m/s (on an
        oval turn of radius R it grows as v^2 t / R: about 50 m/s at 1.5 s,
        85 m/s, R = 221 m).
      context: width of the context encoding of the ego past and speed.
      hidden: width of the reward network.
      eps: share of each step's probability spread over all cells (likelihood floor), in [0, 1).
      plan_mode: "mode" (most likely cell path) or "mean" (mean of the visitation frequencies).
    """

    x_range_m: tuple[float, float] = (-10.0, 150.0)
    y_range_m: tuple[float, float] = (-40.0, 40.0)
    cell_m: float = 2.0
    max_speed_mps: float = 100.0
    max_lateral_mps: float = 50.0
    context: int = 64
    hidden: int = 64
    eps: float = 1e-3
    plan_mode: str = "mode"

    def __post_init__(self):
        _positive_real("DIRLConfig", "cell_m", self.cell_m)
        for name in ("x_range_m", "y_range_m"):
            r = getattr(self, name)
            if not isinstance(r, (list, tuple)) or len(r) != 2 or not all(
                    isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in r):
                raise JaxraceError(f"DIRLConfig.{name} must be (min, max) metres, got {r!r}")
            lo, hi = float(r[0]), float(r[1])
            if not lo < 0 < hi:
                raise JaxraceError(f"DIRLConfig.{name} must contain the ego at 0 (min < 0 < max), got {r!r}")
            n = (hi - lo) / self.cell_m
            if abs(n - round(n)) > 1e-6 * max(1.0, n):
                raise JaxraceError(f"DIRLConfig.{name} = {r!r} is not a whole number of {self.cell_m} m cells")
            object.__setattr__(self, name, (lo, hi))
        _positive_real("DIRLConfig", "max_speed_mps", self.max_speed_mps)
        _positive_real("DIRLConfig", "max_lateral_mps", self.max_lateral_mps, allow_zero=True)
        integer("DIRLConfig.context", self.context)
        integer("DIRLConfig.hidden", self.hidden)
        number("DIRLConfig.eps", self.eps, 0.0, 1.0, high_open=True)
        one_of("DIRLConfig.plan_mode", self.plan_mode, PLAN_MODES, what=f"one of {PLAN_MODES}")

    def grid(self, features: FeatureConfig) -> GridSpec:
        """The grid and move set for the future step of ``features`` (1 / future_rate_hz s)."""
        dt = 1.0 / features.future_rate_hz
        c = self.cell_m
        fwd = int(math.ceil(self.max_speed_mps * dt / c - 1e-9))
        side = int(math.ceil(self.max_lateral_mps * dt / c - 1e-9))
        moves = tuple((dx, dy) for dx in range(0, fwd + 1) for dy in range(-side, side + 1))
        nx = int(round((self.x_range_m[1] - self.x_range_m[0]) / c))
        ny = int(round((self.y_range_m[1] - self.y_range_m[0]) / c))
        return GridSpec(self.x_range_m[0], self.y_range_m[0], c, nx, ny, moves)


def cell_features(grid: GridSpec, env, opp_xy, opp_mask, num_lines: int):
    """Per-cell inputs of the reward network for one sample, (nx, ny, 2 + L + K).

    Channels: the cell centre / POS_SCALE_M; for each of the L lines of ``env``
    (A, 2L) the distance to its nearest point; for each opponent (K, 2) the
    distance to its latest position (absent: 2 * POS_SCALE_M); distances /
    POS_SCALE_M, clipped at 2.
    """
    centres = jnp.asarray(grid.centres())  # (nx, ny, 2)
    flat = centres.reshape(-1, 2)
    lines = env.reshape(env.shape[0], num_lines, 2).transpose(1, 0, 2)  # (L, A, 2)
    d2 = jnp.sum((flat[None, :, None, :] - lines[:, None, :, :]) ** 2, axis=-1)  # (L, N, A)
    d_line = jnp.sqrt(jnp.min(d2, axis=-1) + 1e-6)  # (L, N)
    d_opp = jnp.sqrt(jnp.sum((flat[None] - opp_xy[:, None]) ** 2, axis=-1) + 1e-6)  # (K, N)
    d_opp = jnp.where(opp_mask[:, None] > 0, d_opp, 2 * POS_SCALE_M)
    d = jnp.minimum(jnp.concatenate([d_line, d_opp], axis=0) / POS_SCALE_M, 2.0).T  # (N, L + K)
    return jnp.concatenate([flat / POS_SCALE_M, d], axis=-1).reshape(grid.nx, grid.ny, -1)


class DIRLPlanner(nnx.Module):
    """Reward map, soft value iteration and visitation frequencies (module docstring)."""

    has_density = True

    def __init__(self, features: FeatureConfig, config: DIRLConfig = DIRLConfig(), *, rngs: nnx.Rngs):
        self.feature_config = features
        self.config = config
        self.grid = config.grid(features)
        self.num_lines = len(features.env_channels) // 2
        p = features.num_past
        self.context = MLP(4 * p + 2, (config.context,), config.context, rngs=rngs, out_scale=1.0)
        self.cell_in = nnx.Linear(2 + self.num_lines + features.num_opponents, config.hidden, rngs=rngs)
        self.ctx_in = nnx.Linear(config.context, config.hidden, use_bias=False, rngs=rngs)
        self.reward_hidden = nnx.Linear(config.hidden, config.hidden, rngs=rngs)
        self.reward_out = nnx.Linear(config.hidden, 1, rngs=rngs)
        self.move_reward = nnx.Linear(config.context, features.num_future * len(self.grid.moves), rngs=rngs)

    def rewards(self, f: TPPFeatures):
        """(state reward R (B, nx, ny), move reward A (B, H, A))."""
        b = check_features(self.feature_config, f)
        x = jnp.concatenate([scale_past(f.ego_past).reshape(b, -1), (f.speed / SPEED_SCALE_MPS)[:, None],
                             f.past_dropped[:, None]], axis=-1)
        ctx = jax.nn.gelu(self.context(x))
        cells = jax.vmap(lambda e, o, m: cell_features(self.grid, e, o, m, self.num_lines))(
            f.env, f.opponents[:, :, -1, :2], f.opponents_mask)  # (B, nx, ny, F)
        h = jax.nn.gelu(self.cell_in(cells) + self.ctx_in(ctx)[:, None, None, :])
        h = jax.nn.gelu(self.reward_hidden(h))
        r = self.reward_out(h)[..., 0]
        a = self.move_reward(ctx).reshape(b, self.feature_config.num_future, len(self.grid.moves))
        return r, a

    def _start(self):
        return self.grid.cell_of(jnp.zeros((2,), jnp.float32))

    def policy(self, f: TPPFeatures):
        """(log_pi (B, H, A, nx, ny), R, A) of the soft value iteration."""
        r, a = self.rewards(f)
        log_pi, _ = jax.vmap(lambda ri, ai: soft_value_iteration(self.grid, ri, ai))(r, a)
        return log_pi, r, a

    def prefix_log_prob(self, f: TPPFeatures):
        """(B, H) log q(z_1..z_n) of ``f.future``, grid-area corrected (module docstring)."""
        log_pi, _, _ = self.policy(f)
        return self._log_prob(log_pi, f.future)

    def log_prob(self, f: TPPFeatures):
        """(B, num_horizons) nats per 2-D point in metres (:class:`~jaxrace.models.planner.Planner`)."""
        return horizon_log_prob(self.feature_config, self.prefix_log_prob(f))

    def _log_prob(self, log_pi, future):
        cells = self.grid.cell_of(future)
        start = self._start()
        lp = jax.vmap(lambda l, c: path_log_prob(self.grid, l, c, start, self.config.eps))(log_pi, cells)
        n = jnp.arange(1, future.shape[1] + 1, dtype=jnp.float32)
        return jnp.cumsum(lp, axis=-1) - n * self.grid.log_cell_area

    def plan(self, f: TPPFeatures):
        """(B, H, 2): the centres of the most likely cell path, or the mean of D_h (``plan_mode``)."""
        log_pi, _, _ = self.policy(f)
        start = self._start()
        centres = jnp.asarray(self.grid.centres())
        if self.config.plan_mode == "mode":
            cells = jax.vmap(lambda l: most_likely_cells(self.grid, l, start))(log_pi)
            return centres[cells[..., 0], cells[..., 1]]
        visits, _ = jax.vmap(lambda l: visitation(self.grid, l, start))(log_pi)
        return jnp.einsum("bhij,ijc->bhc", visits[:, 1:], centres)

    def loss(self, f: TPPFeatures, weight=None):
        """Value: the NLL per point of the demonstration; gradient: the maximum-entropy
        IRL gradient (divided by H) through the reward network. aux: nll, off_moves
        (share of demonstrated steps outside the move set or the grid)."""
        r, a = self.rewards(f)
        rs, as_ = jax.lax.stop_gradient(r), jax.lax.stop_gradient(a)
        log_pi, _ = jax.vmap(lambda ri, ai: soft_value_iteration(self.grid, ri, ai))(rs, as_)
        start = self._start()
        cells = self.grid.cell_of(f.future)
        visits, counts = jax.vmap(lambda l: visitation(self.grid, l, start))(log_pi)
        sur = jax.vmap(lambda ri, ai, v, c, z: maxent_surrogate(self.grid, ri, ai, v, c, z, start))(
            r, a, visits, counts, cells)
        h = self.feature_config.num_future
        nll = -self._log_prob(log_pi, f.future)[:, -1] / h
        w = _weight(weight, r.shape[0])
        valid = jax.vmap(lambda c: path_moves(self.grid, c, start)[1])(cells)
        value = weighted_mean(nll, w)
        loss = value + weighted_mean(sur / h, w) - jax.lax.stop_gradient(weighted_mean(sur / h, w))
        return loss, {"nll": value, "off_moves": weighted_mean(1.0 - jnp.mean(valid.astype(jnp.float32), -1), w)}


# ---------------------------------------------------------------------------
# Registry.

CONFIGS = {"bc": BCConfig, "mtp": MTPConfig, "csp": CSPConfig, "dirl": DIRLConfig}
PLANNER_CLASSES = {"bc": BCPlanner, "mtp": MTPPlanner, "csp": CSPPlanner, "dirl": DIRLPlanner}
BASELINES = tuple(CONFIGS)
_DESCRIPTIONS = {
    "bc": "behaviour cloning: regresses the future path, no density",
    "mtp": "MTP-style CNN: M modes, mode probabilities, per-step Gaussians",
    "csp": "CSP-style LSTM with social pooling, unimodal bivariate Gaussian per step",
    "dirl": "maximum-entropy deep IRL: reward map, value iteration, visitation frequencies",
}


def _factory(name):
    cls = PLANNER_CLASSES[name]

    def make(features: FeatureConfig, config, seed: int = 0):
        if not isinstance(features, FeatureConfig):
            raise JaxraceError(f"planner {name!r} needs a FeatureConfig, got {type(features).__name__}")
        return cls(features, config, rngs=nnx.Rngs(int(seed)))

    make.__name__ = f"make_{name}"
    return make


for _name in BASELINES:
    register_planner(_name, _factory(_name), CONFIGS[_name], _DESCRIPTIONS[_name], overwrite=True)

"""1-D MobileNetV3-small encoder (Howard et al. 2019), Flax NNX.

A sequence (L, C_in) -> a feature vector (out_features,). The network is the
paper's MobileNetV3-small with every 2-D convolution replaced by its 1-D
counterpart along the sequence axis:

    stem:   conv k3, 16 channels, hard-swish, stride 2
    blocks: inverted residuals (kernel, expansion, out, SE, non-linearity,
            stride), :data:`MOBILENET_V3_SMALL`
    head:   1x1 conv 576, hard-swish, global average pool, dense -> out

An inverted residual block maps x (L, c) to

    h = act(norm(W_expand x))                (1x1, c -> e; skipped when e == c)
    h = act(norm(depthwise_k(h)))            (stride s)
    h = h * hard_sigmoid(W_2 relu(W_1 mean_L(h)))   (squeeze-and-excitation)
    y = norm(W_project h) (+ x when s == 1 and c == out)

with hard-swish(x) = x relu6(x + 3) / 6 and hard-sigmoid(x) = relu6(x + 3) / 6;
the SE bottleneck is e / 4 channels rounded to a multiple of 8.

Differences from the image network, all for short 1-D inputs:

* Strides are reduced where the input is short: a layer of stride s keeps
  it only while the output keeps at least ``min_length`` positions
  (ceil(L / s) >= min_length), else it runs with stride 1. The schedule is
  decided from the static input length, so every length compiles to a
  fixed-shape network (:func:`stride_schedule`).
* Normalisation is a per-position layer norm over channels instead of batch
  norm, so the encoder is a pure function of its parameters (no running
  statistics to carry through a jitted train step) and independent of the
  batch composition.
* The first layer takes the branch's own channel count plus one constant
  channel of ones: an all-zero input (a dropped past, no opponents) then
  still gives the layer norms a non-constant vector. Without it every
  layer norm sees zero variance, its gain 1 / sqrt(eps) compounds over the
  network and the gradients overflow.
* The last layer is a dense layer to ``out_features`` (128 in the TPP).

Widths and depth are configurable (:class:`MobileNetConfig`): ``width``
scales every channel count, ``num_blocks`` keeps the first blocks of the
table, so tests run a tiny network and the CPU recipe a reduced one; the
defaults are the paper's table.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
from flax import nnx

from jaxrace.config import integer, number, one_of
from jaxrace.errors import JaxraceError


class BlockSpec(NamedTuple):
    """One inverted residual block of the MobileNetV3 table.

    Attributes:
      kernel: depthwise kernel size.
      expansion: expanded channels.
      out: output channels.
      se: squeeze-and-excitation.
      act: "RE" (ReLU) or "HS" (hard-swish).
      stride: depthwise stride.
    """

    kernel: int
    expansion: int
    out: int
    se: bool
    act: str
    stride: int


MOBILENET_V3_SMALL: tuple[BlockSpec, ...] = (
    BlockSpec(3, 16, 16, True, "RE", 2),
    BlockSpec(3, 72, 24, False, "RE", 2),
    BlockSpec(3, 88, 24, False, "RE", 1),
    BlockSpec(5, 96, 40, True, "HS", 2),
    BlockSpec(5, 240, 40, True, "HS", 1),
    BlockSpec(5, 240, 40, True, "HS", 1),
    BlockSpec(5, 120, 48, True, "HS", 1),
    BlockSpec(5, 144, 48, True, "HS", 1),
    BlockSpec(5, 288, 96, True, "HS", 2),
    BlockSpec(5, 576, 96, True, "HS", 1),
    BlockSpec(5, 576, 96, True, "HS", 1),
)
ACTIVATIONS = ("RE", "HS")


def make_divisible(value: float, divisor: int = 8) -> int:
    """Round ``value`` to the nearest multiple of ``divisor`` (>= divisor), never
    more than 10 % below it (the MobileNet channel rule)."""
    v = max(divisor, int(value + divisor / 2) // divisor * divisor)
    if v < 0.9 * value:
        v += divisor
    return v


def hard_sigmoid(x):
    return jax.nn.relu6(x + 3.0) / 6.0


def hard_swish(x):
    return x * hard_sigmoid(x)


def _act(name: str):
    return jax.nn.relu if name == "RE" else hard_swish


@dataclasses.dataclass(frozen=True)
class MobileNetConfig:
    """Shape of a 1-D MobileNetV3-small (static, hashable).

    Attributes:
      blocks: the inverted residual table (default: the paper's).
      stem_channels: channels of the first convolution.
      stem_kernel: its kernel size.
      stem_stride: its stride.
      head_channels: channels of the final 1x1 convolution.
      out_features: size of the output vector.
      width: multiplier of every channel count (rounded to ``divisor``).
      num_blocks: keep the first this many blocks (None: all).
      min_length: a strided layer keeps its stride only while its output
        has at least this many positions.
      divisor: channel counts are multiples of this.
    """

    blocks: tuple[BlockSpec, ...] = MOBILENET_V3_SMALL
    stem_channels: int = 16
    stem_kernel: int = 3
    stem_stride: int = 2
    head_channels: int = 576
    out_features: int = 128
    width: float = 1.0
    num_blocks: int | None = None
    min_length: int = 2
    divisor: int = 8

    def __post_init__(self):
        blocks = tuple(BlockSpec(*b) for b in self.blocks)
        if not blocks:
            raise JaxraceError("MobileNetConfig.blocks must list at least one block")
        for i, b in enumerate(blocks):
            one_of(f"MobileNetConfig.blocks[{i}].act", b.act, ACTIVATIONS, what=f"one of {ACTIVATIONS}")
            for name in ("kernel", "expansion", "out", "stride"):
                integer(f"MobileNetConfig.blocks[{i}].{name}", getattr(b, name))
        object.__setattr__(self, "blocks", blocks)
        for name in ("stem_channels", "stem_kernel", "stem_stride", "head_channels", "out_features",
                     "min_length", "divisor"):
            integer(f"MobileNetConfig.{name}", getattr(self, name))
        number("MobileNetConfig.width", self.width, 0, low_open=True, what="a positive number")
        integer("MobileNetConfig.num_blocks", self.num_blocks, 1, len(blocks), none=True,
                what=f"None or 1..{len(blocks)}")

    def channels(self, c: int) -> int:
        """A table channel count scaled by ``width``."""
        return make_divisible(c * self.width, self.divisor)

    @property
    def used_blocks(self) -> tuple[BlockSpec, ...]:
        return self.blocks if self.num_blocks is None else self.blocks[:self.num_blocks]


def _out_length(length: int, stride: int) -> int:
    return -(-length // stride)  # SAME padding


def stride_schedule(config: MobileNetConfig, length: int) -> tuple[tuple[int, ...], int]:
    """Strides actually used for an input of ``length`` positions.

    Returns:
      (strides of the stem and of each block, final length).
    """
    strides = []
    for s in (config.stem_stride,) + tuple(b.stride for b in config.used_blocks):
        if s > 1 and _out_length(length, s) < config.min_length:
            s = 1
        strides.append(s)
        length = _out_length(length, s)
    return tuple(strides), length


class DepthwiseConv1D(nnx.Module):
    """Depthwise 1-D convolution with SAME padding: (..., L, C) -> (..., ceil(L / stride), C).

    The same parameter (``kernel`` (k, 1, C), LeCun-normal initialisation,
    drawn like ``nnx.Conv(C, C, (k,), feature_group_count=C)`` draws it) and
    the same values as that grouped convolution to float32 rounding, computed
    as a sum of k strided slices times the tap weights. XLA:CPU runs a
    grouped convolution, and its gradients, several times slower than these
    element-wise products (``benchmarks/train_throughput.py``).
    """

    def __init__(self, channels: int, kernel: int, stride: int = 1, *, rngs: nnx.Rngs):
        self.kernel = nnx.Param(nnx.initializers.lecun_normal()(rngs.params(), (kernel, 1, channels), jnp.float32))
        self.stride = stride

    def __call__(self, x):
        return depthwise_conv1d(x, self.kernel[...], self.stride)


def depthwise_conv1d(x, kernel, stride: int = 1):
    """:class:`DepthwiseConv1D` as a function: x (..., L, C), kernel (k, 1, C) -> (..., ceil(L / stride), C)."""
    k, length = kernel.shape[0], x.shape[-2]
    out = _out_length(length, stride)
    total = max((out - 1) * stride + k - length, 0)  # lax's SAME padding
    lo = total // 2
    xp = jnp.pad(x, [(0, 0)] * (x.ndim - 2) + [(lo, total - lo), (0, 0)])
    span = (out - 1) * stride + 1
    y = xp[..., 0:span:stride, :] * kernel[0, 0]
    for t in range(1, k):
        y = y + xp[..., t:t + span:stride, :] * kernel[t, 0]
    return y


class SqueezeExcite(nnx.Module):
    """Channel gates from the sequence mean: x * hard_sigmoid(W2 relu(W1 mean(x)))."""

    def __init__(self, channels: int, squeeze: int, *, rngs: nnx.Rngs):
        self.reduce = nnx.Linear(channels, squeeze, rngs=rngs)
        self.expand = nnx.Linear(squeeze, channels, rngs=rngs)

    def __call__(self, x):
        s = jnp.mean(x, axis=-2)
        s = hard_sigmoid(self.expand(jax.nn.relu(self.reduce(s))))
        return x * s[..., None, :]


class InvertedResidual(nnx.Module):
    """One MobileNetV3 block (module docstring)."""

    def __init__(self, in_channels: int, spec: BlockSpec, stride: int, config: MobileNetConfig, *,
                 rngs: nnx.Rngs):
        exp, out = config.channels(spec.expansion), config.channels(spec.out)
        self.act = spec.act
        self.residual = stride == 1 and in_channels == out
        expand = exp != in_channels
        self.expand = nnx.Conv(in_channels, exp, (1,), use_bias=False, rngs=rngs) if expand else None
        self.expand_norm = nnx.LayerNorm(exp, rngs=rngs) if expand else None
        self.depthwise = DepthwiseConv1D(exp, spec.kernel, stride, rngs=rngs)
        self.depthwise_norm = nnx.LayerNorm(exp, rngs=rngs)
        self.se = SqueezeExcite(exp, make_divisible(exp / 4, config.divisor), rngs=rngs) if spec.se else None
        self.project = nnx.Conv(exp, out, (1,), use_bias=False, rngs=rngs)
        self.project_norm = nnx.LayerNorm(out, rngs=rngs)

    def __call__(self, x):
        act = _act(self.act)
        h = x
        if self.expand is not None:
            h = act(self.expand_norm(self.expand(h)))
        h = act(self.depthwise_norm(self.depthwise(h)))
        if self.se is not None:
            h = self.se(h)
        h = self.project_norm(self.project(h))
        return x + h if self.residual else h


class MobileNet1D(nnx.Module):
    """1-D MobileNetV3-small: (..., L, C_in) -> (..., out_features).

    Args:
      in_channels: C_in of the input sequences.
      length: L, the (static) input length; fixes the stride schedule.
      config: network shape.
      rngs: parameter initialisation.
    """

    def __init__(self, in_channels: int, length: int, config: MobileNetConfig = MobileNetConfig(), *,
                 rngs: nnx.Rngs):
        for name, v in (("in_channels", in_channels), ("length", length)):
            integer(f"MobileNet1D {name}", v)
        self.in_channels = in_channels
        self.length = length
        self.config = config
        strides, self.out_length = stride_schedule(config, length)
        stem = config.channels(config.stem_channels)
        self.stem = nnx.Conv(in_channels + 1, stem, (config.stem_kernel,), strides=(strides[0],), use_bias=False,
                             rngs=rngs)
        self.stem_norm = nnx.LayerNorm(stem, rngs=rngs)
        blocks, c = [], stem
        for spec, s in zip(config.used_blocks, strides[1:]):
            blocks.append(InvertedResidual(c, spec, s, config, rngs=rngs))
            c = config.channels(spec.out)
        self.blocks = nnx.List(blocks)
        head = config.channels(config.head_channels)
        self.head = nnx.Conv(c, head, (1,), use_bias=False, rngs=rngs)
        self.head_norm = nnx.LayerNorm(head, rngs=rngs)
        self.out = nnx.Linear(head, config.out_features, rngs=rngs)

    def _check(self, x):
        if x.shape[-2:] != (self.length, self.in_channels):
            raise JaxraceError(f"MobileNet1D expects inputs (..., {self.length}, {self.in_channels}), "
                               f"got {tuple(x.shape)}")

    def feature_map(self, x):
        """The network before pooling.

        Args:
          x: (..., L, C_in) with L and C_in those given at construction.

        Returns:
          (..., out_length, head channels), out_length from :func:`stride_schedule`.
        """
        self._check(x)
        lead = x.shape[:-2]
        h = x.reshape((-1,) + x.shape[-2:])
        h = jnp.concatenate([h, jnp.ones(h.shape[:-1] + (1,), h.dtype)], axis=-1)
        h = hard_swish(self.stem_norm(self.stem(h)))
        for block in self.blocks:
            h = block(h)
        h = hard_swish(self.head_norm(self.head(h)))
        return h.reshape(lead + h.shape[-2:])

    def __call__(self, x):
        """Encode sequences.

        Args:
          x: (..., L, C_in) with L and C_in those given at construction.

        Returns:
          (..., out_features).
        """
        return self.out(jnp.mean(self.feature_map(x), axis=-2))

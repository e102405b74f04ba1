"""1-D MobileNetV3-small: the block table, output shapes for every input length,
the stride schedule, batch independence and input validation."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
import pytest
from flax import nnx

from jaxrace.errors import JaxraceError
from jaxrace.models.mobilenet import (MOBILENET_V3_SMALL, BlockSpec, DepthwiseConv1D, InvertedResidual, MobileNet1D,
                                      MobileNetConfig, depthwise_conv1d, make_divisible, stride_schedule)

TINY = MobileNetConfig(width=0.25, num_blocks=4, head_channels=32, out_features=8, divisor=4)


def test_default_table_is_mobilenet_v3_small():
    t = MOBILENET_V3_SMALL
    assert len(t) == 11
    assert t[0] == BlockSpec(3, 16, 16, True, "RE", 2)
    assert t[1] == BlockSpec(3, 72, 24, False, "RE", 2)
    assert t[3] == BlockSpec(5, 96, 40, True, "HS", 2)
    assert t[8] == BlockSpec(5, 288, 96, True, "HS", 2)
    assert t[9] == t[10] == BlockSpec(5, 576, 96, True, "HS", 1)
    cfg = MobileNetConfig()
    assert (cfg.stem_channels, cfg.head_channels, cfg.out_features) == (16, 576, 128)
    assert sum(b.stride == 2 for b in t) == 4


def _shapes(in_channels: int, length: int, config: MobileNetConfig = MobileNetConfig(), lead=(2,)):
    """Pre-pool map, output and parameter shapes of a fresh network, traced only (nothing compiled)."""

    def build_and_apply(x):
        net = MobileNet1D(in_channels, length, config, rngs=nnx.Rngs(0))
        return net.feature_map(x), net(x), nnx.state(net, nnx.Param)

    return jax.eval_shape(build_and_apply, jax.ShapeDtypeStruct(lead + (length, in_channels), jnp.float32))


def _schedule_groups(config: MobileNetConfig, max_length: int) -> list[list[int]]:
    groups: dict[tuple[int, ...], list[int]] = {}
    for length in range(1, max_length + 1):
        groups.setdefault(stride_schedule(config, length)[0], []).append(length)
    return list(groups.values())


def test_paper_encoder_shape_for_every_length():
    """Input lengths 1..128: the network's layers depend on the length only through its
    stride schedule, so the shortest and longest length of every schedule cover them all."""
    cfg = MobileNetConfig()
    groups = _schedule_groups(cfg, 128)
    assert len(groups) >= 5 and sum(map(len, groups)) == 128
    for length in sorted({g[0] for g in groups} | {g[-1] for g in groups}):
        fmap, out, _ = _shapes(3, length, cfg, lead=(2, 5))
        _, out_len = stride_schedule(cfg, length)
        assert fmap.shape == (2, 5, out_len, 576), length
        assert out.shape == (2, 5, 128), length
        assert out_len >= min(length, cfg.min_length)
        if length >= 64:  # long enough for all five strides of 2
            assert out_len == -(-length // 32)


@pytest.mark.parametrize("length,channels", [(25, 4), (100, 6), (100, 4), (25, 15)])
def test_full_encoder_on_tpp_inputs(length, channels):
    """The default (paper) network on the TPP's input lengths: 128-d, about 1 M parameters."""
    _, out, params = _shapes(channels, length, lead=(7,))
    assert out.shape == (7, 128)
    n = sum(x.size for x in jax.tree.leaves(params))
    assert 0.8e6 < n < 1.1e6  # MobileNetV3-small without its classifier


@pytest.mark.parametrize("length,kernel,stride", [(13, 3, 1), (13, 5, 2), (4, 5, 2), (1, 3, 2), (50, 5, 2)])
def test_depthwise_equals_grouped_convolution(length, kernel, stride):
    """The slice-sum depthwise convolution is nnx.Conv(feature_group_count=C): same draw, values, gradients."""
    c = 8
    ours = DepthwiseConv1D(c, kernel, stride, rngs=nnx.Rngs(3))
    ref = nnx.Conv(c, c, (kernel,), strides=(stride,), feature_group_count=c, use_bias=False, rngs=nnx.Rngs(3))
    np.testing.assert_array_equal(np.asarray(ours.kernel[...]), np.asarray(ref.kernel[...]))
    x = jr.normal(jr.PRNGKey(0), (2, 3, length, c))
    y = ours(x)
    assert y.shape == (2, 3, -(-length // stride), c)
    np.testing.assert_allclose(np.asarray(y), np.asarray(ref(x)), rtol=1e-5, atol=1e-6)
    weights = jr.normal(jr.PRNGKey(1), y.shape)

    def grouped(w, x):
        flat = x.reshape((-1,) + x.shape[-2:])
        out = jax.lax.conv_general_dilated(flat, w, (stride,), "SAME", dimension_numbers=("NWC", "WIO", "NWC"),
                                           feature_group_count=c)
        return out.reshape(x.shape[:-2] + out.shape[-2:])

    w = ref.kernel[...]
    np.testing.assert_allclose(np.asarray(grouped(w, x)), np.asarray(y), rtol=1e-5, atol=1e-6)
    g_ref = jax.grad(lambda w, x: jnp.sum(grouped(w, x) * weights), argnums=(0, 1))(w, x)
    g_ours = jax.grad(lambda w, x: jnp.sum(depthwise_conv1d(x, w, stride) * weights), argnums=(0, 1))(w, x)
    for a, b in zip(g_ours, g_ref):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-5)


def test_stride_schedule_reduces_strides_only_for_short_inputs():
    cfg = MobileNetConfig()
    table = (cfg.stem_stride,) + tuple(b.stride for b in cfg.blocks)
    assert stride_schedule(cfg, 4096)[0] == table  # long input: the paper's strides
    strides, out = stride_schedule(cfg, 25)
    assert out == 2 and strides.count(2) == 4  # 25 -> 13 -> 7 -> 4 -> 2, the fifth stride dropped
    assert stride_schedule(cfg, 1) == ((1,) * len(table), 1)
    for length in range(1, 64):
        strides, out = stride_schedule(cfg, length)
        assert out >= min(length, cfg.min_length)
        assert all(s in (1, t) for s, t in zip(strides, table))


def test_batch_independent_and_jit_equal():
    net = MobileNet1D(4, 25, TINY, rngs=nnx.Rngs(1))
    x = jr.normal(jr.PRNGKey(0), (5, 25, 4))
    apply = jax.jit(lambda v: net(v))
    batched = apply(x)
    assert batched.shape == (5, 8) and np.all(np.isfinite(np.asarray(batched)))
    single = jnp.concatenate([apply(x[i:i + 1]) for i in range(5)])
    np.testing.assert_allclose(np.asarray(batched), np.asarray(single), rtol=1e-5, atol=1e-5)


def test_all_zero_input_has_finite_gradients():
    """A dropped past or an empty opponent list is all zeros: the gradients stay finite."""
    net = MobileNet1D(4, 25, TINY, rngs=nnx.Rngs(0))
    graphdef, params = nnx.split(net, nnx.Param)
    grads = jax.jit(jax.grad(lambda p, x: jnp.sum(nnx.merge(graphdef, p)(x) ** 2)))(params, jnp.zeros((3, 25, 4)))
    assert all(np.all(np.isfinite(np.asarray(g))) for g in jax.tree.leaves(grads))


def test_block_residual_and_squeeze_excite():
    cfg = MobileNetConfig()
    same = InvertedResidual(40, MOBILENET_V3_SMALL[4], 1, cfg, rngs=nnx.Rngs(0))
    assert same.residual and same.se is not None and same.expand is not None
    strided = InvertedResidual(24, MOBILENET_V3_SMALL[3], 2, cfg, rngs=nnx.Rngs(0))
    assert not strided.residual
    first = InvertedResidual(16, MOBILENET_V3_SMALL[0], 2, cfg, rngs=nnx.Rngs(0))
    assert first.expand is None  # expansion 16 == input 16: no expansion conv
    y = jax.jit(lambda v: strided(v))(jnp.ones((2, 13, 24)))
    assert y.shape == (2, 7, 40)
    assert make_divisible(72 / 4) == 24 and make_divisible(16 / 4) == 8


def test_bad_inputs_raise():
    net = MobileNet1D(4, 25, TINY, rngs=nnx.Rngs(0))
    with pytest.raises(JaxraceError, match=r"\(\.\.\., 25, 4\)"):
        net(jnp.ones((2, 24, 4)))
    with pytest.raises(JaxraceError, match="width"):
        MobileNetConfig(width=0.0)
    with pytest.raises(JaxraceError, match="num_blocks"):
        MobileNetConfig(num_blocks=12)
    with pytest.raises(JaxraceError, match=r"blocks\[0\]\.act"):
        MobileNetConfig(blocks=(BlockSpec(3, 16, 16, True, "XX", 2),))
    with pytest.raises(JaxraceError, match="length"):
        MobileNet1D(4, 0, TINY, rngs=nnx.Rngs(0))

"""The TPP density figure: a PNG with the sampled density, plan and demonstration."""

from __future__ import annotations

import jax.numpy as jnp
import jax.random as jr
import numpy as np
import pytest
from flax import nnx

from jaxrace.data.features import FeatureConfig, TPPFeatures
from jaxrace.errors import JaxraceError
from jaxrace.models.mobilenet import MobileNetConfig
from jaxrace.models.naf import NAFConfig
from jaxrace.models.tpp import TPP, PlanConfig, TPPModelConfig
from jaxrace.viz.density_plot import predicted_paths, save_density_png

FEATURES = FeatureConfig(past_s=0.1, ahead_m=20.0, ahead_step_m=2.0, horizons_s=(0.3,))
TINY = TPPModelConfig(encoder=MobileNetConfig(width=0.25, num_blocks=2, head_channels=16, out_features=8, divisor=4),
                      flow=NAFConfig(num_layers=1, hidden=16, num_units=3, bisection_steps=30),
                      plan=PlanConfig(num_starts=2, steps=5))


def _features(b: int) -> TPPFeatures:
    k = jr.split(jr.PRNGKey(0), 4)
    h, a = FEATURES.num_future, FEATURES.num_ahead
    fut = jnp.stack([60.0 * jnp.arange(1, h + 1) / FEATURES.future_rate_hz, jnp.zeros(h)], -1)
    fut = jnp.broadcast_to(fut, (b, h, 2)) + 0.1 * jr.normal(k[0], (b, h, 2))
    ahead = jnp.arange(a, dtype=jnp.float32) * FEATURES.ahead_step_m
    env = jnp.stack([ahead, jnp.zeros(a), ahead, jnp.full(a, 6.0), ahead, jnp.full(a, -6.0)], -1)
    opp = jr.normal(k[1], (b, FEATURES.num_opponents, FEATURES.num_past, 4)) + jnp.array([10.0, 3.0, 0.0, 60.0])
    return TPPFeatures(ego_past=jr.normal(k[2], (b, FEATURES.num_past, 4)), past_dropped=jnp.zeros(b),
                       env=jnp.broadcast_to(env, (b, a, 6)), opponents=opp,
                       opponents_mask=jnp.broadcast_to(jnp.array([1.0, 0.0, 1.0]), (b, 3)), future=fut,
                       future_by_horizon=(fut,), speed=jnp.full((b,), 60.0))


@pytest.fixture(scope="module")
def model():
    m = TPP(FEATURES, TINY, rngs=nnx.Rngs(0))
    f = _features(16)
    res = np.asarray(f.future - m.base_path(f))
    m.set_standardization(res.mean(0), res.std(0))
    return m


def test_writes_a_png_with_the_density(model, tmp_path):
    f = _features(3)
    plan, samples = predicted_paths(model, jax_slice(f, 1), 64)
    assert plan.shape == (FEATURES.num_future, 2) and samples.shape == (64, FEATURES.num_future, 2)
    assert np.all(np.isfinite(samples)) and np.std(samples[:, -1, 0]) > 0
    out = save_density_png(model, f, tmp_path / "fig" / "density.png", index=1, num_samples=64)
    data = out.read_bytes()
    assert out.name == "density.png" and data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000
    assert not list(out.parent.glob("*.tmp.png"))
    with pytest.raises(JaxraceError, match="scene index"):
        save_density_png(model, f, tmp_path / "bad.png", index=3)
    with pytest.raises(JaxraceError, match="num_samples"):
        save_density_png(model, f, tmp_path / "bad.png", num_samples=0)


def jax_slice(f: TPPFeatures, i: int) -> TPPFeatures:
    import jax

    return jax.tree.map(lambda x: x[i:i + 1], f)

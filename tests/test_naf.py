"""Conditional NAF: exact log-determinant, triangular Jacobian in time order,
invertibility, log-space stability, masks, and a toy density it must learn."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
import optax
import pytest
from flax import nnx

from jaxrace.errors import JaxraceError
from jaxrace.models.naf import MADE, ConditionalNAF, NAFConfig, dsf, made_masks

SMALL = NAFConfig(num_layers=3, hidden=24, num_units=4, init_scale=0.5)  # far from the identity


def _flow(dim=6, ctx=5, cfg=SMALL, seed=0):
    return ConditionalNAF(dim, ctx, cfg, rngs=nnx.Rngs(seed))


def _forward_and_jacobian(naf, x, c):
    @jax.jit
    def f(x, c):
        cond = naf.condition(c)
        u, logdet = naf.forward(x, cond)
        return u, logdet, jax.jacobian(lambda v: naf.forward(v, cond)[0])(x)

    return f(x, c)


def test_log_det_equals_slogdet_of_jacobian_x64():
    with jax.enable_x64(True):
        naf = _flow()
        for seed in range(3):
            x = jr.normal(jr.PRNGKey(seed), (6,), jnp.float64) * 2.0
            c = jr.normal(jr.PRNGKey(100 + seed), (5,), jnp.float64)
            u, logdet, jac = _forward_and_jacobian(naf, x, c)
            assert u.dtype == jnp.float64
            sign, ref = jnp.linalg.slogdet(jac)
            assert float(sign) == 1.0
            np.testing.assert_allclose(float(jnp.sum(logdet)), float(ref), rtol=1e-10, atol=1e-10)
            # the per-dimension terms are the log of the diagonal
            np.testing.assert_allclose(np.asarray(logdet), np.log(np.diag(np.asarray(jac))), rtol=1e-10, atol=1e-10)


def test_jacobian_lower_triangular_in_time_order():
    with jax.enable_x64(True):
        naf = _flow(dim=8)
        x = jr.normal(jr.PRNGKey(1), (8,), jnp.float64)
        c = jr.normal(jr.PRNGKey(2), (5,), jnp.float64)
        jac = np.asarray(_forward_and_jacobian(naf, x, c)[2])
        assert np.all(jac[np.triu_indices(8, 1)] == 0.0)
        assert np.all(np.abs(jac[np.tril_indices(8, -1)]) > 0)  # and it does use the past
        # per-dimension log-density i depends on x_<=i only
        jl = np.asarray(jax.jit(jax.jacobian(lambda v: naf.log_prob_dims(v, naf.condition(c))))(x))
        assert np.all(jl[np.triu_indices(8, 1)] == 0.0)


def test_context_reaches_every_dimension():
    naf = _flow()
    x = jr.normal(jr.PRNGKey(3), (6,))
    c = jr.normal(jr.PRNGKey(4), (5,))
    g = jax.jit(jax.jacobian(lambda cc: naf.log_prob_dims(x, naf.condition(cc))))(c)
    assert np.all(np.abs(np.asarray(g)).sum(-1) > 0)


def test_made_output_depends_only_on_earlier_inputs():
    made = MADE(5, 3, 16, 2, 2, 0.5, np.zeros(2, np.float32), rngs=nnx.Rngs(0))
    c = made.condition(jnp.ones(3))
    jac = np.asarray(jax.jit(jax.jacobian(lambda v: made(v, c)))(jr.normal(jr.PRNGKey(0), (5,))))  # (5, 2, 5)
    for i in range(5):
        assert np.all(jac[i, :, i:] == 0.0)
    masks = made_masks(5, 16, 2, 2)
    assert [m.shape for m in masks] == [(5, 16), (16, 16), (16, 10)]


def test_flow_is_invertible():
    naf = _flow()
    x = jr.normal(jr.PRNGKey(5), (4, 6)) * 3.0
    cond = naf.condition(jr.normal(jr.PRNGKey(6), (4, 5)))
    u, _ = jax.jit(naf.forward)(x, cond)
    back = jax.jit(naf.inverse)(u, cond)
    np.testing.assert_allclose(np.asarray(back), np.asarray(x), atol=2e-4)
    z = jax.jit(naf.sample, static_argnums=2)(jr.PRNGKey(7), cond, (3,))
    assert z.shape == (3, 4, 6) and np.all(np.isfinite(np.asarray(z)))


def test_dsf_log_space_matches_naive_and_stays_finite():
    k = jr.split(jr.PRNGKey(0), 3)
    a, b, w = jr.normal(k[0], (7, 5)), jr.normal(k[1], (7, 5)), jr.normal(k[2], (7, 5))
    x = jnp.linspace(-3, 3, 7)
    y, ld = jax.jit(dsf)(x, a, b, w)
    s = jnp.sum(jax.nn.softmax(w) * jax.nn.sigmoid(jax.nn.softplus(a) * x[:, None] + b), -1)
    np.testing.assert_allclose(np.asarray(y), np.asarray(jnp.log(s / (1 - s))), rtol=1e-4, atol=1e-4)
    dy = jax.jit(jax.vmap(jax.grad(lambda xi, ai, bi, wi: dsf(xi, ai, bi, wi)[0])))(x, a, b, w)
    np.testing.assert_allclose(np.asarray(ld), np.log(np.asarray(dy)), rtol=1e-4, atol=1e-4)
    # far in the tails the naive formula gives inf / nan; the log-space one does not
    big = jnp.array([-2000.0, -60.0, 60.0, 2000.0])
    y, ld = jax.jit(dsf)(big, a[:4], b[:4], w[:4])
    assert np.all(np.isfinite(np.asarray(y))) and np.all(np.isfinite(np.asarray(ld)))
    assert np.all(np.diff(np.asarray(y)) > 0)
    g = jax.jit(jax.grad(lambda v: jnp.sum(dsf(v, a[:4], b[:4], w[:4])[1])))(big)
    assert np.all(np.isfinite(np.asarray(g)))


def test_fresh_flow_is_near_identity():
    naf = ConditionalNAF(4, 3, NAFConfig(hidden=16), rngs=nnx.Rngs(0))
    x = jr.normal(jr.PRNGKey(0), (8, 4))
    u, ld = jax.jit(lambda v, c: naf.forward(v, naf.condition(c)))(x, jnp.zeros((8, 3)))
    np.testing.assert_allclose(np.asarray(u), np.asarray(x), atol=0.1)
    assert float(jnp.max(jnp.abs(ld))) < 0.1


def test_bad_inputs_raise():
    naf = _flow()
    with pytest.raises(JaxraceError, match="6 dimensions"):
        naf.log_prob_dims(jnp.zeros((2, 5)), naf.condition(jnp.zeros((2, 5))))
    with pytest.raises(JaxraceError, match="context of 5"):
        naf.condition(jnp.zeros((2, 4)))
    with pytest.raises(JaxraceError, match="num_units"):
        NAFConfig(num_units=0)
    with pytest.raises(JaxraceError, match="dim"):
        ConditionalNAF(0, 3, rngs=nnx.Rngs(0))


MEANS = np.array([[-1.5, -0.5], [1.5, 0.5]], np.float32)
STD = 0.4


def _mixture_sample(key, n):
    k1, k2, k3 = jr.split(key, 3)
    comp = jr.bernoulli(k1, 0.5, (n,)).astype(jnp.int32)
    c = jr.uniform(k3, (n, 1), minval=-1.0, maxval=1.0)
    x = jnp.asarray(MEANS)[comp] + STD * jr.normal(k2, (n, 2)) + jnp.concatenate([2.0 * c, -c], -1)
    return x, c


def _mixture_entropy():
    x, c = _mixture_sample(jr.PRNGKey(123), 200_000)
    r = np.asarray(x) - np.concatenate([2.0 * np.asarray(c), -np.asarray(c)], -1)
    d2 = ((r[:, None, :] - MEANS[None]) ** 2).sum(-1)
    logp = np.log(0.5) - math.log(2 * math.pi * STD ** 2) - d2 / (2 * STD ** 2)
    return float(-np.mean(np.logaddexp(logp[:, 0], logp[:, 1])))


def test_trained_nll_approaches_true_entropy_of_toy_mixture():
    """A conditional 2-D mixture shifted by the context: the trained flow's
    held-out NLL gets within 0.1 nats of the mixture's entropy."""
    naf = ConditionalNAF(2, 1, NAFConfig(num_layers=2, hidden=32, num_units=8), rngs=nnx.Rngs(0))
    graphdef, params = nnx.split(naf, nnx.Param)
    tx = optax.adam(optax.cosine_decay_schedule(1e-2, 1500, 0.05))

    def loss(p, x, c):
        return -jnp.mean(nnx.merge(graphdef, p).log_prob(x, c))

    @jax.jit
    def train(p):
        def step(carry, key):
            p, s = carry
            x, c = _mixture_sample(key, 256)
            g = jax.grad(loss)(p, x, c)
            u, s = tx.update(g, s, p)
            return (optax.apply_updates(p, u), s), None

        (p, _), _ = jax.lax.scan(step, (p, tx.init(p)), jr.split(jr.PRNGKey(1), 1500))
        return p

    params = train(params)
    x, c = _mixture_sample(jr.PRNGKey(99), 20_000)
    nll = float(jax.jit(loss)(params, x, c))
    entropy = _mixture_entropy()
    assert entropy - 0.02 < nll < entropy + 0.1, (nll, entropy)

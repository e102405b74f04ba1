"""TPP: the step-weighted loss, per-step and per-horizon densities in metres,
planning, the constant-velocity baseline, the open-loop metrics, and a tiny
end-to-end training run that lowers the validation NLL."""

from __future__ import annotations

import dataclasses
import json
import math
import os

import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
import pytest
from flax import nnx

from jaxrace.data.features import FeatureConfig, TPPFeatures
from jaxrace.errors import JaxraceError
from jaxrace.eval.open_loop import evaluate, evaluate_run
from jaxrace.models.mobilenet import MobileNetConfig
from jaxrace.models.naf import NAFConfig
from jaxrace.models.planner import ConstantVelocity, Planner, constant_velocity_path
from jaxrace.models.tpp import TPP, PlanConfig, TPPModelConfig, TPPPlanner, step_weighted_loss

FEATURES = FeatureConfig(past_s=0.1, ahead_m=20.0, ahead_step_m=2.0, horizons_s=(0.3, 0.5))
TINY = TPPModelConfig(encoder=MobileNetConfig(width=0.25, num_blocks=3, head_channels=32, out_features=16, divisor=4),
                      flow=NAFConfig(num_layers=2, hidden=32, num_units=4, init_scale=0.3),
                      plan=PlanConfig(method="ascent", num_starts=3, steps=30, lr=0.05))


def synthetic(config: FeatureConfig, b: int, seed: int = 0) -> TPPFeatures:
    k = jr.split(jr.PRNGKey(seed), 6)
    h = config.num_future
    speed = 60.0 + 10.0 * jr.uniform(k[5], (b,))
    t = jnp.arange(1, h + 1) / config.future_rate_hz
    fut = jnp.stack([speed[:, None] * t, 0.5 * t * t * jr.normal(k[0], (b, 1))], -1)
    return TPPFeatures(ego_past=jr.normal(k[1], (b, config.num_past, 4)), past_dropped=jnp.zeros(b),
                       env=jr.normal(k[2], (b, config.num_ahead, 6)),
                       opponents=jr.normal(k[3], (b, config.num_opponents, config.num_past, 4)),
                       opponents_mask=(jr.uniform(k[4], (b, config.num_opponents)) < 0.5).astype(jnp.float32),
                       future=fut, future_by_horizon=tuple(fut[:, :n] for n in config.horizon_points), speed=speed)


@pytest.fixture(scope="module")
def model():
    m = TPP(FEATURES, TINY, rngs=nnx.Rngs(0))
    f = synthetic(FEATURES, 64, seed=1)
    res = np.asarray(f.future - m.base_path(f))
    m.set_standardization(res.mean(0), res.std(0))
    return m


@pytest.fixture(scope="module")
def planner(model):
    return TPPPlanner(model)


def test_weighted_loss_equals_definition(model):
    f = synthetic(FEATURES, 6, seed=2)
    w = jnp.array([1.0, 1.0, 0.0, 1.0, 0.5, 1.0])
    loss, step = jax.jit(lambda ff, ww: model.loss(ff, ww))(f, w)
    step = np.asarray(step, np.float64)
    n_steps = FEATURES.num_future
    ref = [-sum(n * step[i, n - 1] for n in range(1, n_steps + 1)) / n_steps for i in range(6)]
    ref = float(np.dot(np.asarray(w), ref) / np.sum(np.asarray(w)))
    np.testing.assert_allclose(float(loss), ref, rtol=1e-5)
    # the per-step terms sum to the flow's full log-density of the standardised path
    total = model.flow.log_prob(model.standardize(f.future, model.base_path(f)), model.context(f))
    np.testing.assert_allclose(step.sum(-1), np.asarray(total), rtol=1e-4, atol=1e-3)
    assert float(step_weighted_loss(jnp.ones((2, 4)))) == pytest.approx(-(1 + 2 + 3 + 4) / 4)
    # the target is standardised around the constant-velocity path; the map inverts exactly
    base = model.base_path(f)
    np.testing.assert_allclose(np.asarray(base), np.asarray(constant_velocity_path(f, FEATURES)))
    back = model.destandardize(model.standardize(f.future, base), base)
    np.testing.assert_allclose(np.asarray(back), np.asarray(f.future), rtol=1e-5, atol=1e-4)


def test_horizon_nll_in_metres_is_a_marginal(model, planner):
    f = synthetic(FEATURES, 4, seed=3)
    lp = np.asarray(planner.log_prob(f))
    assert lp.shape == (4, 2)
    # changing the path beyond the first horizon leaves that horizon's NLL alone
    n1 = FEATURES.horizon_points[0]
    moved = f.replace(future=f.future.at[:, n1:].add(3.0))
    lp2 = np.asarray(planner.log_prob(moved))
    np.testing.assert_allclose(lp2[:, 0], lp[:, 0], rtol=1e-5, atol=1e-5)
    assert not np.allclose(lp2[:, 1], lp[:, 1])
    # metres vs standardised units: the log-scale of the standardisation, per point
    std_steps = np.asarray(model.step_log_prob(f))
    logsig = np.log(np.asarray(model.target_std[...])).sum(-1)
    np.testing.assert_allclose(lp[:, 0], (std_steps[:, :n1] - logsig[:n1]).sum(-1) / n1, rtol=1e-4, atol=1e-4)


def test_ascent_plan_is_a_local_maximum_better_than_every_start(model, planner):
    """The multi-start ascent (``method="ascent"``; the lattice has tests/test_planning.py)."""
    f = synthetic(FEATURES, 3, seed=4)
    paths, score = planner.plan_with_score(f)
    assert paths.shape == (3, FEATURES.num_future, 2)
    assert isinstance(planner, Planner)

    @jax.jit
    def scores_and_grads(f, paths):
        cond = model.flow.condition(model.context(f))
        total = lambda z: jnp.sum(model.step_log_prob_std(z, cond), -1)  # noqa: E731
        start = jnp.zeros((3, 2 * FEATURES.num_future))  # start 1: the mean path
        base = model.base_path(f)
        z_cv = model.standardize(constant_velocity_path(f, FEATURES), base)  # start 0
        z_plan = model.standardize(paths, base)
        grad = jax.grad(lambda z: jnp.sum(total(z)))
        return (total(start), total(z_cv), total(model.standardize(f.future, base)), total(z_plan),
                jnp.max(jnp.abs(grad(z_plan))), jnp.max(jnp.abs(grad(start))))

    s_mean, s_cv, s_demo, s_plan, g_plan, g_start = map(np.asarray, scores_and_grads(f, paths))
    score = np.asarray(score)
    assert np.all(score >= s_mean) and np.all(score >= s_cv) and np.all(score >= s_demo - 1e-3)
    # the reported score is the log-density of the returned path
    np.testing.assert_allclose(s_plan, np.asarray(score), rtol=1e-4, atol=1e-3)
    assert g_plan < g_start
    # plan and log_prob from one encoder pass equal the separate calls
    p2, lp2 = planner.plan_and_log_prob(f)
    np.testing.assert_allclose(np.asarray(p2), np.asarray(paths), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(np.asarray(lp2), np.asarray(planner.log_prob(f)), rtol=1e-5, atol=1e-5)


def test_constant_velocity_baseline_and_metrics():
    f = synthetic(FEATURES, 32, seed=5)
    cv = ConstantVelocity(FEATURES).fit([f])
    err = np.asarray(f.future - constant_velocity_path(f, FEATURES))
    np.testing.assert_allclose(np.asarray(cv.sigma), np.sqrt((err ** 2).mean(0)), rtol=1e-4, atol=1e-3)
    out = evaluate(cv, [f])
    n = FEATURES.horizon_points
    d = np.sqrt((err ** 2).sum(-1))
    assert out["rmse_0.3s"] == pytest.approx(math.sqrt((d[:, :n[0]] ** 2).mean()), rel=1e-4)
    assert out["ade_0.5s"] == pytest.approx(d[:, :n[1]].mean(), rel=1e-4)
    assert out["fde_0.5s"] == pytest.approx(d[:, n[1] - 1].mean(), rel=1e-4)
    assert out["samples"] == 32 and np.isfinite(out["nll_0.3s"])

    class Oracle:
        feature_config = FEATURES

        def plan(self, features):
            return features.future

        def log_prob(self, features):
            return None

    perfect = evaluate(Oracle(), [f])
    assert perfect["rmse_0.5s"] == 0.0 and perfect["fde_0.3s"] == 0.0 and math.isnan(perfect["nll_0.3s"])
    with pytest.raises(JaxraceError, match="shape"):
        ConstantVelocity(FEATURES, sigma=np.ones((3, 2)))


def test_bad_inputs_raise(model):
    with pytest.raises(JaxraceError, match="shape"):
        model.set_standardization(np.zeros((2, 2)), np.ones((2, 2)))
    with pytest.raises(JaxraceError, match="FeatureConfig"):
        TPP("nope", TINY, rngs=nnx.Rngs(0))
    with pytest.raises(JaxraceError, match="num_starts"):
        PlanConfig(num_starts=0)


E2E_FEATURES = FeatureConfig(past_s=0.1, ahead_m=20.0, ahead_step_m=2.0, horizons_s=(0.3, 0.5),
                             motion_dropout=0.1)


@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory):
    """About 7 races of 2 s, up to 4 cars: a couple of thousand samples, one shard."""
    from jaxrace.data.generate import GenerateConfig, generate

    data = tmp_path_factory.mktemp("tpp_data")
    generate(data, GenerateConfig(hours=0.01, races_per_shard=8, episode_steps=100, episodes_per_start=1,
                                   max_cars=4, seed=3),
             progress=False, log=lambda *a, **k: None)
    return str(data)


def test_tiny_training_run_lowers_validation_nll(tiny_dataset, tmp_path_factory):
    from jaxrace.data.loader import Loader
    from jaxrace.data.store import Dataset, split
    from jaxrace.learn import tpp as L
    from jaxrace.learn.trainer import OptimConfig, read_metrics

    model_cfg = dataclasses.replace(TINY, plan=PlanConfig(num_starts=2, steps=5))
    cfg = L.TPPConfig(features=E2E_FEATURES, model=model_cfg, optim=OptimConfig(lr=3e-3, warmup_steps=5),
                      steps=60, batch_size=32, log_every=30, eval_every=60, val_batches=2, eval_batch_size=64,
                      eval_batches=1, standardization_batches=4)
    run = str(tmp_path_factory.mktemp("tpp_run"))
    # validation NLL of the untrained (standardised) model on the run's validation batches
    ds = Dataset(tiny_dataset)
    tr, va = split(ds, cfg.val_fraction, cfg.split_seed)
    assert len(tr) and len(va)
    m0 = L.build_model(cfg)
    m0.set_standardization(*L.target_statistics(Loader(ds, tr, cfg.features, batch_size=32, seed=0),
                                                cfg.standardization_batches, m0.base_path))
    g, p, rest = nnx.split(m0, nnx.Param, ...)
    val = Loader(ds, va, cfg.features, batch_size=64, seed=0, dropout=False, drop_last=False)
    before = L.make_eval_fn(g, rest, val, cfg.val_batches, cfg.features)(p)
    result = L.train(tiny_dataset, run, cfg, progress=False)
    after = [r for r in read_metrics(run) if r["split"] == "val"][-1]
    assert after["step"] == 60 and result.fit.step == 60
    # an untrained flow is a standardised Gaussian around the constant-velocity path (already a fair
    # model of the first points); training beats it clearly on the loss and on the longer horizon
    assert after["loss"] < before["loss"] - 1.0, (before, after)
    assert after["nll_0.5s"] < before["nll_0.5s"] - 0.3, (before, after)
    assert after["nll_0.3s"] < before["nll_0.3s"], (before, after)
    rows, _ = evaluate_run(tiny_dataset, run, log=lambda *a: None)
    assert json.load(open(os.path.join(run, "eval.json"))) == rows
    assert {r["model"] for r in rows} == {"tpp", "const_vel"}
    assert all(math.isfinite(r["rmse_0.5s"]) and math.isfinite(r["nll_0.5s"]) for r in rows)
    model, cfg2 = L.load_model(run)
    assert cfg2 == cfg
    f = next(iter(val.epoch(0))).tpp
    np.testing.assert_allclose(np.asarray(TPPPlanner(model).log_prob(f)),
                               np.asarray(TPPPlanner(result.model).log_prob(f)), rtol=1e-5, atol=1e-5)

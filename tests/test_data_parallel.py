"""Data-parallel training on two host-platform devices: the mesh computes what one device computes.

One subprocess with two CPU devices (``--xla_force_host_platform_device_count=2``,
the device count is the point) runs, each on a mesh of one device and on a
mesh of both, at the same global batch:

* a few steps of the TPP's step-weighted loss through :func:`jaxrace.learn.trainer.fit`;
* a few steps of the RCP through :func:`jaxrace.learn.rcp.train_rcp`;
* a run on both devices killed after its first checkpoint, resumed on one
  device, beside an uninterrupted run on one device.

It writes the parameters and the metrics; the tests compare them here. The
mean over the batch becomes an all-reduce on the mesh, so the parameters
agree up to the order of float additions (a tolerance, not equality).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

PROGRAM = r"""
import json, sys
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
from flax import nnx

from jaxrace.data.features import FeatureConfig, TPPFeatures
from jaxrace.data.parallel import batch_mesh
from jaxrace.learn import rcp as R
from jaxrace.learn import tpp as L
from jaxrace.learn import trainer as T
from jaxrace.models.checkpoint import Checkpointer
from jaxrace.models.mobilenet import MobileNetConfig
from jaxrace.models.naf import NAFConfig
from jaxrace.models.rcp import RCPModelConfig
from jaxrace.models.tpp import TPP, PlanConfig, TPPModelConfig

out = sys.argv[1]
assert jax.local_device_count() == 2, jax.devices()
meshes = {"one": batch_mesh(devices=jax.local_devices()[:1]), "two": batch_mesh()}
flat = lambda tree: {jax.tree_util.keystr(p): np.asarray(x) for p, x in jax.tree_util.tree_leaves_with_path(tree)}
saved = {}

# TPP: the step-weighted loss of a tiny TPP on synthetic features, 3 steps of 16 samples.
FEATURES = FeatureConfig(past_s=0.1, ahead_m=20.0, ahead_step_m=2.0, horizons_s=(0.3, 0.5))
TINY = TPPModelConfig(encoder=MobileNetConfig(width=0.25, num_blocks=3, head_channels=32, out_features=16, divisor=4),
                      flow=NAFConfig(num_layers=2, hidden=32, num_units=4, init_scale=0.3),
                      plan=PlanConfig(num_starts=2, steps=5))


class Batch(NamedTuple):
    tpp: Any
    weight: Any


def tpp_batches(start):
    n = start
    while True:
        k = jr.split(jr.PRNGKey(n), 6)
        b, h = 16, FEATURES.num_future
        speed = 60.0 + 10.0 * jr.uniform(k[5], (b,))
        t = jnp.arange(1, h + 1) / FEATURES.future_rate_hz
        fut = jnp.stack([speed[:, None] * t, 0.5 * t * t * jr.normal(k[0], (b, 1))], -1)
        f = TPPFeatures(ego_past=jr.normal(k[1], (b, FEATURES.num_past, 4)), past_dropped=jnp.zeros(b),
                        env=jr.normal(k[2], (b, FEATURES.num_ahead, len(FEATURES.env_channels))),
                        opponents=jr.normal(k[3], (b, FEATURES.num_opponents, FEATURES.num_past, 4)),
                        opponents_mask=(jr.uniform(k[4], (b, FEATURES.num_opponents)) < 0.5).astype(jnp.float32),
                        future=fut, future_by_horizon=tuple(fut[:, :m] for m in FEATURES.horizon_points),
                        speed=speed)
        yield jax.tree.map(np.asarray, Batch(f, np.ones(b, np.float32)))
        n += 1


model = TPP(FEATURES, TINY, rngs=nnx.Rngs(0))
f0 = next(tpp_batches(100)).tpp
res = np.asarray(f0.future - model.base_path(f0))
model.set_standardization(res.mean(0), res.std(0))
graphdef, params, rest = nnx.split(model, nnx.Param, ...)
loss_fn = L.make_loss_fn(graphdef, rest, FEATURES)
cfg = T.FitConfig(steps=3, seed=1, optim=T.OptimConfig(lr=3e-3, warmup_steps=1), log_every=1, steps_per_call=1,
                  progress=False)
for name, mesh in meshes.items():
    r = T.fit(f"{out}/tpp_{name}", params, loss_fn, tpp_batches, config=cfg, mesh=mesh)
    saved.update({f"tpp_{name}/{k}": v for k, v in flat(r.params).items()})

# RCP: the residual MLP on synthetic samples, 4 steps of 64 (2 per jitted call), input noise on.
rng = np.random.default_rng(0)
x = rng.normal(size=(512, 8)).astype(np.float32)
fwd = rng.normal(size=(512, 2)).astype(np.float32)
target = np.stack([0.03 * np.tanh(x[:, 0] - x[:, 3]), 2.0 * x[:, 1] * x[:, 2] + 1.0], axis=1).astype(np.float32)
smp = R.RCPSamples(inputs=x, forward=fwd, expert=fwd + target)
rcfg = R.RCPConfig(model=RCPModelConfig(hidden=(32, 32)), steps=4, batch_size=64, lr=1e-2, eval_every=4,
                   log_every=2, steps_per_call=2, warmup_steps=1, input_noise=0.2)
for name, mesh in meshes.items():
    _, r = R.train_rcp(smp, f"{out}/rcp_{name}", rcfg, val=smp, progress=False, mesh=mesh)
    saved.update({f"rcp_{name}/{k}": v for k, v in flat(r.params).items()})

# Resume: linear regression, checkpoints every 4 steps; killed at step 6 on two devices, resumed on one.
def lin_batches(start, stop_at=None):
    n = start
    while True:
        if stop_at is not None and n >= stop_at:
            raise KeyboardInterrupt
        g = np.random.default_rng(n)
        xs = g.normal(size=(8, 3)).astype(np.float32)
        yield {"x": xs, "y": xs @ np.array([[1.5], [-2.0], [0.5]], np.float32)}
        n += 1


def lin_loss(p, batch, key):
    mse = jnp.mean((batch["x"] @ p["w"] + p["b"] - batch["y"]) ** 2)
    return mse + 1e-6 * jr.normal(key, ()) ** 2, {"mse": mse}


lin0 = {"w": np.zeros((3, 1), np.float32), "b": np.zeros((1,), np.float32)}
lcfg = T.FitConfig(steps=10, seed=3, optim=T.OptimConfig(lr=0.1, warmup_steps=2), checkpoint_every=4, log_every=2,
                   steps_per_call=2, progress=False)
ref = T.fit(f"{out}/lin_ref", lin0, lin_loss, lin_batches, config=lcfg, mesh=meshes["one"])
try:
    T.fit(f"{out}/lin_resumed", lin0, lin_loss, lambda s: lin_batches(s, stop_at=6), config=lcfg,
          mesh=meshes["two"])
except KeyboardInterrupt:
    pass
killed_at = Checkpointer(f"{out}/lin_resumed/checkpoints").latest_step()
res = T.fit(f"{out}/lin_resumed", lin0, lin_loss, lin_batches, config=lcfg, mesh=meshes["one"])
saved.update({f"lin_ref/{k}": v for k, v in flat(ref.params).items()})
saved.update({f"lin_resumed/{k}": v for k, v in flat(res.params).items()})
np.savez(f"{out}/params.npz", **saved)
print(json.dumps({"killed_at": killed_at,
                  "devices": {k: [d.id for d in m.devices.flat] for k, m in meshes.items()}}))
"""


@pytest.fixture(scope="module")
def two_device_runs(tmp_path_factory):
    out = tmp_path_factory.mktemp("data_parallel")
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2", JAX_PLATFORMS="cpu",
               JAXRACE_HUGE_PAGES="0")
    run = subprocess.run([sys.executable, "-c", PROGRAM, str(out)], env=env, capture_output=True, text=True,
                         timeout=900)
    assert run.returncode == 0, run.stderr[-4000:]
    info = json.loads(run.stdout.strip().splitlines()[-1])
    with np.load(out / "params.npz") as z:
        params = dict(z)
    return out, info, params


def _pairs(params, a, b):
    keys = sorted(k.split("/", 1)[1] for k in params if k.startswith(a + "/"))
    assert keys and keys == sorted(k.split("/", 1)[1] for k in params if k.startswith(b + "/"))
    return [(k, params[f"{a}/{k}"], params[f"{b}/{k}"]) for k in keys]


def _metrics(folder):
    from jaxrace.learn.trainer import read_metrics

    return read_metrics(str(folder))


def test_the_runs_used_one_device_and_two(two_device_runs):
    out, info, _ = two_device_runs
    assert info["devices"] == {"one": [0], "two": [0, 1]}
    # every logged line says how many devices computed it
    assert {r["devices"] for r in _metrics(out / "tpp_two") if r["split"] == "train"} == {2}
    assert {r["devices"] for r in _metrics(out / "tpp_one") if r["split"] == "train"} == {1}


@pytest.mark.parametrize("model", ["tpp", "rcp"])
def test_mesh_steps_equal_one_device_steps(two_device_runs, model):
    out, _, params = two_device_runs
    for key, one, two in _pairs(params, f"{model}_one", f"{model}_two"):
        np.testing.assert_allclose(two, one, rtol=2e-4, atol=2e-6, err_msg=f"{model} {key}")
    curve = lambda run: [r["loss"] for r in _metrics(out / run) if r["split"] == "train"]  # noqa: E731
    assert len(curve(f"{model}_one")) >= 2
    np.testing.assert_allclose(curve(f"{model}_two"), curve(f"{model}_one"), rtol=1e-4)


def test_rcp_policy_written_once_from_the_mesh(two_device_runs):
    from jaxrace.policies.rcp import load_policy

    out, _, _ = two_device_runs
    one, two = load_policy(str(out / "rcp_one" / "policy")), load_policy(str(out / "rcp_two" / "policy"))
    x = np.random.default_rng(1).normal(size=(4, 8)).astype(np.float32)
    np.testing.assert_allclose(np.asarray(two.model(x)), np.asarray(one.model(x)), rtol=2e-4, atol=1e-6)


def test_two_device_checkpoint_resumes_on_one_device(two_device_runs):
    out, info, params = two_device_runs
    assert info["killed_at"] == 4  # the two-device run's last checkpoint before its kill at step 6
    for key, ref, resumed in _pairs(params, "lin_ref", "lin_resumed"):
        np.testing.assert_allclose(resumed, ref, rtol=1e-5, atol=1e-7, err_msg=key)
    strip = lambda rs: [{k: v for k, v in r.items() if k not in ("samples_per_s", "devices")} for r in rs]  # noqa
    resumed, ref = _metrics(out / "lin_resumed"), _metrics(out / "lin_ref")
    assert [r["step"] for r in resumed] == [2, 4, 6, 8, 10]
    assert [r["devices"] for r in resumed] == [2, 2, 1, 1, 1]
    for a, b in zip(strip(resumed), strip(ref)):
        assert a.keys() == b.keys()
        np.testing.assert_allclose([a[k] for k in sorted(a) if k != "split"],
                                   [b[k] for k in sorted(b) if k != "split"], rtol=1e-5)

"""Training throughput of the trajectory planning policy and of reference flows.

For each model the program builds one jitted AdamW train step (gradient
clipping, warm-up and cosine schedule: :func:`jaxrace.learn.trainer.make_optimizer`)
on a synthetic batch of ``--batch`` samples, and

* compiles it (``compile_s``, timed apart: lower + compile),
* runs ``--steps`` steps after one warm-up step, blocking on the result,
  ``--repeats`` times, and keeps the best (``samples_per_s`` = batch x steps
  / seconds; the median is reported too).

Models (the ``model`` field):

* ``tpp``: the whole TPP (three 1-D MobileNetV3 encoders and the conditional
  NAF), the step-weighted loss of :func:`jaxrace.learn.tpp.make_loss_fn`, on
  synthetic features of the default :class:`~jaxrace.data.features.FeatureConfig`
  (``--tpp-preset``: ``full`` the paper's encoders, ``cpu`` the CPU recipe's),
  through the training harness's own data-parallel step
  (:class:`jaxrace.learn.trainer.TrainStep`), the global batch split over
  one device and over every local device (``--devices``; on a CPU each core
  is a device, :func:`jaxrace._runtime.use_cpu_cores`), the two timed
  alternately in one process: one row per device count (``devices``), the
  rows on several devices with ``one_device_median_samples_per_s`` and
  ``devices_speedup_median`` (the ratio of the medians).
* ``naf``: the conditional NAF alone, -mean log q of a (B, 2H) target given a
  fixed (B, 384) context (the TPP's sizes).
* ``flowjax_bnaf``: flowjax's block neural autoregressive flow, its closest
  built-in relative of NAF, same target and context, its block size chosen
  for about the NAF's parameter count.
* ``flowjax_maf``: flowjax's affine masked autoregressive flow, likewise.
* ``plan``: most-likely-path search of the TPP (:class:`~jaxrace.models.tpp.TPPPlanner`):
  ``latency_s`` for one scene (batch 1) and ``samples_per_s`` of batched
  planning (scenes per second at ``--plan-batch``).

Each JSON line has ``model``, ``batch``, ``params``, ``samples_per_s``,
``compile_s``, and ``median_samples_per_s``, ``steps``, ``device``,
``cpu_count``, ``loadavg_1min`` (when the timing started), the CPU time
(``cpu_s_per_step``, of it in the kernel ``sys_s_per_step``) and minor page
faults (``minflt_per_step``) per timed step, and ``glibc_tunables`` (the
huge-page start-up of :mod:`jaxrace._runtime`; ``JAXRACE_HUGE_PAGES=0`` runs
without). Absolute numbers on a shared CPU drift with the load; compare
models within one run.

flowjax is a benchmark-only dependency: ``pip install -e ".[bench]"``.

Usage:
  python benchmarks/train_throughput.py                       # all models, batch 512, a few steps
  python benchmarks/train_throughput.py --models naf flowjax_bnaf --steps 20
  python benchmarks/train_throughput.py --tpp-preset cpu --batch 128
  python benchmarks/train_throughput.py --models tpp --devices 1 8      # one GPU and eight
"""

from __future__ import annotations

import argparse
import os
import resource
import statistics
import sys
import time
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
from flax import nnx

from jaxrace.data.features import FeatureConfig, TPPFeatures
from jaxrace.errors import JaxraceError
from jaxrace.learn.tpp import cpu_recipe, full_recipe, make_loss_fn
from jaxrace.data.parallel import batch_mesh, replicate, shard_global
from jaxrace.learn.trainer import OptimConfig, TrainStep, make_optimizer
from jaxrace.models.naf import ConditionalNAF, NAFConfig
from jaxrace.models.tpp import TPP, TPPPlanner
from jaxrace.results import Rows, add_save_option, run_program

MODELS = ("tpp", "naf", "flowjax_bnaf", "flowjax_maf", "plan")
FLOWJAX_MODELS = ("flowjax_bnaf", "flowjax_maf")


class Batch(NamedTuple):
    """What :func:`jaxrace.learn.tpp.make_loss_fn` reads from a loader batch."""

    tpp: TPPFeatures
    weight: jax.Array


def synthetic_features(config: FeatureConfig, batch: int, seed: int = 0) -> TPPFeatures:
    """Random features of the right shapes; the future is a noisy straight path at 45-80 m/s."""
    k = jr.split(jr.PRNGKey(seed), 7)
    h, p, k_opp = config.num_future, config.num_past, config.num_opponents
    speed = jr.uniform(k[0], (batch,), minval=45.0, maxval=80.0)
    t = jnp.arange(1, h + 1) / config.future_rate_hz
    fut = jnp.stack([speed[:, None] * t, 0.3 * jr.normal(k[1], (batch, 1)) * t * t], -1)
    fut = fut + 0.05 * jr.normal(k[2], fut.shape)
    return TPPFeatures(ego_past=jr.normal(k[3], (batch, p, 4)), past_dropped=jnp.zeros(batch),
                       env=jr.normal(k[4], (batch, config.num_ahead, len(config.env_channels))),
                       opponents=jr.normal(k[5], (batch, k_opp, p, 4)),
                       opponents_mask=(jr.uniform(k[6], (batch, k_opp)) < 0.5).astype(jnp.float32),
                       future=fut, future_by_horizon=tuple(fut[:, :n] for n in config.horizon_points), speed=speed)


def count_params(tree) -> int:
    return int(sum(np.size(x) for x in jax.tree.leaves(tree) if hasattr(x, "dtype")
                   and jnp.issubdtype(x.dtype, jnp.inexact)))


def time_step(step: Callable, state: tuple, args: tuple, steps: int, repeats: int) -> dict[str, Any]:
    """Compile ``step(*state, *args) -> (*state, loss)`` and time it.

    Returns:
      {"compile_s", "best_s", "median_s", "loss"} for ``steps`` steps.
    """
    jitted = jax.jit(step, donate_argnums=tuple(range(len(state))))
    t0 = time.perf_counter()
    compiled = jitted.lower(*state, *args).compile()
    compile_s = time.perf_counter() - t0
    out = compiled(*state, *args)  # warm-up
    jax.block_until_ready(out)
    state = out[:-1]
    times = []
    r0 = resource.getrusage(resource.RUSAGE_SELF)
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(steps):
            out = compiled(*state, *args)
            state = out[:-1]
        jax.block_until_ready(out)
        times.append(time.perf_counter() - t0)
    r1 = resource.getrusage(resource.RUSAGE_SELF)
    loss = float(out[-1])
    if not np.isfinite(loss):
        raise JaxraceError(f"non-finite loss {loss} during the benchmark")
    n = steps * repeats
    return {"compile_s": compile_s, "best_s": min(times), "median_s": statistics.median(times), "loss": loss,
            "cpu_s_per_step": (r1.ru_utime - r0.ru_utime + r1.ru_stime - r0.ru_stime) / n,
            "sys_s_per_step": (r1.ru_stime - r0.ru_stime) / n, "minflt_per_step": (r1.ru_minflt - r0.ru_minflt) / n}


def _record(model: str, batch: int, params: int, timing: dict, steps: int, **extra) -> dict:
    return {"model": model, "batch": batch, "params": params,
            "samples_per_s": batch * steps / timing["best_s"],
            "median_samples_per_s": batch * steps / timing["median_s"],
            "compile_s": timing["compile_s"], "steps": steps, "final_loss": timing["loss"],
            "cpu_s_per_step": timing.get("cpu_s_per_step"), "sys_s_per_step": timing.get("sys_s_per_step"),
            "minflt_per_step": timing.get("minflt_per_step"),
            "glibc_tunables": os.environ.get("GLIBC_TUNABLES", ""),
            "device": jax.devices()[0].device_kind, "cpu_count": os.cpu_count(),
            "loadavg_1min": os.getloadavg()[0], **extra}


def optimizer(steps: int):
    return make_optimizer(OptimConfig(warmup_steps=0), max(steps, 10))


# ---------------------------------------------------------------------------
# Models.


class _OnMesh:
    """The harness's train step compiled for one device count, with its state and batch placed."""

    def __init__(self, loss_fn, tx, params, batch, count: int):
        mesh = batch_mesh(devices=jax.local_devices()[:count])
        self.step = TrainStep(loss_fn, tx, 0, mesh)
        self.params, self.opt_state = replicate((jax.tree.map(np.asarray, params), tx.init(params)), mesh)
        self.batch = shard_global(batch, mesh)
        self.n = replicate(np.int32(0), mesh)
        t0 = time.perf_counter()
        self.compiled = self.step.single.lower(self.params, self.opt_state, self.n, self.batch).compile()
        self.compile_s = time.perf_counter() - t0
        self.run(1)  # warm-up

    def run(self, steps: int) -> dict[str, float]:
        """Seconds, process CPU and kernel seconds, minor faults and the last loss of ``steps`` steps."""
        r0, t0 = resource.getrusage(resource.RUSAGE_SELF), time.perf_counter()
        for _ in range(steps):
            self.params, self.opt_state, out = self.compiled(self.params, self.opt_state, self.n, self.batch)
        jax.block_until_ready(out)
        seconds, r1 = time.perf_counter() - t0, resource.getrusage(resource.RUSAGE_SELF)
        return {"s": seconds, "cpu_s": r1.ru_utime - r0.ru_utime + r1.ru_stime - r0.ru_stime,
                "sys_s": r1.ru_stime - r0.ru_stime, "minflt": r1.ru_minflt - r0.ru_minflt,
                "loss": float(np.asarray(out[0])[0])}


def bench_tpp(features: FeatureConfig, preset: str, batch: int, steps: int, repeats: int,
              device_counts: tuple[int, ...] = (1,)) -> tuple[list[dict], TPP]:
    """One row per device count, timed alternately (module docstring)."""
    cfg = {"full": full_recipe, "cpu": cpu_recipe}[preset]()
    model = TPP(features, cfg.model, rngs=nnx.Rngs(0))
    f = synthetic_features(features, batch)
    res = np.asarray(f.future - model.base_path(f))
    model.set_standardization(res.mean(0), res.std(0))
    graphdef, params, rest = nnx.split(model, nnx.Param, ...)
    loss_fn = make_loss_fn(graphdef, rest, features)
    tx = optimizer(steps)
    host_batch = jax.tree.map(np.asarray, Batch(f, jnp.ones(batch)))
    runs = {c: _OnMesh(loss_fn, tx, params, host_batch, c) for c in device_counts}
    out = {c: [] for c in device_counts}
    load = os.getloadavg()[0]
    for _ in range(repeats):
        for c, run in runs.items():
            out[c].append(run.run(steps))
    n = count_params(params)
    rows = []
    for c, run in runs.items():
        loss = out[c][-1]["loss"]
        if not np.isfinite(loss):
            raise JaxraceError(f"non-finite loss {loss} during the benchmark on {c} devices")
        times = [o["s"] for o in out[c]]
        per = lambda key: sum(o[key] for o in out[c]) / (steps * repeats)  # noqa: E731
        timing = {"compile_s": run.compile_s, "best_s": min(times), "median_s": statistics.median(times),
                  "loss": loss, "cpu_s_per_step": per("cpu_s"), "sys_s_per_step": per("sys_s"),
                  "minflt_per_step": per("minflt")}
        rec = _record("tpp", batch, n, timing, steps, preset=preset, devices=c, loadavg_1min=load)
        if c > 1 and 1 in runs:
            one = statistics.median(o["s"] for o in out[1])
            rec["one_device_median_samples_per_s"] = batch * steps / one
            rec["devices_speedup_median"] = one / timing["median_s"]
        rows.append(rec)
    return rows, model


def _target_and_context(features: FeatureConfig, batch: int, context: int):
    f = synthetic_features(features, batch)
    z = np.asarray(f.future).reshape(batch, -1)
    z = (z - z.mean(0)) / (z.std(0) + 1e-3)
    c = jr.normal(jr.PRNGKey(1), (batch, context))
    return jnp.asarray(z, jnp.float32), c


def naf_config_of(preset: str) -> tuple[NAFConfig, int]:
    cfg = {"full": full_recipe, "cpu": cpu_recipe}[preset]()
    return cfg.model.flow, 3 * cfg.model.encoder.out_features


def bench_naf(features: FeatureConfig, preset: str, batch: int, steps: int, repeats: int) -> dict:
    flow_cfg, ctx = naf_config_of(preset)
    z, c = _target_and_context(features, batch, ctx)
    naf = ConditionalNAF(z.shape[-1], ctx, flow_cfg, rngs=nnx.Rngs(0))
    graphdef, params = nnx.split(naf, nnx.Param)
    tx = optimizer(steps)

    def step(p, o, z, c):
        loss, g = jax.value_and_grad(lambda q: -jnp.mean(nnx.merge(graphdef, q).log_prob(z, c)))(p)
        u, o = tx.update(g, o, p)
        return jax.tree.map(lambda a, d: a + d, p, u), o, loss

    timing = time_step(step, (params, tx.init(params)), (z, c), steps, repeats)
    return _record("naf", batch, count_params(params), timing, steps, preset=preset,
                   layers=flow_cfg.num_layers, hidden=flow_cfg.hidden, units=flow_cfg.num_units)


def _flowjax_flow(kind: str, dim: int, ctx: int, size: int, layers: int):
    from flowjax.bijections import Affine
    from flowjax.distributions import Normal
    from flowjax.flows import block_neural_autoregressive_flow, masked_autoregressive_flow

    base = Normal(jnp.zeros(dim))
    if kind == "flowjax_bnaf":
        return block_neural_autoregressive_flow(jr.PRNGKey(0), base_dist=base, cond_dim=ctx, nn_block_dim=size,
                                                nn_depth=1, flow_layers=layers)
    return masked_autoregressive_flow(jr.PRNGKey(0), base_dist=base, transformer=Affine(), cond_dim=ctx,
                                      flow_layers=layers, nn_width=size, nn_depth=2)


def matched_flowjax(kind: str, dim: int, ctx: int, target_params: int, layers: int):
    """The flowjax flow of ``layers`` layers whose size (BNAF block, MAF width) gives the
    parameter count nearest ``target_params`` (bisection on the size)."""
    import equinox as eqx

    def n(size):
        return count_params(eqx.filter(_flowjax_flow(kind, dim, ctx, size, layers), eqx.is_inexact_array))

    lo, hi = 1, 2
    while n(hi) < target_params:
        if hi > 1 << 16:
            raise JaxraceError(f"no {kind} of {layers} layers reaches {target_params} parameters")
        lo, hi = hi, hi * 2
    while hi - lo > 1:
        mid = (lo + hi) // 2
        lo, hi = (mid, hi) if n(mid) < target_params else (lo, mid)
    size = min((lo, hi), key=lambda s: abs(n(s) - target_params))
    return _flowjax_flow(kind, dim, ctx, size, layers), size


def bench_flowjax(kind: str, features: FeatureConfig, preset: str, batch: int, steps: int, repeats: int,
                  target_params: int) -> dict:
    import equinox as eqx

    flow_cfg, ctx = naf_config_of(preset)
    z, c = _target_and_context(features, batch, ctx)
    flow, size = matched_flowjax(kind, z.shape[-1], ctx, target_params, flow_cfg.num_layers)
    params, static = eqx.partition(flow, eqx.is_inexact_array)
    tx = optimizer(steps)

    def step(p, o, z, c):
        def loss(q):
            return -jnp.mean(eqx.combine(q, static).log_prob(z, condition=c))

        value, g = jax.value_and_grad(loss)(p)
        u, o = tx.update(g, o, p)
        return eqx.apply_updates(p, u), o, value

    timing = time_step(step, (params, tx.init(params)), (z, c), steps, repeats)
    return _record(kind, batch, count_params(params), timing, steps, preset=preset, layers=flow_cfg.num_layers,
                   size=size)


def bench_plan(model: TPP, batch: int, repeats: int) -> list[dict]:
    """Latency of one scene and batched throughput of the most-likely-path search."""
    planner = TPPPlanner(model)
    out = []
    n = count_params(nnx.state(model, nnx.Param))
    for b in (1, batch):
        f = synthetic_features(model.features, b, seed=2)
        t0 = time.perf_counter()
        jax.block_until_ready(planner.plan(f))  # compiles the encoders and the search
        compile_s = time.perf_counter() - t0
        times = []
        for _ in range(max(repeats, 3) if b == 1 else repeats):
            t0 = time.perf_counter()
            jax.block_until_ready(planner.plan(f))
            times.append(time.perf_counter() - t0)
        timing = {"compile_s": compile_s, "best_s": min(times), "median_s": statistics.median(times), "loss": 0.0}
        rec = _record("plan", b, n, timing, 1, latency_s=min(times), num_starts=planner.plan_config.num_starts,
                      plan_steps=planner.plan_config.steps)
        rec.pop("final_loss")
        out.append(rec)
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--models", nargs="+", choices=MODELS, default=list(MODELS))
    p.add_argument("--batch", type=int, default=512, help="training batch (default 512)")
    p.add_argument("--steps", type=int, default=3, help="timed steps per repeat (default 3)")
    p.add_argument("--repeats", type=int, default=2, help="timed repeats, best kept (default 2)")
    p.add_argument("--tpp-preset", choices=("full", "cpu"), default="full",
                   help="TPP and NAF sizes: the paper's (full) or the CPU recipe's")
    p.add_argument("--plan-batch", type=int, default=64, help="scenes per batched planning call (default 64)")
    p.add_argument("--devices", type=int, nargs="+", default=None, metavar="N",
                   help="device counts of the tpp rows (default 1 and every local device)")
    add_save_option(p, "train_throughput")
    args = p.parse_args(argv)
    for name in ("batch", "steps", "repeats", "plan_batch"):
        if getattr(args, name) < 1:
            print(f"error: --{name.replace('_', '-')} must be >= 1", file=sys.stderr)
            return 2
    if any(m in FLOWJAX_MODELS for m in args.models):
        try:
            import flowjax  # noqa: F401
        except ImportError:
            print('error: flowjax is not installed (pip install -e ".[bench]")', file=sys.stderr)
            return 2
    local = jax.local_device_count()
    counts = tuple(dict.fromkeys(args.devices or (1, local)))
    bad = [c for c in counts if not 1 <= c <= local or args.batch % c]
    if bad:
        print(f"error: --devices {bad[0]}: each count must be in 1..{local} and divide --batch {args.batch}",
              file=sys.stderr)
        return 2
    results = Rows("train_throughput", args.save)
    features = FeatureConfig()
    model = None
    naf_params = None
    for m in args.models:
        if m == "tpp":
            results.emit(*bench_tpp(features, args.tpp_preset, args.batch, args.steps, args.repeats, counts)[0])
            continue
        elif m == "naf":
            rec = bench_naf(features, args.tpp_preset, args.batch, args.steps, args.repeats)
            naf_params = rec["params"]
        elif m in FLOWJAX_MODELS:
            if naf_params is None:
                flow_cfg, ctx = naf_config_of(args.tpp_preset)
                naf_params = count_params(nnx.state(nnx.eval_shape(lambda: ConditionalNAF(
                    2 * features.num_future, ctx, flow_cfg, rngs=nnx.Rngs(0))), nnx.Param))
            rec = bench_flowjax(m, features, args.tpp_preset, args.batch, args.steps, args.repeats, naf_params)
        else:
            # A fresh model: the train step donated the buffers of the one bench_tpp trained.
            if model is None:
                cfg = {"full": full_recipe, "cpu": cpu_recipe}[args.tpp_preset]()
                model = TPP(features, cfg.model, rngs=nnx.Rngs(0))
            results.emit(*bench_plan(model, args.plan_batch, args.repeats))
            continue
        results.emit(rec)
    return 0


if __name__ == "__main__":
    from jaxrace._runtime import use_huge_pages

    from jaxrace._runtime import use_cpu_cores

    use_huge_pages()  # (starts the program again once; jaxrace._runtime)
    use_cpu_cores()  # one device per core on a CPU, for the tpp rows' device counts (jaxrace._runtime)
    sys.exit(run_program(main))

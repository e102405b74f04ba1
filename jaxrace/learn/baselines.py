"""Training the trajectory planning baselines (BC, MTP, CSP, DIRL) on a dataset folder.

Same data, same features and same harness as the TPP: the dataset's races
are split by race (:func:`jaxrace.data.store.split`), a
:class:`~jaxrace.data.loader.Loader` of kind "tpp" gives the feature batches
(motion dropout on the training side only), and
:func:`jaxrace.learn.trainer.fit` minimises the planner's own ``loss``
(:mod:`jaxrace.models.baselines`) with AdamW and a cosine schedule. The run
folder ``out_dir`` holds::

    out_dir/run/        fit's folder: config.json, metrics.jsonl, checkpoints/
    out_dir/planner/    the trained planner (jaxrace.models.registry.save_planner)

Validation lines of metrics.jsonl carry, over the first ``val_batches``
validation batches: the loss and its aux terms, ``rmse_<h>s`` =
sqrt(mean over samples and points up to horizon h of |plan - z|^2) in metres
and, for planners with a density, ``nll_<h>s`` = -log q per 2-D point in
metres (the :class:`~jaxrace.models.planner.Planner` figure).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from jaxrace.config import instance, integer, number
from jaxrace.data.features import FeatureConfig
from jaxrace.data.loader import Loader, SceneWeighting
from jaxrace.data.parallel import batch_mesh, check_divisible, local_copy
from jaxrace.data.store import Dataset, split
from jaxrace.errors import JaxraceError
from jaxrace.learn import trainer as T
from jaxrace.models import baselines as B
from jaxrace.models.registry import load_planner, make_planner, save_planner

RUN_DIR = "run"
PLANNER_DIR = "planner"


@dataclasses.dataclass(frozen=True)
class _TrainCommon:
    """Settings every baseline's training shares.

    Attributes:
      features: the feature settings (the TPP's by default).
      batch_size: samples per step (the original study used 512).
      steps: optimiser steps.
      optim: AdamW / schedule settings.
      seed: initial weights, sample order, motion dropout and the split.
      val_fraction: share of races held out for validation.
      val_batches: validation batches per evaluation (0: all).
      eval_every: evaluate every this many steps (0: only at the end).
      log_every: a train line every this many steps.
      steps_per_call: optimiser steps per jitted call.
      scene_weighting: None (every training sample once per epoch, as the
        study trains), or the :class:`~jaxrace.data.loader.SceneWeighting`
        that repeats the training samples around overtakes, defences and yields.
    """

    features: FeatureConfig = FeatureConfig(motion_dropout=0.1)
    batch_size: int = 512
    steps: int = 20000
    optim: T.OptimConfig = T.OptimConfig(lr=1e-3, warmup_steps=500)
    seed: int = 0
    val_fraction: float = 0.2
    val_batches: int = 20
    eval_every: int = 2000
    log_every: int = 100
    steps_per_call: int = 1
    scene_weighting: SceneWeighting | None = None

    def __post_init__(self):
        owner = type(self).__name__
        if self.scene_weighting is not None:
            instance(f"{owner}.scene_weighting", self.scene_weighting, SceneWeighting)
        instance(f"{owner}.features", self.features, FeatureConfig)
        instance(f"{owner}.optim", self.optim, T.OptimConfig)
        for name in ("batch_size", "steps", "log_every", "steps_per_call"):
            integer(f"{owner}.{name}", getattr(self, name))
        for name in ("seed", "val_batches", "eval_every"):
            integer(f"{owner}.{name}", getattr(self, name), 0)
        number(f"{owner}.val_fraction", self.val_fraction, 0.0, 1.0, high_open=True)
        instance(f"{owner}.model", self.model, MODEL_CONFIGS[type(self)])


@dataclasses.dataclass(frozen=True)
class BCTrainConfig(_TrainCommon):
    """Behaviour cloning training (``model``: :class:`~jaxrace.models.baselines.BCConfig`)."""

    model: B.BCConfig = B.BCConfig()


@dataclasses.dataclass(frozen=True)
class MTPTrainConfig(_TrainCommon):
    """MTP training (``model``: :class:`~jaxrace.models.baselines.MTPConfig`)."""

    model: B.MTPConfig = B.MTPConfig()


@dataclasses.dataclass(frozen=True)
class CSPTrainConfig(_TrainCommon):
    """CSP training (``model``: :class:`~jaxrace.models.baselines.CSPConfig`)."""

    model: B.CSPConfig = B.CSPConfig()


@dataclasses.dataclass(frozen=True)
class DIRLTrainConfig(_TrainCommon):
    """DIRL training (``model``: :class:`~jaxrace.models.baselines.DIRLConfig`); smaller
    batches by default (the value iteration holds H x moves x cells per sample)."""

    model: B.DIRLConfig = B.DIRLConfig()
    batch_size: int = 128


MODEL_CONFIGS = {BCTrainConfig: B.BCConfig, MTPTrainConfig: B.MTPConfig, CSPTrainConfig: B.CSPConfig,
                 DIRLTrainConfig: B.DIRLConfig}
TRAIN_CONFIGS = {"bc": BCTrainConfig, "mtp": MTPTrainConfig, "csp": CSPTrainConfig, "dirl": DIRLTrainConfig}


def small_config(name: str, **overrides):
    """The reduced-scale CPU settings of baseline ``name`` (small encoders and
    widths, DIRL on 4 m cells planning the mean path, batch 64, 1000 steps);
    ``overrides`` replace fields of the train config."""
    if name not in TRAIN_CONFIGS:
        raise JaxraceError(f"unknown baseline {name!r}; choose one of {sorted(TRAIN_CONFIGS)}")
    models = {
        "bc": B.BCConfig(encoder=B.SMALL_ENCODER, hidden=(128,)),
        "mtp": B.MTPConfig(encoder=B.SMALL_ENCODER, hidden=(128,)),
        "csp": B.CSPConfig(embed=16, encoder_hidden=32, decoder_hidden=64, dyn_embed=16, env_hidden=32,
                           conv_channels=(32, 8)),
        "dirl": B.DIRLConfig(cell_m=4.0, context=32, hidden=32, plan_mode="mean"),
    }
    base = dict(model=models[name], batch_size=64, steps=1000, eval_every=500, log_every=50, val_batches=8,
                optim=T.OptimConfig(lr=2e-3, warmup_steps=50))
    base.update(overrides)
    return TRAIN_CONFIGS[name](**base)


# ---------------------------------------------------------------------------
# Pieces.


def make_loss_fn(graphdef, rest):
    """``loss_fn(params, batch, key)`` for :func:`~jaxrace.learn.trainer.fit` from a
    planner split as ``nnx.split(model, nnx.Param, ...)``; batches are loader Batches."""

    def loss_fn(params, batch, key):
        del key
        model = nnx.merge(graphdef, params, rest)
        return model.loss(batch.tpp, batch.weight)

    return loss_fn


def make_metrics_fn(graphdef, rest):
    """A jitted ``(params, features, weight) -> dict of weighted sums`` over one batch:
    ``weight``, ``loss_sum`` and the aux sums, and per horizon ``sq_<h>`` (sum of
    squared point errors, m^2), ``points_<h>`` and ``nll_<h>`` (sum of -log q per point)."""

    def metrics(params, f, weight):
        model = nnx.merge(graphdef, params, rest)
        fc = model.feature_config
        w = jnp.asarray(weight, jnp.float32)
        loss, aux = model.loss(f, w)
        path = model.plan(f)
        err2 = jnp.sum((path - f.future) ** 2, axis=-1)  # (B, H)
        lp = model.log_prob(f)
        out = {"weight": jnp.sum(w), "loss_sum": loss * jnp.sum(w)}
        out.update({f"{k}_sum": v * jnp.sum(w) for k, v in aux.items()})
        for i, (h, n) in enumerate(zip(fc.horizons_s, fc.horizon_points)):
            out[f"sq_{h:g}"] = jnp.sum(w[:, None] * err2[:, :n])
            out[f"points_{h:g}"] = jnp.sum(w) * n
            if lp is not None:
                out[f"nll_{h:g}"] = -jnp.sum(w * lp[:, i])
        return out

    return jax.jit(metrics)


def summarize(sums: dict, horizons_s) -> dict:
    """Turns summed metrics (:func:`make_metrics_fn`, added over batches) into means."""
    n = max(float(sums["weight"]), 1e-9)
    out = {"loss": float(sums["loss_sum"]) / n}
    out.update({k[:-4]: float(v) / n for k, v in sums.items() if k.endswith("_sum") and k != "loss_sum"})
    for h in horizons_s:
        out[f"rmse_{h:g}s"] = float(np.sqrt(float(sums[f"sq_{h:g}"]) / max(float(sums[f"points_{h:g}"]), 1e-9)))
        if f"nll_{h:g}" in sums:
            out[f"nll_{h:g}s"] = float(sums[f"nll_{h:g}"]) / n
    out["samples"] = int(round(n))
    return out


def evaluate_batches(metrics_fn, params, batches, horizons_s, max_batches: int = 0) -> dict:
    """Runs :func:`make_metrics_fn` over loader batches and summarises (host sync once per batch)."""
    total = None
    for i, batch in enumerate(batches):
        if max_batches and i >= max_batches:
            break
        out = metrics_fn(params, batch.tpp, batch.weight)
        total = out if total is None else jax.tree.map(jnp.add, total, out)
    if total is None:
        raise JaxraceError("no validation batches")
    return summarize(jax.device_get(local_copy(total)), horizons_s)


def _dataset_identity(ds) -> dict:
    raw = json.dumps(ds.manifest, sort_keys=True, default=str).encode()
    return {"folder": str(ds.folder), "manifest_sha256": hashlib.sha256(raw).hexdigest(),
            "races": len(ds)}


# ---------------------------------------------------------------------------
# Training.


def train_baseline(name: str, data_dir: str, out_dir: str, config=None, *, progress: bool = True, log=print,
                   mesh=None):
    """Trains baseline ``name`` on the dataset folder ``data_dir``; resumes ``out_dir``.

    Args:
      name: "bc", "mtp", "csp" or "dirl".
      data_dir: a dataset folder (``jaxrace generate``).
      out_dir: the output folder (``run/`` and ``planner/`` inside).
      config: the baseline's train config (None: its defaults,
        :data:`TRAIN_CONFIGS`).
      progress: progress bar on stderr.
      log: one-line messages.
      mesh: the devices of the data-parallel run (default every device of
        the job, as :func:`jaxrace.learn.tpp.train`); process 0 writes.

    Returns:
      (the trained planner model, the harness's FitResult).

    Raises:
      JaxraceError: unknown name, a config of another baseline, a dataset
        with too few samples, or a run folder with different settings.
    """
    if name not in TRAIN_CONFIGS:
        raise JaxraceError(f"unknown baseline {name!r}; choose one of {sorted(TRAIN_CONFIGS)}")
    cfg = TRAIN_CONFIGS[name]() if config is None else config
    if not isinstance(cfg, TRAIN_CONFIGS[name]):
        raise JaxraceError(f"baseline {name!r} takes a {TRAIN_CONFIGS[name].__name__}, got {type(cfg).__name__}")
    mesh = batch_mesh() if mesh is None else mesh
    check_divisible(cfg.batch_size, mesh, f"--batch-size ({type(cfg).__name__}.batch_size)")
    ds = Dataset(data_dir)
    if cfg.val_fraction > 0 and len(ds) > 1:
        train_ids, val_ids = split(ds, cfg.val_fraction, cfg.seed)
    else:
        train_ids, val_ids = np.arange(len(ds)), np.zeros(0, np.int64)
    train = Loader(ds, train_ids, cfg.features, batch_size=cfg.batch_size, seed=cfg.seed, kind="tpp",
                   dropout=True, weighting=cfg.scene_weighting, mesh=mesh)
    val = None
    if len(val_ids):
        val = Loader(ds, val_ids, cfg.features, batch_size=cfg.batch_size, seed=cfg.seed, kind="tpp",
                     shuffle=False, dropout=False, drop_last=False, mesh=mesh)
    log(f"{name}: {train.num_samples} training samples in {len(train_ids)} races, "
        f"{0 if val is None else val.num_samples} validation samples in {len(val_ids)} races")

    model = make_planner(name, cfg.features, cfg.model, seed=cfg.seed)
    graphdef, params, rest = nnx.split(model, nnx.Param, ...)
    loss_fn = make_loss_fn(graphdef, rest)
    eval_fn = None
    if val is not None:
        metrics_fn = make_metrics_fn(graphdef, rest)

        def eval_fn(p):
            return evaluate_batches(metrics_fn, p, val.epoch(0), cfg.features.horizons_s, cfg.val_batches)

    fit_cfg = T.FitConfig(steps=cfg.steps, seed=cfg.seed, optim=cfg.optim, eval_every=cfg.eval_every,
                          log_every=cfg.log_every, steps_per_call=cfg.steps_per_call, progress=progress)
    run_cfg = {"baseline": name, "train": cfg, "dataset": _dataset_identity(ds),
               "num_train": train.num_samples}
    result = T.fit(os.path.join(out_dir, RUN_DIR), params, loss_fn, T.loader_batches(train), config=fit_cfg,
                   eval_fn=eval_fn, run_config=run_cfg, mesh=mesh)
    model = nnx.merge(graphdef, result.params, rest)
    if jax.process_index() == 0:
        save_planner(os.path.join(out_dir, PLANNER_DIR), name, model)
    return model, result


def load_trained(out_dir: str):
    """(name, planner model) of a folder written by :func:`train_baseline`."""
    path = os.path.join(out_dir, PLANNER_DIR)
    if not os.path.isdir(path):
        raise JaxraceError(f"{out_dir}: no trained planner (no {PLANNER_DIR}/ folder)")
    return load_planner(path)

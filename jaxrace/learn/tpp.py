"""Training of the trajectory planning policy on a dataset folder.

:func:`train` leaves a run folder::

    run/
      config.json, metrics.jsonl, checkpoints/   (jaxrace.learn.trainer.fit)
      model/                                     the trained TPP state (orbax)

Steps: split the races (:func:`jaxrace.data.split`); measure the target
standardisation on training batches; train with the step-weighted loss
(:func:`jaxrace.models.tpp.step_weighted_loss`), motion dropout on the
training samples (``features.motion_dropout``), validation NLL every epoch.
The open-loop evaluation of the run (RMSE / NLL / ADE / FDE at every
horizon on the solo and four-player validation scenes, ``eval.json`` and
``eval.md`` in the run folder) is :func:`jaxrace.eval.open_loop.evaluate_run`.
"""

from __future__ import annotations

import dataclasses
import json
import os

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from jaxrace.config import instance, integer, number
from jaxrace.data.features import FeatureConfig
from jaxrace.data.loader import Loader, SceneWeighting
from jaxrace.data.parallel import batch_mesh, check_divisible, host_value, local_copy
from jaxrace.data.store import Dataset, split
from jaxrace.errors import JaxraceError
from jaxrace.learn.trainer import FitConfig, FitResult, OptimConfig, fit, loader_batches
from jaxrace.models.checkpoint import save_params
from jaxrace.models.mobilenet import MobileNetConfig
from jaxrace.models.naf import NAFConfig
from jaxrace.models.planner import horizon_means
from jaxrace.models.tpp import (
    RUN_CONFIG_FILE,
    RUN_MODEL_DIR,
    TPP,
    PlanConfig,
    TPPModelConfig,
    load_run_model,
    model_config_from_dict,
)

@dataclasses.dataclass(frozen=True)
class TPPConfig:
    """Everything a TPP run depends on (written to the run's config.json).

    Attributes:
      features: feature settings (windows, horizons, future rate, motion dropout).
      model: TPP shape and planning search.
      optim: optimiser.
      steps: optimiser steps.
      batch_size: training batch.
      seed: initialisation, sample order, dropout and step keys.
      val_fraction: share of races held out for validation.
      split_seed: seed of the race split.
      steps_per_call: optimiser steps per jitted call.
      log_every: steps between train lines in metrics.jsonl.
      eval_every: steps between validations (0: once per epoch).
      val_batches: validation batches per validation (NLL and loss).
      eval_batch_size: batch of validation and open-loop evaluation.
      eval_batches: open-loop evaluation batches per scene (0: all).
      standardization_batches: training batches measuring the target statistics.
      scene_weighting: None (the study's recipe: every training sample once
        per epoch), or the :class:`~jaxrace.data.loader.SceneWeighting` that
        repeats the training samples around overtakes, defences and yields.
    """

    features: FeatureConfig = FeatureConfig(motion_dropout=0.1)
    model: TPPModelConfig = TPPModelConfig()
    optim: OptimConfig = OptimConfig()
    steps: int = 20000
    batch_size: int = 512
    seed: int = 0
    val_fraction: float = 0.2
    split_seed: int = 0
    steps_per_call: int = 1
    log_every: int = 50
    eval_every: int = 0
    val_batches: int = 8
    eval_batch_size: int = 256
    eval_batches: int = 16
    standardization_batches: int = 16
    scene_weighting: SceneWeighting | None = None

    def __post_init__(self):
        instance("TPPConfig.features", self.features, FeatureConfig)
        instance("TPPConfig.model", self.model, TPPModelConfig)
        for name in ("steps", "batch_size", "steps_per_call", "log_every", "val_batches", "eval_batch_size",
                     "standardization_batches"):
            integer(f"TPPConfig.{name}", getattr(self, name))
        for name in ("seed", "split_seed", "eval_every", "eval_batches"):
            integer(f"TPPConfig.{name}", getattr(self, name), 0)
        number("TPPConfig.val_fraction", self.val_fraction, 0.0, 1.0, low_open=True, high_open=True)
        if self.scene_weighting is not None:
            instance("TPPConfig.scene_weighting", self.scene_weighting, SceneWeighting)


def cpu_recipe() -> TPPConfig:
    """The short CPU recipe: reduced encoders and flow, minutes of training on a few car-hours.

    Planning uses two starts (the constant-velocity and the mean path) of
    the default 400-step search: fewer steps leave the most likely path
    unconverged (see :class:`~jaxrace.models.tpp.PlanConfig`)."""
    enc = MobileNetConfig(width=0.5, num_blocks=6, head_channels=256, out_features=64)
    return TPPConfig(model=TPPModelConfig(encoder=enc, flow=NAFConfig(num_layers=2, hidden=128, num_units=8),
                                          plan=PlanConfig(num_starts=2)),
                     optim=OptimConfig(lr=2e-3, warmup_steps=50), steps=1500, batch_size=128, log_every=50,
                     val_batches=4, eval_batch_size=256, eval_batches=8, standardization_batches=8)


def full_recipe() -> TPPConfig:
    """The full recipe for a GPU: the paper's encoders, batch 512, 20 k steps.

    Both recipes train on every sample once per epoch, as the study does (no
    ``scene_weighting``)."""
    return TPPConfig()


PRESETS = {"full": full_recipe, "cpu": cpu_recipe}


# ---------------------------------------------------------------------------
# Pieces.


def target_statistics(loader: Loader, num_batches: int, base_path=None) -> tuple[np.ndarray, np.ndarray]:
    """Mean and standard deviation (H, 2) of the future path (minus ``base_path(features)``,
    (B, H, 2), when given: :meth:`TPP.base_path`) over the first ``num_batches``
    batches of epoch 0 (weights mask padding)."""
    s1 = s2 = 0.0
    n = 0.0
    for k, b in enumerate(loader.epoch(0)):
        if k >= num_batches:
            break
        fut = host_value(b.tpp.future).astype(np.float64)
        if base_path is not None:
            fut = fut - host_value(base_path(b.tpp)).astype(np.float64)
        w = host_value(b.weight).astype(np.float64)
        s1 = s1 + np.einsum("b,bhd->hd", w, fut)
        s2 = s2 + np.einsum("b,bhd->hd", w, fut * fut)
        n += w.sum()
    if n == 0:
        raise JaxraceError("no samples to measure the target standardisation")
    mean = s1 / n
    return mean.astype(np.float32), np.sqrt(np.maximum(s2 / n - mean * mean, 0.0)).astype(np.float32)


def make_loss_fn(graphdef, rest, features: FeatureConfig):
    """``loss_fn(params, batch, key) -> (loss, aux)`` of the step-weighted loss for :func:`fit`.

    aux holds the NLL per horizon (nats per 2-D point, metres) of the batch.
    """
    hp = features.horizon_points

    def loss_fn(params, batch, key):
        del key  # the loss is deterministic; dropout happened in the loader
        model = nnx.merge(graphdef, params, rest)
        loss, _ = model.loss(batch.tpp, batch.weight)
        lp = horizon_means(model.step_log_prob_m(batch.tpp), hp)
        w = batch.weight / jnp.maximum(jnp.sum(batch.weight), 1.0)
        aux = {f"nll_{h:g}s": -jnp.sum(w * lp[:, j]) for j, h in enumerate(features.horizons_s)}
        return loss, aux

    return loss_fn


def make_eval_fn(graphdef, rest, loader: Loader, num_batches: int, features: FeatureConfig):
    """``eval_fn(params) -> {"loss", "nll_<h>s"...}`` on the first batches of the validation loader."""
    hp = features.horizon_points

    @jax.jit
    def batch_metrics(params, f, w):
        model = nnx.merge(graphdef, params, rest)
        loss, _ = model.loss(f, w)
        lp = horizon_means(model.step_log_prob_m(f), hp)
        return loss * jnp.sum(w), -jnp.einsum("b,bh->h", w, lp), jnp.sum(w)

    def eval_fn(params):
        tot_loss, tot_nll, n = 0.0, np.zeros(len(hp)), 0.0
        for k, b in enumerate(loader.epoch(0)):
            if k >= num_batches:
                break
            l, nll, w = jax.device_get(local_copy(batch_metrics(params, b.tpp, jnp.asarray(b.weight))))
            tot_loss, tot_nll, n = tot_loss + float(l), tot_nll + nll, n + float(w)
        out = {"loss": tot_loss / n}
        out.update({f"nll_{h:g}s": float(v / n) for h, v in zip(features.horizons_s, tot_nll)})
        return out

    return eval_fn


def _config_tree(cfg: TPPConfig) -> dict:
    return json.loads(json.dumps(dataclasses.asdict(cfg)))


def config_from_dict(d: dict) -> TPPConfig:
    """Inverse of ``dataclasses.asdict`` for :class:`TPPConfig` (reads a run's config.json)."""
    feats = dict(d["features"])
    feats["horizons_s"] = tuple(feats["horizons_s"])
    rest = {k: v for k, v in d.items() if k not in ("features", "model", "optim", "scene_weighting")}
    return TPPConfig(features=FeatureConfig(**feats), model=model_config_from_dict(d["model"]),
                     optim=OptimConfig(**d["optim"]),
                     scene_weighting=SceneWeighting.from_dict(d.get("scene_weighting")), **rest)


def build_model(cfg: TPPConfig) -> TPP:
    return TPP(cfg.features, cfg.model, rngs=nnx.Rngs(cfg.seed))


def load_model(run_dir: str) -> tuple[TPP, TPPConfig]:
    """The trained TPP of a run folder written by :func:`train`, and its config."""
    model = load_run_model(run_dir)
    with open(os.path.join(run_dir, RUN_CONFIG_FILE)) as f:
        return model, config_from_dict(json.load(f)["run"])


# ---------------------------------------------------------------------------
# Train and evaluate.


@dataclasses.dataclass
class TrainResult:
    """What :func:`train` returns.

    Attributes:
      model: the trained TPP.
      fit: the harness's result (final params, step, logged history).
    """

    model: TPP
    fit: FitResult


def train(data_dir: str, run_dir: str, cfg: TPPConfig, *, progress: bool = True, mesh=None) -> TrainResult:
    """Train a TPP on the dataset folder ``data_dir``; resume ``run_dir`` if it holds this run.

    Args:
      mesh: the devices of the data-parallel run (default every device of
        the job, :func:`jaxrace.data.parallel.batch_mesh`); each batch is
        split over them, and under ``jax.distributed`` each process
        computes its rows. Process 0 writes the run folder and the model.

    Returns:
      :class:`TrainResult`; the run folder also holds the model.

    Raises:
      JaxraceError: a bad dataset folder, too few samples, a run folder of
        another configuration, a batch that does not split over the devices.
    """
    if not isinstance(cfg, TPPConfig):
        raise JaxraceError(f"cfg must be a TPPConfig, got {type(cfg).__name__}")
    mesh = batch_mesh() if mesh is None else mesh
    check_divisible(cfg.batch_size, mesh, "--batch-size (TPPConfig.batch_size)")
    check_divisible(cfg.eval_batch_size, mesh, "TPPConfig.eval_batch_size")
    ds = Dataset(data_dir)
    if len(ds) < 2:
        raise JaxraceError(f"{data_dir} holds {len(ds)} race; training needs at least 2 (train and validation)")
    train_ids, val_ids = split(ds, cfg.val_fraction, cfg.split_seed)
    if len(val_ids) == 0 or len(train_ids) == 0:
        raise JaxraceError(f"{data_dir}: {len(ds)} races leave an empty train or validation split at "
                           f"val_fraction {cfg.val_fraction}")
    train_loader = Loader(ds, train_ids, cfg.features, batch_size=cfg.batch_size, seed=cfg.seed, kind="tpp",
                          dropout=True, weighting=cfg.scene_weighting, mesh=mesh)
    val_loader = Loader(ds, val_ids, cfg.features, batch_size=cfg.eval_batch_size, seed=cfg.seed, kind="tpp",
                        dropout=False, drop_last=False, mesh=mesh)
    model = build_model(cfg)
    model.set_standardization(*target_statistics(train_loader, cfg.standardization_batches, model.base_path))
    graphdef, params, rest = nnx.split(model, nnx.Param, ...)
    fit_cfg = FitConfig(steps=cfg.steps, seed=cfg.seed, optim=cfg.optim,
                        eval_every=cfg.eval_every or min(len(train_loader), cfg.steps),
                        log_every=min(cfg.log_every, cfg.steps), steps_per_call=cfg.steps_per_call,
                        progress=progress)
    result = fit(run_dir, params, make_loss_fn(graphdef, rest, cfg.features), loader_batches(train_loader),
                 config=fit_cfg, eval_fn=make_eval_fn(graphdef, rest, val_loader, cfg.val_batches, cfg.features),
                 run_config=_config_tree(cfg), mesh=mesh)
    model = nnx.merge(graphdef, result.params, rest)
    if jax.process_index() == 0:
        save_params(os.path.join(run_dir, RUN_MODEL_DIR), nnx.state(model), config=_config_tree(cfg))
    return TrainResult(model=model, fit=result)

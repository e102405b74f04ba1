"""Supervised training of the residual control policy on a dataset folder.

Loss (the original study's, on normalised targets): with the residual
``res = sigma * g(x_n)`` (:mod:`jaxrace.models.rcp`), forward command F and
expert command E,

    L = lambda       * mean(((res_steer + F_steer - E_steer) / sigma_steer)^2)
      + (1 - lambda) * mean(((res_accel + F_accel - E_accel) / sigma_accel)^2)

where sigma is the standard deviation of E - F over the training samples and
lambda is :attr:`RCPConfig.steer_weight`.

Which samples. The dataset logs the forward controller on the *expert's own
lane* (the race line shifted by the expert's tactical offset), while the
residual is used on a *fixed* reference with no offset, and its input
``cross_track`` is measured to the race line. So that inputs and targets
mean at training what they mean in use, only samples whose lane is the race
line are kept: the lane offset is recovered per sample from the logged
10 m steer and the forward controller recomputed on the race line from the
logged state, ``offset = (F_logged - F_raceline) / K_ey(vx)``, and samples
with ``|offset| > max_offset_m`` are dropped. Optionally (defaults on) only
``follow`` tactic samples with no other car within ``solo_radius_m`` are
kept, so the expert's accel is not a following-distance cap behind a car
the residual cannot see.
"""

from __future__ import annotations

import dataclasses
import os
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx, struct

from jaxrace.config import integer, number
from jaxrace.control.forward import ForwardConfig, make_forward_controller, raceline_reference
from jaxrace.control.lqr import gain_at
from jaxrace.data import features as Fe
from jaxrace.data.parallel import batch_mesh, check_divisible, local_copy, replicate
from jaxrace.data.store import Dataset, split
from jaxrace.errors import JaxraceError
from jaxrace.learn import trainer as T
from jaxrace.models.rcp import RCPModelConfig, ResidualMLP, make_rcp_model, split_model
from jaxrace.policies.rcp import Policy, rcp_inputs, save_policy
from jaxrace.vehicle.dynamics import CarState
from jaxrace.vehicle.params import av21, drive_force_limit

FOLLOW = 0  # jaxrace.drivers.expert.FOLLOW
_STATE_FIELDS = ("x", "y", "yaw", "vx", "vy", "r", "steer", "ax")


@dataclasses.dataclass(frozen=True)
class RCPConfig:
    """Supervised RCP training (static; written to the run's config.json).

    Attributes:
      steer_weight: lambda of the loss, in [0, 1].
      model: network shape.
      batch_size: samples per step.
      steps: optimiser steps.
      lr, weight_decay, warmup_steps, clip_norm: optimiser (AdamW, cosine decay).
      seed: initial weights, sample order and split.
      val_fraction: races held out for validation.
      max_offset_m: keep samples whose lane is within this of the race line, m
        (None: keep every lane). It must be small against the experts' own
        tracking error (about 0.13 m): a sample steering toward a lane 0.3 m
        away, labelled as if the lane were the race line, teaches the wrong
        feedback: on the `evaluate rcp` data a 0.3 m threshold left the
        residual tracking worse than the forward controller in closed loop,
        0.1 m and 0.05 m much better.
      follow_only: keep only samples in the ``follow`` tactic.
      solo_radius_m: keep only samples with no other active car this close, m
        (0: keep all).
      drop_saturated: leave out of the accel term (and of its scale) the samples
        where the forward controller asks for more drive than the engine can
        give (the powertrain clips it anyway; these spawn-acceleration samples
        would otherwise dominate the accel scale and drown the small
        differences at speed that decide the lap time). The steer term keeps them.
      input_noise: std of Gaussian noise added to the inputs during training,
        in units of each input's std. The forward commands at the four
        look-aheads are nearly collinear and the actual steer lags the
        command; without noise the net leans on small differences between
        them, which are exact on the data but run away in closed loop. With
        max_offset_m = 0.05, more noise (0.2 to 2.0) gave faster closed-loop
        laps with about the same tracking error up to 1.0 and a little more
        beyond; 1.0 is the default.
      eval_every, log_every, steps_per_call: training harness settings.
    """

    steer_weight: float = 0.3
    model: RCPModelConfig = RCPModelConfig()
    batch_size: int = 256
    steps: int = 1500
    lr: float = 3e-3
    weight_decay: float = 1e-4
    warmup_steps: int = 50
    clip_norm: float = 1.0
    seed: int = 0
    val_fraction: float = 0.1
    max_offset_m: float | None = 0.05
    follow_only: bool = True
    solo_radius_m: float = 60.0
    input_noise: float = 1.0
    drop_saturated: bool = True
    eval_every: int = 500
    log_every: int = 100
    steps_per_call: int = 10

    def __post_init__(self):
        number("RCPConfig.steer_weight (lambda)", self.steer_weight, 0.0, 1.0)
        for name in ("batch_size", "steps", "steps_per_call", "log_every"):
            integer(f"RCPConfig.{name}", getattr(self, name))
        number("RCPConfig.val_fraction", self.val_fraction, 0.0, 1.0, high_open=True)
        number("RCPConfig.max_offset_m", self.max_offset_m, 0, low_open=True, none=True, what="positive or None")
        number("RCPConfig.input_noise", self.input_noise, 0)
        number("RCPConfig.solo_radius_m", self.solo_radius_m, 0)


@struct.dataclass
class RCPSamples:
    """Training samples (host NumPy or device arrays, leading axis N).

    Attributes:
      inputs: (N, 8) :data:`~jaxrace.data.features.RCP_INPUTS`.
      forward: (N, 2) forward command at 10 m: steer rad, accel m/s^2.
      expert: (N, 2) expert command: steer rad, accel m/s^2.
      accel_weight: (N,) weight of the sample in the accel term (0 where the
        forward controller's accel is beyond the engine: see ``drop_saturated``),
        or None for 1 everywhere.
    """

    inputs: jnp.ndarray
    forward: jnp.ndarray
    expert: jnp.ndarray
    accel_weight: jnp.ndarray | None = None

    def __len__(self) -> int:
        return int(np.shape(self.inputs)[0])


# ---------------------------------------------------------------------------
# Loss.


def rcp_loss(model: ResidualMLP, inputs, forward, expert, steer_weight, weight=None, accel_weight=None):
    """The normalised weighted squared error of ``F + residual`` against the expert.

    Args:
      model: the residual network (its ``out_scale`` normalises the targets).
      inputs: (B, 8); forward, expert: (B, 2).
      steer_weight: lambda.
      weight: optional (B,) sample weights.
      accel_weight: optional (B,) extra weights of the accel term.

    Returns:
      ``(loss, aux)`` with aux ``steer_mse`` and ``accel_mse`` (normalised).
    """
    pred = model.normalized(inputs)
    err = pred - (expert - forward) / model.out_scale[...]
    e2 = err * err
    w = jnp.ones(e2.shape[:1], e2.dtype) if weight is None else weight
    denom = jnp.maximum(jnp.sum(w), 1.0)
    steer = jnp.sum(w * e2[:, 0]) / denom
    wa = w if accel_weight is None else w * accel_weight
    accel = jnp.sum(wa * e2[:, 1]) / jnp.maximum(jnp.sum(wa), 1.0)
    return steer_weight * steer + (1.0 - steer_weight) * accel, {"steer_mse": steer, "accel_mse": accel}


# ---------------------------------------------------------------------------
# Samples.


def _fwd_raceline_fn(track):
    ref = raceline_reference(track)
    fcfg = ForwardConfig()
    veh = av21()
    ctrl = make_forward_controller(veh, fcfg)

    @jax.jit
    def fn(state, s, ey, epsi):
        def one(car, s_, ey_, epsi_):
            _, fwd = rcp_inputs(ctrl, fcfg, veh, track, ref, car, s_, ey_, epsi_)
            return fwd[0], gain_at(ctrl.schedule, car.vx)[0]
        return jax.vmap(one)(state, s, ey, epsi)

    return fn


def race_samples(track, rec: dict, config: RCPConfig, fwd_fn=None) -> tuple[RCPSamples, dict]:
    """The kept samples of one race's records (``Dataset.race(k)``) and counts.

    Returns:
      (RCPSamples as host arrays, {"active": n, "kept": n}).
    """
    fwd_fn = _fwd_raceline_fn(track) if fwd_fn is None else fwd_fn
    active = np.asarray(rec["active"]) != 0
    # Every (t, car) pair, masked below: one shape per race size, so one compilation.
    t, c = (a.reshape(-1) for a in np.indices(active.shape))
    ra = Fe.race_arrays(rec, rcp=True)
    _, feats = Fe.batch_features(Fe.FeatureConfig(), track, ra, t, c, kind="rcp")
    keep = active[t, c].copy()
    if config.max_offset_m is not None:
        car = CarState(*(jnp.asarray(np.asarray(rec[f], np.float32)[t, c]) for f in _STATE_FIELDS))
        f32 = lambda n: jnp.asarray(np.asarray(rec[n], np.float32)[t, c])  # noqa: E731
        fwd0, k_ey = fwd_fn(car, f32("s"), f32("ey"), f32("epsi"))
        logged = np.asarray(feats.forward[:, 0])
        offset = (logged - np.asarray(fwd0)) / np.maximum(np.asarray(k_ey), 1e-6)
        keep &= np.abs(offset) <= config.max_offset_m
    if config.follow_only and "tactic" in rec:
        keep &= np.asarray(rec["tactic"])[t, c] == FOLLOW
    accel_weight = np.ones(t.shape, np.float32)
    if config.drop_saturated:
        vx = np.asarray(rec["vx"], np.float32)[t, c]
        limit = np.asarray(drive_force_limit(av21(), jnp.asarray(vx))) / float(av21().mass)
        accel_weight = (np.asarray(feats.forward[:, 1]) <= limit).astype(np.float32)
    if config.solo_radius_m > 0:
        solo = Fe.solo_mask({"x": rec["x"], "y": rec["y"], "active": rec["active"]}, config.solo_radius_m)
        keep &= solo[t, c]
    keep &= np.all(np.isfinite(np.asarray(feats.inputs)), axis=1)
    out = RCPSamples(inputs=np.asarray(feats.inputs)[keep], forward=np.asarray(feats.forward)[keep],
                     expert=np.asarray(feats.expert)[keep], accel_weight=accel_weight[keep])
    return out, {"active": int(active.sum()), "kept": int(keep.sum())}


def dataset_samples(dataset: Dataset, race_ids, config: RCPConfig) -> tuple[RCPSamples, dict]:
    """:func:`race_samples` over ``race_ids``, concatenated; each race on its own shard's track."""
    ids = np.asarray(race_ids, np.int64).reshape(-1)
    if ids.size == 0:
        raise JaxraceError("no races to take RCP samples from")
    # Every race of a shard shares its track; one track and forward function per distinct track.
    tracks: list[tuple[dict, Any, Any]] = []  # (shared geometry, Track, forward function)
    of_shard: dict[int, int] = {}
    parts, counts = [], {"active": 0, "kept": 0}
    for k in np.sort(ids):
        shard = dataset.locate(int(k))[0]
        if shard not in of_shard:
            shared = dataset.track(int(k))
            same = [i for i, (other, _, _) in enumerate(tracks) if Fe.same_track(other, shared)]
            if not same:
                track = Fe.track_from_shared(shared)
                tracks.append((shared, track, _fwd_raceline_fn(track)))
            of_shard[shard] = same[0] if same else len(tracks) - 1
        _, track, fwd_fn = tracks[of_shard[shard]]
        smp, n = race_samples(track, dataset.race(int(k)), config, fwd_fn)
        parts.append(smp)
        counts = {key: counts[key] + n[key] for key in counts}
    cat = lambda name: np.concatenate([getattr(p, name) for p in parts]).astype(np.float32)  # noqa: E731
    return RCPSamples(inputs=cat("inputs"), forward=cat("forward"), expert=cat("expert"),
                      accel_weight=cat("accel_weight")), counts


def sample_batches(samples: RCPSamples, batch_size: int, seed: int):
    """``fit``'s ``batches(start_step)``: epoch e is ``default_rng((seed, e)).permutation``."""
    n = len(samples)
    aw = np.ones(n, np.float32) if samples.accel_weight is None else np.asarray(samples.accel_weight, np.float32)
    per_epoch = n // batch_size
    if per_epoch < 1:
        raise JaxraceError(f"{n} RCP samples make no full batch of {batch_size}")

    def batches(start_step: int):
        epoch, i = divmod(int(start_step), per_epoch)
        while True:
            order = np.random.default_rng((seed, epoch)).permutation(n)
            for j in range(i, per_epoch):
                idx = order[j * batch_size:(j + 1) * batch_size]
                yield RCPSamples(inputs=samples.inputs[idx], forward=samples.forward[idx],
                                 expert=samples.expert[idx], accel_weight=aw[idx])
            epoch, i = epoch + 1, 0

    return batches


# ---------------------------------------------------------------------------
# Training.


def normalize_model(model: ResidualMLP, samples: RCPSamples) -> None:
    """Sets the model's statistics from ``samples`` (input mean/std, target std)."""
    x = np.asarray(samples.inputs, np.float64)
    tgt = np.asarray(samples.expert, np.float64) - np.asarray(samples.forward, np.float64)
    aw = np.ones(len(samples)) if samples.accel_weight is None else np.asarray(samples.accel_weight, np.float64)
    rms_steer = np.sqrt(np.mean(tgt[:, 0] ** 2))
    rms_accel = np.sqrt(np.sum(aw * tgt[:, 1] ** 2) / max(np.sum(aw), 1.0))
    model.set_normalization(x.mean(0), x.std(0), np.asarray([rms_steer, rms_accel]))


def make_loss_fn(graphdef, stats, steer_weight: float, input_noise: float = 0.0):
    """``loss_fn(params, batch, key)`` for :func:`jaxrace.learn.trainer.fit`.

    ``input_noise`` > 0 perturbs the inputs by ``input_noise * in_std * N(0, 1)``
    drawn from ``key`` (None: no noise, as for evaluation).
    """

    def loss_fn(params, batch: RCPSamples, key):
        model = nnx.merge(graphdef, params, stats)
        x = batch.inputs
        if input_noise > 0 and key is not None:
            x = x + input_noise * model.in_std[...] * jax.random.normal(key, x.shape, x.dtype)
        return rcp_loss(model, x, batch.forward, batch.expert, steer_weight, accel_weight=batch.accel_weight)

    return loss_fn


def train_rcp(train: RCPSamples, run_dir: str, config: RCPConfig = RCPConfig(), *, val: RCPSamples | None = None,
              progress: bool = True, mesh=None) -> tuple[ResidualMLP, T.FitResult]:
    """Trains a residual on samples; resumes ``run_dir``; writes ``run_dir/policy``.

    Args:
      mesh: the devices of the data-parallel run (default every device of
        the job): each batch is split over them (under ``jax.distributed``
        every process holds the samples and takes its rows of each batch),
        the validation samples are on every device. Process 0 writes.

    Returns:
      (the trained model, the harness's FitResult).
    """
    mesh = batch_mesh() if mesh is None else mesh
    check_divisible(config.batch_size, mesh, "--batch (RCPConfig.batch_size)")
    model = make_rcp_model(config.model, config.seed)
    normalize_model(model, train)
    graphdef, params, stats = split_model(model)
    loss_fn = make_loss_fn(graphdef, stats, config.steer_weight, config.input_noise)
    eval_fn = None
    if val is not None and len(val) > 0:
        vdev = replicate(jax.tree.map(np.asarray, val), mesh)
        val_loss = jax.jit(lambda p, v: loss_fn(p, v, None))

        def eval_fn(p):
            loss, aux = jax.device_get(local_copy(val_loss(p, vdev)))
            return {"loss": float(loss), **{k: float(v) for k, v in aux.items()}}

    optim = T.OptimConfig(lr=config.lr, weight_decay=config.weight_decay, warmup_steps=config.warmup_steps,
                          clip_norm=config.clip_norm)
    fit_cfg = T.FitConfig(steps=config.steps, seed=config.seed, optim=optim, eval_every=config.eval_every,
                          log_every=config.log_every, steps_per_call=config.steps_per_call, progress=progress)
    run_cfg = {"rcp": config, "num_train": len(train), "norm": {
        "in_mean": np.asarray(stats["in_mean"][...]).round(6).tolist(),
        "out_scale": np.asarray(stats["out_scale"][...]).round(6).tolist()}}
    result = T.fit(run_dir, params, loss_fn, sample_batches(train, config.batch_size, config.seed),
                   config=fit_cfg, eval_fn=eval_fn, run_config=run_cfg, mesh=mesh)
    model = nnx.merge(graphdef, result.params, stats)
    if jax.process_index() == 0:
        save_policy(os.path.join(run_dir, "policy"), Policy(model=model), {"trained": "supervised"})
    return model, result


def train_rcp_on_dataset(dataset_dir: str, run_dir: str, config: RCPConfig = RCPConfig(), *,
                         progress: bool = True, log=print, mesh=None) -> tuple[ResidualMLP, T.FitResult]:
    """Splits a dataset folder by race, selects samples and trains (see :func:`train_rcp`)."""
    ds = Dataset(dataset_dir)
    if config.val_fraction > 0 and len(ds) > 1:
        train_ids, val_ids = split(ds, config.val_fraction, config.seed)
    else:
        train_ids, val_ids = np.arange(len(ds)), np.zeros(0, np.int64)
    train, counts = dataset_samples(ds, train_ids, config)
    val = dataset_samples(ds, val_ids, config)[0] if len(val_ids) else None
    log(f"rcp samples: {counts['kept']} of {counts['active']} active car-steps kept "
        f"(lane within {config.max_offset_m} m of the race line, follow={config.follow_only}, "
        f"solo radius {config.solo_radius_m} m); val {0 if val is None else len(val)}")
    if len(train) < config.batch_size:
        raise JaxraceError(f"{dataset_dir}: only {len(train)} RCP training samples pass the selection, "
                           f"fewer than a batch of {config.batch_size}; generate more data")
    return train_rcp(train, run_dir, config, val=val, progress=progress, mesh=mesh)


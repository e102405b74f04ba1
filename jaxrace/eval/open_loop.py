"""Open-loop trajectory metrics of any :class:`~jaxrace.models.planner.Planner`.

For every horizon h (H_h future points of the feature configuration), over
the evaluation samples i with weights w_i (0 for padding), planned points
p_in and demonstrated points d_in (ego frame, metres):

    RMSE_h = sqrt( sum_i w_i sum_{n <= H_h} |p_in - d_in|^2 / (H_h sum_i w_i) )
    ADE_h  = sum_i w_i (1 / H_h) sum_{n <= H_h} |p_in - d_in| / sum_i w_i
    FDE_h  = sum_i w_i |p_iH_h - d_iH_h| / sum_i w_i
    NLL_h  = -sum_i w_i log q(d_i1..H_h) / (H_h sum_i w_i)   (nats per 2-D point, metres)

NLL uses the planner's ``log_prob`` (already per point); a planner without a
density gets NaN. A planner with ``plan_and_log_prob(features)`` (the TPP)
answers both at once. Metric names are ``f"{metric}_{h:g}s"``, e.g. ``rmse_1.5s``.

The samples of a batch are split over the local devices (as the simulator
splits races, :mod:`jaxrace.race.devices`: ``jax.shard_map`` over a 1-D
mesh, as many devices as divide the batch), each device planning its
block; every planner treats samples independently (the TPP's random starts
are shared by all samples), so the metrics are those of one device up to
float rounding.

:func:`evaluate_run` makes the table of a TPP training run (the TPP beside
a constant-velocity extrapolation on the run's validation scenes).
"""

from __future__ import annotations

import json
import math
import os
from typing import Any, Callable, Iterable, Mapping

import jax
import jax.numpy as jnp
import numpy as np

from jaxrace.data.features import TPPFeatures
from jaxrace.data.loader import Loader
from jaxrace.data.store import Dataset, split
from jaxrace.errors import JaxraceError
from jaxrace.learn.tpp import TPPConfig, load_model
from jaxrace.models.planner import ConstantVelocity, Planner
from jaxrace.models.tpp import TPP, TPPPlanner
from jaxrace.progress import bar as progress_bar
from jaxrace.race.devices import over_devices, put_races, split_devices

METRICS = ("rmse", "nll", "ade", "fde")


def metric_name(metric: str, horizon_s: float) -> str:
    return f"{metric}_{horizon_s:g}s"


def path_errors(plan, future, horizon_points: tuple[int, ...]):
    """Per-sample errors of planned paths.

    Args:
      plan, future: (B, H, 2) planned and demonstrated points, metres.
      horizon_points: H_h per horizon.

    Returns:
      (mean squared distance, mean distance, final distance), each (B, num_horizons).
    """
    if plan.shape != future.shape:
        raise JaxraceError(f"planned paths {tuple(plan.shape)} and demonstrations {tuple(future.shape)} "
                           "differ in shape")
    d2 = jnp.sum((plan - future) ** 2, axis=-1)
    d = jnp.sqrt(d2)
    msd = jnp.stack([jnp.mean(d2[:, :n], axis=-1) for n in horizon_points], -1)
    ade = jnp.stack([jnp.mean(d[:, :n], axis=-1) for n in horizon_points], -1)
    fde = jnp.stack([d[:, n - 1] for n in horizon_points], -1)
    return msd, ade, fde


def _unpack(item) -> tuple[TPPFeatures, np.ndarray]:
    if isinstance(item, TPPFeatures):
        return item, np.ones(item.future.shape[0], np.float32)
    f = getattr(item, "tpp", None)
    if f is None:
        raise JaxraceError(f"evaluation batches must be TPPFeatures or loader batches with TPP features, "
                           f"got {type(item).__name__}")
    return f, np.asarray(item.weight, np.float32)


def _answer(planner: Planner):
    """``features -> (plans, log_prob or None)`` of a planner (one encoder pass where it has one)."""
    if hasattr(planner, "plan_and_log_prob"):
        return planner.plan_and_log_prob
    return lambda f: (planner.plan(f), planner.log_prob(f))


def evaluate(planner: Planner, batches: Iterable[Any], max_batches: int | None = None,
             devices=None) -> dict[str, float]:
    """Open-loop metrics of ``planner`` over ``batches``.

    Args:
      planner: a :class:`Planner`.
      batches: TPPFeatures batches, or :class:`~jaxrace.data.loader.Batch`
        objects (their ``weight`` masks padding).
      max_batches: stop after this many (None: all).
      devices: the devices to split each batch over (default the local
        devices; as many of them as divide the batch size).

    Returns:
      {"rmse_1s": ..., "nll_1s": ..., "ade_1s": ..., "fde_1s": ..., ...,
      "samples": N} over all horizons of the planner's feature configuration.
    """
    cfg = planner.feature_config
    hp = cfg.horizon_points
    nh = len(hp)
    sums = {m: np.zeros(nh) for m in METRICS}
    total, has_density = 0.0, True
    answer, split = _answer(planner), {}  # (batch size -> the split call and its devices)
    for k, item in enumerate(batches):
        if max_batches is not None and k >= max_batches:
            break
        f, w = _unpack(item)
        if f.future.shape[1:] != (cfg.num_future, 2):
            raise JaxraceError(f"features have {f.future.shape[1]} future points, the planner "
                               f"expects {cfg.num_future}")
        size = int(f.future.shape[0])
        if size not in split:
            use = split_devices(size, devices)
            split[size] = (jax.jit(over_devices(answer, (0,), 0, use)), use) if len(use) > 1 else (answer, None)
        call, use = split[size]
        plan, lp = call(f if use is None else put_races(f, 0, use))
        msd, ade, fde = jax.device_get(path_errors(plan, f.future, hp))
        if lp is None:
            has_density = False
        else:
            sums["nll"] += -np.einsum("b,bh->h", w, np.asarray(lp, np.float64))
        sums["rmse"] += np.einsum("b,bh->h", w, msd)
        sums["ade"] += np.einsum("b,bh->h", w, ade)
        sums["fde"] += np.einsum("b,bh->h", w, fde)
        total += float(w.sum())
    if total == 0:
        raise JaxraceError("no evaluation samples (empty batches or all weights 0)")
    out: dict[str, float] = {}
    for j, h in enumerate(cfg.horizons_s):
        out[metric_name("rmse", h)] = math.sqrt(sums["rmse"][j] / total)
        out[metric_name("nll", h)] = sums["nll"][j] / total if has_density else float("nan")
        out[metric_name("ade", h)] = sums["ade"][j] / total
        out[metric_name("fde", h)] = sums["fde"][j] / total
    out["samples"] = int(round(total))
    return out


def open_loop_table(planners: Mapping[str, Planner], scenes: Mapping[str, Callable[[], Iterable[Any]]],
                    max_batches: int | None = None, progress: bool = False) -> list[dict]:
    """Metrics of every planner on every scene.

    Args:
      planners: name -> planner.
      scenes: scene name -> a function returning that scene's batches
        (called once per planner so every planner sees the same samples).
      max_batches: per scene and planner.
      progress: a progress bar over the (scene, planner) pairs (:mod:`jaxrace.progress`).

    Returns:
      One row per (scene, planner): {"scene", "model", metrics...}.
    """
    rows = []
    with progress_bar(len(scenes) * len(planners), "evaluating", enabled=progress, unit="model") as bar:
        for scene, make in scenes.items():
            for name, planner in planners.items():
                bar.set_postfix_str(f"{scene}: {name}", refresh=False)
                rows.append({"scene": scene, "model": name, **evaluate(planner, make(), max_batches)})
                bar.update(1)
    return rows


def format_table(rows: list[dict], horizons_s: tuple[float, ...], metrics: tuple[str, ...] = METRICS) -> str:
    """A Markdown table: one line per (metric, horizon, scene), one column per model."""
    models = list(dict.fromkeys(r["model"] for r in rows))
    scenes = list(dict.fromkeys(r["scene"] for r in rows))
    by = {(r["scene"], r["model"]): r for r in rows}
    lines = ["| metric | horizon (s) | scene | " + " | ".join(models) + " |",
             "|---|---|---|" + "---|" * len(models)]
    for m in metrics:
        for h in horizons_s:
            for s in scenes:
                vals = []
                for mod in models:
                    v = by.get((s, mod), {}).get(metric_name(m, h), float("nan"))
                    vals.append("-" if not math.isfinite(v) else f"{v:.3f}")
                lines.append(f"| {m.upper()} | {h:g} | {s} | " + " | ".join(vals) + " |")
    n = {s: by.get((s, models[0]), {}).get("samples", 0) for s in scenes}
    lines.append("")
    lines.append("samples: " + ", ".join(f"{s} {n[s]}" for s in scenes))
    return "\n".join(lines)


# ---------------------------------------------------------------------------
# The open-loop table of a TPP training run (jaxrace.learn.tpp.train).

EVAL_SCENES = ("solo", "four_player")
EVAL_JSON, EVAL_MD = "eval.json", "eval.md"


def scene_loaders(ds: Dataset, race_ids, cfg: TPPConfig) -> dict[str, Loader]:
    """Validation loaders of the evaluation scenes that have samples (no dropout, padded last batch)."""
    out = {}
    for scene in EVAL_SCENES:
        try:
            out[scene] = Loader(ds, race_ids, cfg.features, batch_size=cfg.eval_batch_size, seed=cfg.seed,
                                kind="tpp", shuffle=True, dropout=False, scene=scene, drop_last=False)
        except JaxraceError as e:
            if "no valid samples" not in str(e):
                raise
    return out


def evaluate_tpp(model: TPP, ds: Dataset, train_ids, val_ids, cfg: TPPConfig, log=print
                 ) -> tuple[list[dict], str]:
    """Open-loop rows of the TPP and the constant-velocity baseline on the validation scenes."""
    fit_loader = Loader(ds, train_ids, cfg.features, batch_size=cfg.eval_batch_size, seed=cfg.seed, kind="tpp",
                        dropout=False)
    batches = [b for _, b in zip(range(cfg.standardization_batches), fit_loader.epoch(0))]
    cv = ConstantVelocity(cfg.features).fit([b.tpp for b in batches], [b.weight for b in batches])
    loaders = scene_loaders(ds, val_ids, cfg)
    if not loaders:
        raise JaxraceError(f"the validation races hold no {' or '.join(EVAL_SCENES)} scene")
    planners = {"tpp": TPPPlanner(model), "const_vel": cv}
    scenes = {s: (lambda ld=ld: ld.epoch(0)) for s, ld in loaders.items()}
    rows = open_loop_table(planners, scenes, max_batches=cfg.eval_batches or None)
    table = format_table(rows, cfg.features.horizons_s)
    log(table)
    return rows, table


def evaluate_run(data_dir: str, run_dir: str, *, log=print) -> tuple[list[dict], str]:
    """The open-loop table of a TPP run folder, written beside it.

    RMSE / NLL / ADE / FDE at every horizon on the solo and four-player
    validation scenes of the run's own race split, for the TPP and for a
    constant-velocity extrapolation whose per-point spread is fitted on the
    training samples; the rows go to ``run_dir/eval.json`` and the Markdown
    table to ``run_dir/eval.md``.

    Args:
      data_dir: the dataset folder the run was trained on.
      run_dir: the run folder (:func:`jaxrace.learn.tpp.train`).
      log: called with the Markdown table.

    Returns:
      (rows, table).
    """
    model, cfg = load_model(run_dir)
    ds = Dataset(data_dir)
    train_ids, val_ids = split(ds, cfg.val_fraction, cfg.split_seed)
    rows, table = evaluate_tpp(model, ds, train_ids, val_ids, cfg, log=log)
    with open(os.path.join(run_dir, EVAL_JSON), "w") as f:
        json.dump(rows, f, indent=2)
    with open(os.path.join(run_dir, EVAL_MD), "w") as f:
        f.write(table + "\n")
    return rows, table

"""The original study's three tables, regenerated from a dataset and trained models.

* Table I: open-loop RMSE and NLL at 1.0 and 1.5 s on the solo and the
  four-player validation scenes for BC, MTP, CSP, DIRL, the TPP (and a
  constant-velocity extrapolation as a floor), all trained on the same
  dataset, the same split and the same features.
* Table II: the RCP table (:mod:`jaxrace.eval.rcp_eval`): tracking error and
  lap time of the forward controller alone and with the learned parts.
* Table III: the TPP ablation: ego past sampled every 0.01 / 0.02 / 0.05 s,
  with and without the race line input, RMSE at 0.5 and 1.0 s on all
  validation samples (each variant trained with horizons 0.5 and 1.0 s).

:func:`make_tables` works in a folder and makes what is missing::

    work/
      data/                    the dataset (jaxrace generate), unless given
      tpp/                     TPP run (jaxrace.learn.tpp)
      baselines/<name>/        baseline runs (jaxrace.learn.baselines)
      ablation/<variant>/      TPP runs of Table III
      rcp/                     Table II's work folder
      tables.json, tables.md   the result, with the dataset and checkpoint identities

A step whose output exists is skipped (each training resumes where it
stopped), so a second call only re-evaluates. Presets: ``cpu`` (reduced
widths and steps, sized for a CPU) and ``full`` (the paper's model sizes;
for a GPU).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import time
from typing import Callable

from jaxrace.config import integer, number, one_of
from jaxrace.control.laps import LapConfig
from jaxrace.data.features import FeatureConfig
from jaxrace.data.generate import GenerateConfig, generate
from jaxrace.data.loader import Loader
from jaxrace.data.store import Dataset, split
from jaxrace.errors import JaxraceError
from jaxrace.eval.open_loop import evaluate, open_loop_table
from jaxrace.eval.rcp_eval import TableConfig, rcp_table
from jaxrace.eval.rcp_eval import to_markdown as rcp_md
from jaxrace.learn import baselines as LB
from jaxrace.learn import tpp as L
from jaxrace.learn.trainer import read_metrics
from jaxrace.models.planner import ConstantVelocity
from jaxrace.models.registry import jit_planner
from jaxrace.models.tpp import TPPPlanner
from jaxrace.paths import atomic_file, made_folder, output_folder

BASELINES = ("bc", "mtp", "csp", "dirl")
TABLE1_MODELS = BASELINES + ("tpp", "const_vel")
ABLATION_INTERVALS_S = (0.01, 0.02, 0.05)
ABLATION_HORIZONS_S = (0.5, 1.0)
PRESETS = ("cpu", "full")


@dataclasses.dataclass(frozen=True)
class TablesConfig:
    """Scale of :func:`make_tables`.

    Attributes:
      preset: ``cpu`` or ``full`` (model sizes and default steps).
      hours: car-hours generated when no dataset is given.
      track: track of the generated dataset and of Table II.
      seed: data, initialisation and sample order.
      tpp_steps, baseline_steps, ablation_steps: optimiser steps (0: the
        preset's).
      eval_batches: open-loop evaluation batches per scene and model (0: all).
      tables: which tables to make, a subset of (1, 2, 3).
      rcp_laps: evaluation laps per controller and reference in Table II.
    """

    preset: str = "cpu"
    hours: float = 2.0
    track: str = "lvms"
    seed: int = 0
    tpp_steps: int = 0
    baseline_steps: int = 0
    ablation_steps: int = 0
    eval_batches: int = 8
    tables: tuple[int, ...] = (1, 2, 3)
    rcp_laps: int = 8

    def __post_init__(self):
        one_of("preset", self.preset, PRESETS, what=f"one of {PRESETS}")
        number("hours", self.hours, 0, low_open=True, what="a positive number")
        for name in ("tpp_steps", "baseline_steps", "ablation_steps", "eval_batches", "seed"):
            integer(name, getattr(self, name), 0)
        bad = [t for t in self.tables if t not in (1, 2, 3)]
        if bad or not self.tables:
            raise JaxraceError(f"tables must be a non-empty subset of (1, 2, 3), got {self.tables!r}")
        integer("rcp_laps", self.rcp_laps)


# ---------------------------------------------------------------------------
# Identities.


def _sha256_file(path: str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def dataset_identity(data_dir: str) -> dict:
    """Folder, manifest sha256, races and car-hours of a dataset."""
    ds = Dataset(data_dir)
    path = os.path.join(data_dir, "manifest.json")
    totals = ds.manifest.get("totals", {})
    return {"folder": os.path.abspath(data_dir), "manifest_sha256": _sha256_file(path), "races": len(ds),
            "samples": totals.get("samples"), "car_hours": totals.get("car_hours")}


def checkpoint_identity(run_dir: str) -> dict:
    """Folder, config sha256 and final step of a training run folder."""
    out = {"folder": os.path.abspath(run_dir)}
    cfg = os.path.join(run_dir, "config.json")
    if os.path.exists(cfg):
        out["config_sha256"] = _sha256_file(cfg)
    metrics = os.path.join(run_dir, "metrics.jsonl")
    if os.path.exists(metrics):
        with open(metrics) as f:
            steps = [json.loads(ln).get("step", 0) for ln in f if ln.strip()]
        out["step"] = max(steps) if steps else 0
    return out


# ---------------------------------------------------------------------------
# The pieces.


def _tpp_config(cfg: TablesConfig, features: FeatureConfig | None = None, steps: int = 0):
    base = L.cpu_recipe() if cfg.preset == "cpu" else L.full_recipe()
    changes = {"seed": cfg.seed}
    if features is not None:
        changes["features"] = features
    if steps:
        changes["steps"] = steps
    return dataclasses.replace(base, **changes)


def _plan_config(cfg: TablesConfig):
    """The most-likely-path search of the tables: the preset's, also for models trained with another."""
    return _tpp_config(cfg).model.plan


def _baseline_config(cfg: TablesConfig, name: str, features: FeatureConfig):
    if cfg.preset == "cpu":
        bc = LB.small_config(name, features=features, seed=cfg.seed)
    else:
        bc = LB.TRAIN_CONFIGS[name](features=features, seed=cfg.seed)
    if cfg.baseline_steps:
        bc = dataclasses.replace(bc, steps=cfg.baseline_steps, eval_every=min(bc.eval_every, cfg.baseline_steps))
    return bc


def ensure_dataset(work_dir: str, cfg: TablesConfig, data_dir: str | None, *, progress: bool, log) -> str:
    """``data_dir`` if given (validated), else ``work/data`` (generated once)."""
    if data_dir is not None:
        Dataset(data_dir)  # validates: a clear error for a bad folder
        return data_dir
    data_dir = os.path.join(work_dir, "data")
    if os.path.exists(os.path.join(data_dir, "manifest.json")):
        return data_dir
    log(f"generating {cfg.hours:g} car-hours on {cfg.track} into {data_dir}")
    generate(data_dir, GenerateConfig(hours=cfg.hours, track=cfg.track, seed=cfg.seed), progress=progress, log=log)
    return data_dir


def _eval_scenes(ds, val_ids, features: FeatureConfig, batch_size: int, seed: int, scenes=("solo", "four_player")):
    out = {}
    for scene in scenes:
        try:
            ld = Loader(ds, val_ids, features, batch_size=batch_size, seed=seed, kind="tpp", shuffle=True,
                        dropout=False, scene=scene, drop_last=False)
        except JaxraceError as e:
            if "no valid sample" not in str(e):
                raise
            continue
        out[scene or "all"] = (lambda ld=ld: ld.epoch(0))
    return out


def table1(data_dir: str, work_dir: str, cfg: TablesConfig, *, progress: bool = True, log=print) -> tuple[list, dict]:
    """Rows of Table I (one per scene and model) and the checkpoint identities."""
    tcfg = _tpp_config(cfg, steps=cfg.tpp_steps)
    tpp_dir = os.path.join(work_dir, "tpp")
    if not os.path.isdir(os.path.join(tpp_dir, "model")):
        log(f"Table I: training the TPP ({tcfg.steps} steps) in {tpp_dir}")
        L.train(data_dir, tpp_dir, tcfg, progress=progress)
    model, tcfg = L.load_model(tpp_dir)
    planners = {"tpp": TPPPlanner(model, _plan_config(cfg))}
    ids = {"tpp": checkpoint_identity(tpp_dir)}
    for name in BASELINES:
        out = os.path.join(work_dir, "baselines", name)
        if not os.path.isdir(os.path.join(out, LB.PLANNER_DIR)):
            bcfg = _baseline_config(cfg, name, tcfg.features)
            if bcfg.val_fraction != tcfg.val_fraction or bcfg.seed != tcfg.split_seed:
                raise JaxraceError(f"baseline {name} would split the races differently from the TPP")
            log(f"Table I: training {name} ({bcfg.steps} steps) in {out}")
            LB.train_baseline(name, data_dir, out, bcfg, progress=progress, log=log)
        _, m = LB.load_trained(out)
        planners[name] = jit_planner(m)
        ids[name] = checkpoint_identity(os.path.join(out, LB.RUN_DIR))
    ds = Dataset(data_dir)
    train_ids, val_ids = split(ds, tcfg.val_fraction, tcfg.split_seed)
    eval_features = dataclasses.replace(tcfg.features, motion_dropout=0.0)
    fit_scene = _eval_scenes(ds, train_ids, eval_features, tcfg.eval_batch_size, cfg.seed, scenes=(None,))["all"]
    fit_batches = [b for _, b in zip(range(8), fit_scene())]
    planners["const_vel"] = ConstantVelocity(eval_features).fit([b.tpp for b in fit_batches],
                                                                [b.weight for b in fit_batches])
    scenes = _eval_scenes(ds, val_ids, eval_features, tcfg.eval_batch_size, cfg.seed)
    if not scenes:
        raise JaxraceError(f"{data_dir}: the validation races hold no solo or four-player scene")
    log(f"Table I: evaluating {len(planners)} planners on {', '.join(scenes)}")
    ordered = {k: planners[k] for k in TABLE1_MODELS if k in planners}
    rows = open_loop_table(ordered, scenes, max_batches=cfg.eval_batches or None, progress=progress)
    return rows, ids


def ablation_variants() -> list[tuple[str, float, bool]]:
    """(name, past interval s, race line input) of Table III's six TPP runs."""
    return [(f"dt{dt:g}_{'raceline' if rl else 'noraceline'}", dt, rl)
            for rl in (True, False) for dt in ABLATION_INTERVALS_S]


def table3(data_dir: str, work_dir: str, cfg: TablesConfig, *, progress: bool = True, log=print) -> tuple[list, dict]:
    """Rows of Table III (one per variant) and the checkpoint identities."""
    ds = Dataset(data_dir)
    rows, ids = [], {}
    for name, dt, rl in ablation_variants():
        base = _tpp_config(cfg)
        features = dataclasses.replace(base.features, past_interval_s=dt, use_raceline=rl,
                                       horizons_s=ABLATION_HORIZONS_S)
        steps = cfg.ablation_steps or max(base.steps // 2, 1)
        run = os.path.join(work_dir, "ablation", name)
        if not os.path.isdir(os.path.join(run, "model")):
            log(f"Table III: training {name} ({steps} steps) in {run}")
            L.train(data_dir, run, _tpp_config(cfg, features=features, steps=steps), progress=progress)
        model, tcfg = L.load_model(run)
        _, val_ids = split(ds, tcfg.val_fraction, tcfg.split_seed)
        scene = _eval_scenes(ds, val_ids, dataclasses.replace(tcfg.features, motion_dropout=0.0),
                             tcfg.eval_batch_size, cfg.seed, scenes=(None,))["all"]
        m = evaluate(TPPPlanner(model, _plan_config(cfg)), scene(), max_batches=cfg.eval_batches or None)
        rows.append({"variant": name, "past_interval_s": dt, "raceline_input": rl, **m})
        ids[name] = checkpoint_identity(run)
    return rows, ids


def table2(work_dir: str, cfg: TablesConfig, *, checkpoints: dict | None = None, progress: bool = True,
           log=print) -> list[dict]:
    """Rows of Table II (:func:`jaxrace.eval.rcp_eval.rcp_table`)."""
    rc = TableConfig(seed=cfg.seed, laps=LapConfig(num_laps=cfg.rcp_laps, seed=cfg.seed))
    return rcp_table(cfg.track, os.path.join(work_dir, "rcp"), rc, checkpoints=checkpoints, progress=progress,
                     log=log)


# ---------------------------------------------------------------------------
# Formatting.


def training_runs(work_dir: str) -> dict[str, str]:
    """Table I's training run folders under ``work_dir`` that hold metrics: model name -> run folder."""
    runs = {"tpp": os.path.join(work_dir, "tpp")}
    runs.update({name: os.path.join(work_dir, "baselines", name, LB.RUN_DIR) for name in BASELINES})
    return {name: path for name, path in runs.items() if os.path.isfile(os.path.join(path, "metrics.jsonl"))}


def curve_row(model: str, records, **context) -> dict:
    """A results row of one training run from its metrics.jsonl records: the train loss and the
    validation metrics by step (``steps``, ``loss``, ``val_steps``, ``val`` {metric: values})."""
    def number(x):
        return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)

    train = [r for r in records if r.get("split", "train") == "train" and number(r.get("loss"))]
    val = [r for r in records if r.get("split") == "val"]
    metrics = sorted({k for r in val for k, v in r.items() if k not in ("step", "split") and number(v)})
    return {"model": model, **context, "steps": [int(r["step"]) for r in train],
            "loss": [float(r["loss"]) for r in train], "val_steps": [int(r["step"]) for r in val],
            "val": {k: [r[k] if number(r.get(k)) else None for r in val] for k in metrics},
            "final_step": int(train[-1]["step"]) if train else 0,
            "final_loss": float(train[-1]["loss"]) if train else None}


def training_curves(work_dir: str, preset: str) -> list[dict]:
    """One :func:`curve_row` per Table I training run under ``work_dir`` (for the results file and the figure)."""
    return [curve_row(name, read_metrics(path), preset=preset) for name, path in training_runs(work_dir).items()]


def _fmt(v) -> str:
    return "-" if not isinstance(v, (int, float)) or not math.isfinite(v) else f"{v:.2f}"


def table1_markdown(rows: list[dict]) -> str:
    """Table I as in the original: metric x horizon x scene rows, one column per model."""
    models = [m for m in TABLE1_MODELS if any(r["model"] == m for r in rows)]
    scenes = list(dict.fromkeys(r["scene"] for r in rows))
    by = {(r["scene"], r["model"]): r for r in rows}
    out = ["| metric | horizon (s) | scene | " + " | ".join(models) + " |", "|---|---|---|" + "---|" * len(models)]
    for metric, unit in (("rmse", "RMSE (m)"), ("nll", "NLL (nats/pt)")):
        for h in (1.0, 1.5):
            for s in scenes:
                vals = [_fmt(by.get((s, m), {}).get(f"{metric}_{h:g}s")) for m in models]
                out.append(f"| {unit} | {h:g} | {s} | " + " | ".join(vals) + " |")
    n = {s: by.get((s, models[0]), {}).get("samples", 0) for s in scenes} if models else {}
    out.append("")
    out.append("validation samples: " + ", ".join(f"{s} {n[s]}" for s in scenes))
    return "\n".join(out)


def table3_markdown(rows: list[dict]) -> str:
    """Table III as in the original: RMSE per horizon and race line input, one column per past interval."""
    out = ["| metric | horizon (s) | race line input | " + " | ".join(f"{dt:g} s" for dt in ABLATION_INTERVALS_S)
           + " |", "|---|---|---|" + "---|" * len(ABLATION_INTERVALS_S)]
    by = {(r["past_interval_s"], r["raceline_input"]): r for r in rows}
    for h in ABLATION_HORIZONS_S:
        for rl in (False, True):
            vals = [_fmt(by.get((dt, rl), {}).get(f"rmse_{h:g}s")) for dt in ABLATION_INTERVALS_S]
            out.append(f"| RMSE (m) | {h:g} | {'yes' if rl else 'no'} | " + " | ".join(vals) + " |")
    return "\n".join(out)


def to_markdown(result: dict) -> str:
    """All tables made, with their identities, as one Markdown document."""
    parts = [f"dataset: `{result['dataset']['folder']}` (manifest sha256 "
             f"{result['dataset']['manifest_sha256'][:12]}, {result['dataset']['races']} races), "
             f"preset {result['config']['preset']}"]
    if "table1" in result:
        parts += ["", "### Table I: trajectory planning, open loop", "", table1_markdown(result["table1"])]
    if "table2" in result:
        parts += ["", "### Table II: residual control policy, closed loop", "", rcp_md(result["table2"])]
    if "table3" in result:
        parts += ["", "### Table III: TPP input ablation", "", table3_markdown(result["table3"])]
    parts += ["", "checkpoints: " + ", ".join(f"{k} step {v.get('step', '?')} ({v['folder']})"
                                              for k, v in result.get("checkpoints", {}).items())]
    return "\n".join(parts)


def make_tables(work_dir: str, config: TablesConfig = TablesConfig(), *, data_dir: str | None = None,
                rcp_checkpoints: dict | None = None, progress: bool = True,
                log: Callable[..., None] = print) -> dict:
    """Make (or reuse) the data and models under ``work_dir`` and compute the tables.

    Returns:
      {"config", "dataset", "checkpoints", "table1"?, "table2"?, "table3"?,
      "seconds"}; also written to ``work/tables.json`` and ``work/tables.md``.
    """
    if not isinstance(config, TablesConfig):
        raise JaxraceError(f"config must be a TablesConfig, got {type(config).__name__}")
    t0 = time.perf_counter()
    output_folder(work_dir, "--work")
    if data_dir is not None and (1 in config.tables or 3 in config.tables):
        ensure_dataset(work_dir, config, data_dir, progress=progress, log=log)  # checked before anything is made
    with made_folder(work_dir):
        return _make_tables(work_dir, config, t0, data_dir, rcp_checkpoints, progress, log)


def _make_tables(work_dir: str, config: TablesConfig, t0: float, data_dir: str | None, rcp_checkpoints: dict | None,
                 progress: bool, log: Callable[..., None]) -> dict:
    """:func:`make_tables` once its inputs are checked and ``work_dir`` exists."""
    result: dict = {"config": dataclasses.asdict(config)}
    checkpoints: dict = {}
    if 1 in config.tables or 3 in config.tables:
        data_dir = ensure_dataset(work_dir, config, data_dir, progress=progress, log=log)
        result["dataset"] = dataset_identity(data_dir)
    else:
        result["dataset"] = {"folder": os.path.join(work_dir, "rcp", "data"), "manifest_sha256": "-" * 12,
                             "races": 0}
    if 1 in config.tables:
        result["table1"], ids = table1(data_dir, work_dir, config, progress=progress, log=log)
        checkpoints.update(ids)
    if 3 in config.tables:
        result["table3"], ids = table3(data_dir, work_dir, config, progress=progress, log=log)
        checkpoints.update({f"ablation/{k}": v for k, v in ids.items()})
    if 2 in config.tables:
        result["table2"] = table2(work_dir, config, checkpoints=rcp_checkpoints, progress=progress, log=log)
        rcp_data = os.path.join(work_dir, "rcp", "data")
        if 1 not in config.tables and 3 not in config.tables and os.path.exists(os.path.join(rcp_data, "manifest.json")):
            result["dataset"] = dataset_identity(rcp_data)
    result["checkpoints"] = checkpoints
    result["seconds"] = round(time.perf_counter() - t0, 1)
    for name, text in (("tables.json", json.dumps(result, indent=1, default=str)), ("tables.md", to_markdown(result))):
        with atomic_file(os.path.join(work_dir, name)) as tmp, open(tmp, "w") as f:
            f.write(text + "\n")
    return result

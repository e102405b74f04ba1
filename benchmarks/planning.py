"""Most-likely-path planning of the TPP: the lattice search against the multi-start ascent.

Both searches (:class:`~jaxrace.models.tpp.PlanConfig` ``method``) plan the
same validation scenes with the same trained TPP. Per method and batch size
one JSON line:

* ``latency_ms``: wall time of one planning call (encoders included) on
  ``batch`` scenes, the median over the timed calls, blocking on the result;
  ``cpu_ms`` the process CPU time of a call (all threads; a load-independent
  view of the cost on a shared machine), ``compile_s`` the compile, timed
  apart, and ``loadavg_1min`` the machine's load when the timing started;
* ``scenes_per_s`` = batch / latency;
* ``rmse_1s_m``, ``rmse_1p5s_m`` (one per horizon of the model's features):
  RMSE of the planned paths against the demonstrations over the first
  ``--scenes`` validation scenes, the same scenes for both methods
  (:func:`jaxrace.eval.open_loop.path_errors`), the same for every batch
  size of a method (a plan does not depend on the batch it is in);
  ``rmse_1s_vs_ascent`` on the lattice's rows: its RMSE at 1 s over the
  ascent's of the same run (the issue's bar: at most 1.05);
* ``mean_log_q``: mean log q of the chosen paths, nats per 2-D point in
  metres over the largest horizon (higher: a more likely path);
* ``feasible_frac``: the share of chosen paths inside the edges and the g-g
  envelope of :mod:`jaxrace.models.lattice`;

with the conditions: the model (``model_source`` "checkpoint" or "trained"
here, its folder, steps and config hash), the dataset, the scene selection,
the search settings and the device. ``--save`` appends the lines to
``benchmarks/results/planning.jsonl`` (:func:`jaxrace.results.save`).
Timings on a shared CPU drift with its load: compare the methods within one
run. A timed batch holds the first ``batch`` scenes of the validation pool
(``--scenes`` or the largest batch, whichever is more); the ascent, a few
hundred times slower, is timed at ``--ascent-batches`` only.

The model: ``--checkpoint DIR`` (a TPP run folder of
:func:`jaxrace.learn.tpp.train` or a registry planner folder) with
``--data DIR``, the dataset it was trained on (its validation races are
split off as in training). Without a checkpoint the program makes what is
missing under ``--work`` (as ``jaxrace evaluate tables`` does): a small
dataset (``--hours`` car-hours on lvms) and a TPP of the CPU recipe trained
for ``--train-steps`` steps; a second run reuses them.

Examples:
  python benchmarks/planning.py --save                       # trains a small TPP once, under --work
  python benchmarks/planning.py --scenes 200 --ascent-batches 1,200 --save
  python benchmarks/planning.py --checkpoint W/tpp --data W/data --save
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import statistics
import sys
import tempfile
import time

import jax
import numpy as np

from jaxrace._cache import enable_compilation_cache
from jaxrace.errors import JaxraceError
from jaxrace.models.tpp import METHODS, TPPPlanner
from jaxrace.results import Rows, add_save_option, run_program

BENCH = "planning"


def _horizon_key(metric: str, h: float) -> str:
    return f"{metric}_{h:g}s_m".replace(".", "p")


def ensure_model(args, log):
    """(model, dataset folder, (validation fraction, split seed), model identity): the checkpoint given,
    or the one trained under --work."""
    from jaxrace.eval.tables import checkpoint_identity
    from jaxrace.learn import tpp as L

    if args.checkpoint is not None:
        if args.data is None:
            raise JaxraceError("--checkpoint needs --data DIR, the dataset the TPP was trained on")
        split = (L.TPPConfig.val_fraction, L.TPPConfig.split_seed)
        if os.path.isfile(os.path.join(args.checkpoint, "config.json")):
            model, cfg = L.load_model(args.checkpoint)
            split = (cfg.val_fraction, cfg.split_seed)
        else:
            from jaxrace.models.registry import load_planner

            name, model = load_planner(args.checkpoint)
            if name != "tpp":
                raise JaxraceError(f"--checkpoint {args.checkpoint}: a {name} planner, not a TPP")
        return model, args.data, split, {"model_source": "checkpoint", **checkpoint_identity(args.checkpoint)}
    from jaxrace.data.generate import GenerateConfig, generate

    work = args.work
    data = args.data or os.path.join(work, "data")
    if not os.path.exists(os.path.join(data, "manifest.json")):
        log(f"generating {args.hours:g} car-hours on lvms into {data}")
        generate(data, GenerateConfig(hours=args.hours, track="lvms", seed=args.seed), progress=False, log=log)
    run = os.path.join(work, "tpp")
    if not os.path.isdir(os.path.join(run, "model")):
        cfg = dataclasses.replace(L.cpu_recipe(), steps=args.train_steps, seed=args.seed, eval_batches=1)
        log(f"training a TPP (CPU recipe, {cfg.steps} steps) in {run}")
        L.train(data, run, cfg, progress=False)
    model, cfg = L.load_model(run)
    return model, data, (cfg.val_fraction, cfg.split_seed), {"model_source": "trained", **checkpoint_identity(run)}


def validation_scenes(model, data_dir: str, split_args, num: int, scene: str | None, seed: int):
    """The first ``num`` shuffled validation samples (a TPPFeatures batch) of ``data_dir``, split as in training."""
    from jaxrace.data.loader import Loader
    from jaxrace.data.store import Dataset, split

    ds = Dataset(data_dir)
    _, val = split(ds, *split_args)
    features = dataclasses.replace(model.features, motion_dropout=0.0)
    loader = Loader(ds, val, features, batch_size=num, seed=seed, kind="tpp", shuffle=True, dropout=False,
                    scene=scene, drop_last=False)
    batch = next(iter(loader.epoch(0)))
    n = int(np.sum(np.asarray(batch.weight) > 0))
    if n < num:
        raise JaxraceError(f"{data_dir}: the validation races hold {n} {scene or 'valid'} samples, fewer than "
                           f"--scenes {num}")
    return batch.tpp


def quality(model, lattice: PlanConfig, features, paths, score) -> dict:
    """RMSE per horizon, mean log q (nats per point, metres) and the share of the chosen paths feasible by
    the margins of ``lattice`` (the same yardstick for both methods)."""
    from jaxrace.eval.open_loop import path_errors
    from jaxrace.models import lattice as Lt
    from jaxrace.vehicle.params import av21

    fc = model.features
    msd, _, _ = path_errors(paths, features.future, fc.horizon_points)
    out = {_horizon_key("rmse", h): float(np.sqrt(np.mean(np.asarray(msd[:, j]))))
           for j, h in enumerate(fc.horizons_s)}
    log_std = float(np.sum(np.log(np.asarray(model.target_std[...]))))
    out["mean_log_q"] = float(np.mean((np.asarray(score) - log_std) / fc.num_future))
    frame = Lt.track_frame(features, fc, Lt.num_stations(fc, lattice.max_speed_mps))
    ok, _ = Lt.feasible(frame, paths[:, None], features.speed, fc, lattice, av21())
    out["feasible_frac"] = float(np.mean(np.asarray(ok)))
    return out


def time_calls(fn, arg, repeats: int, budget_s: float) -> dict:
    """Compile ``fn`` for ``arg`` (timed apart), then call it up to ``repeats`` times, fewer when the calls
    would run past ``budget_s`` (at least one): wall and process CPU time per call, the last result."""
    t0 = time.perf_counter()
    compiled = jax.jit(fn).lower(arg).compile()
    compile_s = time.perf_counter() - t0
    wall, cpu, out = [], [], None
    start = time.perf_counter()
    while len(wall) < repeats and (not wall or time.perf_counter() - start + wall[-1] <= budget_s):
        t0, c0 = time.perf_counter(), time.process_time()
        out = jax.block_until_ready(compiled(arg))
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return {"compile_s": compile_s, "wall": wall, "cpu": cpu, "out": out}


def _int_list(flag: str, text: str, high: int | None = None) -> list[int]:
    try:
        out = sorted({int(b) for b in text.split(",") if b})
    except ValueError:
        raise JaxraceError(f"{flag} takes comma-separated integers, got {text!r}") from None
    if not out or out[0] < 1 or (high is not None and out[-1] > high):
        raise JaxraceError(f"{flag} takes integers >= 1{'' if high is None else f' and <= {high}'}, got {text!r}")
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", help="a TPP run folder or registry planner folder (needs --data)")
    p.add_argument("--data", help="the dataset folder of the checkpoint (or of the model trained here)")
    p.add_argument("--work", default=os.path.join(tempfile.gettempdir(), "jaxrace-planning"),
                   help="where the model is trained without --checkpoint (default %(default)s)")
    p.add_argument("--hours", type=float, default=0.5, help="car-hours of the dataset made here (default 0.5)")
    p.add_argument("--train-steps", type=int, default=300, help="steps of the TPP trained here (default 300)")
    p.add_argument("--methods", default="lattice,ascent", help="comma-separated (default lattice,ascent)")
    p.add_argument("--batches", default="1,1000", help="comma-separated batch sizes (default 1,1000)")
    p.add_argument("--ascent-batches", default=None,
                   help="batch sizes the ascent is timed at (default --batches); its RMSE is over --scenes")
    p.add_argument("--scenes", type=int, default=200,
                   help="validation scenes of the RMSE and the log q, both methods (default 200)")
    p.add_argument("--scene", choices=("all", "solo", "four_player"), default="all",
                   help="which validation samples (default all)")
    p.add_argument("--ascent-starts", type=int, default=None, help="parallel ascents per scene (default the model's)")
    p.add_argument("--ascent-steps", type=int, default=None, help="Adam steps of the ascent (default the model's)")
    p.add_argument("--refine-steps", type=int, default=None, help="lattice refinement steps (default the model's)")
    p.add_argument("--repeats", type=int, default=5, help="timed calls per measurement (default 5)")
    p.add_argument("--budget-s", type=float, default=30.0,
                   help="stop timing a measurement after this many seconds (at least one timed call)")
    p.add_argument("--seed", type=int, default=0)
    add_save_option(p, BENCH)
    args = p.parse_args(argv)
    results = Rows(BENCH, args.save)
    log = lambda *a: print(*a, file=sys.stderr, flush=True)  # noqa: E731
    rows = run(args, log)
    results.print(*rows, default=str)
    saved = results.save()
    if saved is not None:
        log(f"saved {saved}")
    return 0


def run(args, log) -> list[dict]:
    from jaxrace.eval.tables import dataset_identity

    methods = [m for m in args.methods.split(",") if m]
    bad = [m for m in methods if m not in METHODS]
    if bad or not methods:
        raise JaxraceError(f"--methods takes {', '.join(METHODS)}, got {args.methods!r}")
    if args.scenes < 1:
        raise JaxraceError(f"--scenes must be >= 1, got {args.scenes}")
    batches = {"lattice": _int_list("--batches", args.batches)}
    batches["ascent"] = (batches["lattice"] if args.ascent_batches is None
                         else _int_list("--ascent-batches", args.ascent_batches))
    enable_compilation_cache()
    model, data, split_args, identity = ensure_model(args, log)
    scene = None if args.scene == "all" else args.scene
    pool = max([args.scenes] + [b for m in methods for b in batches[m]])
    f_pool = validation_scenes(model, data, split_args, pool, scene, args.seed)
    f_all = jax.tree.map(lambda x: x[:args.scenes], f_pool)  # the scenes of the RMSE
    base = model.config.plan
    given = lambda **kw: {k: v for k, v in kw.items() if v is not None}  # noqa: E731
    configs = {
        "lattice": dataclasses.replace(base, method="lattice", **given(refine_steps=args.refine_steps)),
        "ascent": dataclasses.replace(base, method="ascent",
                                      **given(num_starts=args.ascent_starts, steps=args.ascent_steps)),
    }
    cond = {"bench_model": identity, "dataset": dataset_identity(data), "scene": args.scene,
            "scenes": args.scenes, "device": jax.devices()[0].platform, "device_kind": jax.devices()[0].device_kind}
    rows = []
    for method in methods:
        cfg = configs[method]
        planner = TPPPlanner(model, cfg)
        fn = lambda f: planner.plan_with_score(f)  # noqa: E731
        found = None
        for b in reversed(batches[method]):
            f = jax.tree.map(lambda x: x[:b], f_pool)
            log(f"{method}: batch {b}")
            load = os.getloadavg()[0]
            t = time_calls(fn, f, args.repeats, args.budget_s)
            if found is None:
                if b >= args.scenes:  # (the first scenes of the batch are those of the RMSE)
                    paths, score = jax.tree.map(lambda x: x[:args.scenes], t["out"])
                else:
                    paths, score = jax.jit(fn)(f_all)
                found = quality(model, configs["lattice"], f_all, paths, score)
            lat = statistics.median(t["wall"])
            row = {"method": method, "batch": b, "latency_ms": 1e3 * lat, "scenes_per_s": b / lat,
                   "cpu_ms": 1e3 * statistics.median(t["cpu"]), "compile_s": t["compile_s"],
                   "timed_calls": len(t["wall"]), "loadavg_1min": load, **found,
                   "plan_config": dataclasses.asdict(cfg), **cond}
            rows.append(row)
    ascent = next((r for r in rows if r["method"] == "ascent"), None)
    for r in rows:
        if r["method"] == "lattice" and ascent is not None:
            r["rmse_1s_vs_ascent"] = r["rmse_1s_m"] / ascent["rmse_1s_m"]
    _summary(rows, log)
    return rows


def _summary(rows, log):
    """The issue's targets, from the rows of this run (stderr)."""
    by = {(r["method"], r["batch"]): r for r in rows}
    one, big = by.get(("lattice", 1)), max((r for r in rows if r["method"] == "lattice"), key=lambda r: r["batch"],
                                           default=None)
    ascent = next((r for r in rows if r["method"] == "ascent"), None)
    if one is not None:
        log(f"lattice, batch 1: {one['latency_ms']:.1f} ms per plan (target <= 20 ms)")
    if big is not None and big["batch"] > 1:
        log(f"lattice, batch {big['batch']}: {big['scenes_per_s']:.0f} scenes/s (target >= 300 at batch 1000)")
    if big is not None and ascent is not None and math.isfinite(ascent.get("rmse_1s_m", math.nan)):
        ratio = big["rmse_1s_m"] / ascent["rmse_1s_m"]
        log(f"RMSE at 1 s: lattice {big['rmse_1s_m']:.3f} m, ascent {ascent['rmse_1s_m']:.3f} m "
            f"(ratio {ratio:.3f}, target <= 1.05)")
    for b in sorted({r["batch"] for r in rows}):
        if ("lattice", b) in by and ("ascent", b) in by:
            log(f"batch {b}: lattice {by[('ascent', b)]['latency_ms'] / by[('lattice', b)]['latency_ms']:.1f} x "
                f"faster than the ascent")


if __name__ == "__main__":
    sys.exit(run_program(main))

"""Make the checkpoints shipped in the package: a TPP and an RCP for one track, from nothing.

    python train/pretrained.py --work runs/pretrained --save          # lvms, into jaxrace/checkpoints/lvms

Stages (each reused when a rerun finds it done, so an interrupted run resumes):

1. ``WORK/tpp_data``: demonstrations of the expert drivers (``jaxrace
   generate``, :class:`~jaxrace.data.generate.GenerateConfig` with
   ``--hours`` car-hours, the default race mix);
2. ``WORK/tpp``: the TPP, the CPU recipe (:func:`jaxrace.learn.tpp.cpu_recipe`)
   for ``--tpp-steps`` steps;
3. ``WORK/rcp``: the residual of Table II's pipeline
   (:func:`jaxrace.eval.rcp_eval.prepare_policies`: its own solo-heavy
   dataset, the supervised residual, then fine-tuned through the simulator);
4. the export: the TPP as a registry planner folder and the fine-tuned RCP as
   a policy folder under ``--out`` (default ``jaxrace/checkpoints/<track>``),
   with ``recipe.json``: this command, every configuration, the datasets'
   manifests' SHA-256 and each stage's wall time. The folder is replaced
   only once everything is written, and refused when over ``--max-mb``.

Every stage is plain JAX and runs unchanged on a GPU (the same command; the
training steps are data parallel over the local devices). ``--save``
appends one row (stage times, sizes, the TPP's validation NLL) to
``benchmarks/results/pretrained.jsonl``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import shlex
import shutil
import sys
import time

from jaxrace._cache import enable_compilation_cache
from jaxrace.config import ArgumentParser
from jaxrace.data.generate import GenerateConfig, generate
from jaxrace.errors import JaxraceError
from jaxrace.eval.rcp_eval import TableConfig, prepare_policies
from jaxrace.eval.tables import checkpoint_identity, dataset_identity
from jaxrace.learn import tpp as L
from jaxrace.models.registry import save_planner
from jaxrace.models.tpp import load_run_model
from jaxrace.policies.rcp import load_policy, save_policy
from jaxrace.pretrained import RECIPE_FILE, ROOT
from jaxrace.race.tracks import race_track
from jaxrace.results import Rows, add_save_option, conditions

BENCH = "pretrained"
TPP_HOURS = 10.0  # car-hours of the TPP's demonstrations
TPP_STEPS = 4000  # TPP optimiser steps of the CPU recipe (its default is 1,500)
MAX_MB = 20.0  # the shipped TPP and RCP together


def parser() -> argparse.ArgumentParser:
    p = ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--track", default="lvms", help="lvms (default), procedural:<seed> or a track CSV")
    p.add_argument("--work", required=True, help="folder of the datasets and training runs (reused by a rerun)")
    p.add_argument("--out", default=None, help="the shipped folder (default jaxrace/checkpoints/<track name>)")
    p.add_argument("--hours", type=float, default=TPP_HOURS, help=f"car-hours of TPP demonstrations "
                                                                  f"(default {TPP_HOURS:g})")
    p.add_argument("--tpp-steps", type=int, default=TPP_STEPS, help=f"TPP steps (default {TPP_STEPS})")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--max-mb", type=float, default=MAX_MB, help=f"size limit of the export (default {MAX_MB:g})")
    p.add_argument("--quiet", action="store_true")
    add_save_option(p, BENCH)
    return p


def _folder_mb(path: str) -> float:
    return sum(os.path.getsize(os.path.join(d, f)) for d, _, fs in os.walk(path) for f in fs) / 2**20


def _last_val(run_dir: str) -> dict:
    """The last validation line of a TPP run's metrics."""
    last = {}
    with open(os.path.join(run_dir, "metrics.jsonl")) as f:
        for line in f:
            row = json.loads(line)
            if row.get("split") == "val":
                last = row
    return {k: v for k, v in last.items() if k.startswith("nll")}


def make(args, log) -> dict:
    if args.hours < 10 or args.tpp_steps < 1:
        raise JaxraceError(f"--hours must be at least 10 car-hours and --tpp-steps positive, "
                           f"got {args.hours:g} and {args.tpp_steps}")
    track = race_track(args.track)
    out = os.path.abspath(args.out or os.path.join(ROOT, track.name))
    os.makedirs(args.work, exist_ok=True)
    times = {}
    progress = not args.quiet

    t = time.perf_counter()
    gen = GenerateConfig(hours=args.hours, track=args.track, seed=args.seed)
    data_dir = os.path.join(args.work, "tpp_data")
    generate(data_dir, gen, progress=progress, log=log)
    times["tpp_data_s"] = time.perf_counter() - t

    t = time.perf_counter()
    tpp_cfg = dataclasses.replace(L.cpu_recipe(), steps=args.tpp_steps, seed=args.seed)
    tpp_dir = os.path.join(args.work, "tpp")
    L.train(data_dir, tpp_dir, tpp_cfg, progress=progress)
    times["tpp_train_s"] = time.perf_counter() - t
    log(f"TPP trained ({times['tpp_train_s']:.0f} s)")

    t = time.perf_counter()
    rcp_cfg = TableConfig(seed=args.seed)
    rcp_work = os.path.join(args.work, "rcp")
    policies = prepare_policies(args.track, rcp_work, rcp_cfg, progress=progress, log=log, stages=("rcp_finetuned",))
    times["rcp_s"] = time.perf_counter() - t

    staging = out + ".tmp"
    shutil.rmtree(staging, ignore_errors=True)
    save_planner(os.path.join(staging, "tpp"), "tpp", load_run_model(tpp_dir))
    save_policy(os.path.join(staging, "rcp"), policies["rcp_finetuned"], info={"stage": "rcp_finetuned"})
    load_policy(os.path.join(staging, "rcp"))  # (reads back: a broken export never replaces a good one)
    size = _folder_mb(staging)
    if size > args.max_mb:
        shutil.rmtree(staging)
        raise JaxraceError(f"the export is {size:.1f} MB, over --max-mb {args.max_mb:g}")
    recipe = {
        "command": _command(sys.argv[1:]),
        "track": track.name,
        "tpp": {"dataset": {"config": dataclasses.asdict(gen), **_portable(dataset_identity(data_dir))},
                "config": dataclasses.asdict(tpp_cfg), "run": _portable(checkpoint_identity(tpp_dir)),
                "validation": _last_val(tpp_dir)},
        "rcp": {"dataset": _portable(dataset_identity(os.path.join(rcp_work, "data"))),
                "config": dataclasses.asdict(rcp_cfg), "stage": "rcp_finetuned"},
        "seconds": {k: round(v, 1) for k, v in times.items()},
        "size_mb": round(size, 2),
        "machine": {k: conditions().get(k) for k in ("backend", "device_kind", "device_count", "cpu", "cores", "jax")},
    }
    with open(os.path.join(staging, RECIPE_FILE), "w") as f:
        json.dump(recipe, f, indent=1, default=str)
    shutil.rmtree(out, ignore_errors=True)
    os.replace(staging, out)
    log(f"wrote {out} ({size:.1f} MB)")
    return {"track": track.name, "out": os.path.relpath(out), "size_mb": round(size, 2),
            "tpp_hours": args.hours, "tpp_steps": args.tpp_steps, **recipe["seconds"],
            "total_s": round(sum(times.values()), 1), **recipe["tpp"]["validation"]}


def _command(argv: list[str]) -> str:
    """This command line, with the work folder (a path of the machine it ran on) as WORK."""
    out, it = ["python", "train/pretrained.py"], iter(argv)
    for a in it:
        if a == "--work":
            out += [a, "WORK"]
            next(it, None)
        else:
            out.append("--work=WORK" if a.startswith("--work=") else a)
    return shlex.join(out)


def _portable(identity: dict) -> dict:
    """An identity without the machine's absolute folder."""
    return {k: v for k, v in identity.items() if k != "folder"}


def main(argv=None) -> int:
    args = parser().parse_args(argv)
    enable_compilation_cache()
    log = (lambda *a, **k: None) if args.quiet else (lambda *a, **k: print(*a, file=sys.stderr, **k))
    rows = Rows(BENCH, args.save)
    rows.emit(make(args, log))
    return 0


if __name__ == "__main__":
    from jaxrace.results import run_program

    sys.exit(run_program(main))

"""Train the trajectory planning policy (TPP) on a dataset folder.

    python train/tpp.py --data data/lvms --out runs/tpp                           # full recipe (GPU)
    python train/tpp.py --data /tmp/d --out /tmp/tpp --preset cpu                 # short CPU recipe

A rerun with the same settings resumes the run folder. The run folder holds
config.json, metrics.jsonl, checkpoints/, model/ and the open-loop
evaluation (eval.json, eval.md). The logic is :func:`jaxrace.learn.tpp.train` and
:func:`jaxrace.eval.open_loop.evaluate_run`.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys

from jaxrace._cache import enable_compilation_cache
from jaxrace.errors import JaxraceError
from jaxrace.eval.open_loop import evaluate_run
from jaxrace.learn.tpp import PRESETS, TPPConfig, train


def config_from_args(args) -> TPPConfig:
    cfg = PRESETS[args.preset]()
    top = {}
    for name in ("steps", "batch_size", "seed", "eval_batches", "steps_per_call", "log_every"):
        v = getattr(args, name)
        if v is not None:
            top[name] = v
    if args.lr is not None:
        top["optim"] = dataclasses.replace(cfg.optim, lr=args.lr)
    if args.motion_dropout is not None:
        top["features"] = dataclasses.replace(cfg.features, motion_dropout=args.motion_dropout)
    if args.future_rate_hz is not None:
        top["features"] = dataclasses.replace(top.get("features", cfg.features), future_rate_hz=args.future_rate_hz)
    if args.no_raceline:
        top["features"] = dataclasses.replace(top.get("features", cfg.features), use_raceline=False)
    return dataclasses.replace(cfg, **top)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", required=True, help="dataset folder (jaxrace generate)")
    p.add_argument("--out", required=True, help="run folder (created; resumed when it holds this run)")
    p.add_argument("--preset", choices=sorted(PRESETS), default="full", help="recipe (default full)")
    p.add_argument("--steps", type=int)
    p.add_argument("--batch-size", type=int)
    p.add_argument("--lr", type=float)
    p.add_argument("--seed", type=int)
    p.add_argument("--steps-per-call", type=int)
    p.add_argument("--log-every", type=int)
    p.add_argument("--eval-batches", type=int, help="open-loop evaluation batches per scene (0: all)")
    p.add_argument("--motion-dropout", type=float)
    p.add_argument("--future-rate-hz", type=float)
    p.add_argument("--no-raceline", action="store_true", help="ablation: no race line input")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    args = p.parse_args(argv)
    enable_compilation_cache()
    try:
        train(args.data, args.out, config_from_args(args), progress=not args.quiet)
        evaluate_run(args.data, args.out)
    except JaxraceError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    from jaxrace._runtime import use_huge_pages

    use_huge_pages()  # (starts the program again once; jaxrace._runtime)
    sys.exit(main())

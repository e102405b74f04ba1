"""Train the trajectory planning baselines (BC, MTP, CSP, DIRL) on a dataset folder.

    python train/baselines.py --data data/lvms --out runs/baselines                # all four, full scale
    python train/baselines.py --data /tmp/d --out /tmp/b --small --steps 300 bc mtp  # CPU recipe

Each baseline trains into ``<out>/<name>/`` (``run/`` and ``planner/``); a
rerun resumes. The logic is :func:`jaxrace.learn.baselines.train_baseline`.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys

from jaxrace.errors import JaxraceError


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("names", nargs="*", default=["bc", "mtp", "csp", "dirl"], help="baselines (default: all four)")
    p.add_argument("--data", required=True, help="dataset folder")
    p.add_argument("--out", required=True, help="output folder (one sub-folder per baseline)")
    p.add_argument("--small", action="store_true", help="reduced-scale CPU settings")
    p.add_argument("--steps", type=int, help="optimiser steps")
    p.add_argument("--batch-size", type=int, help="samples per step")
    p.add_argument("--lr", type=float, help="peak learning rate")
    p.add_argument("--seed", type=int, help="seed")
    p.add_argument("--eval-every", type=int, help="evaluate every this many steps")
    p.add_argument("--val-batches", type=int, help="validation batches per evaluation (0: all)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    args = p.parse_args(argv)

    from jaxrace._cache import enable_compilation_cache
    from jaxrace.learn import baselines as LB

    enable_compilation_cache()
    try:
        for name in args.names:
            if name not in LB.TRAIN_CONFIGS:
                raise JaxraceError(f"unknown baseline {name!r}; choose from {sorted(LB.TRAIN_CONFIGS)}")
            over = {k: v for k, v in (("steps", args.steps), ("batch_size", args.batch_size),
                                      ("seed", args.seed), ("eval_every", args.eval_every),
                                      ("val_batches", args.val_batches)) if v is not None}
            cfg = LB.small_config(name, **over) if args.small else LB.TRAIN_CONFIGS[name](**over)
            if args.lr is not None:
                cfg = dataclasses.replace(cfg, optim=dataclasses.replace(cfg.optim, lr=args.lr))
            _, result = LB.train_baseline(name, args.data, f"{args.out}/{name}", cfg, progress=not args.quiet)
            val = [r for r in result.history if r.get("split") == "val"]
            print(json.dumps({"baseline": name, "step": result.step, **(val[-1] if val else {})}))
    except JaxraceError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    from jaxrace._runtime import use_huge_pages

    use_huge_pages()  # (starts the program again once; jaxrace._runtime)
    sys.exit(main())

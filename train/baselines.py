"""Train the trajectory planning baselines (BC, MTP, CSP, DIRL) on a dataset folder.

    python train/baselines.py --data data/lvms --out runs/baselines                # all four, full scale
    python train/baselines.py --data /tmp/d --out /tmp/b --small --steps 300 bc mtp  # CPU recipe

Each baseline trains into ``<out>/<name>/`` (``run/`` and ``planner/``); a
rerun resumes, on any number of devices. Training is data parallel over every
local device (``--devices N`` for fewer) and, with the ``jax.distributed``
flags (``--coordinator``, ``--num-processes``, ``--process-id``; docs/learning.md),
over several processes, process 0 writing the folders. The logic is :func:`jaxrace.learn.baselines.train_baseline`;
every option is a field the baselines' training configs share (the
baseline's own value when left out).
"""

from __future__ import annotations

import argparse
import json
import sys

from jaxrace._cache import enable_compilation_cache
from jaxrace._runtime import add_process_options, start_from_args
from jaxrace.cli import IN_FOLDER, OUT_FOLDER
from jaxrace.config import ArgumentParser, add_options, apply_options, run_command
from jaxrace.errors import JaxraceError
from jaxrace.learn import baselines as LB

OPTIONS = {"steps": "steps", "batch_size": "batch_size", "lr": "optim.lr", "seed": "seed",
           "eval_every": "eval_every", "val_batches": "val_batches"}


def parser() -> argparse.ArgumentParser:
    p = ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("names", nargs="*", default=["bc", "mtp", "csp", "dirl"], help="baselines (default: all four)")
    p.add_argument("--data", required=True, type=IN_FOLDER, help="dataset folder")
    p.add_argument("--out", required=True, type=OUT_FOLDER, help="output folder (one sub-folder per baseline)")
    p.add_argument("--small", action="store_true", help="reduced-scale CPU settings")
    add_options(p, LB.BCTrainConfig, OPTIONS, show_defaults=False)
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    add_process_options(p)
    return p


def run(args) -> None:
    start_from_args(args)  # (jax.distributed, when asked: before any JAX computation)
    import jax

    from jaxrace.data.parallel import batch_mesh

    enable_compilation_cache()
    mesh = batch_mesh(args.devices)
    for name in args.names:
        if name not in LB.TRAIN_CONFIGS:
            raise JaxraceError(f"unknown baseline {name!r}; choose from {sorted(LB.TRAIN_CONFIGS)}")
        base = LB.small_config(name) if args.small else LB.TRAIN_CONFIGS[name]()
        _, result = LB.train_baseline(name, args.data, f"{args.out}/{name}", apply_options(base, args, OPTIONS),
                                      progress=not args.quiet, mesh=mesh)
        val = [r for r in result.history if r.get("split") == "val"]
        if jax.process_index() == 0:
            print(json.dumps({"baseline": name, "step": result.step, **(val[-1] if val else {})}))


def main(argv=None) -> int:
    return run_command(parser(), run, argv)


if __name__ == "__main__":
    from jaxrace._runtime import use_huge_pages

    use_huge_pages()  # (starts the program again once; jaxrace._runtime)
    sys.exit(main())

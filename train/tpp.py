"""Train the trajectory planning policy (TPP) on a dataset folder, then evaluate it open loop.

    python train/tpp.py --data data/lvms --out runs/tpp                           # full recipe (GPU)
    python train/tpp.py --data /tmp/d --out /tmp/tpp --preset cpu                 # short CPU recipe
    python train/tpp.py --data DIR --out RUN --coordinator HOST0:1234 --num-processes 2 --process-id K

A rerun with the same settings resumes the run folder, on any number of
devices. Training is data parallel over every local device (``--devices N``
for fewer) and, with the ``jax.distributed`` flags (the third line, run once
per process; docs/learning.md), over several processes; process 0 writes
the run folder and the evaluation. The run folder holds config.json,
metrics.jsonl, checkpoints/, model/ and the open-loop evaluation (eval.json,
eval.md). The logic is :func:`jaxrace.learn.tpp.train` and
:func:`jaxrace.eval.open_loop.evaluate_run`; every option is a field of
:class:`jaxrace.learn.tpp.TPPConfig` (the preset's value when left out).
"""

from __future__ import annotations

import argparse
import sys

from jaxrace._cache import enable_compilation_cache
from jaxrace._runtime import add_process_options, start_from_args
from jaxrace.cli import IN_FOLDER, OUT_FOLDER
from jaxrace.config import ArgumentParser, add_options, apply_options, run_command
from jaxrace.eval.open_loop import evaluate_run
from jaxrace.learn.tpp import PRESETS, TPPConfig, train

OPTIONS = {"steps": "steps", "batch_size": "batch_size", "lr": "optim.lr", "seed": "seed",
           "steps_per_call": "steps_per_call", "log_every": "log_every", "eval_batches": "eval_batches",
           "motion_dropout": "features.motion_dropout", "future_rate_hz": "features.future_rate_hz",
           "raceline": "features.use_raceline"}


def parser() -> argparse.ArgumentParser:
    p = ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", required=True, type=IN_FOLDER, help="dataset folder (jaxrace generate)")
    p.add_argument("--out", required=True, type=OUT_FOLDER, help="run folder (created; resumed when it holds this run)")
    p.add_argument("--preset", choices=sorted(PRESETS), default="full", help="recipe (default full)")
    add_options(p, TPPConfig, OPTIONS, PRESETS["full"]())
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    add_process_options(p)
    return p


def run(args) -> None:
    start_from_args(args)  # (jax.distributed, when asked: before any JAX computation)
    import jax

    from jaxrace.data.parallel import batch_mesh

    enable_compilation_cache()
    train(args.data, args.out, apply_options(PRESETS[args.preset](), args, OPTIONS), progress=not args.quiet,
          mesh=batch_mesh(args.devices))
    if jax.process_index() == 0:
        evaluate_run(args.data, args.out)


def main(argv=None) -> int:
    return run_command(parser(), run, argv)


if __name__ == "__main__":
    from jaxrace._runtime import use_huge_pages

    use_huge_pages()  # (starts the program again once; jaxrace._runtime)
    sys.exit(main())

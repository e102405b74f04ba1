"""Train the residual control policy on a dataset folder, optionally fine-tune it closed loop.

    python train/rcp.py --data data/lvms --out runs/rcp                       # supervised
    python train/rcp.py --data data/lvms --out runs/rcp --finetune --qr       # + simulator fine-tuning, Q/R

The supervised run goes to ``<out>/`` (orbax checkpoints, metrics.jsonl,
config.json, and the policy folder ``<out>/policy``); a rerun resumes it.
Closed-loop runs go to ``<out>/finetuned`` and ``<out>/learned_qr``. The
logic is :mod:`jaxrace.learn.rcp` and :mod:`jaxrace.learn.finetune`, and
the options are fields of their configs; ``jaxrace evaluate rcp
--checkpoint <out>/policy`` evaluates the result.

The supervised run is data parallel over every local device (``--devices N``
for fewer) and, with the ``jax.distributed`` flags (``--coordinator``,
``--num-processes``, ``--process-id``; docs/learning.md), over several
processes; a rerun resumes on any number of devices. Process 0 writes the
folders and runs the closed-loop stages on its own devices.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys

from jaxrace._cache import enable_compilation_cache
from jaxrace._runtime import add_process_options, start_from_args
from jaxrace.cli import IN_FOLDER, OUT_FOLDER
from jaxrace.config import ArgumentParser, add_options, apply_options, run_command
from jaxrace.data.features import track_from_shared
from jaxrace.data.store import Dataset
from jaxrace.learn.finetune import ClosedLoop, FinetuneConfig
from jaxrace.learn.rcp import RCPConfig, train_rcp_on_dataset
from jaxrace.policies.rcp import Policy

OPTIONS = {"steps": "steps", "batch": "batch_size", "lr": "lr", "steer_weight": "steer_weight",
           "hidden": "model.hidden", "max_offset": "max_offset_m", "input_noise": "input_noise", "seed": "seed"}
CLOSED_LOOP_OPTIONS = {"closed_loop_steps": "steps"}
CLOSED_LOOP_STEPS = 20  # gradient steps of each closed-loop run unless --closed-loop-steps says otherwise


def parser() -> argparse.ArgumentParser:
    p = ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", required=True, type=IN_FOLDER, help="dataset folder (jaxrace generate)")
    p.add_argument("--out", required=True, type=OUT_FOLDER, help="run folder")
    add_options(p, RCPConfig, OPTIONS)
    p.add_argument("--finetune", action="store_true", help="then fine-tune through the simulator")
    p.add_argument("--qr", action="store_true", help="then learn Q/R per speed band (with the residual)")
    add_options(p, FinetuneConfig, CLOSED_LOOP_OPTIONS, FinetuneConfig(steps=CLOSED_LOOP_STEPS))
    p.add_argument("--quiet", action="store_true")
    add_process_options(p)
    return p


def run(args) -> None:
    start_from_args(args)  # (jax.distributed, when asked: before any JAX computation)
    import jax

    from jaxrace.data.parallel import batch_mesh

    enable_compilation_cache()
    if args.opt_max_offset is not None and args.opt_max_offset <= 0:
        args.opt_max_offset = None  # --max-offset 0 (or less): every lane
    cfg = apply_options(RCPConfig(), args, OPTIONS)
    model, result = train_rcp_on_dataset(args.data, args.out, cfg, progress=not args.quiet,
                                         mesh=batch_mesh(args.devices),
                                         log=print if jax.process_index() == 0 else (lambda *a, **k: None))
    if jax.process_index() != 0:
        return
    print(f"supervised: step {result.step}, policy in {os.path.join(args.out, 'policy')}")
    if not (args.finetune or args.qr):
        return
    track = track_from_shared(Dataset(args.data).track(0))
    closed = apply_options(dataclasses.replace(FinetuneConfig(seed=cfg.seed), steps=CLOSED_LOOP_STEPS), args,
                           CLOSED_LOOP_OPTIONS)
    learner = ClosedLoop(track, model, closed)
    policy = Policy(model=model)
    if args.finetune:
        policy, hist = learner.finetune_residual(policy, run_dir=os.path.join(args.out, "finetuned"),
                                                 progress=not args.quiet)
        print(f"fine-tuned: loss {hist[0]['loss']:.4f} -> {hist[-1]['loss']:.4f}")
    if args.qr:
        _, hist, _ = learner.learn_qr(policy, run_dir=os.path.join(args.out, "learned_qr"), progress=not args.quiet)
        print(f"learned Q/R: loss {hist[0]['loss']:.4f} -> {hist[-1]['loss']:.4f}")


def main(argv=None) -> int:
    return run_command(parser(), run, argv)


if __name__ == "__main__":
    from jaxrace._runtime import use_huge_pages

    use_huge_pages()  # (starts the program again once; jaxrace._runtime)
    sys.exit(main())

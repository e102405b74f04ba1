"""Train the residual control policy on a dataset folder, optionally fine-tune it closed loop.

    python train/rcp.py --data data/lvms --out runs/rcp                       # supervised
    python train/rcp.py --data data/lvms --out runs/rcp --finetune --qr       # + simulator fine-tuning, Q/R

The supervised run goes to ``<out>/`` (orbax checkpoints, metrics.jsonl,
config.json, and the policy folder ``<out>/policy``); a rerun resumes it.
Closed-loop runs go to ``<out>/finetuned`` and ``<out>/learned_qr``. The
logic is :mod:`jaxrace.learn.rcp` and :mod:`jaxrace.learn.finetune`;
``jaxrace evaluate rcp --checkpoint <out>/policy`` evaluates the result.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys

from jaxrace.errors import JaxraceError


def main(argv=None) -> int:
    from jaxrace.learn.rcp import RCPConfig

    d = RCPConfig()  # the defaults, so the CLI cannot drift from the library
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", required=True, help="dataset folder (jaxrace generate)")
    p.add_argument("--out", required=True, help="run folder")
    p.add_argument("--steps", type=int, default=d.steps)
    p.add_argument("--batch", type=int, default=d.batch_size)
    p.add_argument("--lr", type=float, default=d.lr)
    p.add_argument("--steer-weight", type=float, default=d.steer_weight,
                   help=f"lambda of the loss (default {d.steer_weight})")
    p.add_argument("--hidden", default=",".join(map(str, d.model.hidden)), help="hidden widths, comma separated")
    p.add_argument("--max-offset", type=float, default=d.max_offset_m, help="lane offset kept, m (<= 0: every lane)")
    p.add_argument("--input-noise", type=float, default=d.input_noise, help="training input noise, in input stds")
    p.add_argument("--seed", type=int, default=d.seed)
    p.add_argument("--finetune", action="store_true", help="then fine-tune through the simulator")
    p.add_argument("--qr", action="store_true", help="then learn Q/R per speed band (with the residual)")
    p.add_argument("--closed-loop-steps", type=int, default=20)
    p.add_argument("--quiet", action="store_true")
    args = p.parse_args(argv)

    from jaxrace._cache import enable_compilation_cache
    from jaxrace.learn.rcp import train_rcp_on_dataset
    from jaxrace.models.rcp import RCPModelConfig

    try:
        enable_compilation_cache()
        hidden = tuple(int(h) for h in args.hidden.split(",") if h)
        cfg = RCPConfig(steps=args.steps, batch_size=args.batch, lr=args.lr, steer_weight=args.steer_weight,
                        model=RCPModelConfig(hidden=hidden), seed=args.seed,
                        max_offset_m=args.max_offset if args.max_offset > 0 else None, input_noise=args.input_noise)
        model, result = train_rcp_on_dataset(args.data, args.out, cfg, progress=not args.quiet)
        print(f"supervised: step {result.step}, policy in {os.path.join(args.out, 'policy')}")
        if args.finetune or args.qr:
            from jaxrace.data.features import track_from_shared
            from jaxrace.data.store import Dataset
            from jaxrace.policies.rcp import Policy
            from jaxrace.learn.finetune import ClosedLoop, FinetuneConfig

            track = track_from_shared(Dataset(args.data).track(0))
            learner = ClosedLoop(track, model, dataclasses.replace(FinetuneConfig(seed=args.seed),
                                                                   steps=args.closed_loop_steps))
            policy = Policy(model=model)
            if args.finetune:
                policy, hist = learner.finetune_residual(policy, run_dir=os.path.join(args.out, "finetuned"),
                                                         progress=not args.quiet)
                print(f"fine-tuned: loss {hist[0]['loss']:.4f} -> {hist[-1]['loss']:.4f}")
            if args.qr:
                _, hist, _ = learner.learn_qr(policy, run_dir=os.path.join(args.out, "learned_qr"),
                                              progress=not args.quiet)
                print(f"learned Q/R: loss {hist[0]['loss']:.4f} -> {hist[-1]['loss']:.4f}")
    except JaxraceError as e:
        print(f"train/rcp.py: error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    from jaxrace._runtime import use_huge_pages

    use_huge_pages()  # (starts the program again once; jaxrace._runtime)
    sys.exit(main())

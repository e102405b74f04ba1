"""Train brax PPO on the jaxrace race env (the logic lives in jaxrace.learn.ppo).

    python train/ppo.py --steps 20000 --envs 8 --cars 4 --out runs/ppo
    python train/ppo.py --steps 5000000 --envs 256 --cars 11 --out runs/ppo   # GPU scale

Writes ``params.msgpack`` (flax msgpack: normaliser, policy, value) and
``metrics.json`` into ``--out``.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import time

from jaxrace._cache import enable_compilation_cache


def main(argv=None):
    ap = argparse.ArgumentParser(description="brax PPO on the jaxrace race env")
    ap.add_argument("--track", default="lvms")
    ap.add_argument("--cars", type=int, default=4)
    ap.add_argument("--opponents", default="builtin_ai")
    ap.add_argument("--steps", type=int, default=20_000, help="environment steps in all")
    ap.add_argument("--envs", type=int, default=8)
    ap.add_argument("--episode", type=int, default=500, help="steps per episode")
    ap.add_argument("--evals", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="runs/ppo")
    args = ap.parse_args(argv)
    enable_compilation_cache()

    from jaxrace.envs.race_env import RaceEnv
    from jaxrace.learn.ppo import PPOConfig, save_params, train_ppo

    env = RaceEnv(args.track, num_cars=args.cars, opponents=args.opponents)
    config = PPOConfig(num_timesteps=args.steps, num_envs=args.envs, episode_length=args.episode,
                       batch_size=args.envs, num_minibatches=4, num_evals=args.evals,
                       num_eval_envs=min(args.envs, 16), seed=args.seed)
    t0 = time.perf_counter()
    log = []

    def progress(step, metrics):
        row = {"step": int(step), **{k: float(v) for k, v in metrics.items() if getattr(v, "ndim", 0) == 0}}
        log.append(row)
        print(json.dumps(row), flush=True)

    _, params, metrics = train_ppo(env, config, progress_fn=progress)
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    save_params(out / "params.msgpack", params)
    (out / "metrics.json").write_text(json.dumps({"args": vars(args), "wall_s": time.perf_counter() - t0,
                                                  "log": log}, indent=1))
    print(f"wrote {out / 'params.msgpack'}")


if __name__ == "__main__":
    from jaxrace._runtime import use_huge_pages

    use_huge_pages()  # (starts the program again once; jaxrace._runtime)
    main()

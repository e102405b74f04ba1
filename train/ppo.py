"""Train brax PPO on the jaxrace race env (the logic lives in jaxrace.learn.ppo).

    python train/ppo.py --steps 20000 --envs 8 --cars 4 --out runs/ppo
    python train/ppo.py --steps 5000000 --envs 256 --cars 11 --out runs/ppo   # GPU scale

Writes ``params.msgpack`` (flax msgpack: normaliser, policy, value) and
``metrics.json`` into ``--out``. The options are fields of
:class:`jaxrace.envs.race_env.RaceEnvConfig` and
:class:`jaxrace.learn.ppo.PPOConfig`; PPO's batch is one step of every
environment, in four minibatches, and it evaluates on up to 16 environments.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib
import sys
import time

from jaxrace._cache import enable_compilation_cache
from jaxrace.cli import OUT_FOLDER
from jaxrace.config import ArgumentParser, add_options, apply_options, option_values, run_command
from jaxrace.envs.race_env import RaceEnv, RaceEnvConfig
from jaxrace.learn.ppo import PPOConfig, save_params, train_ppo

ENV_OPTIONS = {"cars": "num_cars", "opponents": "opponents"}
PPO_OPTIONS = {"steps": "num_timesteps", "envs": "num_envs", "episode": "episode_length", "evals": "num_evals",
               "seed": "seed"}
ENV = RaceEnvConfig(num_cars=4)
PPO = PPOConfig(num_timesteps=20_000, num_envs=8, episode_length=500, batch_size=8, num_minibatches=4, num_evals=2,
                num_eval_envs=8)


def parser() -> argparse.ArgumentParser:
    p = ArgumentParser(description="brax PPO on the jaxrace race env")
    p.add_argument("--track", default="lvms")
    add_options(p, RaceEnvConfig, ENV_OPTIONS, ENV)
    add_options(p, PPOConfig, PPO_OPTIONS, PPO)
    p.add_argument("--out", default="runs/ppo", type=OUT_FOLDER)
    return p


def run(args) -> None:
    enable_compilation_cache()
    env_config = apply_options(ENV, args, ENV_OPTIONS)
    env = RaceEnv(args.track, env_config)
    config = apply_options(PPO, args, PPO_OPTIONS)
    config = dataclasses.replace(config, batch_size=config.num_envs, num_eval_envs=min(config.num_envs, 16))
    used = {"track": args.track, **option_values(env_config, ENV_OPTIONS), **option_values(config, PPO_OPTIONS),
            "out": args.out}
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
    (out / "metrics.json").write_text(json.dumps({"args": used, "wall_s": time.perf_counter() - t0,
                                                  "log": log}, indent=1))
    print(f"wrote {out / 'params.msgpack'}")


def main(argv=None) -> int:
    return run_command(parser(), run, argv)


if __name__ == "__main__":
    from jaxrace._runtime import use_huge_pages

    use_huge_pages()  # (starts the program again once; jaxrace._runtime)
    sys.exit(main())

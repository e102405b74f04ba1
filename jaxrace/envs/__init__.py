"""Reinforcement-learning environments (brax ``Env``); importing registers them with brax."""

from jaxrace.envs.race_env import (
    DEFAULT_FEATURES,
    RaceEnv,
    RaceEnvConfig,
    observation_size,
    policy_driver,
    ppo_driver,
)

__all__ = ["DEFAULT_FEATURES", "RaceEnv", "RaceEnvConfig", "observation_size", "policy_driver",
           "ppo_driver"]

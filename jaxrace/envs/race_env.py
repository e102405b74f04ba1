"""A brax environment of a race seen from the ego's seat (end-to-end RL).

The ego is car slot 0 of a race of ``num_cars`` equal cars; the others are
expert opponents (a registry driver) stepped inside :meth:`RaceEnv.step`.

* Observation: the TPP features of the ego
  (:func:`jaxrace.data.features.tpp_features`: its past path, the race line
  and edges ahead, the nearest opponents' past paths and mask, its speed),
  flattened in the order ego_past, env, opponents, opponents_mask, speed.
  The past windows come from a history of the last ``past_steps + 1`` poses
  of every car kept in the env state (at reset it holds copies of the start
  pose: the cars are taken to have been where they are).
* Action: (2,) in [-1, 1]: steer * max_steer (rad) and accel scaled to
  ``max_accel`` when positive and ``max_brake`` when negative (m/s^2); the
  powertrain and brakes decide what is achieved.
* Reward per step: ``reward_per_m`` * progress (m along the centre line)
  - ``contact_penalty`` while touching another car - ``wall_penalty`` while
  touching a wall.
* Done: the ego retired (spun and stopped), and optionally on a wall or car
  contact (``done_on_wall``, ``done_on_contact``). The episode length is
  brax's (its EpisodeWrapper).

Registered with brax as ``"jaxrace_race"``:
``brax.envs.get_environment("jaxrace_race", num_cars=4)``.
:func:`policy_driver` wraps a policy (a brax inference function) as a
:class:`~jaxrace.race.rollout.Driver` for the closed-loop harness, and
:func:`ppo_driver` a trained PPO policy.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable

import jax
import jax.numpy as jnp
import jax.random as jr
from brax.envs import register_environment
from brax.envs.base import Env, State
from flax import struct

from jaxrace.config import instance, integer, number, one_of
from jaxrace.data.features import FeatureConfig
from jaxrace.data.history import History, history_features, init_history, push_history
from jaxrace.drivers.registry import make_driver
from jaxrace.race.grid import place_ego, race_params, random_pack, rolling_grid
from jaxrace.race.rollout import Driver
from jaxrace.race.state import RaceConfig, RaceParams, RaceState
from jaxrace.race.step import race_step
from jaxrace.race.tracks import race_track, require_raceline
from jaxrace.track.track import Track
from jaxrace.vehicle.dynamics import Controls
from jaxrace.vehicle.params import av21

EGO = 0
STARTS = ("pack", "rolling")
# A light default observation: 0.5 s of past at 0.05 s, 60 m ahead every 2 m.
DEFAULT_FEATURES = FeatureConfig(past_s=0.5, past_interval_s=0.05, ahead_m=60.0, ahead_step_m=2.0,
                                 horizons_s=(0.1,), future_rate_hz=10.0)


@dataclasses.dataclass(frozen=True)
class RaceEnvConfig:
    """Static settings of the environment.

    Attributes:
      num_cars: cars in the race, the ego included.
      opponents: registry name of the opponents' driver.
      start: "pack" (a random pack anywhere on the lap, the ego a random
        member) or "rolling" (rolling grid, the ego at a random grid slot).
      features: the observation's feature settings (horizons are unused).
      max_accel, max_brake: m/s^2 at action +1 / -1 of the accel channel.
      reward_per_m: reward per metre of progress.
      contact_penalty, wall_penalty: per step in contact.
      done_on_wall, done_on_contact: end the episode on such a contact.
      race: static race settings.
    """

    num_cars: int = 11
    opponents: str = "builtin_ai"
    start: str = "pack"
    features: FeatureConfig = DEFAULT_FEATURES
    max_accel: float = 10.0
    max_brake: float = 14.0
    reward_per_m: float = 0.1
    contact_penalty: float = 1.0
    wall_penalty: float = 1.0
    done_on_wall: bool = True
    done_on_contact: bool = False
    race: RaceConfig = RaceConfig()

    def __post_init__(self):
        integer("RaceEnvConfig.num_cars", self.num_cars, 1, 32)
        one_of("RaceEnvConfig.start", self.start, STARTS)
        instance("RaceEnvConfig.features", self.features, FeatureConfig)
        for name in ("max_accel", "max_brake"):
            number(f"RaceEnvConfig.{name}", getattr(self, name), 0, low_open=True, what="positive")


def observation_size(features: FeatureConfig) -> int:
    """Length of the flattened observation."""
    p, k = features.num_past, features.num_opponents
    return p * 4 + features.num_ahead * len(features.env_channels) + k * p * 4 + k + 1


def observe(features: FeatureConfig, track: Track, hist: History, car=EGO):
    """The flattened TPP features of ``car`` at the newest history row (jit-able)."""
    f = history_features(features, track, hist, car)
    return jnp.concatenate([f.ego_past.ravel(), f.env.ravel(), f.opponents.ravel(), f.opponents_mask,
                            f.speed[None]]).astype(jnp.float32)


def scale_action(config: RaceEnvConfig, max_steer, action):
    """(2,) action in [-1, 1] -> (steer rad, accel m/s^2)."""
    a = jnp.clip(jnp.asarray(action, jnp.float32), -1.0, 1.0)
    accel = jnp.where(a[1] >= 0, a[1] * config.max_accel, a[1] * config.max_brake)
    return a[0] * max_steer, accel


@struct.dataclass
class EnvCarry:
    """The env's pipeline state: the race, the opponents' driver state, the pose history, the step."""

    race: RaceState
    opponents: Any
    history: History
    key: jnp.ndarray
    step: jnp.ndarray


class RaceEnv(Env):
    """A race from the ego's seat; see the module docstring."""

    def __init__(self, track: Track | str = "lvms", config: RaceEnvConfig | None = None, **overrides):
        config = RaceEnvConfig() if config is None else config
        if overrides:
            config = dataclasses.replace(config, **overrides)
        self.track = race_track(track) if isinstance(track, str) else track
        require_raceline(self.track)
        self.config = config
        self.params: RaceParams = race_params(self.track, av21(), config.num_cars)
        self.opponents: Driver = make_driver(config.opponents, self.track)

    # --- brax Env interface ---

    @property
    def observation_size(self) -> int:
        return observation_size(self.config.features)

    @property
    def action_size(self) -> int:
        return 2

    @property
    def backend(self) -> str:
        return "jaxrace"

    def reset(self, rng: jax.Array) -> State:
        cfg = self.config
        k_start, k_slot, k_opp, k_run = jr.split(rng, 4)
        n = cfg.num_cars
        if cfg.start == "pack":
            race = random_pack(k_start, self.params, n, n)
        else:
            race = rolling_grid(self.params, n, n, 60.0)
        _, race = place_ego(self.params, race, jr.randint(k_slot, (), 0, n))
        hist = init_history(cfg.features, race)
        carry = EnvCarry(race=race, opponents=self.opponents.init(k_opp, self.params, race), history=hist,
                         key=k_run, step=jnp.zeros((), jnp.int32))
        zero = jnp.zeros((), jnp.float32)
        metrics = {"progress_m": zero, "contact": zero, "wall": zero}
        return State(pipeline_state=carry, obs=observe(cfg.features, self.track, hist), reward=zero, done=zero,
                     metrics=metrics, info={})

    def step(self, state: State, action: jax.Array) -> State:
        cfg = self.config
        carry: EnvCarry = state.pipeline_state
        controls, opp_state = self.opponents.act(carry.opponents, self.params, carry.race,
                                                 jr.fold_in(carry.key, carry.step))
        steer, accel = scale_action(cfg, self.params.vehicle.max_steer[EGO], action)
        controls = Controls(steer=controls.steer.at[EGO].set(steer), accel=controls.accel.at[EGO].set(accel))
        race, _ = race_step(self.params, carry.race, controls, cfg.race)
        hist = push_history(carry.history, race)
        progress = race.s[EGO] - carry.race.s[EGO]
        contact = race.contact.in_contact[EGO].astype(jnp.float32)
        wall = race.wall_contact[EGO].astype(jnp.float32)
        reward = cfg.reward_per_m * progress - cfg.contact_penalty * contact - cfg.wall_penalty * wall
        done = ~race.active[EGO]
        if cfg.done_on_wall:
            done = done | (wall > 0)
        if cfg.done_on_contact:
            done = done | (contact > 0)
        new = EnvCarry(race=race, opponents=opp_state, history=hist, key=carry.key, step=carry.step + 1)
        metrics = {"progress_m": progress, "contact": contact, "wall": wall}
        return state.replace(pipeline_state=new, obs=observe(cfg.features, self.track, hist),
                             reward=reward.astype(jnp.float32), done=done.astype(jnp.float32), metrics=metrics)


register_environment("jaxrace_race", RaceEnv)


def policy_driver(policy: Callable, features: FeatureConfig = DEFAULT_FEATURES, config: RaceEnvConfig | None = None,
                  ego: int = EGO) -> Driver:
    """A policy ``(obs (1, D), key) -> (action (1, 2), extra)`` (brax's inference function) as a Driver.

    It drives slot ``ego`` from the observation the env gives (its own pose
    history in the driver state); other slots get zero commands (the
    closed-loop harness gives them to the opponents).
    """
    config = RaceEnvConfig(features=features) if config is None else config
    features = config.features

    def init(key, params, state):
        return init_history(features, state)

    def act(hist, params, state, key):
        hist = push_history(hist, state)
        obs = observe(features, params.track, hist, ego)
        action, _ = policy(obs[None], key)
        steer, accel = scale_action(config, params.vehicle.max_steer[ego], action[0])
        c = state.active.shape[0]
        zeros = jnp.zeros(c, jnp.float32)
        return Controls(steer=zeros.at[ego].set(steer), accel=zeros.at[ego].set(accel)), hist

    return Driver(init, act)


def ppo_driver(make_policy, params, env_config=None, deterministic: bool = True):
    """A policy of :func:`jaxrace.learn.ppo.train_ppo` as a :class:`~jaxrace.race.rollout.Driver` (drives slot 0)."""
    env_config = RaceEnvConfig() if env_config is None else env_config
    return policy_driver(make_policy(params, deterministic=deterministic), config=env_config)

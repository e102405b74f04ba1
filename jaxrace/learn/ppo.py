"""End-to-end RL: brax's PPO on :class:`jaxrace.envs.race_env.RaceEnv`.

brax 0.14.2's PPO (``brax.training.agents.ppo.train``) replicates its
training state over the local devices with ``jax.device_put_replicated``,
which jax 0.10 removed (brax issue #671). :func:`device_put_replicated_shim`
is the one place this package works around it: while :func:`train_ppo`
runs, and only if jax lacks the function, ``jax.device_put_replicated`` is
an equivalent that stacks a copy of every leaf per device along a new
leading axis and places it sharded over those devices (what pmap expects);
the attribute is removed again afterwards.

:func:`train_ppo` returns brax's ``(make_policy, params, metrics)``;
:func:`jaxrace.envs.race_env.ppo_driver` turns the trained policy into a
Driver for the closed-loop harness; :func:`save_params` / :func:`load_params`
store the parameters as flax msgpack bytes (no pickle).
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import pathlib
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from brax.training.agents.ppo import networks as ppo_networks
from brax.training.agents.ppo import train as ppo
from flax import serialization

from jaxrace.config import integer
from jaxrace.errors import JaxraceError


def _replicated(x, devices):
    """Equivalent of the removed ``jax.device_put_replicated(x, devices)``."""
    devices = list(devices)
    mesh = jax.sharding.Mesh(np.array(devices), ("devices",))
    sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("devices"))

    def one(leaf):
        leaf = jnp.asarray(leaf)
        return jax.device_put(jnp.broadcast_to(leaf[None], (len(devices),) + leaf.shape), sharding)

    return jax.tree_util.tree_map(one, x)


@contextlib.contextmanager
def device_put_replicated_shim():
    """Provides ``jax.device_put_replicated`` for the duration of a block if jax lacks it (brax issue #671)."""
    if hasattr(jax, "device_put_replicated"):
        yield
        return
    jax.device_put_replicated = _replicated
    try:
        yield
    finally:
        del jax.device_put_replicated


@dataclasses.dataclass(frozen=True)
class PPOConfig:
    """brax PPO settings (a subset; ``extra`` passes any other keyword of ``ppo.train``).

    Attributes:
      num_timesteps: environment steps in all.
      num_envs: parallel environments.
      episode_length: steps per episode.
      unroll_length, batch_size, num_minibatches, num_updates_per_batch: PPO's batching
        (batch_size * num_minibatches must be a multiple of num_envs).
      learning_rate, entropy_cost, discounting, reward_scaling: the usual.
      normalize_observations: running observation normalisation.
      policy_hidden, value_hidden: MLP layer sizes.
      num_evals: evaluations during training (each runs ``num_eval_envs`` episodes).
      num_eval_envs: environments per evaluation.
      seed: PRNG seed.
    """

    num_timesteps: int = 1_000_000
    num_envs: int = 64
    episode_length: int = 1000
    unroll_length: int = 20
    batch_size: int = 64
    num_minibatches: int = 8
    num_updates_per_batch: int = 4
    learning_rate: float = 3e-4
    entropy_cost: float = 1e-3
    discounting: float = 0.99
    reward_scaling: float = 1.0
    normalize_observations: bool = True
    policy_hidden: tuple[int, ...] = (128, 128)
    value_hidden: tuple[int, ...] = (128, 128)
    num_evals: int = 1
    num_eval_envs: int = 8
    seed: int = 0
    extra: tuple[tuple[str, Any], ...] = ()

    def __post_init__(self):
        for name in ("num_timesteps", "num_envs", "episode_length", "unroll_length", "batch_size", "num_minibatches",
                     "num_updates_per_batch", "num_eval_envs"):
            integer(f"PPOConfig.{name}", getattr(self, name), 0 if name == "num_timesteps" else 1,
                    what="a positive integer")
        if (self.batch_size * self.num_minibatches) % self.num_envs:
            raise JaxraceError(f"PPOConfig: batch_size * num_minibatches = {self.batch_size * self.num_minibatches} "
                               f"must be a multiple of num_envs = {self.num_envs}")


def _networks(config: PPOConfig):
    return functools.partial(ppo_networks.make_ppo_networks, policy_hidden_layer_sizes=config.policy_hidden,
                             value_hidden_layer_sizes=config.value_hidden)


def train_ppo(env, config: PPOConfig = PPOConfig(), progress_fn=None):
    """Trains brax's PPO on ``env`` (a RaceEnv or any brax Env).

    Returns:
      (make_policy, params, metrics): brax's inference-function factory,
      (normaliser, policy, value) parameters and the last metrics dict.
    """
    kwargs = dict(
        environment=env, num_timesteps=config.num_timesteps, num_envs=config.num_envs,
        episode_length=config.episode_length, unroll_length=config.unroll_length, batch_size=config.batch_size,
        num_minibatches=config.num_minibatches, num_updates_per_batch=config.num_updates_per_batch,
        learning_rate=config.learning_rate, entropy_cost=config.entropy_cost, discounting=config.discounting,
        reward_scaling=config.reward_scaling, normalize_observations=config.normalize_observations,
        network_factory=_networks(config), num_evals=config.num_evals, num_eval_envs=config.num_eval_envs,
        seed=config.seed, progress_fn=progress_fn or (lambda *a: None))
    kwargs.update(dict(config.extra))
    with device_put_replicated_shim():
        make_policy, params, metrics = ppo.train(**kwargs)
    return make_policy, params, metrics


def save_params(path, params) -> None:
    """Writes PPO parameters as flax msgpack bytes."""
    pathlib.Path(path).write_bytes(serialization.to_bytes(jax.device_get(params)))


def load_params(path, template):
    """Reads parameters written by :func:`save_params` into the structure of ``template``."""
    p = pathlib.Path(path)
    if not p.is_file():
        raise JaxraceError(f"no PPO parameters at {p}")
    try:
        return serialization.from_bytes(template, p.read_bytes())
    except Exception as exc:  # msgpack or structure mismatch
        raise JaxraceError(f"{p} does not hold PPO parameters of this network: {exc}") from None

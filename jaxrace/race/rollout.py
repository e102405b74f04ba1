"""Rollouts: a driver and the race step in one ``lax.scan``, batched by vmap.

A driver is a pair of pure functions (optax style)::

    Driver(init(key, params, state) -> driver_state,
           act(driver_state, params, state, key) -> (Controls, driver_state))

``act`` sees the whole race (every car's state and the track) and returns
controls for every car slot; a driver that only steers some cars leaves the
others to another driver (see :func:`mix_drivers`). Keys are derived per
step with ``fold_in``, so a rollout is deterministic given its key and never
carries a key in the scan.
"""

from __future__ import annotations

import functools
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import jax.random as jr
from flax import struct

from jaxrace.race.state import RaceConfig, RaceParams, RaceState, StepRecord
from jaxrace.race.step import race_step
from jaxrace.vehicle.dynamics import Controls


class Driver(NamedTuple):
    """A driver: ``init(key, params, state)``, ``act(dstate, params, state, key)``.

    ``tactic(dstate) -> (C,) int32`` optionally reports each car's current
    tactic for the records (-1 when the driver has none).
    """

    init: Callable[..., Any]
    act: Callable[..., tuple[Controls, Any]]
    tactic: Callable[[Any], Any] | None = None


@struct.dataclass
class RolloutCarry:
    """The scan carry: race state, driver state and the step counter."""

    race: RaceState
    driver: Any
    step: jnp.ndarray


def constant_driver(steer=0.0, accel=0.0) -> Driver:
    """Every car holds the same fixed commands (benchmarks, tests)."""

    def init(key, params, state):
        return ()

    def act(dstate, params, state, key):
        c = state.active.shape[0]
        return Controls(steer=jnp.full(c, steer, jnp.float32), accel=jnp.full(c, accel, jnp.float32)), dstate

    return Driver(init, act)


def mix_drivers(drivers: tuple[Driver, ...], assignment) -> Driver:
    """Combines drivers: car i is driven by ``drivers[assignment[i]]`` (assignment (C,) ints)."""
    assignment = jnp.asarray(assignment, jnp.int32)

    def init(key, params, state):
        keys = jr.split(key, len(drivers))
        return tuple(d.init(k, params, state) for d, k in zip(drivers, keys))

    def act(dstates, params, state, key):
        keys = jr.split(key, len(drivers))
        outs = [d.act(ds, params, state, k) for d, ds, k in zip(drivers, dstates, keys)]
        steer = outs[0][0].steer
        accel = outs[0][0].accel
        for i, (ctrl, _) in enumerate(outs[1:], start=1):
            steer = jnp.where(assignment == i, ctrl.steer, steer)
            accel = jnp.where(assignment == i, ctrl.accel, accel)
        return Controls(steer=steer, accel=accel), tuple(ds for _, ds in outs)

    return Driver(init, act)


def rollout(params: RaceParams, state: RaceState, driver: Driver, driver_state, key, num_steps: int,
            config: RaceConfig = RaceConfig(), record: Callable[[StepRecord], Any] | None = None):
    """Runs ``num_steps`` race steps of one race.

    Args:
      params, state: the race.
      driver: a Driver; ``driver_state`` its state.
      key: PRNG key (per-step keys are ``fold_in(key, step)``).
      num_steps: static number of steps.
      config: static race settings.
      record: maps each step's StepRecord to what is stacked (default: all of
        it; return ``()`` to keep nothing).

    Returns:
      (final RolloutCarry, stacked records with a leading (num_steps,) axis).
    """
    record = (lambda r: r) if record is None else record

    def body(carry: RolloutCarry, _):
        k = jr.fold_in(key, carry.step)
        controls, dstate = driver.act(carry.driver, params, carry.race, k)
        race, rec = race_step(params, carry.race, controls, config)
        if driver.tactic is not None:
            rec = rec.replace(tactic=driver.tactic(dstate).astype(jnp.int32))
        return RolloutCarry(race=race, driver=dstate, step=carry.step + 1), record(rec)

    carry = RolloutCarry(race=state, driver=driver_state, step=jnp.zeros((), jnp.int32))
    return jax.lax.scan(body, carry, None, length=num_steps)


def params_axes(params: RaceParams) -> RaceParams:
    """vmap in_axes for RaceParams of a batch of races sharing one track."""
    return RaceParams(track=None, vehicle=jax.tree_util.tree_map(lambda _: 0, params.vehicle), mu_scale=0,
                      group=None if params.group is None else 0)


@functools.partial(jax.jit, static_argnames=("driver", "num_steps", "config", "record"))
def batched_rollout(params: RaceParams, state: RaceState, driver: Driver, driver_state, keys, num_steps: int,
                    config: RaceConfig = RaceConfig(), record=None):
    """:func:`rollout` over a batch of races (leading axis B on state, keys and per-race params).

    The track is shared; vehicle parameters and friction have a (B, C) shape.
    """
    fn = functools.partial(rollout, driver=driver, num_steps=num_steps, config=config, record=record)
    return jax.vmap(lambda p, s, ds, k: fn(p, s, driver_state=ds, key=k),
                    in_axes=(params_axes(params), 0, 0, 0))(params, state, driver_state, keys)

"""Solo laps on a fixed reference: random starts around it, lap time and tracking error bookkeeping.

A batch of B solo laps (one car per race, vmapped) starts from randomised
states around the reference (:func:`start_states`): at progress s_0 drawn
uniformly over the lap, lateral offset ey_ref(s_0) + U(-a, a), heading
error slope_ref(s_0) + U(-e, e) and speed U(v_lo, v_hi) * v_ref(s_0). Each
lap runs until the car has covered one track length of progress,
``p(t) = s(t) - s_0 >= L``; :func:`update_lap` interpolates the lap time
inside the step where that happens,

    T_lap = t_k + dt (L - p_k) / (p_{k+1} - p_k),

and sums |ey - ey_ref(s)| over the steps of the lap (before the step that
completes it) for the mean tracking error. The closed-loop evaluation of the
controllers (:mod:`jaxrace.eval.rcp_eval`) and the closed-loop learning
objective (:mod:`jaxrace.learn.finetune`) start from the same states.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import jax.random as jr
from flax import struct

from jaxrace.config import integer, number
from jaxrace.control.forward import Reference
from jaxrace.errors import JaxraceError
from jaxrace.race.grid import init_state, race_params
from jaxrace.race.state import RaceConfig, RaceParams
from jaxrace.track.frenet import interp_periodic
from jaxrace.track.track import Track
from jaxrace.vehicle.params import VehicleParams


@dataclasses.dataclass(frozen=True)
class LapConfig:
    """Closed-loop lap evaluation settings (static).

    Attributes:
      num_laps: B, laps run in parallel, each from its own start state.
      start_ey_m: a, half-width of the start offset around the reference, m.
      start_epsi: e, half-width of the start heading error, rad.
      start_speed: (v_lo, v_hi) start speed as fractions of the reference speed.
      horizon_factor: steps simulated = horizon_factor * (reference lap time) / dt.
      seed: start states.
      race: race settings (walls on; one car, so no collisions or slipstream).
    """

    num_laps: int = 8
    start_ey_m: float = 1.0
    start_epsi: float = 0.02
    start_speed: tuple[float, float] = (0.85, 1.0)
    horizon_factor: float = 1.3
    seed: int = 0
    race: RaceConfig = RaceConfig()

    def __post_init__(self):
        integer("LapConfig.num_laps", self.num_laps)
        lo, hi = self.start_speed
        if not 0.0 < lo <= hi:
            raise JaxraceError(f"LapConfig.start_speed must be 0 < lo <= hi, got {self.start_speed!r}")
        number("LapConfig.horizon_factor", self.horizon_factor, 1.0, low_open=True)
        if self.start_ey_m < 0 or self.start_epsi < 0:
            raise JaxraceError("LapConfig.start_ey_m and start_epsi must be >= 0")


@struct.dataclass
class LapCarry:
    """Per-lap accumulators (leaves (C,), C = 1 car per race).

    Attributes:
      err_sum: sum of |ey - ey_ref(s)| over the lap's steps, m.
      steps: steps counted in the lap.
      lap_time: lap time once done, s (nan before).
      done: the lap is complete.
    """

    err_sum: jnp.ndarray
    steps: jnp.ndarray
    lap_time: jnp.ndarray
    done: jnp.ndarray


def init_lap(num_cars: int) -> LapCarry:
    z = jnp.zeros(num_cars, jnp.float32)
    return LapCarry(err_sum=z, steps=jnp.zeros(num_cars, jnp.int32), lap_time=jnp.full(num_cars, jnp.nan),
                    done=jnp.zeros(num_cars, bool))


def update_lap(m: LapCarry, length, s0, t, dt, s_old, s_new, err, active) -> LapCarry:
    """One step of the lap bookkeeping (pure; all (C,) but ``length``, ``t``, ``dt``).

    Args:
      m: accumulators.
      length: () lap length L, m.
      s0: (C,) progress at the start, m.
      t: () time at the start of the step, s.
      dt: () step, s.
      s_old, s_new: (C,) progress before and after the step, m.
      err: (C,) |ey - ey_ref(s)| before the step, m.
      active: (C,) the car is running.
    """
    counting = ~m.done & active
    p_old, p_new = s_old - s0, s_new - s0
    finishing = counting & (p_new >= length)
    # Guarded division: the progress made this step is positive whenever finishing.
    frac = (length - p_old) / jnp.where(finishing, jnp.maximum(p_new - p_old, 1e-9), 1.0)
    lap_time = jnp.where(finishing, t + dt * jnp.clip(frac, 0.0, 1.0), m.lap_time)
    return LapCarry(err_sum=m.err_sum + jnp.where(counting, err, 0.0),
                    steps=m.steps + counting.astype(jnp.int32), lap_time=lap_time, done=m.done | finishing)


def start_states(key, track: Track, ref: Reference, vehicle: VehicleParams, config: LapConfig):
    """Batched RaceParams and RaceState (B races of one car) at random starts."""
    b = config.num_laps
    k_s, k_ey, k_psi, k_v = jr.split(key, 4)
    s0 = jr.uniform(k_s, (b,)) * track.length
    half = 0.5 * vehicle.width + 0.3
    ey_ref = interp_periodic(track, ref.ey, s0)
    ey = ey_ref + jr.uniform(k_ey, (b,), minval=-1.0, maxval=1.0) * config.start_ey_m
    ey = jnp.clip(ey, -(interp_periodic(track, track.w_right, s0) - half), interp_periodic(track, track.w_left, s0) - half)
    epsi = interp_periodic(track, ref.slope, s0) + jr.uniform(k_psi, (b,), minval=-1.0, maxval=1.0) * config.start_epsi
    lo, hi = config.start_speed
    v = jr.uniform(k_v, (b,), minval=lo, maxval=hi) * interp_periodic(track, ref.v, s0)
    one = race_params(track, vehicle, 1)
    params = RaceParams(track=track, vehicle=jax.tree.map(lambda x: jnp.broadcast_to(x, (b,) + x.shape), one.vehicle),
                        mu_scale=jnp.ones((b, 1), jnp.float32))
    state = jax.vmap(lambda s, e, p, sp: init_state(one, s[None], e[None], sp[None], jnp.ones(1, bool), p[None]))(
        s0, ey, epsi, v)
    return params, state

"""The forward controller's steady-turn feed-forward against the car it drives."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxrace.control import forward as F
from jaxrace.control import lqr
from jaxrace.vehicle import dynamics as D
from jaxrace.vehicle import params as P

VEH = P.av21()
CTRL = F.make_forward_controller(VEH)
SPEEDS = np.array([20.0, 50.0, 80.0])
AY = 4.0  # m/s^2: the tyres' near-linear range at every speed
KAPPA = AY / SPEEDS**2  # 1/m
STEPS = 800  # 8 s: settled


@jax.jit
def _steady_curvature(steer, v):
    """Curvature r / vx the car settles at with a fixed steer command, speed held at v (flat road)."""

    def one(steer, v):
        def body(s, _):
            accel = 2.0 * (v - s.vx) + P.resistance_accel(VEH, s.vx)
            return D.step(VEH, s, D.Controls(steer, accel), D.flat_road()), None

        s0 = D.make_state(vx=v, steer=steer, ax=P.resistance_accel(VEH, v))
        s, _ = jax.lax.scan(body, s0, None, length=STEPS)
        return s.r / s.vx

    return jax.vmap(one)(steer, v)


def _feedforward(ctrl, v):
    """lqr_steer at the steady error state x* (the feedback cancels): the feed-forward steer."""
    sched = ctrl.schedule
    delta = []
    for vx, kappa in zip(v, KAPPA):
        k_us = float(jnp.interp(vx, sched.speeds, ctrl.understeer_at_speed))
        d_ss = float(sched.wheelbase) * kappa + k_us * vx * vx * kappa
        epsi_ss = (-float(sched.lr) + float(jnp.interp(vx, sched.speeds, ctrl.epsi_ss_gradient_at_speed))
                   * vx * vx) * kappa
        car = D.make_state(vx=vx, steer=d_ss)
        x = jnp.asarray([0.0, 0.0, epsi_ss, 0.0], jnp.float32)
        delta.append(float(F.lqr_steer(ctrl, car, x, kappa, kappa)))
        assert delta[-1] == pytest.approx(d_ss, rel=1e-5)
    return np.asarray(delta)


def test_feedforward_steer_holds_the_turn_at_speed():
    """The feed-forward alone keeps the car on the turn's curvature at every speed."""
    delta = _feedforward(CTRL, SPEEDS)
    kappa = np.asarray(_steady_curvature(jnp.asarray(delta, jnp.float32), jnp.asarray(SPEEDS, jnp.float32)))
    np.testing.assert_allclose(kappa, KAPPA, rtol=0.03)
    # Its understeer gradient is the car's at the loads of steady running at the speed.
    cf, cr = P.cornering_stiffness(VEH, jnp.asarray(CTRL.schedule.speeds))
    np.testing.assert_allclose(CTRL.understeer_at_speed, lqr.understeer_gradient(VEH.mass, VEH.lf, VEH.lr, cf, cr),
                               rtol=1e-6)
    assert float(CTRL.understeer_at_speed[0]) == pytest.approx(float(CTRL.understeer), rel=0.2)


def test_static_load_feedforward_would_run_wide_at_speed():
    """The static-load understeer gradient is right standing and far too small at 80 m/s."""
    static = CTRL.replace(understeer_at_speed=jnp.full_like(CTRL.understeer_at_speed, CTRL.understeer))
    delta = _feedforward(static, SPEEDS)
    kappa = np.asarray(_steady_curvature(jnp.asarray(delta, jnp.float32), jnp.asarray(SPEEDS, jnp.float32)))
    assert kappa[0] == pytest.approx(KAPPA[0], rel=0.1)
    assert kappa[-1] < 0.8 * KAPPA[-1]  # runs wide: the car understeers more than the static figure says

"""Vehicle model: parameters, physics invariants, reference agreement, jit/vmap.

Compiled functions are shared at module level with fixed shapes (a batch of
`B` cars, chunks of `T` steps), so the whole file compiles only a handful of
programs.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
import pytest

from jaxrace.vehicle import dynamics as D
from jaxrace.vehicle import params as P
from jaxrace.vehicle import reference as R

PARAMS = P.av21()
B = 8  # cars per shared rollout
T = 500  # steps per rollout chunk (5 s)
DT = D.DEFAULT_DT
F32 = jnp.float32


def _f(a):
    return jnp.asarray(a, F32)


def _road(bank=0.0, epsi=0.0, mu_scale=1.0, drag_scale=1.0, downforce_scale=1.0, n=B):
    vals = [bank, epsi, mu_scale, drag_scale, downforce_scale]
    return D.Road(*[_f(np.broadcast_to(np.asarray(v, float), (n,))) for v in vals])


def _state(n=B, **kw):
    return D.CarState(
        *[_f(np.broadcast_to(np.asarray(kw.get(k, 0.0), float), (n,))) for k in R.STATE_FIELDS]
    )


@jax.jit
def _rollout(s0, steer_seq, accel_seq, v_target, kp, comp, road):
    """B cars, T steps. accel = accel_seq + kp (v_target - vx) + comp * resistance.

    Returns the final state and the trajectory (fields of shape (B, T)).
    """

    def one(s0, steer_seq, accel_seq, v_target, kp, comp, road):
        def body(s, inp):
            steer, accel = inp
            accel = accel + kp * (v_target - s.vx) + comp * P.resistance_accel(PARAMS, s.vx)
            s = D.step(PARAMS, s, D.Controls(steer, accel), road)
            return s, s

        return jax.lax.scan(body, s0, (steer_seq, accel_seq))

    return jax.vmap(one)(s0, steer_seq, accel_seq, v_target, kp, comp, road)


def _per_step(v):
    """Scalar, per-car (B,) or per-step (B, T) input as a (B, T) float32 array."""
    v = np.asarray(v, float)
    return _f(np.broadcast_to(v.reshape(-1, 1) if v.ndim == 1 else v, (B, T)))


def rollout(s0, steer=0.0, accel=0.0, v_target=0.0, kp=0.0, comp=0.0, road=None, chunks=1):
    """Run `chunks` x T steps; steer/accel broadcast to (B, T) (same every chunk)."""
    road = _road() if road is None else road
    steer, accel = (_per_step(v) for v in (steer, accel))
    extra = [_f(np.broadcast_to(np.asarray(v, float), (B,))) for v in (v_target, kp, comp)]
    trajs = []
    s = s0
    for _ in range(chunks):
        s, traj = _rollout(s, steer, accel, *extra, road)
        trajs.append(traj)
    traj = jax.tree.map(lambda *xs: np.concatenate([np.asarray(x) for x in xs], axis=1), *trajs)
    return s, traj


# ---------------------------------------------------------------------------
# Parameters
# ---------------------------------------------------------------------------


def test_params_defaults_and_helpers():
    p = PARAMS
    P.check_params(p)
    leaves = jax.tree.leaves(p)
    assert all(leaf.dtype == F32 for leaf in leaves)
    assert p.gear_ratios.shape == (6,)
    assert abs(float(p.wheelbase) - 2.9718) < 1e-4
    cf, cr = P.cornering_stiffness(p)
    fz_f = float(p.mass) * P.GRAVITY * float(p.lr) / float(p.wheelbase)
    assert float(cf) == pytest.approx(
        float(p.b_f * p.c_f * p.d_f * p.mu) * fz_f, rel=1e-5
    )
    assert 0.0 < float(cf) < float(cr)  # the rear axle is the stiffer, as identified

    pb = P.broadcast(p, 5)
    P.check_params(pb)
    assert pb.mass.shape == (5,) and pb.gear_ratios.shape == (5, 6)
    with pytest.raises(ValueError, match="num_cars"):
        P.broadcast(p, 0)
    with pytest.raises(ValueError, match="max_steer"):
        P.check_params(p.replace(max_steer=_f(1.2)))
    with pytest.raises(ValueError, match="mass"):
        P.check_params(p.replace(mass=_f(np.nan)))

    key = jr.PRNGKey(0)
    pr = P.randomize(key, pb, 0.1)
    assert jax.tree.map(jnp.shape, pr) == jax.tree.map(jnp.shape, pb)
    ratio = np.asarray(pr.mass / pb.mass)
    assert np.all(np.abs(ratio - 1.0) <= 0.1 + 1e-6) and np.ptp(ratio) > 0
    np.testing.assert_array_equal(pr.lf, pb.lf)  # geometry is not jittered
    pr2 = P.randomize(key, pb, 0.1)
    np.testing.assert_array_equal(pr.mass, pr2.mass)
    with pytest.raises(ValueError, match="scale"):
        P.randomize(key, pb, 1.5)


def test_ggv_limits_plausible():
    v = jnp.array([0.0, 20.0, 40.0, 60.0, 80.0])
    ax_drive, ax_brake, ay = (np.asarray(a) for a in P.ggv_limits(PARAMS, v))
    assert np.all(ax_drive > 0) and np.all(ax_brake > 0) and np.all(ay > 0)
    # Traction-limited near 1.1 g at low speed, power-limited at speed: the
    # request is the published P eta / v plus the engine drag it overcomes
    # first, so net of the drivetrain drag it is P eta / v less the spin loss.
    assert 9.0 < ax_drive[0] < 13.0
    p = PARAMS
    net = ax_drive[-1] - float(P.drivetrain_drag_force(p, 80.0) / p.mass)
    assert net == pytest.approx(
        float((p.max_power_w * p.driveline_eff / 80.0 - p.driveline_drag * 80.0) / p.mass), rel=1e-4
    )
    # Downforce adds lateral grip: about 1.6 g standing, more at speed.
    assert 15.0 < ay[0] < 17.0 and np.all(np.diff(ay) > 0)
    assert np.all(ax_brake <= float(p.max_brake_force / p.mass) + 1e-4)
    # Less grip, less of everything that is grip-limited.
    low = P.ggv_limits(PARAMS, v, mu_scale=0.5)
    assert np.all(np.asarray(low[2]) < ay) and float(low[0][0]) < ax_drive[0]


def test_ggv_matches_dynamics():
    """Full throttle / full brake in the model give the ggv figures (flat road)."""
    for v in (10.0, 50.0, 80.0):
        ax_drive, ax_brake, _ = (float(a) for a in P.ggv_limits(PARAMS, v))
        res = float(P.resistance_accel(PARAMS, v))
        for cmd, want in ((D.ACCEL_CMD_LIMIT, ax_drive - res), (-D.ACCEL_CMD_LIMIT, -ax_brake - res)):
            s = D.make_state(vx=v, ax=cmd)
            d = D.derivatives(PARAMS, s, D.Controls(_f(0.0), _f(cmd)), D.flat_road())
            assert float(d.vx) == pytest.approx(want, rel=2e-3, abs=1e-3), (v, cmd)


def test_engine_braking_in_gear():
    """Closed-throttle engine drag: zero at standstill, continuous through the gears, as the reference."""
    v = np.linspace(0.0, 95.0, 9501)  # 0.01 m/s apart
    f = np.asarray(P.engine_brake_force(PARAMS, _f(v)), np.float64)
    assert f[0] == 0.0 and np.all(f[1:] > 0.0)
    # Continuous: the gear change blends over the rev limiter's band, so no
    # 0.01 m/s step changes it by more than a few tens of newtons, while
    # each upshift drops it by hundreds.
    assert np.abs(np.diff(f)).max() < 30.0
    assert f[np.searchsorted(v, 26.0)] - f[np.searchsorted(v, 28.0)] > 300.0
    # The NumPy reference, written per gear, agrees.
    p = R.params_to_numpy(PARAMS)
    np.testing.assert_allclose(f, R.engine_brake_force(p, v), rtol=2e-5, atol=1e-3)
    # (In a rev limiter's band the force falls 35 kN per m/s, so float32 speeds cost 1e-4 there.)
    np.testing.assert_allclose(np.asarray(P.drive_force_limit(PARAMS, _f(v))), R.drive_force_limit(p, v),
                               rtol=1e-4, atol=1e-2)
    # Finite gradients at standstill, in the clutch band and across a gear change.
    grad = jax.jit(jax.vmap(jax.grad(lambda x: P.drivetrain_drag_force(PARAMS, x))))
    g = np.asarray(grad(_f([0.0, 3.0, 26.6, 26.7, 60.0])))
    assert np.all(np.isfinite(g))


def test_requests_add_to_engine_braking():
    """accel = a + resistance_accel gives a net a on both sides of zero: drive cancels, brakes add."""
    for v in (15.0, 45.0, 75.0):
        res = float(P.resistance_accel(PARAMS, v))
        most = float(P.ggv_limits(PARAMS, v)[0]) - res  # the engine's net limit at v
        for a in (-6.0, -2.0, -res, -0.2, 0.0, 0.2, 0.9 * most):
            cmd = a + res
            s = D.make_state(vx=v, ax=cmd)
            d = D.derivatives(PARAMS, s, D.Controls(_f(0.0), _f(cmd)), D.flat_road())
            assert float(d.vx) == pytest.approx(a, abs=2e-3), (v, a)


# ---------------------------------------------------------------------------
# Physics invariants
# ---------------------------------------------------------------------------


def test_straight_line_stays_straight():
    s0 = _state(vx=np.linspace(0.0, 85.0, B))
    accel = np.linspace(-13.0, 10.0, B)
    _, traj = rollout(s0, steer=0.0, accel=accel)
    for k in ("y", "yaw", "vy", "r", "steer"):
        assert np.abs(getattr(traj, k)).max() == 0.0, k
    assert np.all(traj.vx >= 0.0)


def test_mirror_symmetry():
    t = np.arange(T) * DT
    steer = np.stack([0.02 * np.sin(2 * np.pi * 0.8 * t) * (1 + i / B) for i in range(B)])
    accel = np.stack([4.0 * np.cos(2 * np.pi * 0.3 * t) for _ in range(B)])
    vx0 = np.linspace(4.0, 80.0, B)
    _, left = rollout(_state(vx=vx0), steer=steer, accel=accel)
    _, right = rollout(_state(vx=vx0), steer=-steer, accel=accel)
    for k in ("x", "vx", "ax"):
        np.testing.assert_allclose(getattr(left, k), getattr(right, k), rtol=1e-6, atol=1e-5)
    for k in ("y", "yaw", "vy", "r", "steer"):
        np.testing.assert_allclose(getattr(left, k), -getattr(right, k), rtol=1e-6, atol=1e-5)
    assert np.abs(left.y).max() > 1.0  # it did turn


def test_coasting_slows_monotonically():
    """accel = 0 is a closed throttle: engine braking, drag and rolling slow the car."""
    vx0 = np.array([85.0, 60.0, 30.0, 10.0, 5.0, 2.0, 0.5, 0.0])
    steer = np.array([0.0, 0.0, 0.0, 0.0, 0.01, 0.05, 0.1, 0.0])
    _, traj = rollout(_state(vx=vx0), steer=steer, accel=0.0, chunks=2)
    spd = np.hypot(traj.vx, traj.vy)
    spd = np.concatenate([vx0[:, None], spd], 1)
    dv = np.diff(spd, axis=1)
    assert np.all(dv <= 1e-6), dv.max()
    moving = spd[:, :-1] > 0.05
    assert np.all(dv[moving] < 0.0)
    assert np.all(traj.vx[:, -1] < vx0 + 1e-6) and traj.vx[-1, -1] == 0.0


def _linear_yaw_rate(v, delta, ax_state):
    """Steady-state yaw rate of the linear bicycle with the model's loads."""
    p = {k: float(np.asarray(v_)) for k, v_ in vars(PARAMS).items() if k != "gear_ratios"}
    m, lf, lr = p["mass"], p["lf"], p["lr"]
    L = lf + lr
    q = 0.5 * p["rho"] * v * v
    # Load transfer from the net rear tyre force: the request less the drivetrain drag.
    dfz = (m * ax_state - float(P.drivetrain_drag_force(PARAMS, v))) * p["cog_height"] / L
    fz_f = m * P.GRAVITY * lr / L + q * p["cl_a_front"] - dfz
    fz_r = m * P.GRAVITY * lf / L + q * p["cl_a_rear"] + dfz
    cf = p["b_f"] * p["c_f"] * p["d_f"] * p["mu"] * fz_f
    cr = p["b_r"] * p["c_r"] * p["d_r"] * p["mu"] * fz_r
    k_us = m / L * (lr / cf - lf / cr)  # understeer gradient, rad per m/s^2
    return v * delta / (L + k_us * v * v), k_us


def test_steady_state_cornering_matches_linear_bicycle():
    speeds = np.array([10.0, 15.0, 20.0, 25.0, 30.0, 40.0, 50.0, 60.0])
    ay_target = 1.0  # m/s^2: linear range of the tyres
    delta = np.array([ay_target * 2.9718 / v**2 for v in speeds])  # kinematic guess
    s, traj = rollout(_state(vx=speeds), steer=delta, v_target=speeds, kp=2.0, comp=1.0, chunks=2)
    vx, r, ax = np.asarray(s.vx), np.asarray(s.r), np.asarray(s.ax)
    assert np.all(np.abs(vx - speeds) < 0.05 * speeds)
    assert np.all(np.abs(traj.r[:, -50:].std(1)) < 1e-4)  # settled
    for i, v in enumerate(speeds):
        want, k_us = _linear_yaw_rate(vx[i], delta[i], ax[i])
        assert r[i] == pytest.approx(want, rel=0.01), (v, r[i], want)
    assert k_us > 0  # the AV-21 set understeers mildly


def test_low_speed_matches_kinematic_bicycle():
    """Below v_blend_low the car follows the kinematic bicycle exactly."""
    t = np.arange(T) * DT
    speeds = np.linspace(0.5, 2.5, B)
    steer = np.stack([0.25 * np.sin(2 * np.pi * 0.4 * t + i) for i in range(B)])
    s0 = _state(vx=speeds)
    _, traj = rollout(s0, steer=steer, v_target=speeds, kp=2.0, comp=1.0)
    L, lr = float(PARAMS.wheelbase), float(PARAMS.lr)
    # Independent kinematic bicycle driven by the model's own speed and wheel angle.
    delta = np.concatenate([np.zeros((B, 1)), traj.steer[:, :-1]], 1)
    v = np.concatenate([speeds[:, None], traj.vx[:, :-1]], 1)
    beta = np.arctan(lr * np.tan(delta) / L)
    yaw = np.zeros(B)
    pos = np.zeros((B, 2))
    err = 0.0
    for k in range(T):
        spd = v[:, k] / np.cos(beta[:, k])  # vx is the forward component
        yaw_rate = v[:, k] * np.tan(delta[:, k]) / L
        pos += DT * spd[:, None] * np.stack([np.cos(yaw + beta[:, k]), np.sin(yaw + beta[:, k])], 1)
        yaw += DT * yaw_rate
        err = max(err, np.abs(pos - np.stack([traj.x[:, k], traj.y[:, k]], 1)).max())
    assert err < 0.02, err
    r_kin = traj.vx * np.tan(traj.steer) / L
    assert np.abs(traj.r - r_kin).max() < 2e-3
    assert np.abs(traj.vy - lr * traj.r).max() < 2e-3


def test_top_speed_is_power_limited():
    s0 = _state(vx=np.full(B, 60.0))
    s, traj = rollout(s0, steer=0.0, accel=10.0, chunks=8)  # 40 s flat out
    v_top = float(np.asarray(s.vx)[0])
    assert abs(traj.vx[0, -1] - traj.vx[0, -200]) < 0.05  # settled
    p = PARAMS
    v_redline = float(p.redline_rpm * P.RPM_TO_RAD_S * p.wheel_radius / (p.gear_ratios[-1] * p.final_drive))
    assert v_top < v_redline - 1.0  # power, not the rev limiter, sets it
    # Balance: the full request meets the coast-down resistance, to 1 %.
    assert float(P.drive_force_limit(p, v_top)) == pytest.approx(
        float(P.resistance_accel(p, v_top) * p.mass), rel=0.01
    )
    # Power and drag area set it: P eta = v (aero drag + rolling) alone, found
    # by bisection, gives a top speed within 2 % (the driveline's spin loss
    # is all the drivetrain drag costs at full throttle).
    m, q = float(p.mass), 0.5 * float(p.rho)

    def excess(v):  # drive power minus aero drag and rolling resistance, per m/s
        down = q * float(p.cl_a_front + p.cl_a_rear) * v * v
        resist = q * float(p.cd_a) * v * v + float(p.c_roll) * (m * P.GRAVITY + down)
        return float(p.max_power_w * p.driveline_eff) / v - resist

    lo, hi = 50.0, 120.0
    for _ in range(60):
        lo, hi = ((lo + hi) / 2, hi) if excess((lo + hi) / 2) > 0 else (lo, (lo + hi) / 2)
    assert v_top < lo and v_top == pytest.approx(lo, rel=0.02), (v_top, lo)


def test_banking_allows_faster_cornering():
    """Same speed, full lock, speed held: a 20 deg bank gives a tighter circle."""
    speed = np.full(B, 50.0)
    bank = np.array([0.0, math.radians(20.0)] * (B // 2))
    road = _road(bank=bank)
    lock = float(PARAMS.max_steer)
    s, traj = rollout(
        _state(vx=speed), steer=lock, v_target=speed, kp=3.0, comp=1.0, road=road, chunks=2
    )
    curvature = np.asarray(s.r) / np.asarray(s.vx)
    ay = curvature * np.asarray(s.vx) ** 2
    flat, banked = ay[0], ay[1]
    assert banked > 1.1 * flat, (flat, banked)
    # Flat: the tyres cap it near the ggv lateral limit at that speed.
    assert flat < 1.05 * float(P.ggv_limits(PARAMS, float(s.vx[0]))[2])


def test_friction_scale_limits_cornering():
    speed = np.full(B, 40.0)
    mu = np.array([1.0, 0.6] * (B // 2))
    lock = float(PARAMS.max_steer)
    road = _road(mu_scale=mu)
    s, _ = rollout(_state(vx=speed), steer=lock, v_target=speed, kp=3.0, comp=1.0, road=road)
    ay = np.asarray(s.r * s.vx)
    assert ay[1] < 0.7 * ay[0]


def test_standstill_and_no_reverse():
    """Brakes (and rolling resistance on the flat) hold a stopped car."""
    accel = np.array([-13.0, -50.0, 0.0, -1.0, -13.0, -13.0, -50.0, -13.0])
    s0 = _state(ax=accel)  # brakes already applied
    banked = np.array([0, 0, 0, 0, 1, 1, 1, 1], float)  # brakes beat the slope
    side = np.array([1, 1, 1, 1, 1, -1, 1, -1])
    road = _road(bank=0.4 * banked * side, epsi=banked * np.linspace(-3.0, 3.0, B))
    steer = np.linspace(-0.3, 0.3, B)
    _, traj = rollout(s0, steer=steer, accel=accel, road=road)
    assert np.all(traj.vx == 0.0)
    assert np.abs(traj.x).max() == 0.0 and np.abs(traj.y).max() == 0.0
    # Then drive off: it moves forward.
    s, _ = rollout(s0, accel=5.0)
    assert np.all(np.asarray(s.vx) > 10.0)


# ---------------------------------------------------------------------------
# Reference, jit / vmap, robustness
# ---------------------------------------------------------------------------


def test_reference_agrees_over_10s():
    t = np.arange(2 * T) * DT
    vx0 = np.linspace(15.0, 75.0, B)
    gain = 8.0 * float(PARAMS.wheelbase) / vx0**2  # up to about 8 m/s^2 lateral
    steer = np.stack([gain[i] * (np.sin(2 * np.pi * 0.5 * t + i) + 0.3 * (i % 3)) for i in range(B)])
    accel = np.stack([3.0 * np.sin(2 * np.pi * 0.15 * t + 2 * i) for i in range(B)])
    road_arr = np.stack(
        [np.linspace(0.0, 0.3, B), np.linspace(-0.1, 0.1, B), np.linspace(0.8, 1.1, B),
         np.linspace(0.6, 1.0, B), np.linspace(0.9, 1.0, B)], -1
    )
    road = D.Road(*[_f(road_arr[:, i]) for i in range(5)])
    s = _state(vx=vx0)
    states = []
    for c in range(2):
        s, traj = _rollout(s, _f(steer[:, c * T:(c + 1) * T]), _f(accel[:, c * T:(c + 1) * T]),
                           _f(np.zeros(B)), _f(np.zeros(B)), _f(np.zeros(B)), road)
        states.append(R.state_to_array(traj))
    jx = np.concatenate(states, 1)  # (B, 2T, 8)
    p = R.params_to_numpy(PARAMS)
    ref = np.zeros((B, 8))
    ref[:, 3] = vx0
    road_ref = road_arr.astype(np.float32).astype(np.float64)
    out = []
    for k in range(2 * T):
        u = np.stack([steer[:, k], accel[:, k]], -1).astype(np.float32).astype(np.float64)
        ref = R.reference_step_batch(p, ref, u, road_ref, DT)
        out.append(ref)
    ref = np.stack(out, 1)
    pos_err = np.hypot(jx[..., 0] - ref[..., 0], jx[..., 1] - ref[..., 1]).max()
    assert pos_err < 0.05, pos_err
    np.testing.assert_allclose(jx[..., 3], ref[..., 3], atol=5e-3)
    np.testing.assert_allclose(jx[..., 5], ref[..., 5], atol=1e-4)
    assert np.abs(ref[..., 1]).max() > 10.0  # a real manoeuvre
    # One car through the scalar entry point, a few steps.
    one = R.reference_step(p, ref[0, 0], [0.01, 1.0], road_ref[0], DT)
    assert one.shape == (8,) and np.all(np.isfinite(one))


def _random_inputs(key, n):
    ks = jr.split(key, 16)
    u = lambda k, lo, hi: jr.uniform(k, (n,), F32, lo, hi)  # noqa: E731
    s = D.CarState(
        x=u(ks[0], -1e3, 1e3), y=u(ks[1], -1e3, 1e3), yaw=u(ks[2], -10.0, 10.0),
        vx=u(ks[3], 0.0, 100.0), vy=u(ks[4], -30.0, 30.0), r=u(ks[5], -5.0, 5.0),
        steer=u(ks[6], -0.279, 0.279), ax=u(ks[7], -50.0, 50.0),
    )
    c = D.Controls(steer=u(ks[8], -10.0, 10.0), accel=u(ks[9], -1e3, 1e3))
    road = D.Road(
        bank=u(ks[10], -0.6, 0.6), epsi=u(ks[11], -4.0, 4.0), mu_scale=u(ks[12], 0.0, 2.0),
        drag_scale=u(ks[13], 0.0, 2.0), downforce_scale=u(ks[14], 0.0, 2.0),
    )
    return s, c, road


_step_jit = jax.jit(D.step, static_argnames=("substeps", "scheme"))
_deriv_jit = jax.jit(D.derivatives)
_step_vmap = jax.jit(jax.vmap(D.step, in_axes=(0, 0, 0, 0)))


@pytest.mark.parametrize("batched", [False, True])
def test_jit_and_vmap_agree(batched):
    n = 16
    s, c, road = _random_inputs(jr.PRNGKey(1), n)
    s = s.replace(vx=s.vx * 0.9)
    pb = P.broadcast(PARAMS, n)
    if batched:
        out = _step_vmap(pb, s, c, road)
        for i in range(0, n, 5):
            pick = lambda t: jax.tree.map(lambda a: a[i], t)  # noqa: E731
            one = _step_jit(PARAMS, pick(s), pick(c), pick(road))
            for k in R.STATE_FIELDS:
                np.testing.assert_allclose(getattr(out, k)[i], getattr(one, k), rtol=1e-5, atol=1e-5)
    else:
        pick = lambda t: jax.tree.map(lambda a: a[3], t)  # noqa: E731
        args = (PARAMS, pick(s), pick(c), pick(road))
        for f_jit, f in ((_step_jit, D.step), (_deriv_jit, D.derivatives)):
            a, b = f_jit(*args), f(*args)
            for k in R.STATE_FIELDS:
                np.testing.assert_allclose(getattr(a, k), getattr(b, k), rtol=1e-5, atol=1e-4)
                assert getattr(a, k).dtype == F32


@jax.jit
def _extreme_rollout(params, s, c, road):
    def body(s, _):
        s = jax.vmap(D.step)(params, s, c, road)
        return s, jnp.all(jnp.stack([jnp.all(jnp.isfinite(v)) for v in jax.tree.leaves(s)]))

    return jax.lax.scan(body, s, None, length=100)


def test_no_nan_under_extreme_inputs():
    n = 1024
    s, c, road = _random_inputs(jr.PRNGKey(2), n)
    # A slice of named corner cases: standstill, full lock, full brake at top speed.
    s = s.replace(
        vx=s.vx.at[:64].set(0.0).at[64:128].set(90.0),
        vy=s.vy.at[:64].set(0.0),
        r=s.r.at[:64].set(0.0),
    )
    c = c.replace(steer=c.steer.at[:32].set(1.0).at[128:160].set(-1.0), accel=c.accel.at[64:128].set(-50.0))
    key = jr.PRNGKey(3)
    params = P.randomize(key, P.broadcast(PARAMS, n), 0.3)
    final, finite = _extreme_rollout(params, s, c, road)
    assert bool(jnp.all(finite))
    assert float(final.vx.min()) >= 0.0
    assert float(jnp.abs(final.steer).max()) <= float(params.max_steer.max()) + 1e-6
    assert float(jnp.abs(final.yaw).max()) <= math.pi + 1e-5


def test_gradients_finite_at_standstill_and_speed():
    def loss(state_vec, ctrl_vec):
        s = D.CarState(*[state_vec[i] for i in range(8)])
        out = D.step(PARAMS, s, D.Controls(ctrl_vec[0], ctrl_vec[1]), D.flat_road())
        return out.x + out.y + out.vx + out.vy + out.r + out.yaw + D.speed(out)

    g = jax.jit(jax.grad(loss, argnums=(0, 1)))
    for vx, steer in ((0.0, 0.0), (0.0, 0.3), (2.0, 0.1), (4.5, 0.05), (80.0, 0.02)):
        sv = _f([0, 0, 0, vx, 0, 0, steer, 0])
        gs, gc = g(sv, _f([steer, 1.0]))
        assert np.all(np.isfinite(gs)) and np.all(np.isfinite(gc)), (vx, steer)
    assert np.isfinite(float(jax.grad(lambda v: D.speed(D.make_state(vx=v)))(0.0)))


def test_no_recompilation_with_new_values():
    # A wrapper of its own: jit caches are shared by every jit of D.step.
    f = jax.jit(lambda p, s, c, r, dt: D.step(p, s, c, r, dt))
    s1, c1, r1 = (jax.tree.map(lambda a: a[0], t) for t in _random_inputs(jr.PRNGKey(4), 2))
    s2, c2, r2 = (jax.tree.map(lambda a: a[1], t) for t in _random_inputs(jr.PRNGKey(4), 2))
    f(PARAMS, s1, c1, r1, 0.01)
    f(PARAMS.replace(mass=_f(900.0)), s2, c2, r2, 0.02)
    assert f._cache_size() == 1


def test_helpers():
    s = D.make_state(vx=3.0, vy=4.0, yaw=math.pi / 2)
    assert float(D.speed(s)) == pytest.approx(5.0)
    vxw, vyw = D.world_velocity(s)
    assert float(vxw) == pytest.approx(-4.0, abs=1e-5) and float(vyw) == pytest.approx(3.0, abs=1e-5)
    x = jnp.linspace(-40.0, 40.0, 20001)
    sin_x, cos_x = D._sincos(x)
    assert float(jnp.abs(sin_x - jnp.sin(x)).max()) < 2e-6
    assert float(jnp.abs(cos_x - jnp.cos(x)).max()) < 2e-6
    assert float(jnp.abs(D._atan(x) - jnp.arctan(x)).max()) < 5e-7
    t = jnp.linspace(-1.5 * math.pi, 1.5 * math.pi, 20001)
    assert float(jnp.abs(D._sin_mf(t) - jnp.sin(t)).max()) < 1e-6
    with pytest.raises(ValueError, match="vx"):
        D.make_state(vx=-1.0)
    with pytest.raises(ValueError, match="substeps"):
        D.step(PARAMS, s, D.Controls(_f(0.0), _f(0.0)), D.flat_road(), substeps=0)
    with pytest.raises(ValueError, match="scheme"):
        D.step(PARAMS, s, D.Controls(_f(0.0), _f(0.0)), D.flat_road(), scheme="leapfrog")

"""Tests for the differentiable discrete LQR (jaxrace.control.lqr).

python-control and scipy are the references. Accuracy checks run under x64
(``jax.enable_x64`` as a context manager, scoped to each test by the ``x64``
fixture); the float32 check turns it off inside the test.
"""

from __future__ import annotations

import control
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg
import scipy.signal
from jax.test_util import check_grads

from jaxrace.control import lqr

# AV-21-like numbers (racing-facts.md section 3), axle stiffnesses in N/rad.
AV21 = dict(mass=815.0, lf=1.6785, lr=1.2933, iz=1000.0, cf=2.0e5, cr=2.5e5)
DT = 0.01  # s
SPEEDS = (10.0, 25.0, 40.0, 55.0, 70.0, 90.0)  # m/s
WEIGHTS = (  # (diag Q, R)
    ((1.0, 0.1, 1.0, 0.1), 1.0),
    ((10.0, 1.0, 5.0, 0.1), 100.0),
    ((1e-2, 0.0, 1e-2, 0.0), 1e-2),
    ((1.0, 0.0, 0.0, 0.0), 10.0),
)


@pytest.fixture
def x64():
    with jax.enable_x64(True):
        yield


pytestmark = pytest.mark.usefixtures("x64")


# --------------------------------------------------------------------------
# NumPy references


def np_lateral_model(vx, mass, lf, lr, iz, cf, cr):
    """Rajamani's error model written out plainly (racing-facts.md 4.1)."""
    a = np.zeros((4, 4))
    a[0, 1] = 1.0
    a[1, 1] = -(cf + cr) / (mass * vx)
    a[1, 2] = (cf + cr) / mass
    a[1, 3] = (-lf * cf + lr * cr) / (mass * vx)
    a[2, 3] = 1.0
    a[3, 1] = (-lf * cf + lr * cr) / (iz * vx)
    a[3, 2] = (lf * cf - lr * cr) / iz
    a[3, 3] = -(lf**2 * cf + lr**2 * cr) / (iz * vx)
    b = np.array([[0.0], [cf / mass], [0.0], [lf * cf / iz]])
    e = np.array([[0.0], [(-lf * cf + lr * cr) / (mass * vx) - vx], [0.0], [-(lf**2 * cf + lr**2 * cr) / (iz * vx)]])
    return a, b, e


def np_discrete_model(vx, dt=DT, **params):
    a, b, e = np_lateral_model(vx, **params)
    ad, bde, *_ = scipy.signal.cont2discrete((a, np.hstack([b, e]), np.eye(4), np.zeros((4, 2))), dt, method="zoh")
    return ad, bde[:, :1], bde[:, 1:]


def jax_discrete_model(vx, dt=DT, **params):
    a, b, e = lqr.lateral_error_model(vx, **params)
    return lqr.discretize(a, b, e, dt)


def random_system(seed, n, m, radius=1.3):
    rng = np.random.default_rng(seed)
    a = rng.standard_normal((n, n))
    a *= radius / np.abs(np.linalg.eigvals(a)).max()  # open-loop unstable
    b = rng.standard_normal((n, m))
    c = rng.standard_normal((n, n))
    d = rng.standard_normal((m, m))
    return a, b, c.T @ c + 0.1 * np.eye(n), d.T @ d + 0.1 * np.eye(m)


def riccati_residual(a, b, q, r, p):
    m = r + b.T @ p @ b
    return a.T @ p @ a - p - a.T @ p @ b @ np.linalg.solve(m, b.T @ p @ a) + q


def rel_err(x, ref):
    return np.abs(np.asarray(x) - ref).max() / np.abs(ref).max()


# --------------------------------------------------------------------------
# The error model and its discretisation


@pytest.mark.parametrize("vx", SPEEDS)
def test_lateral_model_matches_numpy_reference(vx):
    a, b, e = lqr.lateral_error_model(vx, **AV21)
    a_ref, b_ref, e_ref = np_lateral_model(vx, **AV21)
    np.testing.assert_allclose(a, a_ref, rtol=1e-14, atol=1e-12)
    np.testing.assert_allclose(b, b_ref, rtol=1e-14)
    np.testing.assert_allclose(e, e_ref, rtol=1e-14)


@pytest.mark.parametrize("vx", SPEEDS)
def test_discretize_matches_scipy_zoh(vx):
    ad, bd, ed = jax_discrete_model(vx, **AV21)
    ad_ref, bd_ref, ed_ref = np_discrete_model(vx, **AV21)
    np.testing.assert_allclose(ad, ad_ref, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(bd, bd_ref, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(ed, ed_ref, rtol=1e-12, atol=1e-14)


# --------------------------------------------------------------------------
# DARE / DLQR against python-control


@pytest.mark.parametrize("vx", SPEEDS)
@pytest.mark.parametrize("weights", WEIGHTS)
def test_dlqr_matches_control_on_lateral_model(vx, weights):
    q, r = np.diag(weights[0]), np.array([[weights[1]]])
    ad, bd, _ = np_discrete_model(vx, **AV21)
    k, p = lqr.dlqr(ad, bd, q, r)
    k_ref, p_ref, _ = control.dlqr(ad, bd, q, r)
    assert rel_err(p, p_ref) < 1e-6
    assert rel_err(k, k_ref) < 1e-6
    p_dare = lqr.dare(ad, bd, q, r)
    x_ref, _, g_ref = control.dare(ad, bd, q, r)
    assert rel_err(p_dare, x_ref) < 1e-6
    assert rel_err(k, g_ref) < 1e-6
    assert np.abs(riccati_residual(ad, bd, q, r, np.asarray(p))).max() < 1e-10 * np.abs(p_ref).max()


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("n, m", [(4, 1), (4, 2), (6, 3)])
def test_dare_matches_control_on_random_systems(seed, n, m):
    a, b, q, r = random_system(seed, n, m)
    p = np.asarray(lqr.dare(a, b, q, r))
    p_ref, _, k_ref = control.dare(a, b, q, r)
    assert rel_err(p, p_ref) < 1e-6
    k, _ = lqr.dlqr(a, b, q, r)
    assert rel_err(k, k_ref) < 1e-6
    np.testing.assert_array_equal(p, p.T)
    assert np.abs(riccati_residual(a, b, q, r, p)).max() < 1e-9 * np.abs(p).max()
    assert np.abs(np.linalg.eigvals(a - b @ np.asarray(k))).max() < 1.0


def test_dare_float32_within_1e_4():
    with jax.enable_x64(False):
        for vx in SPEEDS:
            for diag_q, r in WEIGHTS:
                ad, bd, _ = jax_discrete_model(jnp.float32(vx), **AV21)
                q, rr = np.diag(diag_q).astype(np.float32), np.array([[r]], np.float32)
                k, p = lqr.dlqr(ad, bd, q, rr)
                assert k.dtype == jnp.float32 and p.dtype == jnp.float32
                # Reference: the same float32 matrices, solved in float64.
                k_ref, p_ref, _ = control.dlqr(np.float64(ad), np.float64(bd), np.float64(q), np.float64(rr))
                assert rel_err(np.float64(p), p_ref) < 1e-4
                assert rel_err(np.float64(k), k_ref) < 1e-4


def test_dare_symmetrises_weights():
    a, b, q, r = random_system(7, 4, 2)
    skew = np.triu(np.ones((4, 4)), 1)
    skew = skew - skew.T
    np.testing.assert_allclose(lqr.dare(a, b, q + 0.3 * skew, r), lqr.dare(a, b, q, r), rtol=1e-12)


# --------------------------------------------------------------------------
# Gradients


def test_check_grads_dare():
    a, b, q, r = random_system(3, 4, 2, radius=1.1)
    check_grads(lqr.dare, (a, b, q, r), order=1, modes=["rev"], eps=1e-6, rtol=1e-5, atol=1e-6)


def test_check_grads_dlqr_lateral_second_order():
    ad, bd, _ = np_discrete_model(40.0, **AV21)
    q, r = np.diag([1.0, 0.1, 1.0, 0.1]), np.array([[2.0]])

    def gain(a, b, q, r):
        return lqr.dlqr(a, b, q, r)[0]

    check_grads(gain, (ad, bd, q, r), order=2, modes=["rev"], eps=1e-6, rtol=1e-4, atol=1e-6)


def test_stein_solvers_match_scipy():
    rng = np.random.default_rng(0)
    a = rng.standard_normal((5, 5))
    a *= 0.97 / np.abs(np.linalg.eigvals(a)).max()
    c = rng.standard_normal((5, 5))
    ref = scipy.linalg.solve_discrete_lyapunov(a, c)  # X = A X A' + C
    for method in ("kron", "doubling"):
        np.testing.assert_allclose(lqr.solve_stein(a, c, method=method), ref, rtol=1e-10, atol=1e-10)


K_WEIGHTS = np.array([1.0, -0.3, 2.0, 0.5])  # fixed scalarisation of K


def reference_objective(vx, cf, diag_q, r):
    params = dict(AV21, cf=cf)
    ad, bd, _ = np_discrete_model(vx, **params)
    k, _, _ = control.dlqr(ad, bd, np.diag(diag_q), np.array([[r]]))
    return float(k[0] @ K_WEIGHTS)


def jax_objective(vx, cf, diag_q, r):
    params = dict(AV21, cf=cf)
    ad, bd, _ = jax_discrete_model(vx, **params)
    k, _ = lqr.dlqr(ad, bd, jnp.diag(diag_q), jnp.reshape(r, (1, 1)))
    return k[0] @ K_WEIGHTS


OBJECTIVE_GRAD = jax.jit(jax.grad(jax_objective, argnums=(0, 1, 2, 3)))


def central_difference(f, x, h):
    return (f(x + h) - f(x - h)) / (2.0 * h)


@pytest.mark.parametrize("vx", (12.0, 45.0, 85.0))
def test_gradients_match_finite_differences_of_control(vx):
    cf, diag_q, r = AV21["cf"], np.array([1.0, 0.2, 3.0, 0.1]), 5.0
    grads = OBJECTIVE_GRAD(vx, cf, jnp.asarray(diag_q), r)
    g_vx, g_cf, g_q, g_r = (np.asarray(g) for g in grads)

    rel = 1e-4  # finite-difference step relative to the value
    fd_vx = central_difference(lambda v: reference_objective(v, cf, diag_q, r), vx, rel * vx)
    fd_cf = central_difference(lambda c: reference_objective(vx, c, diag_q, r), cf, rel * cf)
    fd_r = central_difference(lambda x: reference_objective(vx, cf, diag_q, x), r, rel * r)
    def objective_q(i):
        return lambda x: reference_objective(vx, cf, diag_q + x * np.eye(4)[i], r)

    fd_q = np.array([central_difference(objective_q(i), 0.0, rel * diag_q[i]) for i in range(4)])
    # Finite-difference noise is about 1e-9 relative here; the implicit gradient
    # lands within it, so 1e-6 leaves a wide margin.
    np.testing.assert_allclose(g_vx, fd_vx, rtol=1e-6)
    np.testing.assert_allclose(g_cf, fd_cf, rtol=1e-6)
    np.testing.assert_allclose(g_r, fd_r, rtol=1e-6)
    np.testing.assert_allclose(g_q, fd_q, rtol=1e-6, atol=1e-6 * np.abs(fd_q).max())


def test_float32_gradients_match_float64():
    diag_q = np.array([1.0, 0.2, 3.0, 0.1])
    g64 = [np.asarray(g) for g in OBJECTIVE_GRAD(45.0, AV21["cf"], jnp.asarray(diag_q), 5.0)]
    with jax.enable_x64(False):
        f32 = jnp.float32
        g32 = OBJECTIVE_GRAD(f32(45.0), f32(AV21["cf"]), jnp.asarray(diag_q, f32), f32(5.0))
        assert all(g.dtype == jnp.float32 for g in g32)
        for x, y in zip(g32, g64):
            assert rel_err(np.float64(x), y) < 1e-4


def test_low_speed_guard_is_finite_with_finite_gradient():
    diag_q = jnp.array([1.0, 0.1, 1.0, 0.1])
    for vx in (0.0, 1e-9, -3.0):
        grads = OBJECTIVE_GRAD(vx, AV21["cf"], diag_q, 1.0)
        assert all(np.all(np.isfinite(g)) for g in grads)
        assert grads[0] == 0.0  # the model is frozen below VX_MIN
        assert np.isfinite(jax_objective(vx, AV21["cf"], diag_q, 1.0))
    # Below VX_MIN the model is the one at VX_MIN.
    for x, y in zip(lqr.lateral_error_model(0.0, **AV21), lqr.lateral_error_model(lqr.VX_MIN, **AV21)):
        np.testing.assert_array_equal(x, y)


# --------------------------------------------------------------------------
# jit / vmap (the public functions are jitted themselves; the checks are that
# a jitted pipeline equals the pieces called one by one, and vmap equals a loop)


def lateral_gain(vx, diag_q, r):
    ad, bd, _ = jax_discrete_model(vx, **AV21)
    return lqr.dlqr(ad, bd, jnp.diag(diag_q), jnp.reshape(r, (1, 1)))[0][0]


def test_jit_and_vmap_match_unjitted_and_unbatched():
    systems = [random_system(s, 4, 1) for s in range(4)]
    a, b, q, r = (np.stack(x) for x in zip(*systems))
    k_batch, p_batch = jax.vmap(lqr.dlqr)(a, b, q, r)
    for i in range(len(systems)):
        k_i, p_i = lqr.dlqr(a[i], b[i], q[i], r[i])
        np.testing.assert_allclose(k_batch[i], k_i, rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(p_batch[i], p_i, rtol=1e-12, atol=1e-14)

    vxs = jnp.asarray(SPEEDS)
    diag_q = jnp.array([1.0, 0.1, 1.0, 0.1])
    gain_jit = jax.jit(lateral_gain)
    k_vmap = jax.vmap(gain_jit, in_axes=(0, None, None))(vxs, diag_q, 2.0)
    for i, vx in enumerate(SPEEDS):
        k_pieces = lateral_gain(vx, diag_q, 2.0)
        np.testing.assert_allclose(gain_jit(vx, diag_q, 2.0), k_pieces, rtol=1e-12)
        np.testing.assert_allclose(k_vmap[i], k_pieces, rtol=1e-12)


def test_vmapped_gradient_matches_unbatched():
    systems = [random_system(s, 4, 1) for s in range(3)]
    a, b, q, r = (np.stack(x) for x in zip(*systems))

    def loss(a, b, q, r):
        return jnp.sum(lqr.dlqr(a, b, q, r)[0] ** 2)

    grad = jax.jit(jax.grad(loss, argnums=(0, 1, 2, 3)))
    g_batch = jax.vmap(grad)(a, b, q, r)
    for i in range(3):
        for x, y in zip(g_batch, grad(a[i], b[i], q[i], r[i])):
            np.testing.assert_allclose(x[i], y, rtol=1e-10, atol=1e-14)


# --------------------------------------------------------------------------
# Gain schedule (one grid everywhere, so the schedule compiles once)

SCHEDULE_SPEEDS = np.arange(10.0, 91.0, 5.0)  # m/s, S = 17
SCHEDULE_Q = np.diag([1.0, 0.1, 1.0, 0.1])
SCHEDULE_R = np.array([[1.0]])


@pytest.fixture
def schedule(x64):
    return lqr.build_gain_schedule(SCHEDULE_SPEEDS, SCHEDULE_Q, SCHEDULE_R, DT, **AV21)


def test_schedule_matches_control_and_closes_stable_loops(schedule):
    assert schedule.gains.shape == (len(SCHEDULE_SPEEDS), 4)
    for i, vx in enumerate(SCHEDULE_SPEEDS):
        ad, bd, _ = np_discrete_model(vx, **AV21)
        k_ref, _, _ = control.dlqr(ad, bd, SCHEDULE_Q, SCHEDULE_R)
        assert rel_err(schedule.gains[i], k_ref[0]) < 1e-6
        radius = np.abs(np.linalg.eigvals(ad - bd @ np.asarray(schedule.gains[i])[None, :])).max()
        assert radius < 1.0


def test_gain_at_exact_at_grid_linear_between_clamped_outside(schedule):
    speeds, gains = np.asarray(schedule.speeds), np.asarray(schedule.gains)
    for i, vx in enumerate(speeds):
        np.testing.assert_array_equal(lqr.gain_at(schedule, vx), gains[i])
    for i in range(len(speeds) - 1):
        for w in (0.25, 0.5, 0.9):
            vx = (1 - w) * speeds[i] + w * speeds[i + 1]
            np.testing.assert_allclose(lqr.gain_at(schedule, vx), (1 - w) * gains[i] + w * gains[i + 1], rtol=1e-12)
    np.testing.assert_array_equal(lqr.gain_at(schedule, 0.0), gains[0])
    np.testing.assert_array_equal(lqr.gain_at(schedule, 200.0), gains[-1])
    # Any shape of vx; vmap and op-by-op evaluation agree.
    vxs = jnp.linspace(0.0, 120.0, 37)
    batched = lqr.gain_at(schedule, vxs)
    assert batched.shape == (37, 4)
    np.testing.assert_allclose(jax.vmap(lambda v: lqr.gain_at(schedule, v))(vxs), batched, rtol=1e-14)
    with jax.disable_jit():
        np.testing.assert_allclose(lqr.gain_at(schedule, vxs), batched, rtol=1e-14)  # XLA may fuse to FMA
    ref = np.stack([np.interp(vxs, speeds, gains[:, j]) for j in range(4)], -1)
    np.testing.assert_allclose(batched, ref, rtol=1e-12)


def test_per_speed_weights_match_separate_solves_and_shared_broadcast(schedule):
    num = len(SCHEDULE_SPEEDS)
    scales = np.geomspace(0.3, 3.0, num)
    qs = SCHEDULE_Q[None] * scales[:, None, None]
    rs = np.geomspace(0.1, 100.0, num)
    per_speed = lqr.build_gain_schedule(SCHEDULE_SPEEDS, qs, rs, DT, **AV21)
    np.testing.assert_array_equal(
        per_speed.gains, lqr.build_gain_schedule(SCHEDULE_SPEEDS, qs, rs[:, None, None], DT, **AV21).gains
    )
    for i in (0, num // 2, num - 1):
        single = lqr.build_gain_schedule(SCHEDULE_SPEEDS[i : i + 1], qs[i], rs[i], DT, **AV21)
        np.testing.assert_allclose(per_speed.gains[i], single.gains[0], rtol=1e-12)
    # A single-speed schedule is constant.
    np.testing.assert_array_equal(lqr.gain_at(single, 10.0), single.gains[0])
    assert lqr.gain_at(single, jnp.zeros((2, 3))).shape == (2, 3, 4)
    # Shared weights equal the same weights repeated per speed.
    repeated = lqr.build_gain_schedule(
        SCHEDULE_SPEEDS, np.stack([SCHEDULE_Q] * num), np.full(num, SCHEDULE_R[0, 0]), DT, **AV21
    )
    np.testing.assert_array_equal(repeated.gains, schedule.gains)


def test_schedule_gradient_wrt_per_speed_weights_and_no_recompile():
    speeds = jnp.array([20.0, 60.0])

    @jax.jit
    def loss(log_q, log_r):
        q = SCHEDULE_Q * jnp.exp(log_q)[:, None, None]
        sched = lqr.build_gain_schedule(speeds, q, jnp.exp(log_r), DT, **AV21)
        return jnp.sum(lqr.gain_at(sched, jnp.array([30.0, 45.0])) @ K_WEIGHTS)

    args = (jnp.zeros(2), jnp.array([0.0, 1.0]))
    loss(*args)
    loss(args[0] + 0.5, args[1] - 0.5)
    assert loss._cache_size() == 1  # new values, no recompilation
    check_grads(loss, args, order=1, modes=["rev"], eps=1e-6, rtol=1e-5)


# --------------------------------------------------------------------------
# Feed-forward


def test_understeer_gradient_value_and_sign():
    m, lf, lr, cf, cr = (AV21[k] for k in ("mass", "lf", "lr", "cf", "cr"))
    k_us = lqr.understeer_gradient(m, lf, lr, cf, cr)
    np.testing.assert_allclose(k_us, m / (lf + lr) * (lr / cf - lf / cr), rtol=1e-14)
    assert lqr.understeer_gradient(m, lf, lr, cf, 2.0 * cr) > 0  # stiffer rear axle understeers


@pytest.mark.parametrize("vx", (15.0, 60.0, 88.0))
def test_feedforward_settles_steady_turn_at_zero_lateral_error(vx, schedule):
    kappa = 1.0 / 232.0  # LVMS turn core
    sched = schedule
    k = np.asarray(lqr.gain_at(sched, vx))
    ad, bd, ed = np_discrete_model(vx, **AV21)
    p = {key: AV21[key] for key in ("mass", "lf", "lr", "cf", "cr")}
    delta_ff = float(lqr.steady_state_feedforward(vx, kappa, k_epsi=k[2], **p))
    np.testing.assert_allclose(delta_ff, lqr.feedforward_at(sched, vx, kappa), rtol=1e-12)
    # Fixed point of x+ = Ad x + Bd (-K x + delta_ff) + Ed vx kappa.
    lhs = np.eye(4) - ad + bd @ k[None, :]
    x_ss = np.linalg.solve(lhs, bd[:, 0] * delta_ff + ed[:, 0] * vx * kappa)
    assert abs(x_ss[0]) < 1e-9
    epsi_ss = lqr.steady_state_heading_error(vx, kappa, p["mass"], p["lf"], p["lr"], p["cr"])
    np.testing.assert_allclose(x_ss[2], epsi_ss, rtol=1e-9)
    np.testing.assert_allclose(x_ss[[1, 3]], 0.0, atol=1e-12)
    # Without the heading-error term the car settles off the line.
    delta_plain = float(lqr.steady_state_feedforward(vx, kappa, **p))
    x_plain = np.linalg.solve(lhs, bd[:, 0] * delta_plain + ed[:, 0] * vx * kappa)
    assert abs(x_plain[0]) > 1e-4


# --------------------------------------------------------------------------
# Input validation


def test_bad_inputs_fail_with_named_values():
    a, b, q, r = random_system(0, 4, 1)
    with pytest.raises(ValueError, match="R must be"):
        lqr.dare(a, b, q, np.eye(2))
    with pytest.raises(ValueError, match="B must be"):
        lqr.dlqr(a, b.T, q, r)
    with pytest.raises(ValueError, match="strictly increasing"):
        lqr.build_gain_schedule(np.array([10.0, 30.0, 20.0]), q, r, DT, **AV21)
    with pytest.raises(ValueError, match="dt must be positive"):
        lqr.build_gain_schedule(np.array([10.0, 20.0]), q, r, 0.0, **AV21)
    with pytest.raises(ValueError, match="Q must have shape"):
        lqr.build_gain_schedule(np.array([10.0, 20.0]), np.stack([q] * 3), r, DT, **AV21)
    with pytest.raises(ValueError, match="solve_stein"):
        lqr.solve_stein(np.eye(3), np.eye(4))

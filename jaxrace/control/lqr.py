r"""Differentiable discrete LQR for the lateral error model, and its gain schedule.

Lateral error dynamics (Rajamani, *Vehicle Dynamics and Control*, sec. 2.5,
with axle cornering stiffnesses ``cf``, ``cr`` in N/rad, i.e. Rajamani's
``2 C_alpha``). State ``x = [e_y, de_y/dt, e_psi, de_psi/dt]``, input the
front road-wheel angle ``delta``, disturbance ``psi_dot_des = vx * kappa``::

    dx/dt = A x + B delta + E psi_dot_des

    A = [[0, 1,                           0,                 0                            ],
         [0, -(cf+cr)/(m vx),             (cf+cr)/m,         (-lf cf + lr cr)/(m vx)      ],
         [0, 0,                           0,                 1                            ],
         [0, (-lf cf + lr cr)/(iz vx),    (lf cf - lr cr)/iz, -(lf^2 cf + lr^2 cr)/(iz vx)]]
    B = [0, cf/m, 0, lf cf/iz]^T
    E = [0, (-lf cf + lr cr)/(m vx) - vx, 0, -(lf^2 cf + lr^2 cr)/(iz vx)]^T

Discretisation is an exact zero-order hold over ``dt`` (both ``delta`` and
``psi_dot_des`` held): ``expm(dt [[A, B, E], [0, 0, 0]]) = [[Ad, Bd, Ed], [0, I, 0], [0, 0, I]]``.

Discrete LQR: minimise ``sum_k x_k' Q x_k + u_k' R u_k`` subject to
``x_{k+1} = A x_k + B u_k``. The value matrix ``P`` solves the discrete
algebraic Riccati equation (DARE)::

    A' P A - P - A' P B (R + B' P B)^{-1} B' P A + Q = 0,

and ``u = -K x`` with ``K = (R + B' P B)^{-1} B' P A`` (python-control's
``control.dlqr`` convention).

The DARE is solved by the structure-preserving doubling algorithm (SDA of
E. K.-W. Chu, H.-Y. Fan, W.-W. Lin and co-authors). With ``G = B R^{-1} B'``, start from
``A_0 = A, G_0 = G, H_0 = Q`` and iterate, with ``W_k = I + G_k H_k``::

    A_{k+1} = A_k W_k^{-1} A_k
    G_{k+1} = G_k + A_k W_k^{-1} G_k A_k'
    H_{k+1} = H_k + A_k' H_k W_k^{-1} A_k

``H_k -> P`` quadratically: the error falls like ``rho(A - BK)^(2^(k+1))``,
so the steps needed grow only like ``log2(1 / (1 - rho))``. The AV-21 model
at ``dt = 0.01`` (closed-loop ``rho`` up to about 0.999) converges in 15; the
fixed default of 50 leaves a wide margin. After convergence ``A_k`` underflows
to zero and the iterates stay put. The count is static (``lax.fori_loop``),
so the solve is jit- and vmap-able.

Gradients come from implicit differentiation of the DARE (``jax.custom_vjp``),
not from unrolling the iteration. At the solution, with ``Acl = A - B K``,
a perturbation obeys the Stein (discrete Lyapunov) equation::

    dP = Acl' dP Acl + dQ + K' dR K + (dA - dB K)' P Acl + Acl' P (dA - dB K),

so for a cotangent ``P_bar`` the adjoint ``Y`` solves ``Y = Acl Y Acl' + sym(P_bar)``
and ``Q_bar = Y``, ``R_bar = K Y K'``, ``A_bar = 2 P Acl Y``,
``B_bar = -2 P Acl Y K'``. Only the symmetric parts of ``Q`` and ``R`` are
used (they are symmetrised on entry) and ``P`` is returned exactly symmetric.
The Stein equation is solved directly as the ``n^2 x n^2`` linear system
``(I - Acl (x) Acl) vec(Y) = vec(C)`` (``solve_stein``): for n = 4 that is one
16 x 16 LU, exact to rounding however close ``rho(Acl)`` is to 1, with no
iteration count to choose; above n = 8 (cost ``n^6``) Smith's doubling is
used instead. The backward pass is itself differentiable (reverse over
reverse works); forward mode (``jax.jvp``, ``jacfwd``) is not defined.

Feed-forward for a steady turn of curvature ``kappa`` (Rajamani eq. 3.12,
axle stiffnesses): with ``L = lf + lr`` and the understeer gradient
``K_us = m (lr cr - lf cf) / (L cf cr)`` (rad per m/s^2), the steady state of
the error model has ``e_y = 0`` and ``e_psi = e_psi_ss`` when::

    delta_ff = (L + K_us vx^2) kappa + k_epsi * e_psi_ss,
    e_psi_ss = (-lr + lf m vx^2 / (cr L)) kappa,

where ``k_epsi = K[2]`` is the heading-error gain of ``u = -K x + delta_ff``.
The first term alone (``k_epsi = 0``) is the steer of the steady turn itself
(kinematic plus understeer); the second offsets the feedback
``-k_epsi * e_psi_ss`` that the turn's unavoidable heading error would
otherwise add, which would leave the car settled off the line (``e_y != 0``).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

NUM_STATES = 4  # [e_y (m), de_y/dt (m/s), e_psi (rad), de_psi/dt (rad/s)]
VX_MIN = 1.0  # m/s; the error model is frozen below this speed (it is singular at 0)
SDA_ITERS = 50  # doubling steps of the DARE solve; converged long before
KRON_MAX_STATES = 8  # Stein adjoint by Kronecker solve up to this n, doubling above


# --------------------------------------------------------------------------
# Small helpers


def _sym(x):
    return 0.5 * (x + jnp.swapaxes(x, -1, -2))


def _float_dtype(*xs):
    # Python floats are weak, so float32 arrays stay float32 and ints promote.
    return jnp.result_type(float, *xs)


def _concrete(x):
    """``np.asarray(x)`` when ``x`` holds values on the host, else ``None``."""
    if isinstance(x, jax.core.Tracer):
        return None
    return np.asarray(x)


def _check_positive(name, x):
    value = _concrete(x)
    if value is not None and not np.all(value > 0):
        raise ValueError(f"{name} must be positive, got {value!r}")


# --------------------------------------------------------------------------
# Stein equation X = A X A' + C


def _stein_kron(a, c):
    n = a.shape[-1]
    # Row-major vec: vec(A X A') = kron(A, A) vec(X).
    lhs = jnp.eye(n * n, dtype=a.dtype) - jnp.kron(a, a)
    return jnp.linalg.solve(lhs, c.reshape(n * n)).reshape(n, n)


def _stein_doubling(a, c, num_iters):
    # Smith's doubling: X_{k+1} = X_k + A_k X_k A_k', A_{k+1} = A_k^2, so after
    # k steps X_k sums the first 2^k terms of sum_j A^j C A'^j.
    def body(_, carry):
        ak, xk = carry
        return ak @ ak, xk + ak @ xk @ ak.T

    _, x = jax.lax.fori_loop(0, num_iters, body, (a, c))
    return x


def solve_stein(a, c, *, method=None, num_iters=SDA_ITERS):
    """Solve the Stein (discrete Lyapunov) equation ``X = A X A' + C``.

    Args:
      a: (n, n) matrix with spectral radius below 1.
      c: (n, n) right-hand side.
      method: ``"kron"`` (dense ``n^2 x n^2`` solve, exact to rounding),
        ``"doubling"`` (Smith iteration, ``num_iters`` squarings) or ``None``
        to pick ``"kron"`` for ``n <= 8`` and ``"doubling"`` above.
      num_iters: squarings for ``"doubling"`` (static).

    Returns:
      (n, n) solution ``X``.
    """
    a = jnp.asarray(a)
    c = jnp.asarray(c)
    n = a.shape[-1]
    if a.shape != (n, n) or c.shape != (n, n):
        raise ValueError(f"solve_stein needs square a and c of one size, got {a.shape} and {c.shape}")
    if method is None:
        method = "kron" if n <= KRON_MAX_STATES else "doubling"
    if method == "kron":
        return _stein_kron(a, c)
    if method == "doubling":
        return _stein_doubling(a, c, num_iters)
    raise ValueError(f"method must be 'kron', 'doubling' or None, got {method!r}")


# --------------------------------------------------------------------------
# DARE and LQR


def _sda(a, b, q, r, num_iters):
    n = a.shape[-1]
    eye = jnp.eye(n, dtype=a.dtype)
    g = _sym(b @ jnp.linalg.solve(r, b.T))

    def body(_, carry):
        ak, gk, hk = carry
        w = eye + gk @ hk
        # One factorisation of W for both right-hand sides.
        w_inv_ag = jnp.linalg.solve(w, jnp.concatenate([ak, gk], axis=1))
        w_inv_a, w_inv_g = w_inv_ag[:, :n], w_inv_ag[:, n:]
        a_next = ak @ w_inv_a
        g_next = _sym(gk + ak @ w_inv_g @ ak.T)
        h_next = _sym(hk + ak.T @ hk @ w_inv_a)
        return a_next, g_next, h_next

    _, _, h = jax.lax.fori_loop(0, num_iters, body, (a, g, q))
    return h


def _gain(a, b, r, p):
    return jnp.linalg.solve(r + b.T @ p @ b, b.T @ p @ a)


@functools.partial(jax.custom_vjp, nondiff_argnums=(4,))
def _dare(a, b, q, r, num_iters):
    return _sym(_sda(a, b, q, r, num_iters))


def _dare_fwd(a, b, q, r, num_iters):
    p = _dare(a, b, q, r, num_iters)
    return p, (a, b, r, p)


def _dare_bwd(num_iters, res, p_bar):
    del num_iters
    a, b, r, p = res
    k = _gain(a, b, r, p)
    a_cl = a - b @ k
    y = solve_stein(a_cl, _sym(p_bar))
    p_acl_y = p @ a_cl @ y
    a_bar = 2.0 * p_acl_y
    b_bar = -2.0 * p_acl_y @ k.T
    q_bar = y
    r_bar = k @ y @ k.T
    return a_bar, b_bar, q_bar, r_bar


_dare.defvjp(_dare_fwd, _dare_bwd)


def _lqr_args(a, b, q, r):
    dtype = _float_dtype(a, b, q, r)
    a, b, q, r = (jnp.asarray(x, dtype) for x in (a, b, q, r))
    if a.ndim != 2 or a.shape[0] != a.shape[1]:
        raise ValueError(f"A must be square (n, n), got shape {a.shape}")
    n = a.shape[0]
    if b.ndim != 2 or b.shape[0] != n:
        raise ValueError(f"B must be (n, m) with n = {n}, got shape {b.shape}")
    m = b.shape[1]
    if q.shape != (n, n):
        raise ValueError(f"Q must be ({n}, {n}), got shape {q.shape}")
    if r.shape != (m, m):
        raise ValueError(f"R must be ({m}, {m}), got shape {r.shape}")
    return a, b, _sym(q), _sym(r)


@functools.partial(jax.jit, static_argnames=("num_iters",))
def dare(A, B, Q, R, *, num_iters=SDA_ITERS):
    """Stabilising solution of the discrete algebraic Riccati equation.

    Solves ``A' P A - P - A' P B (R + B' P B)^{-1} B' P A + Q = 0`` by the
    structure-preserving doubling algorithm with a static iteration count.
    Differentiable in all four inputs by implicit differentiation (reverse
    mode; ``jax.jvp``/``jacfwd`` are not defined for it). One system per call:
    ``jax.vmap`` it for many.

    Args:
      A: (n, n) state matrix.
      B: (n, m) input matrix; ``(A, B)`` stabilisable.
      Q: (n, n) state weight, symmetric positive semi-definite (only its
        symmetric part is used); ``(A, Q^(1/2))`` detectable.
      R: (m, m) input weight, symmetric positive definite.
      num_iters: doubling steps (static). The error falls like
        ``rho(A - B K)^(2^(k+1))``; the default 50 is far beyond convergence.

    Returns:
      (n, n) symmetric ``P`` in the inputs' float dtype.
    """
    a, b, q, r = _lqr_args(A, B, Q, R)
    return _dare(a, b, q, r, int(num_iters))


@functools.partial(jax.jit, static_argnames=("num_iters",))
def dlqr(A, B, Q, R, *, num_iters=SDA_ITERS):
    """Discrete-time LQR gain, with ``u = -K x`` as in ``control.dlqr``.

    Args:
      A: (n, n) state matrix.
      B: (n, m) input matrix.
      Q: (n, n) state weight.
      R: (m, m) input weight.
      num_iters: doubling steps of the DARE solve (static).

    Returns:
      ``(K, P)``: (m, n) gain ``K = (R + B' P B)^{-1} B' P A`` and the
      (n, n) DARE solution ``P``.
    """
    a, b, q, r = _lqr_args(A, B, Q, R)
    p = _dare(a, b, q, r, int(num_iters))
    return _gain(a, b, r, p), p


# --------------------------------------------------------------------------
# Lateral error model


@jax.jit
def lateral_error_model(vx, mass, lf, lr, iz, cf, cr):
    """Continuous-time lateral error dynamics at constant speed (Rajamani).

    Args:
      vx: () longitudinal speed, m/s. Below ``VX_MIN`` the model is frozen at
        ``VX_MIN`` (it is singular at standstill); no gradient flows there.
      mass: () kg.
      lf: () CoG to front axle, m.
      lr: () CoG to rear axle, m.
      iz: () yaw inertia, kg m^2.
      cf: () front axle cornering stiffness, N/rad.
      cr: () rear axle cornering stiffness, N/rad.

    Returns:
      ``(A, B, E)``: (4, 4), (4, 1) and (4, 1); ``dx/dt = A x + B delta
      + E psi_dot_des`` with ``x = [e_y, de_y/dt, e_psi, de_psi/dt]``.
    """
    dtype = _float_dtype(vx, mass, lf, lr, iz, cf, cr)
    vx, m, lf, lr, iz, cf, cr = (jnp.asarray(x, dtype) for x in (vx, mass, lf, lr, iz, cf, cr))
    # Inner half of the double-where trick: every 1/vx below sees vx_safe, so
    # neither the value nor the gradient ever meets 1/0 (a single
    # where(vx > VX_MIN, f(1/vx), ...) would still differentiate 1/vx at 0 and
    # turn the zero cotangent of the unused branch into inf * 0 = NaN). The
    # outer where is not needed: the low-speed model *is* the model at VX_MIN.
    vx_safe = jnp.where(vx > VX_MIN, vx, VX_MIN)
    c_sum = cf + cr
    c_mom = lr * cr - lf * cf  # N/rad * m; > 0 understeer-like yaw moment
    c_mom2 = lf * lf * cf + lr * lr * cr
    zero = jnp.zeros((), dtype)
    one = jnp.ones((), dtype)
    a = jnp.stack(
        [
            jnp.stack([zero, one, zero, zero]),
            jnp.stack([zero, -c_sum / (m * vx_safe), c_sum / m, c_mom / (m * vx_safe)]),
            jnp.stack([zero, zero, zero, one]),
            jnp.stack([zero, c_mom / (iz * vx_safe), -c_mom / iz, -c_mom2 / (iz * vx_safe)]),
        ]
    )
    b = jnp.stack([zero, cf / m, zero, lf * cf / iz])[:, None]
    e = jnp.stack([zero, c_mom / (m * vx_safe) - vx_safe, zero, -c_mom2 / (iz * vx_safe)])[:, None]
    return a, b, e


@jax.jit
def discretize(A, B, E, dt):
    """Exact zero-order-hold discretisation of ``dx/dt = A x + B u + E d``.

    Args:
      A: (n, n).
      B: (n, m).
      E: (n, p).
      dt: () step, s.

    Returns:
      ``(Ad, Bd, Ed)``: (n, n), (n, m), (n, p), from the matrix exponential
      of ``dt * [[A, B, E], [0, 0, 0]]`` (``jax.scipy.linalg.expm``, which
      gives NaN past its 16 squarings, i.e. for a norm above about 3e5).
    """
    dtype = _float_dtype(A, B, E, dt)
    a, b, e, dt = (jnp.asarray(x, dtype) for x in (A, B, E, dt))
    n, m, p = a.shape[0], b.shape[1], e.shape[1]
    top = jnp.concatenate([a, b, e], axis=1)
    aug = jnp.concatenate([top, jnp.zeros((m + p, n + m + p), dtype)], axis=0)
    phi = jax.scipy.linalg.expm(dt * aug)
    return phi[:n, :n], phi[:n, n : n + m], phi[:n, n + m :]


def with_steering_lag(A, B, E, tau):
    """Augments the error model with a first-order steering actuator.

    State ``[x; delta]`` with ``d delta / dt = (u - delta) / tau``: the
    command ``u`` reaches the road wheels through the lag, so an LQR designed
    on this model keeps its bandwidth below what the actuator can follow
    (the 4-state design ignores the lag and rings at high speed).

    Args:
      A: (n, n), B: (n, 1), E: (n, p) continuous-time model.
      tau: () steering time constant, s.

    Returns:
      ``(A5, B5, E5)``: (n+1, n+1), (n+1, 1), (n+1, p).
    """
    n = A.shape[0]
    dtype = _float_dtype(A, B, E, tau)
    a, b, e, tau = (jnp.asarray(x, dtype) for x in (A, B, E, tau))
    top = jnp.concatenate([a, b], axis=1)
    bottom = jnp.concatenate([jnp.zeros((1, n), dtype), -jnp.ones((1, 1), dtype) / tau], axis=1)
    a5 = jnp.concatenate([top, bottom], axis=0)
    b5 = jnp.concatenate([jnp.zeros((n, 1), dtype), jnp.ones((1, 1), dtype) / tau], axis=0)
    e5 = jnp.concatenate([e, jnp.zeros((1, e.shape[1]), dtype)], axis=0)
    return a5, b5, e5


# --------------------------------------------------------------------------
# Feed-forward


def understeer_gradient(mass, lf, lr, cf, cr):
    """Understeer gradient ``K_us = m (lr cr - lf cf) / (L cf cr)``.

    Args:
      mass: () kg.
      lf, lr: () CoG to front / rear axle, m.
      cf, cr: () axle cornering stiffnesses, N/rad.

    Returns:
      () rad per m/s^2 of lateral acceleration (> 0 understeer, < 0 oversteer).
    """
    return mass * (lr * cr - lf * cf) / ((lf + lr) * cf * cr)


def steady_state_heading_error(vx, kappa, mass, lf, lr, cr):
    """Heading error of the steady turn that has ``e_y = 0``.

    ``e_psi_ss = (-lr + lf m vx^2 / (cr L)) kappa``: minus the body side-slip
    angle of a steady turn of curvature ``kappa`` at speed ``vx``.

    Args:
      vx: (...) m/s.
      kappa: (...) path curvature, 1/m (> 0 left).
      mass: () kg.
      lf, lr: () CoG to front / rear axle, m.
      cr: () rear axle cornering stiffness, N/rad.

    Returns:
      (...) rad.
    """
    return (-lr + lf * mass * vx * vx / (cr * (lf + lr))) * kappa


def steady_state_feedforward(vx, kappa, mass, lf, lr, cf, cr, k_epsi=0.0):
    """Steady-turn steering feed-forward (Rajamani eq. 3.12, axle stiffnesses).

    ``delta_ff = (L + K_us vx^2) kappa + k_epsi * e_psi_ss``. With
    ``u = -K x + delta_ff`` and ``k_epsi = K[2]`` the steady state of the
    error model has ``e_y = 0`` (and ``e_psi = e_psi_ss``); with
    ``k_epsi = 0`` it is the plain kinematic-plus-understeer steer.

    Args:
      vx: (...) m/s.
      kappa: (...) path curvature, 1/m (> 0 left).
      mass: () kg.
      lf, lr: () CoG to front / rear axle, m.
      cf, cr: () axle cornering stiffnesses, N/rad.
      k_epsi: (...) heading-error gain ``K[2]``, rad/rad.

    Returns:
      (...) road-wheel angle, rad.
    """
    k_us = understeer_gradient(mass, lf, lr, cf, cr)
    epsi_ss = steady_state_heading_error(vx, kappa, mass, lf, lr, cr)
    return (lf + lr + k_us * vx * vx) * kappa + k_epsi * epsi_ss


# --------------------------------------------------------------------------
# Gain schedule


@struct.dataclass
class GainSchedule:
    """LQR gains on a speed grid, with what the steady-turn feed-forward needs.

    Attributes:
      speeds: (S,) strictly increasing grid speeds, m/s.
      gains: (S, 4) one gain row ``K`` per speed; ``steer = -K @ x`` with
        ``x = [e_y, de_y/dt, e_psi, de_psi/dt]``.
      wheelbase: () ``L = lf + lr``, m.
      understeer_gradient: () ``K_us``, rad per m/s^2.
      lr: () CoG to rear axle, m (the speed-free part of ``e_psi_ss``).
      epsi_ss_gradient: () ``lf m / (cr L)``, s^2/m: ``e_psi_ss =
        (-lr + epsi_ss_gradient vx^2) kappa``.
    """

    speeds: jax.Array
    gains: jax.Array
    wheelbase: jax.Array
    understeer_gradient: jax.Array
    lr: jax.Array
    epsi_ss_gradient: jax.Array


def _per_speed(name, x, num_speeds, shared_shapes, per_speed_shapes, target_shape):
    """Broadcast a shared or per-speed weight to (S, *target_shape)."""
    if x.shape in shared_shapes:
        return jnp.broadcast_to(x.reshape(target_shape), (num_speeds, *target_shape))
    if x.shape in per_speed_shapes:
        return x.reshape((num_speeds, *target_shape))
    allowed = " or ".join(map(str, shared_shapes + per_speed_shapes))
    raise ValueError(f"{name} must have shape {allowed}, got {x.shape}")


def build_gain_schedule(speeds, Q, R, dt, mass, lf, lr, iz, cf, cr, *, num_iters=SDA_ITERS, steer_tau=None):
    """LQR gains of the discretised lateral error model on a speed grid.

    Differentiable in every array argument (e.g. to learn ``Q``/``R`` per
    speed band through the DARE). Values are checked on the host when they
    are concrete; under ``jit`` only shapes are checked.

    Args:
      speeds: (S,) strictly increasing positive speeds, m/s.
      Q: (4, 4) shared or (S, 4, 4) per-speed state weight.
      R: () or (1, 1) shared, (S,) or (S, 1, 1) per-speed steer weight.
      dt: () control period, s.
      mass: () kg.
      lf, lr: () CoG to front / rear axle, m.
      iz: () yaw inertia, kg m^2.
      cf, cr: () axle cornering stiffnesses, N/rad.
      num_iters: doubling steps of each DARE solve (static).
      steer_tau: None for the 4-state design, or the steering lag (s): the
        model gains the actual road-wheel angle as a fifth state
        (:func:`with_steering_lag`), Q is (5, 5) and each gain row has 5
        entries, the last multiplying the actual steering angle.

    Returns:
      A ``GainSchedule``.
    """
    dtype = _float_dtype(speeds, Q, R, dt, mass, lf, lr, iz, cf, cr)
    speeds, q, r, dt, mass, lf, lr, iz, cf, cr = (
        jnp.asarray(x, dtype) for x in (speeds, Q, R, dt, mass, lf, lr, iz, cf, cr)
    )
    tau = None if steer_tau is None else jnp.asarray(steer_tau, dtype)
    if speeds.ndim != 1 or speeds.shape[0] < 1:
        raise ValueError(f"speeds must be a non-empty 1-D array, got shape {speeds.shape}")
    num_speeds = speeds.shape[0]
    for name, x in (("dt", dt), ("mass", mass), ("lf", lf), ("lr", lr), ("iz", iz), ("cf", cf), ("cr", cr)):
        if x.ndim != 0:
            raise ValueError(f"{name} must be a scalar, got shape {x.shape}")
        _check_positive(name, x)
    speeds_host = _concrete(speeds)
    if speeds_host is not None:
        if not np.all(speeds_host > 0):
            raise ValueError(f"speeds must be positive, got {speeds_host!r}")
        if not np.all(np.diff(speeds_host) > 0):
            raise ValueError(f"speeds must be strictly increasing, got {speeds_host!r}")
    n = NUM_STATES + (0 if tau is None else 1)
    q = _per_speed("Q", q, num_speeds, [(n, n)], [(num_speeds, n, n)], (n, n))
    r = _per_speed("R", r, num_speeds, [(), (1, 1)], [(num_speeds,), (num_speeds, 1, 1)], (1, 1))

    return _build_gain_schedule(speeds, q, r, dt, mass, lf, lr, iz, cf, cr, tau, num_iters=int(num_iters))


@functools.partial(jax.jit, static_argnames=("num_iters",))
def _build_gain_schedule(speeds, q, r, dt, mass, lf, lr, iz, cf, cr, tau, *, num_iters):
    def one(vx, q_s, r_s):
        a, b, e = lateral_error_model(vx, mass, lf, lr, iz, cf, cr)
        if tau is not None:
            a, b, e = with_steering_lag(a, b, e, tau)
        ad, bd, _ = discretize(a, b, e, dt)
        k, _ = dlqr(ad, bd, q_s, r_s, num_iters=num_iters)
        return k[0]

    gains = jax.vmap(one)(speeds, q, r)
    wheelbase = lf + lr
    return GainSchedule(
        speeds=speeds,
        gains=gains,
        wheelbase=wheelbase,
        understeer_gradient=understeer_gradient(mass, lf, lr, cf, cr),
        lr=lr,
        epsi_ss_gradient=lf * mass / (cr * wheelbase),
    )


@jax.jit
def gain_at(schedule, vx):
    """Gain row at speed ``vx``, linear between grid speeds, clamped at the ends.

    Exact (bit for bit) at grid speeds. Works for any shape of ``vx``.

    Args:
      schedule: a ``GainSchedule`` with ``S`` speeds.
      vx: (...) speed, m/s.

    Returns:
      (..., 4) gain rows; ``steer = -K @ x``.
    """
    speeds, gains = schedule.speeds, schedule.gains
    vx = jnp.asarray(vx, speeds.dtype)
    if speeds.shape[0] == 1:
        return jnp.broadcast_to(gains[0], (*vx.shape, gains.shape[-1]))
    idx = jnp.clip(jnp.searchsorted(speeds, vx, side="right") - 1, 0, speeds.shape[0] - 2)
    s0, s1 = speeds[idx], speeds[idx + 1]
    w = jnp.clip((vx - s0) / (s1 - s0), 0.0, 1.0)[..., None]
    return (1.0 - w) * gains[idx] + w * gains[idx + 1]


@jax.jit
def feedforward_at(schedule, vx, kappa):
    """Steady-turn feed-forward steer using the schedule's heading gain.

    ``delta_ff = (L + K_us vx^2) kappa + K[2](vx) e_psi_ss`` (see
    ``steady_state_feedforward``), so ``steer = -K(vx) @ x + delta_ff``
    settles a steady turn at ``e_y = 0``.

    Args:
      schedule: a ``GainSchedule``.
      vx: (...) speed, m/s.
      kappa: (...) path curvature, 1/m (> 0 left).

    Returns:
      (...) road-wheel angle, rad.
    """
    vx = jnp.asarray(vx, schedule.speeds.dtype)
    k_epsi = gain_at(schedule, vx)[..., 2]
    epsi_ss = (-schedule.lr + schedule.epsi_ss_gradient * vx * vx) * kappa
    return (schedule.wheelbase + schedule.understeer_gradient * vx * vx) * kappa + k_epsi * epsi_ss

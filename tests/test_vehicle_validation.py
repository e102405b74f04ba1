"""The car against identified data: the identified model itself, and the default car's checks.

The identified single-track model (:mod:`jaxrace.vehicle.identified`) is
checked on values worked out by hand in the comments; the default AV-21
parameters are checked against the real car's figures (cornering stiffness
at static load within 10 % of the identified axles', coast-down at 10-20 m/s
within 1.2-1.8 m/s^2) and a plausible peak slip angle.
"""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np
import pytest

from jaxrace.vehicle import dynamics as D
from jaxrace.vehicle import identified as I
from jaxrace.vehicle import params as P

ID = I.IdentifiedParams()
FRONT = ID.axle("front")
REAR = ID.axle("rear")


# ---------------------------------------------------------------------------
# The identified model, on hand-checked values
# ---------------------------------------------------------------------------


def test_identified_forces_at_zero_slip():
    # Front, alpha = 0: x = B Sh = 17 * 0.007 = 0.119; atan 0.119 = 0.118443
    # (series x - x^3/3 + x^5/5); phi = 0.119 - 0.2 (0.119 - 0.118443)
    # = 0.118889; atan phi = 0.118334; C atan phi = 1.67 * 0.118334 =
    # 0.197618; sin = 0.196334; Fy = 2651 * 0.196334 + 134.7 = 655.18 N.
    assert float(I.lateral_force(0.0, *FRONT)) == pytest.approx(655.18, abs=0.02)
    # Rear: x = 17.4 * 0.01 = 0.174; atan x = 0.172275; phi = 0.174 + 0.08
    # (0.174 - 0.172275) = 0.174138; atan phi = 0.172409; times 1.7 =
    # 0.293096; sin = 0.288917; Fy = 3452 * 0.288917 + 194.07 = 1191.41 N.
    assert float(I.lateral_force(0.0, *REAR)) == pytest.approx(1191.41, abs=0.02)
    # Odd about the curve's centre once the shifts are taken out.
    a = np.linspace(-0.3, 0.3, 61)
    np.testing.assert_allclose(I.lateral_force(a, *FRONT[:4]), -I.lateral_force(-a, *FRONT[:4]), atol=1e-9)


def test_identified_slopes():
    # Without shifts the slope at zero is B C D: 17 * 1.67 * 2651 = 75261.89 N/rad.
    assert float(I.lateral_force_slope(0.0, *FRONT[:4])) == pytest.approx(75261.89, rel=1e-9)
    # With the front shift, at alpha = 0 (x = 0.119, phi = 0.118889 above):
    # cos(0.197618) = 0.980530, 1 / (1 + phi^2) = 0.986062, 1 - E x^2 /
    # (1 + x^2) = 1 - 0.2 * 0.014161 / 1.014161 = 0.997207; product 0.96418,
    # times B C D gives 72566 N/rad: the shift costs 3.6 % of the slope.
    assert float(I.lateral_force_slope(0.0, *FRONT)) == pytest.approx(72566.0, rel=2e-5)
    # The chain rule agrees with a central difference everywhere on the curve.
    a = np.linspace(-0.4, 0.4, 81)
    h = 1e-6
    for axle in (FRONT, REAR):
        fd = (I.lateral_force(a + h, *axle) - I.lateral_force(a - h, *axle)) / (2 * h)
        np.testing.assert_allclose(I.lateral_force_slope(a, *axle), fd, rtol=1e-6, atol=1e-3)


def test_identified_zero_force_slip_and_trim():
    # Front: sin(C atan phi) = -Sv / D = -134.7 / 2651 = -0.050811, so
    # C atan phi = -0.050833, atan phi = -0.030439, phi = -0.030448; x from
    # x = phi + 0.2 (x - atan x), with x - atan x = x^3 / 3 = -9.4e-6, is
    # -0.030450; alpha0 = x / 17 - 0.007 = -0.008791 rad.
    a0_f = I.zero_force_slip(*FRONT)
    assert a0_f == pytest.approx(-0.008791, abs=2e-6)
    assert float(I.lateral_force(a0_f, *FRONT)) == pytest.approx(0.0, abs=1e-9)
    a0_r = I.zero_force_slip(*REAR)
    assert float(I.lateral_force(a0_r, *REAR)) == pytest.approx(0.0, abs=1e-9)
    # Trim at 20 m/s: vy0 = -20 tan(a0_r), delta0 = a0_f - a0_r; it is an
    # equilibrium (both derivatives vanish).
    delta0, vy0 = I.trim(ID, 20.0)
    assert vy0 == pytest.approx(-20.0 * math.tan(a0_r), rel=1e-12) and vy0 > 0.0
    assert delta0 == pytest.approx(a0_f - a0_r, rel=1e-12)
    vy_dot, r_dot = I.derivatives(ID, vy0, 0.0, delta0, 20.0)
    assert abs(float(vy_dot)) < 1e-9 and abs(float(r_dot)) < 1e-9


def test_identified_derivatives_by_hand():
    # Straight at 20 m/s, zero steer: both slip angles 0, so the forces are
    # those of test_identified_forces_at_zero_slip.
    # vy_dot = (1191.41 + 655.18) / 800 - 0 = 2.30824 m/s^2;
    # r_dot = (1.7 * 655.18 - 1.2 * 1191.41) / 1000 = -0.31589 rad/s^2.
    vy_dot, r_dot = I.derivatives(ID, 0.0, 0.0, 0.0, 20.0)
    assert float(vy_dot) == pytest.approx(2.30824, abs=2e-5)
    assert float(r_dot) == pytest.approx(-0.31589, abs=2e-5)


def test_identified_linear_steady_state():
    """Shift-free and E = 0, a small step settles where the linear bicycle says."""
    p = I.IdentifiedParams(e_f=0.0, e_r=0.0, sh_f=0.0, sh_r=0.0, sv_f=0.0, sv_r=0.0)
    v, delta = 20.0, 0.002
    _, r = I.simulate(p, np.full(600, delta), v, 0.01)
    cf, cr = p.b_f * p.c_f * p.d_f, p.b_r * p.c_r * p.d_r
    k_us = p.mass * (p.lr * cr - p.lf * cf) / (p.wheelbase * cf * cr)
    assert k_us == pytest.approx(I.linear_understeer_gradient(p, "bcd"), rel=1e-12)
    # Linear tyres give v delta / (L + K v^2); at these slip angles (under
    # 0.002 rad, B alpha < 0.04) the Magic Formula is linear to 1e-4.
    assert float(r[-1]) == pytest.approx(v * delta / (p.wheelbase + k_us * v * v), rel=1e-3)
    assert abs(r[-1] - r[-50]) < 1e-6  # settled


def test_identified_errors():
    with pytest.raises(ValueError, match="forward speed"):
        I.derivatives(ID, 0.0, 0.0, 0.0, 0.0)
    with pytest.raises(ValueError, match="forward speed"):
        I.simulate(ID, [0.0, 0.0], -1.0, 0.01)
    with pytest.raises(ValueError, match="dt"):
        I.simulate(ID, [0.0], 10.0, 0.0)
    with pytest.raises(ValueError, match="Sv"):
        I.zero_force_slip(17.0, 1.67, 100.0, 0.2, 0.0, 150.0)
    with pytest.raises(ValueError, match="axle"):
        ID.axle("middle")


# ---------------------------------------------------------------------------
# The default car against the identified figures
# ---------------------------------------------------------------------------


def test_default_stiffness_matches_identified_axles():
    """Static-load stiffness within 10 % of the identified axles' (the slope at zero force)."""
    cf, cr = (float(c) for c in P.cornering_stiffness(P.av21()))
    k = I.axle_stiffness(ID)
    assert k["front"]["at_zero_force"] == pytest.approx(75081.0, rel=1e-4)
    assert k["rear"]["at_zero_force"] == pytest.approx(101846.0, rel=1e-4)
    assert cf == pytest.approx(k["front"]["at_zero_force"], rel=0.10)
    assert cr == pytest.approx(k["rear"]["at_zero_force"], rel=0.10)
    # Within 10 % of the two other readings of the fit as well (B C D, and
    # the slope at zero slip the shifts lower by 3.6 / 6.9 %).
    for name in ("bcd", "at_zero_slip"):
        assert cf == pytest.approx(k["front"][name], rel=0.10), name
        assert cr == pytest.approx(k["rear"][name], rel=0.10), name


def test_default_peak_slip_angle_is_a_racing_slicks():
    """The default lateral curves peak between 4 and 10 deg and keep most of the peak beyond."""
    p = P.av21()
    alpha = jnp.linspace(0.0, 0.5 * math.pi, 20001)
    for b, c, e in ((p.b_f, p.c_f, p.e_f), (p.b_r, p.c_r, p.e_r)):
        f = np.asarray(D.magic_formula(alpha, b, c, e))
        peak = math.degrees(float(alpha[int(np.argmax(f))]))
        assert 4.0 < peak < 10.0, peak
        assert f.max() == pytest.approx(1.0, abs=1e-5)  # D is the peak
        assert f[-1] > 0.6  # a slick's plateau, not a cliff


def test_default_coast_down_window():
    """Throttle closed in gear at 10-20 m/s: 1.2-1.8 m/s^2, and resistance_accel predicts it."""
    p = P.av21()
    speeds = np.linspace(10.0, 20.0, 21)
    decel = []
    for v in speeds:
        d = D.derivatives(p, D.make_state(vx=v), D.Controls(jnp.float32(0.0), jnp.float32(0.0)), D.flat_road())
        decel.append(-float(d.vx))
    decel = np.asarray(decel)
    assert np.all((decel >= 1.2) & (decel <= 1.8)), decel
    np.testing.assert_allclose(decel, np.asarray(P.resistance_accel(p, jnp.asarray(speeds, jnp.float32))),
                               rtol=1e-5)
    # Most of it is the drivetrain's: aero and rolling alone give 0.2-0.4 m/s^2.
    drivetrain = np.asarray(P.drivetrain_drag_force(p, jnp.asarray(speeds, jnp.float32))) / float(p.mass)
    assert np.all(drivetrain > 0.7 * decel)

"""Solo-lap bookkeeping: the lap time interpolated inside the finishing step, the mean tracking error."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from jaxrace.control import laps as L


def test_lap_bookkeeping_gives_the_exact_lap_time_and_error():
    """A car covering v dt per step at a constant offset d: T = L / v (interpolated), error = d."""
    length, v, dt, d = 100.0, 7.3, 0.01, 0.42
    s0 = jnp.asarray([3.0, 50.0])
    m = L.init_lap(2)
    for k in range(2000):
        t = k * dt
        s_old, s_new = s0 + v * t, s0 + v * (t + dt)
        active = jnp.asarray([True, k < 500])  # the second car stops running after 5 s
        m = L.update_lap(m, length, s0, t, dt, s_old, s_new, jnp.full(2, d), active)
    assert bool(m.done[0]) and not bool(m.done[1])
    np.testing.assert_allclose(float(m.lap_time[0]), length / v, rtol=1e-5)
    assert np.isnan(float(m.lap_time[1]))
    np.testing.assert_allclose(float(m.err_sum[0] / m.steps[0]), d, rtol=1e-5)
    assert int(m.steps[0]) == int(np.ceil(length / v / dt))  # steps before the one that completes it
    assert int(m.steps[1]) == 500

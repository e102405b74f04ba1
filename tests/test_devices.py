"""Races split over several devices (jaxrace.race.devices) equal the races on one."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import pytest

# Runs in a fresh process: the device count is fixed when JAX starts.
PROGRAM = textwrap.dedent("""
    import jax, jax.numpy as jnp, jax.random as jr, numpy as np
    from jaxrace.race import grid
    from jaxrace.race.devices import check_divisible, in_blocks, over_devices, put_races
    from jaxrace.race.rollout import params_axes
    from jaxrace.race.state import RaceConfig
    from jaxrace.race.step import race_step
    from jaxrace.race.tracks import race_track
    from jaxrace.vehicle.dynamics import Controls

    assert jax.local_device_count() == 2
    params, state = grid.race_batch(jr.PRNGKey(3), race_track("lvms"), 6, 4, 4, start="pack")
    # Each race's leader brakes hard and the cars behind accelerate into it: contacts.
    controls = Controls(steer=jr.uniform(jr.PRNGKey(4), (6, 4), minval=-0.01, maxval=0.01),
                        accel=jnp.tile(jnp.array([-20.0, 4.0, 4.0, 4.0]), (6, 1)))
    axes = params_axes(params)
    step = jax.vmap(race_step, in_axes=(axes, 0, 0, None))

    def run(params, state, controls):
        def body(s, _):
            s, rec = step(params, s, controls, RaceConfig())
            return s, rec.contact
        return jax.lax.scan(body, state, None, length=150)

    one = jax.jit(run)(params, state, controls)
    split = jax.jit(over_devices(run, (axes, 0, 0), (0, 1)))(*put_races((params, state, controls), (axes, 0, 0)))
    # Split and, on each device, in blocks of one race (the records' race axis is axis 1).
    blocked = jax.jit(over_devices(in_blocks(run, (axes, 0, 0), (0, 1), 1), (axes, 0, 0), (0, 1)))(
        *put_races((params, state, controls), (axes, 0, 0)))
    assert len(split[0].s.sharding.device_set) == 2  # the races stayed on their devices
    assert int((np.asarray(one[1]) >= 0).sum()) > 0, "the braking leaders should be hit"
    for other in (split, blocked):
        np.testing.assert_array_equal(one[1], other[1])  # every contact, every step
        for name in ("laps", "active", "rank"):
            np.testing.assert_array_equal(getattr(one[0], name), getattr(other[0], name), err_msg=name)
        for name in ("s", "ey", "epsi"):
            np.testing.assert_allclose(getattr(one[0], name), getattr(other[0], name), rtol=0, atol=1e-4,
                                       err_msg=name)
        np.testing.assert_allclose(one[0].cars.vx, other[0].cars.vx, rtol=0, atol=1e-4)
    try:
        check_divisible(5)
    except ValueError as e:
        assert "5 races do not split evenly over 2 devices" in str(e), e
    else:
        raise AssertionError("5 races over 2 devices should be refused")
    assert check_divisible(6) == 2
    print("ok")
""")


@pytest.mark.slow
def test_races_split_over_two_devices_and_in_blocks_equal_the_races_on_one():
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2", JAXRACE_HUGE_PAGES="0")
    out = subprocess.run([sys.executable, "-c", PROGRAM], env=env, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    assert out.stdout.split() == ["ok"]


def test_one_device_runs_the_function_itself():
    from jaxrace.race.devices import over_devices

    fn = lambda x: x  # noqa: E731
    import jax

    assert over_devices(fn, (0,), 0, devices=jax.local_devices()[:1]) is fn


def test_in_blocks_gives_the_unblocked_results_with_shared_leaves_and_any_race_axis():
    import jax
    import jax.numpy as jnp
    import numpy as np

    from jaxrace.race.devices import in_blocks

    def fn(shared, x, y):  # x (B, 3), y (2, B): per-race maths plus a shared table
        total = x.sum(axis=1) + y[0] * y[1] + shared["w"][0]
        return {"per_race": total, "minor": jnp.stack([total, -total])}, x * shared["w"][1]

    shared = {"w": jnp.array([0.5, 2.0])}
    x = jnp.arange(18.0).reshape(6, 3)
    y = jnp.arange(12.0).reshape(2, 6)
    axes = (None, 0, 1)
    out_axes = ({"per_race": 0, "minor": 1}, 0)
    want = fn(shared, x, y)
    for block in (1, 2, 3, 6, lambda n: n // 3, lambda n: None):
        got = jax.jit(in_blocks(fn, axes, out_axes, block))(shared, x, y)
        jax.tree.map(np.testing.assert_array_equal, got, want)
    assert in_blocks(fn, axes, out_axes, None) is fn


def test_in_blocks_refuses_what_does_not_split():
    import jax.numpy as jnp

    from jaxrace.race.devices import in_blocks

    fn = lambda x, y: x + y  # noqa: E731
    with pytest.raises(ValueError, match="block must be >= 1 race, got 0"):
        in_blocks(fn, (0, 0), 0, 0)
    with pytest.raises(ValueError, match="6 races do not split into blocks of 4"):
        in_blocks(fn, (0, 0), 0, 4)(jnp.zeros(6), jnp.zeros(6))
    with pytest.raises(ValueError, match=r"disagree on the number of races: \[5, 6\]"):
        in_blocks(fn, (0, 0), 0, 1)(jnp.zeros(6), jnp.zeros(5))
    with pytest.raises(ValueError, match="out axis None"):
        in_blocks(fn, (0, 0), None, 2)(jnp.zeros(6), jnp.zeros(6))


def test_blocks_only_on_cpus_split_over_their_cores():
    from jaxrace.race.devices import block_races

    assert block_races(2048, 11, 2, "cpu") == 256  # 8 blocks of the target size
    assert block_races(4096, 11, 4, "cpu") == 256
    assert block_races(1000, 11, 2, "cpu") == 500  # the most blocks (<= 3) that divide 1000: 2
    assert block_races(256, 11, 2, "cpu") is None  # one block of the target size
    assert block_races(2047, 11, 2, "cpu") is None  # a prime: no split into equal blocks
    assert block_races(2048, 4, 2, "cpu") is None  # 8 pair slots per race: target 1,760 races
    assert block_races(4096, 4, 2, "cpu") == 2048
    assert block_races(4096, 1, 2, "cpu") is None  # no pairs
    assert block_races(2048, 11, 1, "cpu") is None  # one device: XLA splits each loop over the cores
    assert block_races(2048, 11, 2, "gpu") is None

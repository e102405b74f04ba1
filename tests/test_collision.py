"""Car-car collisions: overlap, tunnelling, conservation laws, masks, batching, gradients.

Every scenario is padded to NUM_CARS slots with inactive cars parked on top of
the active ones (mass 0), so all tests share a few compiled functions and the
inactive mask is exercised everywhere.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax import test_util as jtu

from jaxrace.race.collision import (
    CollisionConfig,
    ContactRecord,
    rectangle_overlap,
    resolve_collisions,
    sincos,
)

NUM_CARS = 4
MASS = 815.0  # kg, AV-21
IZ = 800.0  # kg m^2
LENGTH = 4.9  # m
WIDTH = 1.9  # m
DT = 0.01  # s
DEFAULT = CollisionConfig()
FRICTIONLESS = CollisionConfig(friction=0.0)
ARGS = ("pos", "yaw", "vel", "omega", "mass", "iz", "length", "width", "active")

resolve = jax.jit(resolve_collisions, static_argnums=0)
overlap = jax.jit(rectangle_overlap)


def cars(pos, yaw, vel, omega=None, mass=None, active=None, pad=True):
    """resolve_collisions arguments (after the config) as float32 arrays, padded
    with inactive zero-mass cars sitting on top of car 0."""
    pos = np.asarray(pos, np.float64).reshape(-1, 2)
    n = len(pos)
    yaw = np.asarray(yaw, np.float64)
    vel = np.asarray(vel, np.float64).reshape(-1, 2)
    omega = np.zeros(n) if omega is None else np.asarray(omega, np.float64)
    mass = np.full(n, MASS) if mass is None else np.asarray(mass, np.float64)
    active = np.ones(n, bool) if active is None else np.asarray(active, bool)
    extra = NUM_CARS - n if pad else 0
    if extra > 0:
        pos = np.concatenate([pos, pos[:1] + 0.3 * np.arange(1, extra + 1)[:, None]])
        yaw = np.concatenate([yaw, np.full(extra, 0.4)])
        vel = np.concatenate([vel, np.full((extra, 2), 7.0)])
        omega = np.concatenate([omega, np.ones(extra)])
        mass = np.concatenate([mass, np.zeros(extra)])
        active = np.concatenate([active, np.zeros(extra, bool)])
    m = len(pos)
    return dict(
        pos=jnp.asarray(pos, jnp.float32),
        yaw=jnp.asarray(yaw, jnp.float32),
        vel=jnp.asarray(vel, jnp.float32),
        omega=jnp.asarray(omega, jnp.float32),
        mass=jnp.asarray(mass, jnp.float32),
        iz=jnp.full(m, IZ, jnp.float32),
        length=jnp.full(m, LENGTH, jnp.float32),
        width=jnp.full(m, WIDTH, jnp.float32),
        active=jnp.asarray(active),
    )


def run(config, state):
    return resolve(config, *(state[k] for k in ARGS))


def max_pair_depth(state, pos):
    """Largest SAT depth over all pairs of active cars (m)."""
    idx = np.flatnonzero(np.asarray(state["active"]))
    a, b = np.triu_indices(len(idx), 1)
    a, b = idx[a], idx[b]
    depth, _ = overlap(pos[a], state["yaw"][a], state["length"][a], state["width"][a],
                       pos[b], state["yaw"][b], state["length"][b], state["width"][b])
    return float(jnp.max(depth))


def momentum(state, vel, omega, pos):
    """Linear momentum (2,) and angular momentum about the origin of the active cars."""
    act = np.asarray(state["active"])
    m = np.asarray(state["mass"], np.float64)[act]
    v = np.asarray(vel, np.float64)[act]
    p = np.asarray(pos, np.float64)[act]
    w = np.asarray(omega, np.float64)[act]
    lin = (m[:, None] * v).sum(axis=0)
    ang = (m * (p[:, 0] * v[:, 1] - p[:, 1] * v[:, 0])).sum() + (np.asarray(state["iz"])[act] * w).sum()
    return lin, ang


def kinetic(state, vel, omega):
    act = np.asarray(state["active"])
    m = np.asarray(state["mass"], np.float64)[act]
    v = np.asarray(vel, np.float64)[act]
    w = np.asarray(omega, np.float64)[act]
    return 0.5 * (m * (v**2).sum(axis=1)).sum() + 0.5 * (np.asarray(state["iz"])[act] * w**2).sum()


def scenario(kind, speed, x0=1200.0, y0=-800.0):
    """Two cars in contact one 100 Hz step after touching, closing at ``speed``."""
    step = speed * DT  # overlap built up in one step
    if kind == "head_on":
        return cars([[x0, y0], [x0 + LENGTH - 0.7 * step, y0]], [0.0, math.pi],
                    [[speed / 2, 0.0], [-speed / 2, 0.0]])
    if kind == "rear_end":
        return cars([[x0, y0], [x0 + LENGTH - 0.7 * step, y0 + 0.4]], [0.0, 0.0],
                    [[80.0, 0.0], [80.0 - speed, 0.0]])
    if kind == "side_swipe":  # lateral closing at `speed`, at 80 / 75 m/s
        return cars([[x0, y0], [x0 + 1.5, y0 + WIDTH - 0.7 * step]], [0.0, 0.05],
                    [[80.0, speed / 2], [75.0, -speed / 2]])
    if kind == "t_bone":
        return cars([[x0, y0], [x0 + 0.5 * (LENGTH + WIDTH) - 0.7 * step, y0 + 0.8]],
                    [0.0, math.pi / 2], [[speed, 0.0], [0.0, 0.0]])
    raise ValueError(kind)


def _np_sat_depth(pa, ya, la, wa, pb, yb, lb, wb):
    """Slow reference: project all eight vertices on the four face axes."""

    def corners(p, y, length, width):
        u = np.array([math.cos(y), math.sin(y)])
        v = np.array([-math.sin(y), math.cos(y)])
        return np.array([p + sl * 0.5 * length * u + sw * 0.5 * width * v
                         for sl in (1, -1) for sw in (1, -1)])

    ca, cb = corners(pa, ya, la, wa), corners(pb, yb, lb, wb)
    axes = [np.array([math.cos(y), math.sin(y)]) for y in (ya, ya + math.pi / 2, yb, yb + math.pi / 2)]
    best = np.inf
    for k in axes:
        qa, qb = ca @ k, cb @ k
        # Shortest translation along k that separates the projections.
        best = min(best, qa.max() - qb.min(), qb.max() - qa.min())
    return best


def test_rectangle_overlap_matches_numpy_reference():
    rng = np.random.default_rng(0)
    n = 400
    pa = rng.uniform(-3, 3, (n, 2))
    pb = rng.uniform(-3, 3, (n, 2))
    ya, yb = rng.uniform(-math.pi, math.pi, (2, n))
    la, lb = rng.uniform(3, 6, (2, n))
    wa, wb = rng.uniform(1, 2.5, (2, n))
    depth, normal = overlap(pa, ya, la, wa, pb, yb, lb, wb)
    ref = np.array([_np_sat_depth(pa[i], ya[i], la[i], wa[i], pb[i], yb[i], lb[i], wb[i]) for i in range(n)])
    np.testing.assert_allclose(np.asarray(depth), ref, atol=2e-5)
    assert (ref > 0).sum() > 50 and (ref < 0).sum() > 50
    np.testing.assert_allclose(np.linalg.norm(np.asarray(normal), axis=-1), 1.0, atol=1e-6)
    assert np.all((np.asarray(normal) * (pb - pa)).sum(axis=-1) >= -1e-6)  # from a to b


def test_sincos_accuracy():
    x = np.linspace(-3000.0, 3000.0, 200_001).astype(np.float32)
    c, s = jax.jit(sincos)(x)
    ref = x.astype(np.float64)
    assert np.max(np.abs(np.asarray(c) - np.cos(ref))) < 3e-7
    assert np.max(np.abs(np.asarray(s) - np.sin(ref))) < 3e-7


@pytest.mark.parametrize("kind", ["head_on", "rear_end", "side_swipe", "t_bone"])
@pytest.mark.parametrize("speed", [5.0, 30.0, 90.0])
def test_single_contact_resolution(kind, speed):
    state = scenario(kind, speed)
    assert max_pair_depth(state, state["pos"]) > 0
    pos, vel, omega, rec = run(DEFAULT, state)
    # No overlap left (separation_m is 1 mm).
    assert max_pair_depth(state, pos) <= 1e-4
    # Linear momentum to float32 rounding; angular momentum about a far point
    # exactly for the impulses (same point, opposite impulses) ...
    lin0, ang0 = momentum(state, state["vel"], state["omega"], state["pos"])
    lin1, ang1 = momentum(state, vel, omega, state["pos"])
    np.testing.assert_allclose(lin1, lin0, rtol=1e-5, atol=2e-5 * MASS * 80.0)
    scale = MASS * 100.0 * 1500.0
    assert abs(ang1 - ang0) <= 1e-6 * scale
    # ... and approximately once the bodies have been moved apart.
    _, ang2 = momentum(state, vel, omega, pos)
    assert abs(ang2 - ang0) <= MASS * speed + 1e-6 * scale
    # Impacts never add energy.
    assert kinetic(state, vel, omega) <= kinetic(state, state["vel"], state["omega"]) * (1 + 1e-6)
    # Inactive cars do not move.
    np.testing.assert_array_equal(pos[2:], state["pos"][2:])
    np.testing.assert_array_equal(vel[2:], state["vel"][2:])
    # The record names the partner and a closing speed of the order of `speed`.
    np.testing.assert_array_equal(rec.partner, [1, 0, -1, -1])
    np.testing.assert_array_equal(rec.in_contact, [True, True, False, False])
    assert np.all(np.asarray(rec.rel_speed[:2]) > 0.3 * speed)
    assert np.all(np.asarray(rec.rel_speed[:2]) <= 1.01 * speed + 1.0)
    dv = np.linalg.norm(np.asarray(vel[:2]) - np.asarray(state["vel"][:2]), axis=1)
    np.testing.assert_allclose(np.asarray(rec.impulse[:2]), MASS * dv, rtol=1e-3)


@pytest.mark.parametrize("restitution", [0.2, 0.7])
@pytest.mark.parametrize("speed", [5.0, 30.0, 90.0])
def test_head_on_restitution(restitution, speed):
    state = scenario("head_on", speed)
    cfg = CollisionConfig(friction=0.0, restitution=restitution)
    _, vel, omega, rec = run(cfg, state)
    v = np.asarray(vel)
    np.testing.assert_allclose(v[1, 0] - v[0, 0], restitution * speed, rtol=1e-4, atol=1e-3)
    np.testing.assert_allclose(v[:2, 1], 0.0, atol=1e-4)
    np.testing.assert_allclose(np.asarray(omega[:2]), 0.0, atol=1e-3)  # aligned: no torque
    np.testing.assert_allclose(np.asarray(rec.rel_speed[:2]), speed, rtol=1e-5)


def test_aligned_rear_end_restitution():
    state = cars([[0.0, 0.0], [LENGTH - 0.1, 0.0]], [0.0, 0.0], [[80.0, 0.0], [60.0, 0.0]])
    _, vel, omega, _ = run(FRICTIONLESS, state)
    v = np.asarray(vel)
    np.testing.assert_allclose(v[1, 0] - v[0, 0], FRICTIONLESS.restitution * 20.0, rtol=1e-4)
    np.testing.assert_allclose(np.asarray(omega[:2]), 0.0, atol=1e-4)


def test_friction_reduces_sliding_and_obeys_coulomb():
    state = scenario("side_swipe", 10.0)
    _, v_slick, _, _ = run(FRICTIONLESS, state)
    _, v_grip, _, rec = run(DEFAULT, state)
    rel_slick = float(v_slick[1, 0] - v_slick[0, 0])
    rel_grip = float(v_grip[1, 0] - v_grip[0, 0])
    assert abs(rel_grip) < abs(rel_slick)
    # |J| <= sqrt(1 + mu^2) J_n; J_n is about the frictionless lateral impulse.
    jn = MASS * abs(float(v_slick[1, 1] - state["vel"][1, 1]))
    assert float(rec.impulse[0]) <= math.sqrt(1 + DEFAULT.friction**2) * jn * 1.2


def _approach(config, num_steps, state):
    """Plain x += v dt, yaw += omega dt, then collisions, for num_steps steps."""

    def step(carry, _):
        pos, yaw, vel, omega = carry
        pos = pos + vel * DT
        yaw = yaw + omega * DT
        pos, vel, omega, rec = resolve_collisions(
            config, pos, yaw, vel, omega, state["mass"], state["iz"], state["length"],
            state["width"], state["active"],
        )
        depth, _ = rectangle_overlap(pos[0], yaw[0], LENGTH, WIDTH, pos[1], yaw[1], LENGTH, WIDTH)
        return (pos, yaw, vel, omega), (depth, pos[:2], rec.in_contact[0])

    carry = (state["pos"], state["yaw"], state["vel"], state["omega"])
    _, out = jax.lax.scan(step, carry, None, length=num_steps)
    return out


approach = jax.jit(jax.vmap(_approach, in_axes=(None, None, 0)), static_argnums=(0, 1))


def _stack(states):
    return {k: jnp.stack([s[k] for s in states]) for k in states[0]}


def test_no_tunnelling_over_multi_step_approach():
    """Cars driven into each other at up to 90 m/s never overlap after a step
    and never pass through each other (one batched, scanned call)."""
    states, labels = [], []
    for speed in (30.0, 60.0, 90.0):
        for offset in (0.0, 0.5, 1.0, 1.5):  # lateral offset < width: they must hit
            for phase in (0.0, 0.37):  # where in a step the bodies first touch
                x_gap = LENGTH + 10.0 + phase * speed * DT
                states.append(cars([[0.0, 0.0], [x_gap, offset]], [0.0, math.pi],
                                   [[speed / 2, 0.0], [-speed / 2, 0.0]]))
                labels.append(("head_on", speed, offset))
                states.append(cars([[0.0, 0.0], [x_gap, offset]], [0.0, 0.0],
                                   [[speed + 40.0, 0.0], [40.0, 0.0]]))
                labels.append(("rear_end", speed, offset))
        states.append(cars([[0.0, 0.0], [10.0, 0.6]], [0.0, math.pi / 2], [[speed, 0.0], [0.0, 0.0]]))
        labels.append(("t_bone", speed, 0.6))
        states.append(cars([[0.0, 0.0], [1.0, 5.0]], [0.2, -0.2], [[60.0, speed / 2], [60.0, -speed / 2]]))
        labels.append(("side_swipe", speed, 0.0))
    depth, pos, touched = map(np.asarray, approach(DEFAULT, 150, _stack(states)))
    for k, label in enumerate(labels):
        assert touched[k].any(), label
        assert depth[k].max() <= 1e-4, (label, depth[k].max())
        if label[0] != "side_swipe":
            # The struck car stays ahead along x: the bodies never pass through.
            # (A side-swipe may legitimately spin both cars round each other.)
            gap_x = pos[k, :, 1, 0] - pos[k, :, 0, 0]
            assert gap_x.min() > 0.0, (label, gap_x.min())


def test_three_wide_squeeze_and_pileup():
    """Several simultaneous contacts (Jacobi sweeps) end separated or nearly so."""
    y = WIDTH - 0.1
    three_wide = cars([[0.0, -y], [0.0, 0.0], [0.3, y]], [0.0, 0.0, 0.0],
                      [[80.0, 4.0], [80.0, 0.0], [80.0, -4.0]])
    x = LENGTH - 0.2
    pileup = cars([[0.0, -0.3], [0.0, 1.7], [x, 0.7], [2 * x, 0.6]], [0.0, 0.0, 0.0, 0.05],
                  [[85.0, 0.0], [85.0, 0.0], [70.0, 0.0], [65.0, 0.0]])
    for state in (three_wide, pileup):
        assert max_pair_depth(state, state["pos"]) > 0.05
        pos, vel, omega, rec = run(DEFAULT, state)
        # Gauss-Seidel sweeps: a few mm at most (exact for a lone pair).
        assert max_pair_depth(state, pos) <= 2e-3
        lin0, _ = momentum(state, state["vel"], state["omega"], state["pos"])
        lin1, _ = momentum(state, vel, omega, state["pos"])
        np.testing.assert_allclose(lin1, lin0, rtol=1e-5, atol=1e-5 * MASS * 80)
        assert kinetic(state, vel, omega) <= kinetic(state, state["vel"], state["omega"]) * (1 + 1e-6)
        act = np.asarray(state["active"])
        assert np.all(np.asarray(rec.in_contact)[act])
    # More position sweeps leave no overlap at all.
    for state in (three_wide, pileup):
        pos, *_ = run(CollisionConfig(position_iterations=12), state)
        assert max_pair_depth(state, pos) <= 1e-4


def test_inactive_cars_are_ignored():
    """The padded cars (inactive, mass 0, on top of car 0) change nothing."""
    padded = scenario("head_on", 40.0)
    bare = {k: v[:2] for k, v in padded.items()}
    pos4, vel4, om4, rec4 = run(DEFAULT, padded)
    pos2, vel2, om2, rec2 = resolve(DEFAULT, *(bare[k] for k in ARGS))
    np.testing.assert_allclose(pos4[:2], pos2, rtol=1e-6)
    np.testing.assert_allclose(vel4[:2], vel2, rtol=1e-6)
    np.testing.assert_allclose(om4[:2], om2, atol=1e-6)
    np.testing.assert_array_equal(rec4.partner, [1, 0, -1, -1])
    np.testing.assert_array_equal(rec2.partner, [1, 0])
    np.testing.assert_array_equal(pos4[2:], padded["pos"][2:])
    np.testing.assert_array_equal(om4[2:], padded["omega"][2:])
    assert not np.any(np.asarray(rec4.in_contact[2:]))


def test_inactive_garbage_does_not_leak():
    """NaN or huge values in inactive slots change nothing for the others."""
    state = scenario("t_bone", 40.0)
    clean = run(DEFAULT, state)
    dirty_state = dict(state)
    for key in ("pos", "yaw", "vel", "omega", "length", "width", "iz"):
        dirty_state[key] = state[key].at[2].set(jnp.nan).at[3].set(1e30)
    dirty = run(DEFAULT, dirty_state)
    for a, b in zip(jax.tree.leaves(clean), jax.tree.leaves(dirty)):
        np.testing.assert_array_equal(np.asarray(a)[:2], np.asarray(b)[:2])
    # ... and the inactive slots come back as they went in.
    np.testing.assert_array_equal(np.asarray(dirty[0])[2:], np.asarray(dirty_state["pos"])[2:])


def test_separated_cars_untouched():
    state = cars([[0.0, 0.0], [LENGTH + 0.01, 0.0], [0.0, WIDTH + 0.01]], [0.0, 0.0, 0.0],
                 [[80.0, 0.0], [70.0, 0.0], [80.0, -3.0]])
    pos, vel, omega, rec = run(DEFAULT, state)
    np.testing.assert_array_equal(pos, state["pos"])
    np.testing.assert_array_equal(vel, state["vel"])
    np.testing.assert_array_equal(omega, state["omega"])
    np.testing.assert_array_equal(rec.partner, [-1] * NUM_CARS)
    assert not np.any(np.asarray(rec.in_contact))
    np.testing.assert_array_equal(rec.impulse, 0.0)


def test_disabled_is_identity():
    state = scenario("t_bone", 50.0)
    pos, vel, omega, rec = run(CollisionConfig(enabled=False), state)
    np.testing.assert_array_equal(pos, state["pos"])
    np.testing.assert_array_equal(vel, state["vel"])
    np.testing.assert_array_equal(omega, state["omega"])
    empty = ContactRecord.empty(NUM_CARS)
    for got, want in zip(jax.tree.leaves(rec), jax.tree.leaves(empty)):
        np.testing.assert_array_equal(got, want)
        assert got.dtype == want.dtype


def test_config_validation_names_the_bad_value():
    with pytest.raises(ValueError, match="restitution"):
        CollisionConfig(restitution=1.5)
    with pytest.raises(ValueError, match="iterations"):
        CollisionConfig(iterations=0)
    with pytest.raises(ValueError, match="max_progress_gap_m"):
        CollisionConfig(max_progress_gap_m=0.0)


def _random_races(num_races, seed, spread):
    """Cars in a box so that several touch, some inactive."""
    rng = np.random.default_rng(seed)
    races = []
    for _ in range(num_races):
        pos = rng.uniform([0, 0], [spread, 5], (NUM_CARS, 2)) + [1000.0, 500.0]
        races.append(cars(
            pos, rng.normal(0.0, 0.3, NUM_CARS),
            np.stack([rng.uniform(50, 90, NUM_CARS), rng.normal(0, 3, NUM_CARS)], -1),
            rng.normal(0, 0.2, NUM_CARS), mass=rng.uniform(750, 850, NUM_CARS),
            active=rng.uniform(size=NUM_CARS) > 0.15,
        ))
    return races


# Few shared slots: 6 races x 0.5 gives 3, raised to K = 4, so a batch with
# more contacts runs them page by page.
SPARSE_SLOTS = CollisionConfig(max_contacts=4, batch_slots_per_race=0.5)
vmapped = {SPARSE_SLOTS: jax.jit(jax.vmap(lambda *a: resolve_collisions(SPARSE_SLOTS, *a)))}


@functools.lru_cache(maxsize=None)
def _eager_reference(spread):
    """Races and their op-by-op (no jit) per-race results."""
    races = _random_races(6, seed=1, spread=spread)
    with jax.disable_jit():
        want = [resolve_collisions(SPARSE_SLOTS, *(r[k] for k in ARGS)) for r in races]
    return races, want


@pytest.mark.parametrize("mode, spread", [
    ("jit", 10.0),
    ("vmap", 3000.0),  # no contacts: the solver is skipped
    ("vmap", 40.0),  # a few contacts: shared slots
    ("vmap", 10.0),  # more contacts than shared slots: several pages
])
def test_jit_and_vmap_match_eager(mode, spread):
    races, want = _eager_reference(spread)
    if mode == "jit":
        got = [run(SPARSE_SLOTS, r) for r in races]
    else:
        out = vmapped[SPARSE_SLOTS](*(_stack(races)[k] for k in ARGS))
        got = [jax.tree.map(lambda x, r=r: x[r], out) for r in range(len(races))]
    pairs = sum(int(np.asarray(g[3].in_contact).sum()) for g in got) / 2
    expected = {3000.0: (0, 0), 40.0: (1, 4), 10.0: (6, 100)}[spread]
    assert expected[0] <= pairs <= expected[1], pairs
    for g, w in zip(got, want):
        for a, b in zip(jax.tree.leaves(g), jax.tree.leaves(w)):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=2e-5, atol=2e-4)


_with_progress = jax.jit(jax.vmap(lambda a, p: resolve_collisions(DEFAULT, *a, progress=p, lap_length=2000.0),
                                  in_axes=(None, 0)))


def test_progress_filter_separates_the_levels_of_a_crossover():
    """Bodies that overlap in x-y but are more than max_progress_gap_m apart in
    progress (modulo the 2000 m lap) are on different levels and pass through
    each other; closer ones collide as without the filter, in the batched
    (vmapped) kernel as in the per-race call."""
    state = scenario("t_bone", 30.0)
    args = tuple(state[k] for k in ARGS)
    progress = jnp.asarray([
        [100.0, 103.0, 0.0, 0.0],  # 3 m apart: contact
        [100.0, 1100.0, 0.0, 0.0],  # 1000 m: the other branch of a figure of eight
        [1998.0, 4003.0, 0.0, 0.0],  # two laps on, 5 m across the line: contact
        [100.0, 149.0, 0.0, 0.0],  # 49 m: inside the 50 m gap
        [100.0, 151.0, 0.0, 0.0],  # 51 m: outside
    ], jnp.float32)
    pos, vel, omega, rec = _with_progress(args, progress)
    touched = np.asarray(rec.in_contact[:, :2]).all(axis=1)
    np.testing.assert_array_equal(touched, [True, False, True, True, False])
    np.testing.assert_array_equal(pos[1], state["pos"])
    np.testing.assert_array_equal(vel[1], state["vel"])
    plain = run(DEFAULT, state)
    for got, want in zip(jax.tree.leaves((pos[0], vel[0], omega[0], jax.tree.map(lambda x: x[0], rec))),
                         jax.tree.leaves(plain)):
        np.testing.assert_array_equal(np.asarray(got), np.asarray(want))
    single = jax.jit(lambda a, p: resolve_collisions(DEFAULT, *a, progress=p, lap_length=2000.0))
    for r in range(len(progress)):
        one = single(args, progress[r])
        assert bool(one[3].in_contact[0]) == touched[r]


def test_contact_cap_per_race():
    """With more overlapping pairs than max_contacts, the first K (pair order)
    are resolved and the rest wait: nothing breaks, momentum still holds."""
    state = cars([[0.0, 0.0], [0.5, 0.3], [1.0, 0.6], [1.5, 0.9]], [0.0] * 4, [[80.0, 0.0]] * 4)
    cfg = CollisionConfig(max_contacts=2)
    pos, vel, omega, rec = resolve(cfg, *(state[k] for k in ARGS))
    assert 2 <= int(np.asarray(rec.in_contact).sum()) <= 4
    lin0, _ = momentum(state, state["vel"], state["omega"], state["pos"])
    lin1, _ = momentum(state, vel, omega, state["pos"])
    np.testing.assert_allclose(lin1, lin0, rtol=1e-5)
    assert np.all(np.isfinite(np.asarray(pos)))


def test_no_recompile_for_new_values():
    f = vmapped[SPARSE_SLOTS]
    for seed in (2, 3):
        f(*(_stack(_random_races(6, seed=seed, spread=10.0))[k] for k in ARGS))
    assert f._cache_size() == 1


def _loss(pos, vel, omega, yaw, mass, state):
    p, v, w, _ = resolve_collisions(DEFAULT, pos, yaw, vel, omega, mass, state["iz"],
                                    state["length"], state["width"], state["active"])
    return jnp.sum(p**2) * 1e-6 + jnp.sum(v**2) + jnp.sum(w**2)


grad_loss = jax.jit(jax.grad(_loss, argnums=(0, 1, 2, 3, 4)))


@pytest.mark.parametrize("kind", ["head_on", "t_bone", "side_swipe", "apart", "coincident"])
def test_gradients_are_finite(kind):
    if kind == "apart":
        state = cars([[0.0, 0.0], [20.0, 0.0]], [0.0, 0.0], [[50.0, 0.0], [50.0, 0.0]])
    elif kind == "coincident":  # identical centres and headings: every sign at 0
        state = cars([[5.0, 5.0], [5.0, 5.0]], [0.0, 0.0], [[50.0, 0.0], [50.0, 0.0]])
    else:
        state = scenario(kind, 60.0)
    grads = grad_loss(state["pos"], state["vel"], state["omega"], state["yaw"], state["mass"], state)
    for g in grads:
        assert np.all(np.isfinite(np.asarray(g))), (kind, g)
    if kind == "head_on":
        # A contact couples the cars: the first car's speed moves the second's.
        assert float(jnp.abs(grads[1]).sum()) > 0


def test_vmapped_gradients_match_per_race():
    races = _random_races(3, seed=3, spread=10.0)
    batch = _stack(races)
    loss = lambda vel, st: _loss(st["pos"], vel, st["omega"], st["yaw"], st["mass"], st)
    got = jax.jit(jax.vmap(jax.grad(loss)))(batch["vel"], batch)
    for r, race in enumerate(races):
        want = grad_loss(race["pos"], race["vel"], race["omega"], race["yaw"], race["mass"], race)[1]
        np.testing.assert_allclose(np.asarray(got[r]), np.asarray(want), rtol=1e-4, atol=1e-3)


def test_check_grads_x64():
    with jax.enable_x64(True):
        state = {k: (v.astype(jnp.float64) if v.dtype == jnp.float32 else v)
                 for k, v in scenario("t_bone", 20.0).items()}

        def f(vel, omega):
            p, v, w, _ = resolve_collisions(DEFAULT, state["pos"], state["yaw"], vel, omega,
                                            state["mass"], state["iz"], state["length"],
                                            state["width"], state["active"])
            return jnp.concatenate([v.ravel(), w, p.ravel()])

        jtu.check_grads(jax.jit(f), (state["vel"], state["omega"]), order=1, modes=["rev"], eps=1e-4)

"""Several independent races in one set of car slots (RaceParams.group), and generation's packing of them."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxrace.data import generate as generate_mod
from jaxrace.data.format import CAR_FIELDS
from jaxrace.data.generate import GenerateConfig, Packing, pack_worlds
from jaxrace.drivers.expert import expert_driver
from jaxrace.errors import JaxraceError
from jaxrace.race import grid
from jaxrace.race.rollout import params_axes
from jaxrace.race.state import RaceConfig
from jaxrace.race.step import race_step
from jaxrace.race.tracks import race_track
from jaxrace.vehicle.dynamics import Controls
from jaxrace.vehicle.params import av21

TRACK = race_track("lvms")
C = 4
S0 = 1090.0  # m, on the back straight
PARAMS = grid.race_params(TRACK, av21(), C)
GROUP = jnp.array([0, 0, 1, 1], jnp.int32)
# Race A: cars 0 and 1, car 1 10 m behind car 0. Race B: cars 2 and 3, car 2
# overlapping car 0 (0.6 m to its left) and car 3 12 m ahead of car 0. Were
# the races one, cars 0 and 2 would collide at once and car 0 would draft car 3.
S = np.array([S0, S0 - 10.0, S0, S0 + 12.0])
EY = np.array([0.0, 0.0, 0.6, 0.0])
V = np.array([60.0, 62.0, 60.0, 60.0])
IN_A = np.array([True, True, False, False])


def _state(active):
    park = -0.5 * float(TRACK.length) - 50.0 * np.arange(C)
    return grid.init_state(PARAMS, np.where(active, S, park), np.where(active, EY, 0.0), np.where(active, V, 0.0),
                           active)


WORLD = _state(np.ones(C, bool))
RACE_A, RACE_B = _state(IN_A), _state(~IN_A)
CONFIG = RaceConfig(retire_spun=False)


def _run(params, state, steps=30):
    u = Controls(steer=jnp.zeros(C), accel=jnp.full(C, 1.0))

    def body(s, _):
        new, rec = race_step(params, s, u, CONFIG)
        return new, (rec.contact, rec.drag_scale)

    return jax.lax.scan(body, state, None, length=steps)


run_one = jax.jit(_run, static_argnames="steps")


@jax.jit
def run_batched(params, states):
    return jax.vmap(_run, in_axes=(params_axes(params), 0))(params, states)


def _assert_same_cars(world, alone, mask):
    for a, b in zip(jax.tree.leaves(world.cars), jax.tree.leaves(alone.cars)):
        np.testing.assert_allclose(np.asarray(a)[mask], np.asarray(b)[mask], rtol=1e-5, atol=1e-4)


def test_the_scene_interacts_as_one_race():
    """Without groups the scene has the contact and the draft that groups must remove."""
    _, (contact, drag) = run_one(PARAMS, WORLD)
    assert (np.asarray(contact)[:, 0] == 2).any()
    assert np.asarray(drag)[:, 0].min() < 0.9


@pytest.mark.parametrize("batched", [False, True])
def test_groups_in_one_world_equal_separate_races(batched):
    grouped = PARAMS.replace(group=GROUP)
    if batched:  # the race-minor kernels under vmap (two copies of the world)
        stack = lambda *xs: jax.tree.map(lambda *x: jnp.stack(x), *xs)  # noqa: E731
        shared = grouped.replace(track=None)
        two = stack(shared, shared).replace(track=TRACK)
        world, (contact, drag) = jax.tree.map(lambda x: x[0], run_batched(two, stack(WORLD, WORLD)))
    else:
        world, (contact, drag) = run_one(grouped, WORLD)
    alone_a, (_, drag_a) = run_one(PARAMS, RACE_A)
    alone_b, (_, drag_b) = run_one(PARAMS, RACE_B)
    _assert_same_cars(world, alone_a, IN_A)
    _assert_same_cars(world, alone_b, ~IN_A)
    contact = np.asarray(contact)
    partner_group = np.where(contact >= 0, np.asarray(GROUP)[np.maximum(contact, 0)], np.asarray(GROUP)[None, :])
    assert (partner_group == np.asarray(GROUP)[None, :]).all()  # no contact across races
    drag = np.asarray(drag)
    np.testing.assert_allclose(drag[:, IN_A], np.asarray(drag_a)[:, IN_A], rtol=1e-5)
    np.testing.assert_allclose(drag[:, ~IN_A], np.asarray(drag_b)[:, ~IN_A], rtol=1e-5)
    # Ranks count within a race: every race has its own leader.
    assert sorted(np.asarray(world.rank)[IN_A]) == [0, 1] and sorted(np.asarray(world.rank)[~IN_A]) == [0, 1]


def test_experts_see_only_their_own_race():
    drv = expert_driver(TRACK)
    grouped = PARAMS.replace(group=GROUP)
    ds = drv.init(jax.random.PRNGKey(0), PARAMS, WORLD)
    act = jax.jit(lambda p, s: drv.act(ds, p, s, jax.random.PRNGKey(1))[0])
    world = act(grouped, WORLD)
    a, b = act(PARAMS, RACE_A), act(PARAMS, RACE_B)
    for got, want_a, want_b in zip(*map(jax.tree.leaves, (world, a, b))):
        np.testing.assert_allclose(np.asarray(got)[IN_A], np.asarray(want_a)[IN_A], rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(np.asarray(got)[~IN_A], np.asarray(want_b)[~IN_A], rtol=1e-5, atol=1e-6)
    # Seeing one another (no groups) the drivers act otherwise.
    merged = act(PARAMS, WORLD)
    assert not np.allclose(np.asarray(merged.steer), np.asarray(world.steer), atol=1e-5)


def test_packing_fills_worlds_and_each_race_once():
    # Hundreds of races per shard leave almost no slot empty; the default's
    # few dozen starts per shard (16 races each) a few per cent.
    for config, full in ((GenerateConfig(hours=60, episodes_per_start=1).sized(), 0.98),
                         (GenerateConfig(hours=60).sized(), 0.95)):
        sizes = np.random.default_rng(0).permutation(config.field_sizes(config.starts_per_shard))
        worlds = pack_worlds(sizes, 11)
        assert sorted(r for w in worlds for r in w) == list(range(len(sizes)))
        assert all(sum(sizes[r] for r in w) <= 11 for w in worlds)
        assert sizes.sum() / (11 * len(worlds)) > full
        assert pack_worlds(sizes, 11) == worlds  # a pure function of the sizes
    with pytest.raises(JaxraceError, match="field sizes must be in 1..11"):
        pack_worlds([3, 12], 11)


def test_every_shard_packs_into_the_world_count_the_chunk_is_compiled_for():
    # The chunk is lowered for num_worlds(config) before any shard exists; every
    # shard's field sizes, in whatever order its key draws, must pack into as many.
    rng = np.random.default_rng(3)
    for config in (GenerateConfig(hours=60).sized(), GenerateConfig(max_cars=5, races_per_shard=37 * 16),
                   GenerateConfig(max_cars=1, races_per_shard=9, episodes_per_start=1),
                   GenerateConfig(hours=60, episodes_per_start=1).sized(), GenerateConfig(solo_fraction=0.6)):
        sizes = config.field_sizes(config.starts_per_shard)
        counts = {Packing(rng.permutation(sizes), config.max_cars).num_worlds for _ in range(5)}
        assert counts == {generate_mod.num_worlds(config)}


def test_pack_then_unpack_gives_every_race_its_cars_back():
    rng = np.random.default_rng(1)
    sizes = np.array([3, 1, 4, 2, 4, 1])
    r, c = len(sizes), 4
    packing = Packing(sizes, c)
    assert packing.num_worlds == 4  # 4 | 4 | 3+1 | 2+1
    cars = rng.normal(size=(r, c)).astype(np.float32)
    present = np.arange(c)[None, :] < sizes[:, None]
    world = np.asarray(packing.pack({"v": jnp.asarray(cars)}, r)["v"])
    assert world.shape == (4, c)
    for w in range(packing.num_worlds):  # a race's cars sit together, in one group
        for g in np.unique(packing.group[w][packing.group[w] >= 0]):
            assert np.diff(np.flatnonzero(packing.group[w] == g)).max(initial=1) == 1
    # (W, T, C) records with the car axis last come back per race, absent cars filled.
    rec = np.repeat(world[:, None, :], 5, axis=1) + np.arange(5)[None, :, None]
    back = packing.unpack(rec, car_axis=2, fill=-1)
    want = np.where(present[:, None, :], cars[:, None, :] + np.arange(5)[None, :, None], -1)
    np.testing.assert_array_equal(back, want.astype(back.dtype))


def test_race_records_are_each_races_world_slots():
    rng = np.random.default_rng(2)
    sizes = np.array([3, 1, 4, 2, 4, 1])
    packing = Packing(sizes, 4)
    w, t, c = packing.num_worlds + 1, 6, 4  # one padding world, as _mesh_put may add
    worlds = {"x": rng.normal(size=(w, t, c)).astype(np.float32) * 300.0,  # (W, T, C, ...) per field
              "vy": rng.normal(size=(w, t, c)).astype(np.float16),
              "fwd_steer": rng.normal(size=(w, t, c, 4)).astype(np.float32),
              "contact": rng.integers(-1, 4, size=(w, t, c)).astype(np.int8)}

    def chunk_layout(worlds):  # make_chunk_fn's records: world-major device arrays
        return {k: jnp.asarray(v) for k, v in worlds.items()}

    fine = {"vy": jnp.zeros(w, bool).at[w - 1].set(True)}  # an overflow in the padding world is not read
    races = generate_mod.race_records(chunk_layout(worlds), fine, packing, sizes)
    assert len(races) == len(sizes)
    for name, x in worlds.items():
        want = packing.unpack(x[:packing.num_worlds], car_axis=2)  # (R, T, C, ...)
        for r, n in enumerate(sizes):
            got = races[r][name]
            assert got.dtype == x.dtype and got.shape == (t, n) + x.shape[3:]
            np.testing.assert_array_equal(got, want[r, :, :n], err_msg=f"{name}, race {r}")
    world = int(packing.world[2, 0])
    with pytest.raises(JaxraceError, match=r"record fields \['vy'\]: values beyond the range of float16"):
        generate_mod.race_records(chunk_layout(worlds), {"vy": jnp.zeros(w, bool).at[world].set(True)},
                                  packing, sizes)


def test_storage_dtypes_round_as_numpy_and_flag_only_a_real_cars_overflow():
    x = np.array([1.0 / 3.0, 7e4, np.inf, 7e4, -65519.0, 65520.0], np.float32)
    real = jnp.array([True, False, True, False, True, False])
    out = {k: jnp.asarray(x) for k in generate_mod.FLOAT16_FIELDS}
    out["x"] = jnp.asarray(x)  # a float32 field passes through
    got, overflow = jax.jit(generate_mod._storage_dtypes)(out, real)
    assert set(generate_mod.FLOAT16_FIELDS) == {k for k, f in CAR_FIELDS.items() if f.dtype == "<f2"}
    with np.errstate(over="ignore"):
        want = x.astype(np.float16)
    for k in generate_mod.FLOAT16_FIELDS:
        assert got[k].dtype == jnp.float16
        np.testing.assert_array_equal(np.asarray(got[k]).view(np.uint16), want.view(np.uint16))
        assert not bool(overflow[k])  # the 7e4 and 65520 (-> inf) are in slots without a car; inf was inf
    assert got["x"].dtype == jnp.float32
    _, overflow = jax.jit(generate_mod._storage_dtypes)(out, real.at[5].set(True))
    assert all(bool(v) for v in overflow.values())

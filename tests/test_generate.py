"""Dataset generation: contents, determinism, resume after SIGKILL, sharding, the CLI."""

from __future__ import annotations

import hashlib
import json
import os
import pathlib
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from mcap.reader import make_reader

from jaxrace.cli import main
from jaxrace.data import Dataset
from jaxrace.data.format import decode_car_steps
from jaxrace.data.store import TOPIC_CARS, complete_shards, shard_config, write_shard
from jaxrace.data.generate import GenerateConfig, generate

# Two small shards: 2 starts each, each recorded as 3 races of 150 steps (a
# fresh start and two continued episodes).
SMALL = GenerateConfig(hours=0.02, races_per_shard=6, episode_steps=150, episodes_per_start=3, seed=3)
SMALL_ARGS = ["--hours", "0.02", "--races-per-shard", "6", "--episode-steps", "150", "--episodes-per-start", "3",
              "--seed", "3", "--quiet"]


def _digests(folder):
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(pathlib.Path(folder).glob("*.mcap"))}


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    out = tmp_path_factory.mktemp("ref")
    manifest = generate(out, SMALL, progress=False)
    return out, manifest


def test_dataset_holds_what_the_manifest_says(reference):
    out, manifest = reference
    assert SMALL.num_shards() == 2 and manifest["totals"]["shards"] == 2
    ds = Dataset(out, verify=True)
    assert ds.num_races == 12  # 2 shards of 2 starts of 3 races (the 0.02 h spread evenly)
    race = ds.race(0)
    active = race["active"].astype(bool)
    assert race["x"].shape == (150, 11)
    assert race["fwd_steer"].shape == (150, 11, 4)
    n = int(race["meta"]["cars"])
    assert active[:, :n].all() and not active[:, n:].any()
    # The logged state is consistent with the commands the expert took on it:
    # speed changes follow the acceleration command's sign on average.
    assert np.isfinite(race["x"][:, :n]).all()
    dv = np.diff(race["vx"][:, :n], axis=0)
    assert np.corrcoef(dv.ravel(), race["ax"][:-1, :n].ravel())[0, 1] > 0.2
    # Progress is continuous (no jumps beyond one step at 100 m/s).
    assert np.abs(np.diff(race["s"][:, :n], axis=0)).max() < 1.2
    # Races are simulated packed into shared slots (several per world) and
    # unpacked on writing: every race's contacts are with its own cars, and
    # the slots beyond its field hold nothing.
    samples = 0
    for k in range(ds.num_races):
        rk = ds.race(k)
        nk = int(rk["meta"]["cars"])
        assert rk["contact"].max() < nk and (rk["contact"][:, nk:] == -1).all()
        assert not rk["active"][:, nk:].any() and (rk["x"][:, nk:] == 0).all()
        samples += int(rk["active"].sum())
    assert samples == manifest["totals"]["samples"]
    assert abs(manifest["totals"]["car_hours"] - samples / 360000) < 1e-9
    assert samples >= SMALL.hours * 360000  # at least the hours asked for


def test_shards_store_each_races_own_cars_as_write_shard_does(reference, tmp_path):
    # The generator writes each race from its cars' world slots; the general
    # writer, given the decoded (R, T, C) records, makes the same bytes.
    out, manifest = reference
    ds = Dataset(out)
    for i, entry in enumerate(manifest["shards"]):
        shard = ds.shard(i)
        with open(ds.shard_file(i), "rb") as fh:
            cars = [decode_car_steps(m.data)[0]["num_cars"] for _, _, m in make_reader(fh).iter_messages(
                topics=[TOPIC_CARS], log_time_order=False)]
        assert cars == [m["cars"] for m in shard.race_meta]
        again = write_shard(tmp_path / f"{i}.mcap", shard.records, shard.race_meta, shard.shared,
                            config=shard_config(shard.header))
        assert again.sha256 == entry["sha256"] and again.samples == entry["samples"]


def test_continued_races_carry_on_the_race_their_start_began(reference):
    from jaxrace.data import split

    out, _ = reference
    ds = Dataset(out)
    m = SMALL.episodes_per_start
    for k in range(0, ds.num_races, m):
        shard = k // SMALL.races_per_shard
        first = ds.race(k)
        n = first["meta"]["cars"]
        origin = first["meta"]["id"]
        assert first["meta"]["start"] == {"kind": "fresh", "from": origin, "t_s": 0.0}
        prev = first
        for e in range(1, m):
            race = ds.race(k + e)
            meta = race["meta"]
            assert meta["start"] == {"kind": "continued", "from": origin, "previous": prev["meta"]["id"],
                                     "t_s": e * SMALL.episode_steps * 0.01}
            assert meta["id"].startswith(f"{shard}/")
            # The same cars, drivers and vehicles, one step on from where the previous race stopped.
            for key in ("cars", "personality", "vehicle_mass", "vehicle_length", "mu_scale"):
                assert meta[key] == first["meta"][key]
            moved = race["s"][0, :n] - prev["s"][-1, :n]
            run = prev["active"][-1, :n] != 0
            np.testing.assert_allclose(moved[run], prev["vx"][-1, :n][run] * 0.01, atol=0.05)
            assert set(race["laps"][0, :n] - prev["laps"][-1, :n]) <= {0, 1}  # laps keep counting
            assert (race["active"][0, :n] <= prev["active"][-1, :n]).all()  # a retired car stays retired
            prev = race
    # The races of one start go to the same side of the split: no validation
    # race continues a training race.
    starts = ds.start_ids()
    np.testing.assert_array_equal(starts, np.repeat(np.arange(0, ds.num_races, m), m))
    for seed in range(4):
        train, val = split(ds, 0.3, seed)
        assert set(starts[train]).isdisjoint(starts[val]) and len(train) + len(val) == ds.num_races
        assert len(val) % m == 0 and len(val) >= round(0.3 * ds.num_races)


def test_contacts_in_a_race_packed_behind_another_name_its_own_cars():
    """A race in world slots 3-4 records its cars' contact partners as slots 0-1 of the race."""
    import jax
    import jax.numpy as jnp
    import jax.random as jr

    from jaxrace.data import generate as G
    from jaxrace.data.interactions import race_counts
    from jaxrace.race.grid import init_state
    from jaxrace.race.state import RaceParams
    from jaxrace.race.tracks import race_track

    config = SMALL.sized()
    track = race_track(config.track)
    world_params, states, _, keys, _, packing = G._shard_races(config, track, jr.PRNGKey(0), G._shard_arrays(config))
    w, c = packing.num_worlds, config.max_cars
    # World 0: race A (3 cars spread out) in slots 0-2, race B (2 cars starting
    # with their bodies overlapping, so they touch at once) in slots 3-4; the
    # other worlds empty. The chunk is the one generate compiles for SMALL.
    mine = G.Packing(np.array([3, 2]), c)
    assert mine.slot[1, :2].tolist() == [3, 4] and mine.num_worlds == 1
    group = np.full((w, c), -1, np.int32)
    group[0] = mine.group[0]
    s = np.array([100.0, 140.0, 180.0, 1000.0, 1000.5] + [-1500.0 - 50 * i for i in range(c - 5)])
    ey = np.array([0.0, 0.0, 0.0, 0.5, -0.5] + [0.0] * (c - 5))
    speed = np.where(np.arange(c) < 5, 50.0, 0.0)
    params = RaceParams(track=track, vehicle=world_params.vehicle, mu_scale=world_params.mu_scale,
                        group=jnp.asarray(group))
    one = lambda active: init_state(params.replace(vehicle=jax.tree_util.tree_map(lambda x: x[0], params.vehicle)),  # noqa: E731
                                    s, ey, speed, active)
    worlds = [one(np.arange(c) < 5)] + [one(np.zeros(c, bool))] * (w - 1)
    states = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *worlds).replace(t=jnp.zeros((w,), jnp.float32))
    run = G.make_chunk_fn(config, track)
    params_s, states_s, keys_s = G._mesh_put((params.replace(track=None), states, keys), w)
    rec, _, overflow = run(params_s.replace(track=track), states_s, keys_s)
    races = G.race_records(rec, overflow, mine, np.array([3, 2]), config.episodes_per_start)
    b = races[config.episodes_per_start]  # race B's first episode
    touching = b["contact"] >= 0
    assert touching.any() and not (races[0]["contact"] >= 0).any()
    assert set(np.unique(b["contact"])) <= {-1, 0, 1}
    t_idx, car = np.nonzero(touching)
    np.testing.assert_array_equal(b["contact"][t_idx, car], 1 - car)  # each names the other
    assert race_counts(b, dt=0.01, track_length_m=float(track.length))["contacts"] >= 2


@pytest.mark.parametrize("hours, kwargs", [
    (60.0, {}), (0.5, {}), (60.0, dict(episodes_per_start=1)),
    (0.02, dict(races_per_shard=6, episode_steps=150, episodes_per_start=1)),
    (0.02, dict(races_per_shard=6, episode_steps=150, episodes_per_start=3)),
    (0.3, dict(max_cars=3, solo_fraction=0.6, episode_steps=3000, races_per_shard=64, episodes_per_start=5)),
    (5.0, dict(max_cars=1, races_per_shard=7, episodes_per_start=1)), (1.0, dict(solo_fraction=1.0)),
    (1.0, dict(solo_fraction=0.0, episodes_per_start=2)),
])
def test_the_shard_plan_holds_the_hours_asked_for(hours, kwargs):
    from jaxrace.data.generate import RETIRE_MARGIN

    config = GenerateConfig(hours=hours, **kwargs)
    shards, races = config.plan()
    m = config.episodes_per_start
    starts = races // m
    assert races == starts * m  # whole starts
    sizes = config.field_sizes(starts)
    slots = shards * int(sizes.sum()) * config.start_steps
    assert 1 <= races <= config.races_per_shard and config.start_steps == m * config.episode_steps
    assert slots >= hours * 360000 * (1 + RETIRE_MARGIN)
    # One start fewer per shard would not do, or the shards are full.
    fewer = shards * int(config.field_sizes(starts - 1).sum()) * config.start_steps if starts > 1 else 0
    assert fewer < hours * 360000 * (1 + RETIRE_MARGIN) or starts == config.starts_per_shard
    # The sizes are the mix: solo with solo_fraction, the rest spread over 2..max_cars.
    assert sizes.min() >= 1 and sizes.max() <= config.max_cars
    if 0 < config.solo_fraction < 1 and config.max_cars > 1:
        assert abs(np.mean(sizes == 1) - config.solo_fraction) <= 1.0 / starts + 1e-9
        assert set(np.unique(sizes[sizes > 1])) <= set(range(2, config.max_cars + 1))
    # The sized configuration plans the same shards.
    assert config.sized().plan() == (shards, races) and config.sized().num_shards() == shards


def test_a_start_must_fit_a_shard():
    from jaxrace.errors import JaxraceError

    for bad in (dict(races_per_shard=6), dict(episodes_per_start=0)):
        with pytest.raises(JaxraceError, match="--episodes-per-start must be between 1 and the races per shard"):
            GenerateConfig(hours=1.0, **bad).plan()


def test_generation_programs_take_the_cpu_compiler_options_on_cpu_only():
    import types

    import jax

    from jaxrace.data.generate import CPU_COMPILER_OPTIONS, _compiler_options

    assert CPU_COMPILER_OPTIONS == {"xla_backend_optimization_level": 2}
    assert jax.local_devices()[0].platform == "cpu"
    assert _compiler_options() == CPU_COMPILER_OPTIONS
    assert _compiler_options(jax.local_devices()) == CPU_COMPILER_OPTIONS
    options = _compiler_options()
    options["xla_backend_optimization_level"] = 3  # a copy: the module's options stay
    assert CPU_COMPILER_OPTIONS["xla_backend_optimization_level"] == 2
    # Another platform keeps XLA's own defaults.
    assert _compiler_options([types.SimpleNamespace(platform="gpu")]) is None


def test_same_seed_gives_the_same_bytes_and_another_seed_does_not(reference, tmp_path):
    out, _ = reference
    again = generate(tmp_path / "again", SMALL, progress=False)
    assert _digests(tmp_path / "again") == _digests(out)
    assert again["totals"] == reference[1]["totals"]
    import dataclasses

    other = tmp_path / "other"
    generate(other, dataclasses.replace(SMALL, seed=4), progress=False)
    assert _digests(other) != _digests(out)


def test_a_killed_run_resumes_to_the_same_dataset(reference, tmp_path):
    out, _ = reference
    target = tmp_path / "killed"
    # Shard 1's temporary file is a FIFO: its writer blocks opening it, so the
    # kill lands while the run is mid-way, with shard 0 complete, every time.
    target.mkdir()
    fifo = target / "shard-00001.mcap.tmp"
    os.mkfifo(fifo)
    # One device, as the resumed half below runs in this process (the command
    # alone takes one per core, and other device counts round differently).
    env = dict(os.environ, PYTHONUNBUFFERED="1", JAXRACE_CPU_DEVICES="1")
    env.pop("XLA_FLAGS", None)
    cmd = [sys.executable, "-m", "jaxrace.cli", "generate", "--out", str(target)] + SMALL_ARGS
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 240
    while time.time() < deadline and proc.poll() is None and not (target / "shard-00000.mcap").exists():
        time.sleep(0.05)
    time.sleep(0.2)  # (the writer thread reaches the FIFO)
    assert proc.poll() is None, "the run ended before it was killed"
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert not (target / "manifest.json").exists()
    assert not (target / "shard-00001.mcap").exists()
    fifo.unlink()
    fifo.write_bytes(b"\x89MCAP0\r\n half a shard")  # a stale temporary file, as a kill mid-write leaves
    rc = main(["generate", "--out", str(target)] + SMALL_ARGS)
    assert rc == 0
    assert _digests(target) == _digests(out)
    # The manifest lists the shard found on disk and the one written now as an uninterrupted run does.
    resumed = json.loads((target / "manifest.json").read_text())
    assert resumed["shards"] == reference[1]["shards"] and resumed["totals"] == reference[1]["totals"]


def test_a_corrupt_shard_is_rewritten_on_rerun(reference, tmp_path):
    out, _ = reference
    target = tmp_path / "corrupt"
    generate(target, SMALL, progress=False)
    shard = target / "shard-00001.mcap"
    data = bytearray(shard.read_bytes())
    data[len(data) // 2] ^= 0xFF
    shard.write_bytes(bytes(data))
    generate(target, SMALL, progress=False)
    assert _digests(target) == _digests(out)


def test_another_configuration_in_the_same_folder_is_refused(reference):
    out, _ = reference
    import dataclasses

    from jaxrace.errors import JaxraceError

    with pytest.raises(JaxraceError, match="another configuration"):
        generate(out, dataclasses.replace(SMALL, seed=99), progress=False)


@pytest.mark.parametrize("flag, value, words", [
    ("--seed", "7", "--seed 3 in the shard, 7 in this run"),
    ("--cars", "4", "--cars 11 in the shard, 4 in this run"),
    ("--randomize", "0.1", "--randomize 0.0 in the shard, 0.1 in this run"),
])
def test_resuming_shards_of_another_configuration_is_refused(reference, tmp_path, capsys, flag, value, words):
    """Shards left without a manifest (an interrupted run, a deleted manifest) are reused by their own
    configuration only."""
    out, _ = reference
    target = tmp_path / "k"
    target.mkdir()
    for p in sorted(out.glob("shard-*.mcap")):
        (target / p.name).write_bytes(p.read_bytes())
    before = _digests(target)
    args = list(SMALL_ARGS)
    if flag in args:
        args[args.index(flag) + 1] = value
    else:
        args += [flag, value]
    assert main(["generate", "--out", str(target)] + args) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith(f"jaxrace: error: {target / 'shard-00000.mcap'}: made with another "
                                                    "configuration"), err
    assert words in err and str(target) in err and "Config" not in err, err
    assert _digests(target) == before and sorted(p.name for p in target.iterdir()) == sorted(before)


def test_a_shard_without_its_configuration_is_not_reused(reference, tmp_path, capsys):
    """A shard written without the identity of what made it (by hand, or an older jaxrace) is refused too."""
    out, _ = reference
    target = tmp_path / "bare"
    target.mkdir()
    shard = Dataset(out).shard(0)
    write_shard(target / "shard-00000.mcap", shard.records, shard.race_meta, shard.shared)
    assert main(["generate", "--out", str(target)] + SMALL_ARGS) == 2
    assert "carries no configuration" in capsys.readouterr().err


def test_sigterm_finishes_or_removes_the_shard_and_the_rerun_resumes(reference, tmp_path):
    """SIGTERM stops generate as Ctrl-C does: exit 130, no temporary file, only complete shards (or no folder)."""
    out, _ = reference
    target = tmp_path / "term"
    env = dict(os.environ, PYTHONUNBUFFERED="1", JAXRACE_CPU_DEVICES="1")
    env.pop("XLA_FLAGS", None)
    cmd = [sys.executable, "-m", "jaxrace.cli", "generate", "--out", str(target)] + SMALL_ARGS
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 240
    while time.time() < deadline and proc.poll() is None and not target.exists():
        time.sleep(0.02)
    assert proc.poll() is None, "the run ended before it was stopped"
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=240)
    assert proc.returncode == 130 and err.strip().splitlines()[-1] == "jaxrace: interrupted", err
    if target.exists():  # stopped after its first shard: the complete ones stay
        assert not list(target.glob("*.tmp")) and not (target / "manifest.json").exists()
        done = complete_shards(target)
        assert sorted(p.name for p in target.iterdir()) == [f"shard-{k:05d}.mcap" for k in sorted(done)]
    rc = main(["generate", "--out", str(target)] + SMALL_ARGS)
    assert rc == 0 and _digests(target) == _digests(out)


def test_sharded_over_two_host_devices_equals_one_device(reference, tmp_path):
    out, _ = reference
    target = tmp_path / "two_devices"
    # The command's own split: one CPU device per core, here two whatever the machine has.
    env = dict(os.environ, JAXRACE_CPU_DEVICES="2", PYTHONUNBUFFERED="1")
    env.pop("XLA_FLAGS", None)
    subprocess.run([sys.executable, "-m", "jaxrace.cli", "generate", "--out", str(target)] + SMALL_ARGS,
                   env=env, check=True, capture_output=True, timeout=600)
    # The same races to float rounding: XLA partitions and fuses the program
    # differently (and the race axis is padded to the device count), so a
    # few values differ in their last bits and drift by far less than a mm.
    one, two = Dataset(out), Dataset(target)
    for k in range(one.num_races):
        a, b = one.race(k), two.race(k)
        for field in ("laps", "active"):
            np.testing.assert_array_equal(a[field], b[field], err_msg=field)
        for field in ("x", "y", "s", "ey", "vx"):
            np.testing.assert_allclose(a[field], b[field], rtol=0, atol=1e-3, err_msg=field)
        for field in ("steer_cmd", "fwd_steer"):
            np.testing.assert_allclose(a[field], b[field], rtol=1e-3, atol=1e-3, err_msg=field)
        # The speed loops amplify those drifts: the command is clipped to the
        # grip the yaw rate leaves and follows the profile's acceleration at
        # the car's progress, so a sub-mm, sub-mrad/s difference moves it by
        # up to ~0.01 m/s^2 (the states above stay within 1e-3).
        for field in ("accel_cmd", "fwd_accel"):
            np.testing.assert_allclose(a[field], b[field], rtol=1e-3, atol=3e-2, err_msg=field)
    manifest = json.loads((target / "manifest.json").read_text())
    assert manifest["extra"]["devices_per_process"] == 2


def test_inspect_prints_a_summary_and_bad_folders_fail_cleanly(reference, tmp_path, capsys):
    out, _ = reference
    assert main(["inspect", str(out)]) == 0
    text = capsys.readouterr().out
    assert "car_hours" in text and "races: 12" in text and "starts: continued: 8, fresh: 4" in text
    assert "racing on lvms: 12 races" in text and "per car per 10 laps" in text
    assert main(["inspect", str(out), "--json", "--verify"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["races"] == 12 and summary["starts"] == {"continued": 8, "fresh": 4}
    racing = summary["interactions"]["lvms"]
    assert racing["races"] == 12 and racing["car_hours"] == pytest.approx(summary["car_hours"])
    for key in ("overtakes", "overtake_attempts", "drafts", "defends", "yields", "contacts", "side_by_side_s"):
        assert set(racing[key]) == {"count", "per_car_hour", "per_car_per_10_laps"}
    assert 0 < racing["multi_car_share"] <= 1
    assert main(["inspect", str(tmp_path / "nothing")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("jaxrace: error:") and "nothing" in err
    assert main(["generate", "--out", str(tmp_path / "x"), "--hours", "-1", "--quiet"]) == 2
    assert "--hours must be positive" in capsys.readouterr().err


def test_replay_writes_a_foxglove_mcap_and_pictures(reference, tmp_path, capsys):
    from mcap.reader import make_reader

    out, _ = reference
    mcap_path = tmp_path / "race.mcap"
    assert main(["replay", str(out), "--race", "1", "--out", str(mcap_path), "--png", str(tmp_path / "r.png"),
                 "--gif", str(tmp_path / "r.gif")]) == 0
    with open(mcap_path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        topics = {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}
        assert {"/scene": "foxglove.SceneUpdate", "/track": "foxglove.SceneUpdate",
                "/tf": "foxglove.FrameTransforms"}.items() <= topics.items()  # (tests/test_replay.py: the rest)
        times = [m.log_time for _, _, m in reader.iter_messages(topics=["/scene"])]
    assert len(times) == 150 // 4 + 1  # 25 Hz from 100 Hz
    assert times == sorted(times) and times[1] - times[0] == 40_000_000
    assert (tmp_path / "r.png").read_bytes()[:4] == b"\x89PNG"
    assert (tmp_path / "r.gif").read_bytes()[:3] == b"GIF"
    assert main(["replay", str(out), "--race", "99", "--out", str(tmp_path / "x.mcap")]) == 2
    assert "--race must be in 0..11" in capsys.readouterr().err


def test_logged_forward_commands_equal_the_forward_controller():
    import jax
    import jax.numpy as jnp

    from jaxrace.control.forward import (RCP_LOOKAHEADS_M, ForwardConfig, forward_commands,
                                         make_forward_controller, raceline_reference)
    from jaxrace.data.generate import lane_forward_commands
    from jaxrace.race.grid import init_state, race_params
    from jaxrace.race.tracks import race_track
    from jaxrace.vehicle.params import av21

    track = race_track("lvms")
    params = race_params(track, av21(), 3)
    state = init_state(params, jnp.array([10.0, 700.0, 2450.0]), jnp.array([1.0, -2.0, 3.0]),
                       jnp.array([60.0, 80.0, 40.0]), jnp.ones(3, bool), epsi=jnp.array([0.02, -0.03, 0.01]))
    state = state.replace(cars=state.cars.replace(vy=jnp.array([0.1, -0.2, 0.0]), r=jnp.array([0.05, 0.1, -0.02]),
                                                  steer=jnp.array([0.01, 0.0, -0.01])))
    offset = jnp.array([0.5, -1.0, 2.0])
    fcfg = ForwardConfig()
    ctrl = make_forward_controller(av21(), fcfg)
    ref = raceline_reference(track)
    want = jax.vmap(lambda veh, car, s, ey, epsi, off: forward_commands(
        ctrl, fcfg, veh, track, ref, car, s, ey, epsi, RCP_LOOKAHEADS_M, off))(
        params.vehicle, state.cars, state.s, state.ey, state.epsi, offset)
    fn = lane_forward_commands(track)
    got = jax.jit(fn)(params, state, offset)
    np.testing.assert_allclose(got[0], want[0], rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(got[1], want[1], rtol=1e-4, atol=1e-4)
    # Batched over races (race-minor kernel) it gives each race's own commands.
    flip = lambda x: x[::-1] if jnp.ndim(x) >= 1 and x.shape[0] == 3 else x  # noqa: E731
    batch = jax.tree_util.tree_map(lambda x: jnp.stack([x, flip(x)]), (params, state, offset))
    got_b = jax.jit(jax.vmap(fn, in_axes=(jax.tree_util.tree_map(lambda _: 0, batch[0]), 0, 0)))(*batch)
    np.testing.assert_allclose(got_b[0][0], got[0], rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(got_b[0][1], got[0][::-1], rtol=1e-6, atol=1e-7)


# ---------------------------------------------------------------------------
# Mixed-track datasets: several --track, the hours split by --track-share.

import dataclasses  # noqa: E402

# Twice the hours on lvms as on a small procedural road course: 3 + 2 shards of SMALL's size.
MIXED = dataclasses.replace(SMALL, hours=0.06, track=("lvms", "procedural:1"), track_shares=(2.0, 1.0))
MIXED_ARGS = ["--track", "lvms", "--track", "procedural:1", "--track-share", "2", "--track-share", "1"]


@pytest.fixture(scope="module")
def mixed(tmp_path_factory):
    out = tmp_path_factory.mktemp("mixed")
    return out, generate(out, MIXED, progress=False)


def test_a_mixed_dataset_holds_each_track_in_its_own_shards(mixed):
    out, manifest = mixed
    assert manifest["config"]["track"] == ["lvms", "procedural:1"]
    assert manifest["config"]["track_shares"] == pytest.approx([2 / 3, 1 / 3])
    assert manifest["shard_config"]["GenerateConfig"] == manifest["config"]
    rows = manifest["extra"]["tracks"]
    assert [r["track"] for r in rows] == ["lvms", "procedural:1"]
    assert [r["first_shard"] for r in rows] == [0, rows[0]["shards"]]
    assert sum(r["shards"] for r in rows) == manifest["totals"]["shards"] == MIXED.num_shards()
    ds = Dataset(out, verify=True)
    hours = {}
    for i in range(ds.num_shards):
        shard = ds.shard(i)
        names = {meta["track"] for meta in shard.race_meta}
        assert len(names) == 1  # one track per shard, its geometry the shard's shared metadata
        track = names.pop()
        assert shard.shared["name"] == track
        hours[track] = hours.get(track, 0.0) + int(np.count_nonzero(shard.records["active"])) / 360000
    # Every track gets at least its share of the hours, and the split is near the shares.
    for row in rows:
        assert hours[row["track"]] == pytest.approx(row["car_hours"])
        assert row["car_hours"] >= row["hours_requested"] == pytest.approx(MIXED.hours * row["share"])
    assert hours["lvms"] / sum(hours.values()) == pytest.approx(2 / 3, abs=0.08)
    assert sum(hours.values()) == pytest.approx(manifest["totals"]["car_hours"])


def test_inspect_reports_each_track(mixed, capsys):
    out, manifest = mixed
    rows = {r["track"]: r for r in manifest["extra"]["tracks"]}
    assert main(["inspect", str(out)]) == 0
    text = capsys.readouterr().out
    line = next(ln for ln in text.splitlines() if ln.strip().startswith("tracks:"))
    for track, row in rows.items():
        assert f"{track}: {row['races']} races, {row['car_hours']:.4g} car-hours" in line
        assert f"racing on {track}: {row['races']} races" in text
    assert main(["inspect", str(out), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["tracks"] == {t: r["races"] for t, r in rows.items()}
    for track, row in rows.items():
        assert summary["interactions"][track]["car_hours"] == pytest.approx(row["car_hours"])


def test_the_loader_computes_each_mixed_sample_on_its_own_track(mixed):
    from jaxrace.data import features as Fe
    from jaxrace.data.loader import Loader

    out, _ = mixed
    ds = Dataset(out)
    cfg = Fe.FeatureConfig(past_interval_s=0.05, horizons_s=(0.5,))  # (windows inside a 1.5 s race)
    loader = Loader(ds, np.arange(len(ds)), cfg, batch_size=64, seed=1, kind="both", dropout=False)
    assert sorted(t.name for t in loader.tracks) == ["lvms", "procedural:1"]
    batch = next(iter(loader))
    for leaf in jax_leaves(batch.tpp) + jax_leaves(batch.rcp):
        assert np.isfinite(leaf).all()
    names = [ds.race_meta(int(r))["track"] for r in batch.race]
    assert set(names) == {"lvms", "procedural:1"}
    for i in range(0, 64, 7):
        r = int(batch.race[i])
        own = Fe.track_from_shared(ds.track(r))
        assert loader.track_of(r).name == own.name == names[i]
        ra = Fe.race_arrays(ds.race(r))
        one = Fe.tpp_features(cfg, own, ra, int(batch.t[i]), int(batch.car[i]))
        np.testing.assert_allclose(batch.tpp.env[i], one.env, atol=1e-3)
        rcp = Fe.rcp_features(own, ra, int(batch.t[i]), int(batch.car[i]))
        np.testing.assert_allclose(batch.rcp.cross_track[i], rcp.cross_track, atol=1e-4)


def jax_leaves(tree):
    import jax

    return [np.asarray(x) for x in jax.tree_util.tree_leaves(tree)]


def test_a_mixed_run_resumes_and_refuses_another_mix(mixed, tmp_path, capsys):
    out, _ = mixed
    target = tmp_path / "resumed"
    target.mkdir()
    for p in sorted(out.glob("shard-*.mcap"))[1:]:  # shard 0 (lvms) missing, as after a kill
        (target / p.name).write_bytes(p.read_bytes())
    assert main(["generate", "--out", str(target), "--hours", "0.06"] + MIXED_ARGS + SMALL_ARGS[2:]) == 0
    capsys.readouterr()
    assert _digests(target) == _digests(out)
    # Other shares (or another track set) are another dataset: refused, the folder untouched.
    before = _digests(target)
    other = MIXED_ARGS[:-1] + ["2"]
    assert main(["generate", "--out", str(target), "--hours", "0.06"] + other + SMALL_ARGS[2:]) == 2
    assert "another configuration" in capsys.readouterr().err
    from jaxrace.errors import JaxraceError

    with pytest.raises(JaxraceError, match="another configuration"):
        generate(target, dataclasses.replace(MIXED, track=("lvms",), track_shares=None), progress=False)
    assert _digests(target) == before


def test_one_track_in_a_tuple_is_the_single_track_dataset(reference):
    from jaxrace.data.generate import _config_dict, shard_identity

    one = dataclasses.replace(SMALL, track=("lvms",), track_shares=(5.0,))
    assert _config_dict(one) == _config_dict(SMALL) and "track_shares" not in _config_dict(SMALL)
    assert shard_identity(one.parts()[0].sized()) == shard_identity(SMALL.sized())
    assert one.num_shards() == SMALL.num_shards()


def test_the_identity_of_a_mix_holds_every_track_file(shared_tracks, tmp_path):
    from jaxrace.data.generate import shard_identity
    from jaxrace.errors import JaxraceError

    copy = tmp_path / "Norisring.csv"
    copy.write_bytes((shared_tracks / "tracks" / "Norisring.csv").read_bytes())
    config = dataclasses.replace(SMALL, track=("lvms", str(copy)))
    identity = shard_identity(config)
    assert identity["track_file_sha256"] == {str(copy): hashlib.sha256(copy.read_bytes()).hexdigest()}
    copy.write_bytes(copy.read_bytes() + b"\n")  # an edited file is another track
    assert shard_identity(config) != identity
    # The same file spelt two ways is the same track, given twice.
    with pytest.raises(JaxraceError, match="given twice"):
        dataclasses.replace(SMALL, track=(str(copy), str(tmp_path / "." / "Norisring.csv"))).validate()

"""Dataset storage: MCAP shards, manifest, validation, resume and split."""

from __future__ import annotations

import hashlib
import json
import os
import pathlib
import signal
import subprocess
import sys
import textwrap
import time

import mcap
import numpy as np
import pytest
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from mcap.reader import make_reader
from mcap.writer import Writer

import jaxrace
from jaxrace.data import format as F
from jaxrace.data import store as S
from jaxrace.errors import JaxraceError

REPO_ROOT = pathlib.Path(__file__).resolve().parents[1]


def make_records(num_races=3, num_steps=50, num_cars=4, seed=0):
    """Every field in its storage dtype, values spread over each dtype's range."""
    rng = np.random.default_rng(seed)
    out = {}
    for name, f in F.CAR_FIELDS.items():
        shape = (num_races, num_steps, num_cars) + f.shape
        dt = f.np_dtype
        if dt.kind == "f":
            a = (rng.standard_normal(shape) * (1000.0 if dt.itemsize == 4 else 3.0)).astype(dt)
        else:
            info = np.iinfo(dt)
            a = rng.integers(info.min, info.max, size=shape, endpoint=True).astype(dt)
        out[name] = a
    out["active"] = (rng.random(out["active"].shape) < 0.8).astype(np.uint8)
    out["contact"] = rng.integers(-1, num_cars, out["contact"].shape).astype(np.int8)
    out["wall"] = (rng.random(out["wall"].shape) < 0.1).astype(np.uint8)
    laps = np.repeat(np.arange(num_steps, dtype=np.int16)[None, :, None] // 10, num_races, 0)
    out["laps"] = np.repeat(laps, num_cars, 2)
    out["x"][0, 0, 0] = np.nan  # NaN round-trips bit for bit
    out["vy"][0, 1, 0] = np.float16(65504.0)
    return out


def make_meta(num_races, offset=0, track="lvms"):
    return [{"track": track, "seed": 100 + offset + k, "num_active_cars": 3 + k % 2,
             "vehicle": {"mass": [690.0, 700.5], "name": "av21"}, "driver": [0.1, 0.25, -1.5],
             "flags": [True, None, "x"], "metrics": {"laps": k, "lap_time_s": 20.25 + k}}
            for k in range(num_races)]


def make_shared(n=40, name="lvms"):
    rng = np.random.default_rng(1)
    return {"name": name, "length": 2414.5,
            "xy": (rng.standard_normal((n, 2)) * 1000).astype(np.float32),
            "w_left": rng.random(n).astype(np.float32), "w_right": rng.random(n).astype(np.float32),
            "bank": rng.random(n).astype(np.float32), "raceline_ey": rng.random(n).astype(np.float32),
            "raceline_v": rng.random(n).astype(np.float32), "lap_index": np.arange(3, dtype=np.int32),
            "scalar": np.float64(3.5)}


def write_dataset(folder, shapes=((3, 50, 4), (2, 50, 4)), tracks=("lvms", "oval")):
    infos, all_recs, all_meta = [], [], []
    offset = 0
    for i, ((r, t, c), track) in enumerate(zip(shapes, tracks)):
        rec = make_records(r, t, c, seed=i)
        meta = make_meta(r, offset, track)
        infos.append(S.write_shard(S.shard_path(folder, i), rec, meta, make_shared(name=track)))
        all_recs.append(rec)
        all_meta.extend(meta)
        offset += r
    S.write_manifest(folder, {"seed": 7, "races": offset, "nested": {"dt": 0.01}}, infos, {"note": "test"})
    return infos, all_recs, all_meta


def assert_records_equal(got, want):
    assert set(got) == set(want)
    for name in want:
        assert got[name].dtype == F.CAR_FIELDS[name].np_dtype, name
        assert got[name].shape == want[name].shape, name
        np.testing.assert_array_equal(got[name], want[name], err_msg=name)


# ---------------------------------------------------------------------------


def test_field_table():
    assert F.FORMAT_VERSION == 3 and F.READABLE_VERSIONS == (1, 2, 3)
    fields = F.CAR_FIELDS
    for name in ("x", "y", "s"):
        assert fields[name].dtype == "<f4"
    assert fields["fwd_steer"].shape == (4,)
    assert fields["laps"].dtype == "<i2" and fields["contact"].dtype == "|i1"
    assert fields["wall"].dtype == "|u1" and fields["active"].dtype == "|u1" and fields["tactic"].dtype == "|i1"
    assert fields["contact_speed"].dtype in ("<f2", "<f4")
    numbers = [f.number for f in fields.values()]
    assert len(set(numbers)) == len(numbers) and min(numbers) > 6
    for f in fields.values():
        assert f.description and f.np_dtype.str == f.dtype
        if f.dtype == "<f2":
            assert "float16" in f.description  # its precision is documented
    assert F.RAW_BYTES_PER_SAMPLE == sum(f.itemsize for f in fields.values())
    assert {n: f.fill for n, f in fields.items() if f.fill} == {"contact": -1}  # no partner
    assert F.field_table()["contact"]["fill"] == -1


def test_round_trip(tmp_path, monkeypatch):
    # Small messages, so a race spans several CarSteps blocks.
    monkeypatch.setattr(S, "MESSAGE_BYTES", 4 * F.RAW_BYTES_PER_SAMPLE * 7)
    rec = make_records(3, 50, 4)
    meta = make_meta(3)
    shared = make_shared()
    path = S.shard_path(tmp_path, 0)
    info = S.write_shard(path, rec, meta, shared, dt=0.01)
    assert info.path == str(path) and info.races == 3
    assert info.samples == int(rec["active"].sum())
    assert info.bytes == path.stat().st_size
    assert not path.with_name(path.name + ".tmp").exists()

    shard = S.read_shard(path, sha256=info.sha256, size=info.bytes)
    assert_records_equal(shard.records, rec)
    assert shard.race_meta == json.loads(json.dumps(meta))
    assert shard.shared.keys() == shared.keys()
    for k, v in shared.items():
        if isinstance(v, (np.ndarray, np.generic)):
            assert shard.shared[k].dtype == v.dtype and shard.shared[k].shape == np.shape(v)
            np.testing.assert_array_equal(shard.shared[k], v)
        else:
            assert shard.shared[k] == v
    assert shard.header["steps_per_message"] == "7"

    # Log time = simulation time of each block's first step; sequence = race.
    with open(path, "rb") as fh:
        times = [(m.sequence, m.log_time) for _, c, m in make_reader(fh).iter_messages(
            topics=[S.TOPIC_CARS], log_time_order=False)]
    assert times == [(k, round(t0 * 0.01 * 1e9)) for k in range(3) for t0 in range(0, 50, 7)]


def test_input_is_cast_and_checked(tmp_path):
    rec = make_records(2, 10, 3)
    rec32 = {k: v.astype(np.float32) if v.dtype == np.float16 else v for k, v in rec.items()}
    rec32["active"] = rec["active"].astype(np.float32)
    rec32["laps"] = rec["laps"].astype(np.int64)
    S.write_shard(tmp_path / "a.mcap", rec32, make_meta(2), {})
    assert_records_equal(S.read_shard(tmp_path / "a.mcap").records, rec)

    bad_cases = {
        "missing": ({k: v for k, v in rec.items() if k != "ey"}, "missing fields \\['ey'\\]"),
        "unknown": ({**rec, "foo": rec["x"]}, "unknown fields \\['foo'\\]"),
        "shape": ({**rec, "fwd_steer": rec["x"]}, "fwd_steer"),
        "lead": ({**rec, "y": rec["y"][:, :5]}, "'y'"),
        "range": ({**rec, "contact": np.full(rec["x"].shape, 300)}, "contact"),
        "float16": ({**rec, "vy": np.full(rec["x"].shape, 1e6, np.float32)}, "vy"),
        "fraction": ({**rec, "tactic": np.full(rec["x"].shape, 0.5)}, "tactic"),
    }
    for name, (records, match) in bad_cases.items():
        with pytest.raises(JaxraceError, match=match):
            S.write_shard(tmp_path / f"{name}.mcap", records, make_meta(2), {})
    with pytest.raises(JaxraceError, match="race metadata"):
        S.write_shard(tmp_path / "m.mcap", rec, make_meta(1), {})
    with pytest.raises(JaxraceError, match="race metadata 1"):
        S.write_shard(tmp_path / "m.mcap", rec, [{}, {"bad": object()}], {})


def test_deterministic_bytes(tmp_path):
    rec, meta, shared = make_records(), make_meta(3), make_shared()
    a = S.write_shard(S.shard_path(tmp_path, 0), rec, meta, shared)
    b = S.write_shard(tmp_path / "b.mcap", {k: v.copy() for k, v in rec.items()}, meta, shared)
    assert S.shard_path(tmp_path, 0).read_bytes() == (tmp_path / "b.mcap").read_bytes()
    assert a.sha256 == b.sha256 == hashlib.sha256((tmp_path / "b.mcap").read_bytes()).hexdigest()
    m1 = S.write_manifest(tmp_path, {"seed": 1}, [a]).read_bytes()
    m2 = S.write_manifest(tmp_path, {"seed": 1}, [a]).read_bytes()
    assert m1 == m2


def test_chunks_are_zstd_at_the_mcap_writers_own_level(tmp_path):
    """The store compresses through mcap-python's writer as it is: no module of the library swapped."""
    import mcap.writer
    import zstandard
    from mcap.records import Chunk
    from mcap.stream_reader import StreamReader

    path = tmp_path / "z.mcap"
    S.write_shard(path, make_records(2, 400, 3), make_meta(2), make_shared())
    assert mcap.writer.zstandard is zstandard
    with open(path, "rb") as fh:
        chunks = [r for r in StreamReader(fh, emit_chunks=True).records if isinstance(r, Chunk)]
    assert chunks and all(c.compression == "zstd" for c in chunks)
    for c in chunks:
        raw = zstandard.ZstdDecompressor().decompress(c.data, max_output_size=c.uncompressed_size)
        assert len(raw) == c.uncompressed_size
        assert c.data == zstandard.compress(raw) == zstandard.compress(raw, level=S.ZSTD_LEVEL)


def test_any_mcap_reader_and_google_protobuf_decode(tmp_path):
    rec, meta, shared = make_records(2, 30, 3), make_meta(2), make_shared()
    path = tmp_path / "s.mcap"
    S.write_shard(path, rec, meta, shared)
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        channels = {c.topic: c for c in summary.channels.values()}
        assert set(channels) == {S.TOPIC_CARS, S.TOPIC_RACES, S.TOPIC_SHARED}
        schemas = summary.schemas
        assert schemas[channels[S.TOPIC_CARS].schema_id].encoding == "protobuf"
        assert schemas[channels[S.TOPIC_CARS].schema_id].name == F.CAR_STEPS_SCHEMA
        assert schemas[channels[S.TOPIC_RACES].schema_id].encoding == "jsonschema"
        assert all(chunk.compression == "zstd" for chunk in summary.chunk_indexes)
        msgs = [(c.topic, s, m) for s, c, m in reader.iter_messages(log_time_order=False)]

    fds = descriptor_pb2.FileDescriptorSet.FromString(schemas[channels[S.TOPIC_CARS].schema_id].data)
    # Every field of every message carries a comment (units, dtype, shape).
    locs = {tuple(loc.path) for loc in fds.file[0].source_code_info.location if loc.leading_comments}
    for i, m in enumerate(fds.file[0].message_type):
        assert all((4, i, 2, j) in locs for j in range(len(m.field))), m.name
    pool = descriptor_pool.DescriptorPool()
    for f in fds.file:
        pool.Add(f)
    car_cls = message_factory.GetMessageClass(pool.FindMessageTypeByName(F.CAR_STEPS_SCHEMA))
    shared_cls = message_factory.GetMessageClass(pool.FindMessageTypeByName(F.SHARED_SCHEMA))

    cars = [m for t, _, m in msgs if t == S.TOPIC_CARS]
    assert len(cars) == 2
    for m in cars:
        pb = car_cls.FromString(m.data)
        k, t0, n = pb.race, pb.step_start, pb.num_steps
        assert (n, pb.num_cars, pb.dt) == (30, 3, 0.01)
        infos = {a.name: a for a in pb.arrays}
        assert set(infos) == set(F.CAR_FIELDS)
        for name, f in F.CAR_FIELDS.items():
            info = infos[name]
            assert info.dtype == f.dtype and tuple(info.shape) == (n, 3) + f.shape
            value = getattr(pb, name)
            if isinstance(value, bytes):
                got = np.frombuffer(value, f.dtype).reshape(tuple(info.shape))
            else:  # packed repeated float: google.protobuf gives the numbers
                got = np.asarray(list(value), f.dtype).reshape(tuple(info.shape))
            np.testing.assert_array_equal(got, rec[name][k, t0:t0 + n], err_msg=name)

    (shared_msg,) = [m for t, _, m in msgs if t == S.TOPIC_SHARED]
    pb = shared_cls.FromString(shared_msg.data)
    assert json.loads(pb.json) == {"length": 2414.5, "name": "lvms"}
    for a in pb.arrays:
        np.testing.assert_array_equal(np.frombuffer(a.data, a.dtype).reshape(tuple(a.shape)), shared[a.name])

    races = [json.loads(m.data) for t, _, m in msgs if t == S.TOPIC_RACES]
    assert [r["race"] for r in races] == [0, 1] and races[1]["meta"] == meta[1]


def test_dataset_access_and_summary(tmp_path):
    infos, recs, meta = write_dataset(tmp_path)
    ds = S.Dataset(tmp_path)
    assert len(ds) == ds.num_races == 5 and ds.num_shards == 2
    manifest = json.loads((tmp_path / "manifest.json").read_text())
    assert manifest["format_version"] == F.FORMAT_VERSION
    assert manifest["package_version"] == jaxrace.__version__
    assert manifest["config"]["nested"] == {"dt": 0.01} and manifest["seeds"] == 7
    assert [s["file"] for s in manifest["shards"]] == ["shard-00000.mcap", "shard-00001.mcap"]
    assert [s["sha256"] for s in manifest["shards"]] == [i.sha256 for i in infos]
    samples = sum(i.samples for i in infos)
    assert manifest["totals"] == {"shards": 2, "races": 5, "samples": samples,
                                  "car_hours": samples / 360000, "bytes": sum(i.bytes for i in infos)}

    r = ds.race(4)  # last race, second shard
    assert ds._cache[0] == 1
    for name in F.CAR_FIELDS:
        np.testing.assert_array_equal(r[name], recs[1][name][1])
        assert r[name].shape == recs[1][name].shape[1:]
    assert r["meta"] == meta[4] and ds.race_meta(4) == meta[4]
    r0 = ds.race(0)
    assert ds._cache[0] == 0  # one decoded shard at a time
    np.testing.assert_array_equal(r0["fwd_steer"], recs[0]["fwd_steer"][0])
    r0["x"][:] = 0  # copies: the cache is untouched
    assert not np.array_equal(ds.race(0)["x"], r0["x"])
    assert ds.track(4)["name"] == "oval" and ds.track()["xy"].shape == (40, 2)

    shards = list(ds.iter_shards())
    assert [s.records["x"].shape[0] for s in shards] == [3, 2]
    assert_records_equal(shards[1].records, recs[1])

    summ = ds.summary()
    assert summ["races"] == 5 and summ["shards"] == 2 and summ["samples"] == samples
    assert summ["car_hours"] == pytest.approx(samples / 360000)
    assert summ["bytes"] == sum(i.bytes for i in infos)
    assert summ["tracks"] == {"lvms": 3, "oval": 2}
    act = [int((rec["active"].any(axis=1)).sum(axis=1)[k]) for rec in recs for k in range(rec["x"].shape[0])]
    assert summ["cars_per_race"] == {n: act.count(n) for n in sorted(set(act))}
    assert summ["total_laps"] == sum(act) * 4  # laps go 0..4 over 50 steps
    assert summ["metrics"]["metrics.laps"] == 0 + 1 + 2 + 0 + 1
    assert summ["metrics"]["metrics.lap_time_s"] == pytest.approx(sum(20.25 + k for k in (0, 1, 2, 0, 1)))
    assert summ["metrics"]["num_active_cars"] == sum(m["num_active_cars"] for m in meta)
    assert not any("seed" in k for k in summ["metrics"])
    # The racing per track, summed from the stats the writer counted (the race's own records).
    from jaxrace.data import interactions as I

    assert set(summ["interactions"]) == {"lvms", "oval"}
    lvms = summ["interactions"]["lvms"]
    want = sum(I.race_counts({n: a[k] for n, a in recs[0].items()}, dt=0.01)["overtakes"]
               for k in range(3))
    assert lvms["races"] == 3 and lvms["overtakes"]["count"] == want
    assert lvms["car_hours"] == pytest.approx(sum(i.samples for i in infos[:1]) / 360000)
    assert summ["starts"] == {"fresh": 5}
    with pytest.raises(JaxraceError, match="out of range"):
        ds.race(5)


def test_stats_are_recounted_and_checked_against_the_records(tmp_path, monkeypatch):
    from jaxrace.data import interactions as I

    write_dataset(tmp_path)
    want = S.Dataset(tmp_path).summary()
    assert S.Dataset(tmp_path).check_stats() == 5
    # Shards of format versions 1 and 2 hold no interaction counts: the summary counts them from the records.
    counts = I.race_counts
    monkeypatch.setattr(I, "race_counts", lambda race, **kw: {})
    old = tmp_path / "old"
    write_dataset(old)
    assert "overtakes" not in S.Dataset(old).shard(0).race_stats[0]
    monkeypatch.setattr(I, "race_counts", counts)
    got = S.Dataset(old).summary()
    assert got["interactions"] == want["interactions"]
    # Stats that are not what the records hold are found, naming the shard and the race.
    monkeypatch.setattr(I, "race_counts", lambda race, **kw: dict(counts(race, **kw), defends=99))
    bad = tmp_path / "bad"
    write_dataset(bad)
    monkeypatch.setattr(I, "race_counts", counts)
    with pytest.raises(JaxraceError, match=r"shard-00000.mcap: race 0: .*defends 99 stored, \d+ counted"):
        S.Dataset(bad).check_stats()


def test_metadata_reads_seek_past_the_records(tmp_path, monkeypatch):
    """summary / race_meta / track read the footer, summary and metadata chunks, checked by their CRCs."""
    rec, meta = make_records(2, 3000, 11), make_meta(2)
    path = S.shard_path(tmp_path, 0)
    info = S.write_shard(path, rec, meta, make_shared())
    S.write_manifest(tmp_path, {"seed": 0}, [info], {})
    with open(path, "rb") as fh:
        chunks = sorted(make_reader(fh).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)
    assert len(chunks) > 2
    good = path.read_bytes()
    want = S.Dataset(tmp_path).summary()
    assert want["races"] == 2 and want["samples"] == int(rec["active"].sum())

    def flip(offset):
        bad = bytearray(good)
        bad[offset] ^= 0xFF
        path.write_bytes(bytes(bad))

    # A byte of the last chunk (car records only) changed: the metadata reads without
    # touching the records, the records do not read.
    flip(chunks[-1].chunk_start_offset + chunks[-1].chunk_length // 2)
    with monkeypatch.context() as m:
        m.setattr(S, "_read_bytes", lambda *a, **k: pytest.fail("a metadata read read the whole shard"))
        ds = S.Dataset(tmp_path)
        assert ds.summary() == want
        assert ds.race_meta(1) == meta[1] and ds.track()["xy"].shape == (40, 2)
    with pytest.raises(JaxraceError, match=f"{path}.*sha256"):
        S.Dataset(tmp_path).race(0)
    # The first chunk (shared and race metadata) or the summary section changed: named.
    flip(chunks[0].chunk_start_offset + chunks[0].chunk_length // 2)
    with pytest.raises(JaxraceError, match=f"{path}.*(CRC|corrupt)"):
        S.Dataset(tmp_path).summary()
    flip(len(good) - 8 - 29 - 3)  # the summary section's last bytes, before the footer
    with pytest.raises(JaxraceError, match=f"{path}.*summary CRC"):
        S.Dataset(tmp_path).summary()
    path.write_bytes(good[:8] + b"\0" * (len(good) - 8))  # same size, no footer
    with pytest.raises(JaxraceError, match=f"{path}.*truncated"):
        S.Dataset(tmp_path).summary()


def test_the_data_section_crc_covers_what_no_chunk_crc_does(tmp_path):
    """A byte of a message index (between the chunks, covered by no chunk CRC) changed: a whole read
    and the resume check name the shard through mcap's data-section CRC check."""
    path = tmp_path / "s.mcap"
    S.write_shard(path, make_records(2, 30, 3), make_meta(2), make_shared())
    good = path.read_bytes()
    with open(path, "rb") as fh:
        index = make_reader(fh).get_summary().chunk_indexes[0]
    offset = min(index.message_index_offsets.values()) + 17  # (a log time: opcode 1, length 8, channel 2, size 4 bytes)
    bad = bytearray(good)
    bad[offset] ^= 0x01
    path.write_bytes(bytes(bad))
    with pytest.raises(JaxraceError, match=f"{path}: corrupt jaxrace shard \\(CRCValidationError"):
        S.read_shard(path)
    with pytest.raises(JaxraceError, match=f"{path}: corrupt jaxrace shard \\(CRCValidationError"):
        S.shard_info(path)
    path.write_bytes(good)
    assert S.shard_info(path).races == 2


def test_split_by_race():
    train, val = S.split(100, val_fraction=0.2, seed=0)
    assert len(val) == 20 and len(train) == 80
    assert set(train) | set(val) == set(range(100)) and not set(train) & set(val)
    t2, v2 = S.split(100, val_fraction=0.2, seed=0)
    np.testing.assert_array_equal(val, v2)
    np.testing.assert_array_equal(train, t2)
    assert not np.array_equal(S.split(100, 0.2, seed=1)[1], val)
    assert len(S.split(100, 0.0)[1]) == 0 and len(S.split(100, 1.0)[0]) == 0
    # Growing the dataset keeps most races on their side.
    _, val_big = S.split(110, 0.2, seed=0)
    assert len(set(val) & set(val_big)) >= 15
    with pytest.raises(JaxraceError):
        S.split(10, 1.5)


def test_split_of_dataset(tmp_path):
    write_dataset(tmp_path)
    ds = S.Dataset(tmp_path)
    train, val = S.split(ds, val_fraction=0.4, seed=3)
    assert len(val) == 2 and sorted([*train, *val]) == list(range(5))
    np.testing.assert_array_equal(S.split(S.Dataset(tmp_path), 0.4, 3)[1], val)


def test_errors_name_the_file(tmp_path):
    with pytest.raises(JaxraceError, match="manifest.json"):
        S.Dataset(tmp_path)
    infos, _, _ = write_dataset(tmp_path)
    shard0, shard1 = S.shard_path(tmp_path, 0), S.shard_path(tmp_path, 1)
    good0 = shard0.read_bytes()

    # Checksum mismatch: same size, one byte changed.
    bad = bytearray(good0)
    bad[len(bad) // 2] ^= 0xFF
    shard0.write_bytes(bytes(bad))
    ds = S.Dataset(tmp_path)  # lazy: opens
    with pytest.raises(JaxraceError, match=f"{shard0}.*sha256"):
        ds.race(0)
    with pytest.raises(JaxraceError, match=f"{shard0}.*sha256"):
        S.Dataset(tmp_path, verify=True)
    with pytest.raises(JaxraceError, match=f"{shard0}.*(CRC|corrupt)"):
        S.read_shard(shard0)  # without a manifest, the MCAP CRCs catch it

    # Truncated.
    shard0.write_bytes(good0[: len(good0) // 2])
    with pytest.raises(JaxraceError, match=f"{shard0}.*truncated"):
        S.Dataset(tmp_path)
    with pytest.raises(JaxraceError, match=f"{shard0}.*truncated"):
        S.read_shard(shard0)
    shard0.write_bytes(good0[:-3])
    with pytest.raises(JaxraceError, match=f"{shard0}.*truncated"):
        S.read_shard(shard0)

    # Foreign files: not MCAP, and MCAP without the jaxrace metadata.
    shard0.write_bytes(b"x,y\n1,2\n" * 100)
    with pytest.raises(JaxraceError, match=f"{shard0}.*not an MCAP file"):
        S.read_shard(shard0)
    with open(shard0, "wb") as fh:
        w = Writer(fh)
        w.start()
        sid = w.register_schema("foo", "jsonschema", b"{}")
        cid = w.register_channel("/foo", "json", sid)
        w.add_message(cid, log_time=0, data=b"{}", publish_time=0)
        w.finish()
    with pytest.raises(JaxraceError, match=f"{shard0}.*not a jaxrace shard"):
        S.read_shard(shard0)
    shard0.write_bytes(good0)
    S.read_shard(shard0, sha256=infos[0].sha256)

    # Missing shard.
    good1 = shard1.read_bytes()
    shard1.unlink()
    with pytest.raises(JaxraceError, match=f"{shard1}.*missing"):
        S.Dataset(tmp_path)
    shard1.write_bytes(good1)

    # Manifest of another format version.
    mpath = tmp_path / "manifest.json"
    manifest = json.loads(mpath.read_text())
    mpath.write_text(json.dumps({**manifest, "format_version": 4}))
    with pytest.raises(JaxraceError, match=f"{mpath}.*format version 4, .* reads versions 1, 2 and 3"):
        S.Dataset(tmp_path)
    mpath.write_text("{not json")
    with pytest.raises(JaxraceError, match=str(mpath)):
        S.Dataset(tmp_path)


def test_shard_of_another_format_version(tmp_path, monkeypatch):
    monkeypatch.setattr(F, "FORMAT_VERSION", 4)
    S.write_shard(tmp_path / "v4.mcap", make_records(1, 5, 2), make_meta(1), {})
    monkeypatch.undo()
    with pytest.raises(JaxraceError, match="v4.mcap.*format version 4, .* reads versions 1, 2 and 3"):
        S.read_shard(tmp_path / "v4.mcap")
    assert S.complete_shards(tmp_path) == set()


def test_version_1_dataset_reads(tmp_path, monkeypatch):
    # Version 1 differs only in that every message holds all car slots, which
    # is what version 2 writes for races whose every slot holds data.
    monkeypatch.setattr(F, "FORMAT_VERSION", 1)
    infos, recs, _ = write_dataset(tmp_path)
    monkeypatch.undo()
    assert json.loads((tmp_path / "manifest.json").read_text())["format_version"] == 1
    ds = S.Dataset(tmp_path, verify=True)
    assert ds.shard(0).header["format_version"] == "1"
    assert_records_equal(ds.shard(1).records, recs[1])


def _fielded_records(sizes, num_steps=30, num_cars=5):
    """Races of ``sizes`` cars in ``num_cars`` slots, the later slots holding the fills."""
    rec = make_records(len(sizes), num_steps, num_cars, seed=3)
    rec["active"][:] = 1
    for k, n in enumerate(sizes):
        rec["active"][k, num_steps // 2:, n - 1] = 0  # a car that retires stays stored
        contact = rec["contact"][k]
        contact[contact >= n] = -1  # (a partner is a car of the race)
        for name, spec in F.CAR_FIELDS.items():
            rec[name][k, :, n:] = spec.fill
    return rec


def _message_cars(path):
    with open(path, "rb") as fh:
        return [F.decode_car_steps(m.data)[0]["num_cars"] for _, _, m in make_reader(fh).iter_messages(
            topics=[S.TOPIC_CARS], log_time_order=False)]


def test_slots_without_a_car_are_not_stored(tmp_path):
    sizes = [5, 1, 3, 2]
    rec = _fielded_records(sizes)
    path = tmp_path / "s.mcap"
    info = S.write_shard(path, rec, make_meta(4), {})
    assert _message_cars(path) == sizes
    shard = S.read_shard(path, sha256=info.sha256)
    assert_records_equal(shard.records, rec)  # the later slots read back as the fills
    assert (shard.records["contact"][1, :, 1:] == -1).all() and (shard.records["x"][1, :, 1:] == 0).all()
    assert info.samples == int(rec["active"].sum())
    # Against the same races with every slot stored: the shard is smaller.
    full = dict(rec, active=np.ones_like(rec["active"]))
    full_info = S.write_shard(tmp_path / "full.mcap", full, make_meta(4), {})
    assert _message_cars(tmp_path / "full.mcap") == [5] * 4 and info.bytes < full_info.bytes


@pytest.mark.parametrize("name, value", [("x", -0.0), ("laps", 1), ("contact", 0), ("fwd_steer", 1e-30),
                                         ("active", 1)])
def test_a_slot_holding_anything_but_its_fill_is_stored(tmp_path, name, value):
    rec = _fielded_records([2, 2])
    spec = F.CAR_FIELDS[name]
    rec[name][1, 7, 3] = np.asarray(value, spec.np_dtype)  # one value in race 1's slot 3, beyond its field
    path = tmp_path / "s.mcap"
    S.write_shard(path, rec, make_meta(2), {})
    assert _message_cars(path) == [2, 4]
    got = S.read_shard(path).records
    assert_records_equal(got, rec)
    assert got["x"][1, 7, 3].tobytes() == rec["x"][1, 7, 3].tobytes()  # -0.0 keeps its sign bit


def test_write_races_stores_what_write_shard_stores_and_checks_its_input(tmp_path):
    sizes = [3, 1, 2]
    rec = _fielded_records(sizes, num_cars=4)
    races = [{n: a[k, :, :sizes[k]] for n, a in rec.items()} for k in range(3)]  # strided views
    info = S.write_races(tmp_path / "r.mcap", races, make_meta(3), make_shared(), num_cars=4)
    want = S.write_shard(tmp_path / "s.mcap", rec, make_meta(3), make_shared())
    assert info.sha256 == want.sha256 and info.samples == want.samples
    assert_records_equal(S.read_shard(tmp_path / "r.mcap").records, rec)

    def bad(races, match, num_cars=4):
        with pytest.raises(JaxraceError, match=match):
            S.write_races(tmp_path / "bad.mcap", races, make_meta(len(races)), {}, num_cars=num_cars)
        assert not (tmp_path / "bad.mcap").exists()

    bad([], "at least one race")
    bad([{k: v for k, v in races[0].items() if k != "ey"}], "race 0: records must be a dict of every field")
    bad([races[0], dict(races[1], vy=races[1]["vy"].astype(np.float32))],
        r"race 1: field 'vy' is <f4\(30, 1\), expected <f2 \(steps, 1\)")
    bad([dict(races[0], fwd_steer=races[0]["fwd_steer"][..., :2])], r"race 0: field 'fwd_steer' .*\+\(4,\)")
    bad([races[0], {n: a[:20] for n, a in races[1].items()}], "race 1: 20 steps of 1 cars, the shard has 30 steps")
    bad([races[0]], "race 0: 30 steps of 3 cars, the shard has 30 steps of 1 to 2 cars", num_cars=2)
    with pytest.raises(JaxraceError, match="2 race metadata dicts for 3 races"):
        S.write_races(tmp_path / "bad.mcap", races, make_meta(2), {}, num_cars=4)


def test_message_with_more_cars_than_the_shard_is_an_error(tmp_path, monkeypatch):
    rec = _fielded_records([5])
    real = F.encode_car_steps

    def wider(race, t0, dt, arrays):  # one slot more than the shard's 5
        return real(race, t0, dt, {n: np.concatenate([a, a[:, :1]], axis=1) for n, a in arrays.items()})

    monkeypatch.setattr(F, "encode_car_steps", wider)
    S.write_shard(tmp_path / "s.mcap", rec, make_meta(1), {})
    monkeypatch.undo()
    with pytest.raises(JaxraceError, match="s.mcap: CarSteps message \\(race 0, steps 0\\+30, 6 cars\\) "
                                           "does not fit the shard \\(1 races, 30 steps, 5 cars"):
        S.read_shard(tmp_path / "s.mcap")


def test_complete_shards(tmp_path):
    infos, _, _ = write_dataset(tmp_path)
    assert S.complete_shards(tmp_path) == {0, 1}
    assert S.shard_path(tmp_path, 3).name == "shard-00003.mcap"
    assert S.shard_info(S.shard_path(tmp_path, 1)) == infos[1]
    # A stale .tmp and unrelated files are ignored.
    (tmp_path / "shard-00002.mcap.tmp").write_bytes(b"\x89MCAP0\r\npartial")
    (tmp_path / "notes.txt").write_text("hi")
    assert S.complete_shards(tmp_path) == {0, 1}
    # A shard whose sha256 differs from the manifest's does not count.
    manifest = json.loads((tmp_path / "manifest.json").read_text())
    manifest["shards"][1]["sha256"] = "0" * 64
    (tmp_path / "manifest.json").write_text(json.dumps(manifest))
    assert S.complete_shards(tmp_path) == {0}
    # Nor one that is corrupt, with no manifest to compare with.
    (tmp_path / "manifest.json").unlink()
    data = bytearray(S.shard_path(tmp_path, 0).read_bytes())
    data[200] ^= 1
    S.shard_path(tmp_path, 0).write_bytes(bytes(data))
    assert S.complete_shards(tmp_path) == {1}


_KILLED_WRITER = textwrap.dedent("""
    import sys, time
    import numpy as np
    sys.path.insert(0, {tests!r})
    from test_store import make_records, make_meta
    from jaxrace.data import store as S
    write = S._HashingStream.write
    def slow_write(self, data):  # a slow disk: the kill lands mid-write
        time.sleep(0.01)
        return write(self, data)
    S._HashingStream.write = slow_write
    rec = make_records(16, 1000, 11)
    print("writing", flush=True)
    S.write_shard(S.shard_path({folder!r}, 0), rec, make_meta(16), {{}})
    print("done", flush=True)
""")


def test_sigkill_leaves_no_final_file(tmp_path):
    final = S.shard_path(tmp_path, 0)
    tmp = final.with_name(final.name + ".tmp")
    code = _KILLED_WRITER.format(tests=str(REPO_ROOT / "tests"), folder=str(tmp_path))
    with subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True,
                          env={**os.environ, "PYTHONPATH": str(REPO_ROOT)}) as proc:
        try:
            assert proc.stdout.readline().strip() == "writing"
            deadline = time.monotonic() + 20
            while not (tmp.exists() and tmp.stat().st_size > 100_000):
                assert proc.poll() is None and time.monotonic() < deadline
                time.sleep(0.005)
            os.kill(proc.pid, signal.SIGKILL)
            assert proc.wait(timeout=10) == -signal.SIGKILL
        finally:
            if proc.poll() is None:
                os.kill(proc.pid, signal.SIGKILL)
                proc.wait()
    assert not final.exists() and tmp.exists()
    assert S.complete_shards(tmp_path) == set()
    # A rerun overwrites the stale .tmp and publishes the shard.
    info = S.write_shard(final, make_records(2, 10, 3), make_meta(2), {})
    assert final.exists() and not tmp.exists()
    assert S.complete_shards(tmp_path) == {0} and S.shard_info(final) == info


def test_no_wall_clock_in_the_file(tmp_path):
    path = tmp_path / "s.mcap"
    S.write_shard(path, make_records(1, 5, 2), make_meta(1), {"name": "t"})
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        header = reader.get_header()
        stats = reader.get_summary().statistics
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
    assert header.library == f"jaxrace {jaxrace.__version__}; mcap-python {mcap.__version__}"
    assert (stats.message_start_time, stats.message_end_time) == (0, 0)
    assert meta["jaxrace"]["format_version"] == "3" and meta["jaxrace"]["samples"] == str(
        int(make_records(1, 5, 2)["active"].sum()))


def test_error_mid_write_leaves_nothing(tmp_path, monkeypatch):
    def fail(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(F, "encode_car_steps", fail)
    path = S.shard_path(tmp_path / "new", 0)
    with pytest.raises(OSError, match="disk full"):
        S.write_shard(path, make_records(1, 5, 2), make_meta(1), {})
    assert list(path.parent.iterdir()) == []

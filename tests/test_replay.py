"""Foxglove replays (jaxrace replay --out): every message decodes with foxglove-schemas-protobuf's own
classes (no jaxrace code on the reading side), and the cars are where the dataset has them."""

from __future__ import annotations

import json

import numpy as np
import pytest
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.LinePrimitive_pb2 import LinePrimitive
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from google.protobuf import descriptor_pb2
from mcap.reader import make_reader

from jaxrace.cli import main
from jaxrace.data import format as F
from jaxrace.data import store as S

STEPS, CARS, LEAVES_AT = 120, 3, 61  # car 2 drops out at step 61
CLASSES = {"foxglove.SceneUpdate": SceneUpdate, "foxglove.FrameTransforms": FrameTransforms}


def _dataset(folder):
    """One race of three cars on a 400 m circle, car 2 inactive from step LEAVES_AT, a contact at step 40."""
    n = 64
    th = np.linspace(0, 2 * np.pi, n, endpoint=False)
    shared = {"name": "circle", "length_m": 400.0, "xy": (63.66 * np.stack([np.cos(th), np.sin(th)], 1)).astype(np.float32),
              "heading": (th + np.pi / 2).astype(np.float32), "w_left": np.full(n, 6.0, np.float32),
              "w_right": np.full(n, 5.0, np.float32), "raceline_ey": np.full(n, 1.0, np.float32)}
    rng = np.random.default_rng(3)
    rec = {}
    for name, f in F.CAR_FIELDS.items():
        shape = (1, STEPS, CARS) + f.shape
        rec[name] = (rng.standard_normal(shape) * 10).astype(f.np_dtype) if f.np_dtype.kind == "f" else \
            rng.integers(0, 3, shape).astype(f.np_dtype)
    rec["yaw"] = rng.uniform(-np.pi, np.pi, rec["yaw"].shape).astype(np.float32)
    rec["active"][:] = 1
    rec["active"][0, LEAVES_AT:, 2] = 0
    rec["contact"][:] = -1
    rec["contact"][0, 40, 0] = 1
    info = S.write_shard(S.shard_path(folder, 0), rec, [{"track": "circle"}], shared)
    S.write_manifest(folder, {"seed": 0}, [info])
    return S.Dataset(folder).race(0), shared


@pytest.fixture(scope="module")
def replay(tmp_path_factory):
    folder = tmp_path_factory.mktemp("replay")
    race, shared = _dataset(folder / "data")
    out = folder / "race.mcap"
    assert main(["replay", str(folder / "data"), "--race", "0", "--out", str(out), "--rate", "25"]) == 0
    with open(out, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        messages = [(s, c, m) for s, c, m in reader.iter_messages()]
    return race, shared, summary, messages


def _decode(schema, message):
    if schema.encoding == "protobuf":
        return CLASSES[schema.name].FromString(message.data)
    assert schema.encoding == "jsonschema"
    return json.loads(message.data)


def test_every_channel_uses_the_schema_package_and_every_message_decodes(replay):
    _, _, summary, messages = replay
    topics = {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}
    assert topics == {"/track": "foxglove.SceneUpdate", "/scene": "foxglove.SceneUpdate",
                      "/tf": "foxglove.FrameTransforms", **{f"/cars/{c}/telemetry": "jaxrace.CarTelemetry"
                                                            for c in range(CARS)}}
    for schema in summary.schemas.values():
        if schema.encoding == "protobuf":  # the package's own descriptors, dependencies included
            files = {fd.name: fd for fd in descriptor_pb2.FileDescriptorSet.FromString(schema.data).file}
            own = descriptor_pb2.FileDescriptorProto()
            CLASSES[schema.name].DESCRIPTOR.file.CopyToProto(own)
            assert files[own.name] == own
    counts = {}
    for schema, channel, message in messages:
        _decode(schema, message)  # (raises on anything that is not a message of its schema)
        counts[channel.topic] = counts.get(channel.topic, 0) + 1
    assert counts["/track"] == 1 and counts["/scene"] == counts["/tf"] == STEPS // 4


def test_the_cars_are_where_the_dataset_has_them(replay):
    race, _, _, messages = replay
    scenes = [(m.log_time, _decode(s, m)) for s, c, m in messages if c.topic == "/scene"]
    tfs = {m.log_time: _decode(s, m) for s, c, m in messages if c.topic == "/tf"}
    assert [t for t, _ in scenes] == [k * 40_000_000 for k in range(STEPS // 4)]  # 25 Hz of 100 Hz
    deleted, reds = [], 0
    for log_time, update in scenes:
        t = log_time // 10_000_000
        want = {f"car{c}" for c in range(CARS) if race["active"][t, c]}
        assert {e.id for e in update.entities} == want
        deleted += [(t, d.id) for d in update.deletions]
        frames = {tf.child_frame_id: tf for tf in tfs[log_time].transforms}
        assert set(frames) == want
        for e in update.entities:
            c = int(e.id[3:])
            (cube,) = e.cubes
            p, q = cube.pose.position, cube.pose.orientation
            assert e.frame_id == "world" and e.timestamp.ToNanoseconds() == log_time
            np.testing.assert_allclose([p.x, p.y], [race["x"][t, c], race["y"][t, c]], rtol=1e-6)
            yaw = 2 * np.arctan2(q.z, q.w)
            assert abs(np.angle(np.exp(1j * (yaw - race["yaw"][t, c])))) < 1e-5
            tf = frames[e.id]
            assert tf.parent_frame_id == "world"
            np.testing.assert_allclose([tf.translation.x, tf.translation.y], [p.x, p.y])
            assert (tf.rotation.z, tf.rotation.w) == (q.z, q.w)
            red = (cube.color.r, cube.color.g, cube.color.b, cube.color.a) == (1.0, 0.0, 0.0, 1.0)
            assert red == (race["contact"][t, c] >= 0)  # red exactly while in contact
            reds += red
            assert f"{race['vx'][t, c] * 3.6:.0f} km/h" in e.texts[0].text
    assert deleted == [(64, "car2")]  # once, at the first frame without it
    assert reds == 1  # car 0 at step 40


def test_the_track_and_the_telemetry(replay):
    race, shared, _, messages = replay
    (track,) = [_decode(s, m) for s, c, m in messages if c.topic == "/track"]
    (entity,) = track.entities
    left, right, line = entity.lines
    assert all(ln.type == LinePrimitive.LINE_LOOP and len(ln.points) == 64 for ln in entity.lines)
    normal = np.stack([-np.sin(shared["heading"]), np.cos(shared["heading"])], 1)
    for ln, offset in ((left, shared["w_left"]), (right, -shared["w_right"]), (line, shared["raceline_ey"])):
        pts = np.array([[p.x, p.y] for p in ln.points])
        np.testing.assert_allclose(pts, shared["xy"] + offset[:, None] * normal, atol=1e-4)
    for c in range(CARS):
        tele = [(m.log_time, _decode(s, m)) for s, ch, m in messages if ch.topic == f"/cars/{c}/telemetry"]
        steps = [t // 10_000_000 for t, _ in tele]
        assert steps == [t for t in range(0, STEPS, 4) if race["active"][t, c]]
        for t, row in zip(steps, (r for _, r in tele)):
            assert row["car"] == c and row["t_s"] == pytest.approx(t * 0.01)
            np.testing.assert_allclose([row["s_m"], row["speed_mps"], row["steer_cmd_rad"]],
                                       [race["s"][t, c], race["vx"][t, c], race["steer_cmd"][t, c]], rtol=1e-6)
            assert row["contact"] == race["contact"][t, c] and row["tactic"] == race["tactic"][t, c]

"""Shards other tools read without jaxrace: the published .proto, a standard decoder, the wire codec.

* ``jaxrace/data/proto/jaxrace/v1/dataset.proto``, compiled by protoc
  (grpcio-tools), is the descriptor every shard embeds: the same messages,
  fields, numbers, types and comments.
* The ``mcap`` reader with ``mcap-protobuf-support``'s decoder alone (no
  jaxrace code on the reading side) gets the arrays, the shared track
  geometry and the race metadata jaxrace's own loader gets.
* jaxrace's NumPy wire codec writes the bytes protobuf's own serializer
  writes for the same message, and reads what it writes.
"""

from __future__ import annotations

import json
import pathlib
import subprocess
import sys

import numpy as np
import pytest
from google.protobuf import descriptor_pb2

from jaxrace.data import format as F
from jaxrace.data import store as S
from shard_records import synthetic_records

ROOT = pathlib.Path(__file__).resolve().parents[1]


SHARED = {"name": "test", "length_m": 812.5, "xy": np.arange(16, dtype=np.float32).reshape(8, 2),
          "w_left": np.full(8, 7.5, np.float32), "raceline_v": np.linspace(40, 80, 8).astype(np.float32)}


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    folder = tmp_path_factory.mktemp("interop")
    info = S.write_shard(S.shard_path(folder, 0), synthetic_records(), [{"track": "test", "seed": k} for k in range(3)],
                         SHARED)
    S.write_manifest(folder, {"seed": 0}, [info])
    return folder


# ---------------------------------------------------------------------------
# The published .proto.


def _comments(fdp) -> dict[tuple, str]:
    """Leading comment of each element, by descriptor path, whitespace normalised (the .proto wraps lines)."""
    return {tuple(loc.path): " ".join(loc.leading_comments.split())
            for loc in fdp.source_code_info.location if loc.leading_comments}


def test_the_published_proto_compiles_to_the_descriptor_shards_embed(tmp_path):
    proto_root = ROOT / "jaxrace" / "data" / "proto"
    assert (proto_root / F.PROTO_FILE).is_file() and F.proto_path() == proto_root / F.PROTO_FILE
    out = tmp_path / "fds.pb"
    subprocess.run([sys.executable, "-m", "grpc_tools.protoc", f"-I{proto_root}", "--include_source_info",
                    f"--descriptor_set_out={out}", F.PROTO_FILE], check=True, capture_output=True, text=True)
    (compiled,) = descriptor_pb2.FileDescriptorSet.FromString(out.read_bytes()).file
    (embedded,) = descriptor_pb2.FileDescriptorSet.FromString(F.descriptor_set()).file
    assert (compiled.name, compiled.package, compiled.syntax) == (embedded.name, embedded.package, embedded.syntax)
    assert [m.name for m in compiled.message_type] == [m.name for m in embedded.message_type]
    for ours, theirs in zip(embedded.message_type, compiled.message_type):
        for f in theirs.field:
            f.ClearField("json_name")  # (protoc derives it; the embedded descriptor leaves it to the reader)
        assert ours == theirs, ours.name  # every field: name, number, label, type, type name, packed
    want = _comments(embedded)
    got = {path: text for path, text in _comments(compiled).items() if path in want}
    assert got == want


# ---------------------------------------------------------------------------
# A reader with the standard decoder alone.


def _third_party_read(path):
    """A shard read with mcap and mcap-protobuf-support only: (records, shared, race JSON)."""
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        head = next(m.metadata for m in reader.iter_metadata() if m.name == "jaxrace")
        num_races, num_steps, num_cars = (int(head[k]) for k in ("races", "steps", "cars"))
        table = json.loads(head["fields"])
        records = {name: np.full((num_races, num_steps, num_cars, *f["shape"]), f["fill"], f["dtype"])
                   for name, f in table.items()}
        shared = {}
        races = [json.loads(m.data) for _, _, m in reader.iter_messages(topics=["/jaxrace/races"])]
        for _, channel, _, decoded in reader.iter_decoded_messages(topics=["/jaxrace/car_steps", "/jaxrace/shared"],
                                                                   log_time_order=False):
            if channel.topic == "/jaxrace/car_steps":
                t0, n, c = decoded.step_start, decoded.num_steps, decoded.num_cars
                for info in decoded.arrays:
                    value = getattr(decoded, info.name)
                    a = np.frombuffer(value, info.dtype) if isinstance(value, bytes) else np.asarray(value, info.dtype)
                    records[info.name][decoded.race, t0:t0 + n, :c] = a.reshape(tuple(info.shape))
            else:
                shared.update(json.loads(decoded.json))
                shared.update({a.name: np.frombuffer(a.data, a.dtype).reshape(tuple(a.shape)) for a in decoded.arrays})
    return records, shared, races


def test_the_mcap_reader_and_the_protobuf_decoder_alone_read_what_jaxrace_reads(dataset):
    records, shared, races = _third_party_read(S.shard_path(dataset, 0))
    ds = S.Dataset(dataset)
    ours = ds.shard(0).records
    assert sorted(records) == sorted(ours) == sorted(F.CAR_FIELDS)
    for name in F.CAR_FIELDS:
        assert records[name].dtype == ours[name].dtype and records[name].shape == ours[name].shape, name
        np.testing.assert_array_equal(records[name], ours[name], err_msg=name)
    track = ds.track()
    assert sorted(shared) == sorted(track)
    for name, value in track.items():
        np.testing.assert_array_equal(shared[name], value, err_msg=name)
    assert [r["meta"] for r in sorted(races, key=lambda r: r["race"])] == [ds.race_meta(k) for k in range(3)]
    # the slots without a car came back as the fills (race 0 stores 2 of 5 slots)
    assert (records["contact"][0, :, 2:] == -1).all() and (records["x"][0, :, 2:] == 0).all()


# ---------------------------------------------------------------------------
# The NumPy codec is protobuf's encoding.


def _message_classes():
    from google.protobuf import descriptor_pool, message_factory

    pool = descriptor_pool.DescriptorPool()
    for fdp in descriptor_pb2.FileDescriptorSet.FromString(F.descriptor_set()).file:
        pool.Add(fdp)
    return {name: message_factory.GetMessageClass(pool.FindMessageTypeByName(name))
            for name in (F.CAR_STEPS_SCHEMA, F.SHARED_SCHEMA)}


def test_the_numpy_codec_writes_what_protobuf_serializes():
    classes = _message_classes()
    rec = synthetic_records(num_races=1, num_steps=40)
    race = {name: np.ascontiguousarray(a[0, :, :4]) for name, a in rec.items()}
    for race_index, step_start in ((0, 0), (7, 1200)):  # (zeros are not written in proto3)
        ours = F.encode_car_steps(race_index, step_start, 0.01, race)
        msg = classes[F.CAR_STEPS_SCHEMA].FromString(ours)
        assert (msg.race, msg.step_start, msg.num_steps, msg.num_cars, msg.dt) == (race_index, step_start, 40, 4, 0.01)
        assert msg.SerializeToString(deterministic=True) == ours
        _, arrays = F.decode_car_steps(msg.SerializeToString())
        for name in F.CAR_FIELDS:
            np.testing.assert_array_equal(arrays[name], race[name], err_msg=name)
    shared = F.encode_shared(SHARED)
    assert classes[F.SHARED_SCHEMA].FromString(shared).SerializeToString(deterministic=True) == shared

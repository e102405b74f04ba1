"""The on-disk record format of a jaxrace dataset (format version 3; versions 1 and 2 read too).

A dataset shard is an MCAP file with three channels (layout in
:mod:`jaxrace.data.store`); this module defines what travels in them:

* :data:`CAR_FIELDS`, the per-car-per-step record table: name -> dtype,
  per-sample shape, unit, description and the protobuf field number that
  carries it, and the fill value of a slot without a car. Every field of a
  race block is one contiguous little-endian array of shape (num_steps,
  num_cars, *shape), row-major, where ``num_cars`` is the number of the
  race's slots the message holds: slots 0 to ``num_cars - 1`` of the shard's
  ``cars``. Later slots hold no car and read back as every field's fill
  (version 2; in version 1 files every message holds all the shard's slots).
* The protobuf schemas (``jaxrace.v1.CarSteps`` for the car records,
  ``jaxrace.v1.SharedArrays`` for track geometry) as a serialized
  ``FileDescriptorSet`` with a comment on every field, so any MCAP reader can
  list and decode the messages. The same schemas are published as a
  ``.proto`` file (:func:`proto_path`, shipped with the package) from which
  protoc generates a reader in any language; a test compiles it and checks
  it against the descriptor built here.
* A wire codec written with NumPy. Protobuf's packed repeated fixed-width
  scalars (``float``, ``double``, ``sfixed32``...) are on the wire exactly
  ``key, varint(byte length), raw little-endian values``, the same bytes a
  ``bytes`` field holds, so encoding a field is one header plus the array's
  buffer, and decoding is ``np.frombuffer`` on a slice. Types protobuf lacks
  (float16, int8, uint8, int16) travel as ``bytes``; their dtype and shape
  are in the schema comments and in each message's ``arrays`` companion list.
  The bytes are those protobuf's own serializer writes for the same message
  (``tests/test_interop.py``); encoding this way is many times faster than
  filling a message through protobuf's Python API, and decoding about as
  fast (``benchmarks/store_throughput.py``, its ``codec`` rows).

Precision. float32 keeps ~7 significant digits: positions and progress are
float32 because they are km-scale (spacing 0.24 mm at 2 km, 8 mm at 100 km of
progress). float16 keeps 11 significant bits: a value in [2^e, 2^(e+1)) is
stored to within 2^(e-11) (relative 4.9e-4), the largest finite value is
65504 and values below 6.1e-5 lose relative precision (subnormals, absolute
spacing 6e-8). Each float16 field's description gives its error over its
usual range. The expert's and the forward controller's commands are float32:
the learning target is their difference, a small number from two close ones.

Sizes. A sample is 70 bytes raw (:data:`RAW_BYTES_PER_SAMPLE`), and zstd
takes about a fifth off (float records compress poorly), so 60 car-hours
(21.6 M samples) fit the dataset budget of 1.5 GB; with every float field float32 the same
data come too close to it for trajectories that compress worse than the
benchmark's synthetic ones. ``benchmarks/store_throughput.py`` (synthetic
trajectories) and ``benchmarks/generate.py`` (the generated dataset) measure
the bytes per sample; docs/results.md has the figures. Version 1 stored all
of a shard's car slots in every message, about half of them empty, and
compressed them at three times the cost.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import pathlib
from typing import Any, Iterable

import numpy as np
from google.protobuf import descriptor_pb2

from jaxrace.errors import JaxraceError

FORMAT_VERSION = 3
# Version 1: every message holds all car slots. Versions 1 and 2: the race
# stats hold no interaction counts, and a generated race that did not sit
# first in its packed world recorded its contact partners as world slots.
READABLE_VERSIONS = (1, 2, 3)
SAMPLE_RATE_HZ = 100  # one record per car per 0.01 s simulation step
SAMPLES_PER_CAR_HOUR = 3600 * SAMPLE_RATE_HZ

PROTO_PACKAGE = "jaxrace.v1"
PROTO_FILE = "jaxrace/v1/dataset.proto"
CAR_STEPS_SCHEMA = f"{PROTO_PACKAGE}.CarSteps"
SHARED_SCHEMA = f"{PROTO_PACKAGE}.SharedArrays"
RACE_SCHEMA = f"{PROTO_PACKAGE}.Race"  # JSON schema, one JSON message per race

# Wire types of the protobuf encoding.
WT_VARINT, WT_I64, WT_LEN, WT_I32 = 0, 1, 2, 5


@dataclasses.dataclass(frozen=True)
class FieldSpec:
    """One per-car-per-step record field.

    Attributes:
      name: field name, also the protobuf field name.
      dtype: NumPy dtype string, little-endian (``"<f4"``, ``"<f2"``, ``"|i1"``...).
      shape: per-sample shape, () for a scalar.
      unit: SI unit, or "" for counts, indices and flags.
      description: meaning, and the precision of float16 fields.
      number: protobuf field number in ``jaxrace.v1.CarSteps`` (stable across versions).
      fill: the value of a car slot without a car (and of slots a message does not hold).
    """

    name: str
    dtype: str
    shape: tuple[int, ...]
    unit: str
    description: str
    number: int
    fill: int = 0

    @property
    def np_dtype(self) -> np.dtype:
        return np.dtype(self.dtype)

    @property
    def itemsize(self) -> int:
        """Bytes per sample (per car and step)."""
        return self.np_dtype.itemsize * math.prod(self.shape)


_F4, _F2, _I2, _I1, _U1 = "<f4", "<f2", "<i2", "|i1", "|u1"

CAR_FIELDS: dict[str, FieldSpec] = {
    f.name: f
    for f in (
        FieldSpec("x", _F4, (), "m", "position of the centre of gravity, world x", 16),
        FieldSpec("y", _F4, (), "m", "position of the centre of gravity, world y", 17),
        FieldSpec("yaw", _F4, (), "rad", "heading, counter-clockwise from +x", 18),
        FieldSpec("vx", _F4, (), "m/s", "longitudinal velocity, body frame", 19),
        FieldSpec("vy", _F2, (), "m/s", "lateral velocity, body frame, left positive "
                  "(float16: error <= 0.001 m/s below 4 m/s)", 20),
        FieldSpec("r", _F2, (), "rad/s", "yaw rate, counter-clockwise positive "
                  "(float16: error <= 4.9e-4 rad/s below 2 rad/s)", 21),
        FieldSpec("steer", _F2, (), "rad", "actual road-wheel steering angle, left positive "
                  "(float16: error <= 1.5e-5 rad below 0.03 rad, 1.2e-4 rad below 0.5 rad)", 22),
        FieldSpec("ax", _F2, (), "m/s^2", "longitudinal acceleration "
                  "(float16: error <= 0.008 m/s^2 below 32 m/s^2)", 23),
        FieldSpec("steer_cmd", _F4, (), "rad", "the expert's steering command", 24),
        FieldSpec("accel_cmd", _F4, (), "m/s^2", "the expert's longitudinal acceleration command", 25),
        FieldSpec("fwd_steer", _F4, (4,), "rad", "forward controller's steering command on the "
                  "same state at look-ahead 4, 10, 15, 24 m", 26),
        FieldSpec("fwd_accel", _F4, (), "m/s^2", "forward controller's acceleration command", 27),
        FieldSpec("s", _F4, (), "m", "progress along the centre line counting laps "
                  "(lap * length + arc length)", 28),
        FieldSpec("ey", _F4, (), "m", "lateral offset from the centre line, left positive", 29),
        FieldSpec("epsi", _F2, (), "rad", "heading relative to the centre line "
                  "(float16: error <= 1.2e-4 rad below 0.5 rad)", 30),
        FieldSpec("laps", _I2, (), "", "completed laps", 31),
        FieldSpec("contact", _I1, (), "", "the race's car slot in contact, -1 for none", 32, fill=-1),
        FieldSpec("contact_speed", _F2, (), "m/s", "closing speed of the contact, 0 for none "
                  "(float16: error <= 0.008 m/s below 32 m/s)", 33),
        FieldSpec("wall", _U1, (), "", "1 while touching a wall, else 0", 34),
        FieldSpec("tactic", _I1, (), "", "the expert's tactic id", 35),
        FieldSpec("active", _U1, (), "", "1 while the car slot takes part in the race, else 0", 36),
    )
}

RAW_BYTES_PER_SAMPLE = sum(f.itemsize for f in CAR_FIELDS.values())

# Protobuf scalar types whose packed encoding is the raw little-endian array.
_FD = descriptor_pb2.FieldDescriptorProto
_PACKED_TYPES = {
    "<f4": _FD.TYPE_FLOAT,
    "<f8": _FD.TYPE_DOUBLE,
    "<i4": _FD.TYPE_SFIXED32,
    "<u4": _FD.TYPE_FIXED32,
    "<i8": _FD.TYPE_SFIXED64,
    "<u8": _FD.TYPE_FIXED64,
}


def field_table() -> dict[str, dict[str, Any]]:
    """The record table as JSON-able data (for manifests and MCAP metadata)."""
    return {
        name: {
            "dtype": f.dtype,
            "shape": list(f.shape),
            "unit": f.unit,
            "description": f.description,
            "field_number": f.number,
            "fill": f.fill,
        }
        for name, f in CAR_FIELDS.items()
    }


# ---------------------------------------------------------------------------
# Schemas.


def _field(msg, name, number, ftype, label=_FD.LABEL_OPTIONAL, type_name="", packed=False):
    f = msg.field.add(name=name, number=number, type=ftype, label=label)
    if type_name:
        f.type_name = type_name
    if packed:
        f.options.packed = True
    return f


def _comment(sci, path, text):
    loc = sci.location.add(path=path, span=[0, 0, 0])
    loc.leading_comments = " " + text + "\n"


def _file_descriptor() -> descriptor_pb2.FileDescriptorProto:
    fdp = descriptor_pb2.FileDescriptorProto(name=PROTO_FILE, package=PROTO_PACKAGE, syntax="proto3")
    sci = fdp.source_code_info
    rep = _FD.LABEL_REPEATED

    info = fdp.message_type.add(name="ArrayInfo")
    _comment(sci, [4, 0], "Dtype and shape of one bulk array field of the enclosing message.")
    for j, (name, num, ftype, text) in enumerate((
        ("name", 1, _FD.TYPE_STRING, "field name"),
        ("dtype", 2, _FD.TYPE_STRING, "NumPy dtype string, little-endian: <f4 float32, <f2 float16, "
         "<i2 int16, |i1 int8, |u1 uint8"),
        ("shape", 3, _FD.TYPE_UINT32, "array shape, row-major: (num_steps, num_cars, *per-sample shape)"),
        ("unit", 4, _FD.TYPE_STRING, "SI unit, empty for counts and flags"),
        ("field_number", 5, _FD.TYPE_UINT32, "number of the field that holds the data"),
    )):
        _field(info, name, num, ftype, label=rep if name == "shape" else _FD.LABEL_OPTIONAL,
               packed=name == "shape")
        _comment(sci, [4, 0, 2, j], text)

    cars = fdp.message_type.add(name="CarSteps")
    _comment(sci, [4, 1], "A block of consecutive simulation steps of one race, its car slots 0 to "
             "num_cars - 1. Bulk fields hold (num_steps, num_cars, *shape) arrays, row-major, "
             "little-endian; message log time = simulation time of step_start. The shard's later "
             "slots (metadata 'cars') hold no car: every field its 'fill' (field table), "
             "contact -1, all others 0.")
    header = (
        ("race", 1, _FD.TYPE_UINT32, "race index within the shard"),
        ("step_start", 2, _FD.TYPE_UINT32, "index of the first step of the block in the race"),
        ("num_steps", 3, _FD.TYPE_UINT32, "steps in the block"),
        ("num_cars", 4, _FD.TYPE_UINT32, "car slots held: the race's slots up to the last one "
         "that is ever active or holds a value other than its fill"),
        ("dt", 5, _FD.TYPE_DOUBLE, "step length, s"),
    )
    for j, (name, num, ftype, text) in enumerate(header):
        _field(cars, name, num, ftype)
        _comment(sci, [4, 1, 2, j], text)
    _field(cars, "arrays", 6, _FD.TYPE_MESSAGE, label=rep, type_name=f".{PROTO_PACKAGE}.ArrayInfo")
    _comment(sci, [4, 1, 2, len(header)], "dtype and shape of every bulk field below")
    for j, f in enumerate(CAR_FIELDS.values(), start=len(header) + 1):
        ptype = _PACKED_TYPES.get(f.dtype)
        shape = "(num_steps, num_cars" + "".join(f", {n}" for n in f.shape) + ")"
        unit = f", {f.unit}" if f.unit else ""
        if ptype is None:
            _field(cars, f.name, f.number, _FD.TYPE_BYTES)
            text = f"{f.dtype} raw little-endian bytes, shape {shape}{unit}: {f.description}"
        else:
            _field(cars, f.name, f.number, ptype, label=rep, packed=True)
            text = f"{f.dtype} shape {shape}{unit}: {f.description}"
        _comment(sci, [4, 1, 2, j], text)

    arr = fdp.message_type.add(name="Array")
    _comment(sci, [4, 2], "A named N-d array, raw little-endian bytes.")
    for j, (name, num, ftype, text) in enumerate((
        ("name", 1, _FD.TYPE_STRING, "array name"),
        ("dtype", 2, _FD.TYPE_STRING, "NumPy dtype string, little-endian"),
        ("shape", 3, _FD.TYPE_UINT32, "shape, row-major"),
        ("data", 4, _FD.TYPE_BYTES, "the values"),
    )):
        _field(arr, name, num, ftype, label=rep if name == "shape" else _FD.LABEL_OPTIONAL,
               packed=name == "shape")
        _comment(sci, [4, 2, 2, j], text)

    shared = fdp.message_type.add(name="SharedArrays")
    _comment(sci, [4, 3], "Data shared by all races of a shard: track geometry arrays (centre line "
             "xy (N, 2) m, w_left, w_right m, bank rad, raceline_ey m, raceline_v m/s) and "
             "JSON scalars.")
    _field(shared, "json", 1, _FD.TYPE_STRING)
    _comment(sci, [4, 3, 2, 0], "JSON object of the non-array entries, sorted keys")
    _field(shared, "arrays", 2, _FD.TYPE_MESSAGE, label=rep, type_name=f".{PROTO_PACKAGE}.Array")
    _comment(sci, [4, 3, 2, 1], "the array entries, sorted by name")
    return fdp


def proto_path() -> pathlib.Path:
    """The published ``jaxrace/v1/dataset.proto`` (``protoc -I <its root> jaxrace/v1/dataset.proto``)."""
    return pathlib.Path(__file__).resolve().parent / "proto" / PROTO_FILE


def descriptor_set() -> bytes:
    """Serialized ``FileDescriptorSet`` of ``jaxrace/v1/dataset.proto`` (MCAP schema data)."""
    fds = descriptor_pb2.FileDescriptorSet(file=[_file_descriptor()])
    return fds.SerializeToString(deterministic=True)


RACE_JSON_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": RACE_SCHEMA,
    "description": "Metadata of one race of the shard; message log time = simulation time of its first step.",
    "type": "object",
    "properties": {
        "race": {"type": "integer", "description": "race index within the shard"},
        "meta": {"type": "object", "description": "the generator's per-race metadata: track name, seeds, "
                 "number of active cars, vehicle and driver parameters, summary metrics"},
        "stats": {"type": "object", "description": "computed from the records when writing: active_cars, "
                  "active_samples, laps (completed by active cars), contact_samples, wall_samples"},
    },
    "required": ["race", "meta", "stats"],
}


# ---------------------------------------------------------------------------
# JSON.


def _jsonable(obj: Any) -> Any:
    """Plain JSON types: NumPy scalars and arrays become numbers and lists,
    tuples lists, non-finite floats null (strict JSON has no NaN)."""
    if isinstance(obj, dict):
        out = {}
        for k, v in obj.items():
            if not isinstance(k, str):
                raise JaxraceError(f"metadata keys must be strings, got {k!r}")
            out[k] = _jsonable(v)
        return out
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        x = float(obj)
        return x if math.isfinite(x) else None
    if isinstance(obj, str) or obj is None:
        return obj
    if hasattr(obj, "__array__"):
        return _jsonable(np.asarray(obj).tolist())
    raise JaxraceError(f"metadata value of type {type(obj).__name__} is not JSON-able: {obj!r}")


def dumps(obj: Any, indent: int | None = None) -> str:
    """Canonical JSON: sorted keys, fixed separators, no NaN."""
    seps = (",", ": ") if indent else (",", ":")
    return json.dumps(_jsonable(obj), sort_keys=True, indent=indent, separators=seps, allow_nan=False)


# ---------------------------------------------------------------------------
# Protobuf wire codec.


def _varint(n: int) -> bytes:
    if n < 0:
        raise ValueError("varint of a negative number")
    out = bytearray()
    while n > 0x7F:
        out.append((n & 0x7F) | 0x80)
        n >>= 7
    out.append(n)
    return bytes(out)


def _key(number: int, wire_type: int) -> bytes:
    return _varint((number << 3) | wire_type)


def _len_header(number: int, length: int) -> bytes:
    return _key(number, WT_LEN) + _varint(length)


def _string(number: int, text: str) -> bytes:
    b = text.encode()
    return _len_header(number, len(b)) + b


def _packed_varints(number: int, values: Iterable[int]) -> bytes:
    payload = b"".join(_varint(int(v)) for v in values)
    return _len_header(number, len(payload)) + payload if payload else b""


def _uint(number: int, value: int) -> bytes:
    return _key(number, WT_VARINT) + _varint(int(value)) if value else b""


def _read_varint(buf, pos: int) -> tuple[int, int]:
    result = shift = 0
    while True:
        if pos >= len(buf):
            raise JaxraceError("protobuf message ends inside a varint")
        b = buf[pos]
        pos += 1
        result |= (b & 0x7F) << shift
        if b < 0x80:
            return result, pos
        shift += 7
        if shift > 63:
            raise JaxraceError("protobuf varint longer than 10 bytes")


def parse_fields(buf) -> list[tuple[int, int, Any]]:
    """Splits a protobuf message into (field number, wire type, value).

    Values: int for varints, 8 or 4 raw bytes for fixed-width scalars, a
    memoryview slice (no copy) for length-delimited fields.
    """
    view = memoryview(buf)
    out = []
    pos, end = 0, len(view)
    while pos < end:
        key, pos = _read_varint(view, pos)
        number, wt = key >> 3, key & 7
        if wt == WT_VARINT:
            value, pos = _read_varint(view, pos)
        elif wt == WT_LEN:
            n, pos = _read_varint(view, pos)
            if pos + n > end:
                raise JaxraceError(f"protobuf field {number} runs past the end of the message")
            value, pos = view[pos:pos + n], pos + n
        elif wt == WT_I64:
            value, pos = bytes(view[pos:pos + 8]), pos + 8
        elif wt == WT_I32:
            value, pos = bytes(view[pos:pos + 4]), pos + 4
        else:
            raise JaxraceError(f"unsupported protobuf wire type {wt} in field {number}")
        if pos > end:
            raise JaxraceError(f"protobuf field {number} runs past the end of the message")
        out.append((number, wt, value))
    return out


def _unpack_varints(view) -> list[int]:
    values, pos = [], 0
    while pos < len(view):
        v, pos = _read_varint(view, pos)
        values.append(v)
    return values


@functools.lru_cache(maxsize=1024)
def _array_info(name: str, dtype: str, shape: tuple[int, ...], unit: str, number: int) -> bytes:
    body = (_string(1, name) + _string(2, dtype) + _packed_varints(3, shape)
            + (_string(4, unit) if unit else b"") + _uint(5, number))
    return _len_header(6, len(body)) + body


def encode_car_steps(race: int, step_start: int, dt: float, arrays: dict[str, np.ndarray]) -> bytes:
    """Encodes one ``jaxrace.v1.CarSteps`` message.

    Args:
      race: race index within the shard.
      step_start: index of the block's first step.
      dt: step length, s.
      arrays: every :data:`CAR_FIELDS` name -> C-contiguous array of the
        field's dtype, shape (num_steps, num_cars, *shape).

    Returns:
      The protobuf wire bytes.
    """
    first = arrays[next(iter(CAR_FIELDS))]
    num_steps, num_cars = first.shape[:2]
    parts = [_uint(1, race), _uint(2, step_start), _uint(3, num_steps), _uint(4, num_cars),
             _key(5, WT_I64) + np.float64(dt).astype("<f8").tobytes()]
    for f in CAR_FIELDS.values():
        parts.append(_array_info(f.name, f.dtype, tuple(arrays[f.name].shape), f.unit, f.number))
    for f in CAR_FIELDS.values():
        a = arrays[f.name]
        parts.append(_len_header(f.number, a.nbytes))
        parts.append(memoryview(a).cast("B"))
    return b"".join(parts)


def _decode_array_info(view) -> dict[str, Any]:
    return dict(_decode_array_info_bytes(bytes(view)))


@functools.lru_cache(maxsize=1024)
def _decode_array_info_bytes(view: bytes) -> tuple[tuple[str, Any], ...]:
    info = {"name": "", "dtype": "", "shape": (), "unit": "", "field_number": 0}
    for number, wt, value in parse_fields(view):
        if number in (1, 2, 4) and wt == WT_LEN:
            info[("", "name", "dtype", "", "unit")[number]] = bytes(value).decode()
        elif number == 3 and wt == WT_LEN:
            info["shape"] = tuple(_unpack_varints(value))
        elif number == 3 and wt == WT_VARINT:  # unpacked encoding, also valid protobuf
            info["shape"] = info["shape"] + (value,)
        elif number == 5 and wt == WT_VARINT:
            info["field_number"] = value
    return tuple(info.items())


def _as_array(view, dtype: str, shape: tuple[int, ...], what: str) -> np.ndarray:
    dt = np.dtype(dtype)
    count = math.prod(shape)
    if len(view) != count * dt.itemsize:
        raise JaxraceError(f"{what}: {len(view)} bytes do not hold a {dtype} array of shape {shape}")
    return np.frombuffer(view, dtype=dt, count=count).reshape(shape)


def decode_car_steps(buf) -> tuple[dict[str, int | float], dict[str, np.ndarray]]:
    """Decodes a ``jaxrace.v1.CarSteps`` message.

    Arrays are read-only views into ``buf`` (no copy), typed and shaped by the
    message's own ``arrays`` companion list.

    Returns:
      (header {race, step_start, num_steps, num_cars, dt}, {name: array}).
    """
    header: dict[str, int | float] = {"race": 0, "step_start": 0, "num_steps": 0, "num_cars": 0, "dt": 0.0}
    infos, payloads = [], {}
    names = ("", "race", "step_start", "num_steps", "num_cars")
    for number, wt, value in parse_fields(buf):
        if 1 <= number <= 4 and wt == WT_VARINT:
            header[names[number]] = value
        elif number == 5 and wt == WT_I64:
            header["dt"] = float(np.frombuffer(value, "<f8")[0])
        elif number == 6 and wt == WT_LEN:
            infos.append(_decode_array_info(value))
        elif wt == WT_LEN:
            payloads[number] = value
    arrays = {}
    for info in infos:
        view = payloads.get(info["field_number"])
        if view is None:
            if math.prod(info["shape"]) == 0:
                view = memoryview(b"")
            else:
                raise JaxraceError(f"CarSteps message lacks the data of field {info['name']!r}")
        arrays[info["name"]] = _as_array(view, info["dtype"], info["shape"], f"field {info['name']!r}")
    return header, arrays


def encode_shared(shared: dict[str, Any]) -> bytes:
    """Encodes a ``jaxrace.v1.SharedArrays`` message.

    Args:
      shared: name -> NumPy array (any numeric dtype, stored as given) or a
        JSON-able value.
    """
    arrays, scalars = {}, {}
    for name, value in shared.items():
        if isinstance(value, np.ndarray) or (hasattr(value, "__array__") and not isinstance(value, (str, bytes))):
            a = np.asarray(value)
            if a.dtype.kind not in "biuf":
                raise JaxraceError(f"shared array {name!r} has unsupported dtype {a.dtype}")
            arrays[name] = np.asarray(a, dtype=a.dtype.newbyteorder("<"), order="C")
        else:
            scalars[name] = value
    parts = [_string(1, dumps(scalars))]
    for name in sorted(arrays):
        a = arrays[name]
        body = [_string(1, name), _string(2, a.dtype.str), _packed_varints(3, a.shape),
                _len_header(4, a.nbytes), a.tobytes()]
        size = sum(len(b) for b in body)
        parts.append(_len_header(2, size))
        parts.extend(body)
    return b"".join(parts)


def decode_shared(buf) -> dict[str, Any]:
    """Decodes a ``jaxrace.v1.SharedArrays`` message into name -> array or JSON value."""
    out: dict[str, Any] = {}
    for number, wt, value in parse_fields(buf):
        if number == 1 and wt == WT_LEN:
            out.update(json.loads(bytes(value).decode()))
        elif number == 2 and wt == WT_LEN:
            name, dtype, shape, data = "", "", (), memoryview(b"")
            for n2, w2, v2 in parse_fields(value):
                if n2 == 1:
                    name = bytes(v2).decode()
                elif n2 == 2:
                    dtype = bytes(v2).decode()
                elif n2 == 3 and w2 == WT_LEN:
                    shape = tuple(_unpack_varints(v2))
                elif n2 == 3 and w2 == WT_VARINT:
                    shape = shape + (v2,)
                elif n2 == 4:
                    data = v2
            out[name] = _as_array(data, dtype, shape, f"shared array {name!r}").copy()
    return out

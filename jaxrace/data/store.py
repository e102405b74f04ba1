"""Dataset storage: MCAP shards, the manifest, and reading them back.

A dataset is a folder::

    manifest.json          format version, package version, configuration,
                           seeds, per-shard file/races/samples/bytes/sha256, totals
    shard-00000.mcap       a block of R races x T steps x C car slots
    shard-00001.mcap
    ...

Shard layout (MCAP, zstd chunk compression, chunks of ``CHUNK_SIZE``):

* metadata record ``jaxrace``: format and package version, races, steps,
  cars, samples, dt, the record field table (JSON), and, for a shard made by
  the generator, the identity of the configuration that made it
  (``config``: canonical JSON; ``config_sha256``: its SHA-256). It comes
  first, so a foreign MCAP file is told apart by its summary alone.
* ``/jaxrace/shared`` (protobuf ``jaxrace.v1.SharedArrays``): one message,
  the track geometry arrays and JSON scalars shared by the shard's races.
* ``/jaxrace/races`` (JSON, JSON schema ``jaxrace.v1.Race``): one small
  message per race, ``{"race", "meta", "stats"}``, sequence = race index.
* ``/jaxrace/car_steps`` (protobuf ``jaxrace.v1.CarSteps``): one message per
  race and block of steps, every record field of the race's car slots (up to
  its last slot that is ever active or holds anything but the fills; the
  shard's later slots read back as the fills), at most about
  ``MESSAGE_BYTES`` raw; log time = simulation time of the block's first
  step, sequence = race index.

Why one channel for all car fields rather than one per field group: every
consumer (feature computation, replay) needs all fields of a race at once, so
a race arrives as one message and one decode; messages stay near 1 MiB for
any number of cars; and there is one schema to read. Field-major arrays
inside the message keep each field's bytes together for the compressor
(per-field, (C, T) order compressed no better in measurements).

Compression: zstd, at mcap-python's own setting (``zstandard.compress``'s
default level, 3). The writer takes no level and offers no hook for one;
level 1 compresses these records faster for a few per cent more bytes
(``benchmarks/store_throughput.py`` measures the levels side by side on the
same messages), but choosing it meant swapping a name in the library's
module while writing, which other writers in the process would see. Float
records leave little for any level: the low mantissa bytes are noise.
zstandard releases the GIL while compressing, as do hashlib, zlib.crc32,
NumPy casts and file writes (most of the write time), so
:func:`write_shard` in a background thread overlaps with JAX work.

Validation on read: mcap's own readers. A whole-shard read is one pass of
its ``StreamReader`` with CRCs on (the magic at both ends, the data-section
CRC, every chunk's CRC, decoding as it goes); metadata-only reads seek with
its ``SeekingReader``, which checks the CRC of each chunk it reads. The
store adds only what the library lacks: neither reader checks the summary
section's CRC (the footer's ``summary_crc``), so :func:`_check_summary` does,
before the summary is parsed; and both report a file cut short or a foreign
file as a bare end-of-file or bad-magic error, so :func:`_check_ends` looks
at the magic at both ends first to say which it is.

Writes are atomic: a shard goes to ``<name>.tmp``, is fsynced and renamed
over the final name, so a kill at any moment leaves the complete shard or
nothing under the final name. Same inputs give byte-identical shards (no
clock anywhere, sorted JSON, fixed chunk size and level).

What a reader trusts. The manifest names its shards by file name only, as
the writer names them (``shard-00042.mcap``, in the dataset folder: no path,
nothing outside the folder), with integer counts and hex checksums; its
totals must be the sums of its entries. :meth:`Dataset.verify` reads every
shard and compares what the shards hold (races, samples, bytes, checksums,
the configuration identity) with what the manifest says. A resumed
generation (:func:`complete_shards` with ``config``) refuses a shard that a
different configuration made, naming the shard and the settings that differ.
"""

from __future__ import annotations

import collections
import copy
import hashlib
import io
import json
import math
import os
import pathlib
import re
import struct
import zlib
from typing import Any, Iterator, NamedTuple, Sequence

import mcap
import numpy as np
from mcap.exceptions import McapError
from mcap.reader import FOOTER_SIZE, SeekingReader
from mcap.records import Channel, Footer, Message, Metadata, Statistics
from mcap.stream_reader import MAGIC_SIZE, StreamReader
from mcap.writer import MCAP0_MAGIC, CompressionType, Writer

import jaxrace
from jaxrace.data import format as F
from jaxrace.data import interactions
from jaxrace.errors import JaxraceError

TOPIC_SHARED = "/jaxrace/shared"
TOPIC_RACES = "/jaxrace/races"
TOPIC_CARS = "/jaxrace/car_steps"
METADATA_NAME = "jaxrace"
CHUNK_SIZE = 1 << 20  # bytes of uncompressed records per MCAP chunk (a chunk closes past this)
MESSAGE_BYTES = 1 << 20  # target raw size of one CarSteps message
ZSTD_LEVEL = 3  # chunk compression: mcap-python's writer calls zstandard.compress(chunk), its default level
MANIFEST_NAME = "manifest.json"
DATASET_FORMAT = "jaxrace-dataset"
_SHARD_RE = re.compile(r"shard-(\d{5,})\.mcap")
_SHA256_RE = re.compile(r"[0-9a-f]{64}")


class ShardInfo(NamedTuple):
    """What the manifest records about one written shard."""

    path: str
    races: int
    samples: int  # active car-steps (records with active != 0)
    bytes: int
    sha256: str


class Shard(NamedTuple):
    """A decoded shard.

    Attributes:
      records: field name -> array (R, T, C, *shape) of the field's dtype.
      race_meta: R per-race metadata dicts, as written.
      race_stats: R dicts computed when writing: active_cars, active_samples,
        laps, contact_samples, wall_samples.
      shared: the shared metadata: name -> array or JSON value.
      header: the shard's ``jaxrace`` metadata record (strings).
    """

    records: dict[str, np.ndarray]
    race_meta: list[dict]
    race_stats: list[dict]
    shared: dict[str, Any]
    header: dict[str, str]


def shard_path(folder, index: int) -> pathlib.Path:
    """Final path of shard ``index`` in a dataset folder: ``shard-00042.mcap``."""
    if index < 0:
        raise JaxraceError(f"shard index must be >= 0, got {index}")
    return pathlib.Path(folder) / f"shard-{index:05d}.mcap"


def config_sha256(config: dict) -> str:
    """SHA-256 of the canonical JSON of a shard's configuration identity (:func:`write_races`'s ``config``)."""
    return hashlib.sha256(F.dumps(config).encode()).hexdigest()


def _flat(obj, prefix: str = "") -> dict[str, Any]:
    if isinstance(obj, dict):
        out = {}
        for key, value in obj.items():
            out.update(_flat(value, f"{prefix}{key}."))
        return out
    return {prefix[:-1]: obj}


def config_differences(stored: dict | None, wanted: dict, where: str = "the shard", other: str = "this run") -> str:
    """The settings in which two configuration identities differ, as one phrase.

    Nested keys are joined with '.' (``GenerateConfig.seed``):
    ``"GenerateConfig.seed 0 in the shard, 7 in this run"``.
    """
    if stored is None:
        return f"{where} carries no configuration (written by an older jaxrace or by hand)"
    a, b = _flat(stored), _flat(wanted)
    diffs = [f"{k} {a.get(k, '(none)')} in {where}, {b.get(k, '(none)')} in {other}"
             for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k)]
    return "; ".join(diffs) or "the same settings, another encoding"


# ---------------------------------------------------------------------------
# Writing.


def _cast(name: str, a: np.ndarray, spec: F.FieldSpec) -> np.ndarray:
    dt = spec.np_dtype
    if a.dtype.kind not in "biuf":
        raise JaxraceError(f"record field {name!r}: unsupported dtype {a.dtype}")
    if a.dtype == dt:
        return np.asarray(a, order="C")
    if dt.kind == "f":
        with np.errstate(over="ignore"):  # overflow is reported below, naming the field
            out = np.asarray(a, dtype=dt, order="C")
        if a.dtype.kind == "f" and not np.isfinite(out).all() and (np.isfinite(a) & ~np.isfinite(out)).any():
            raise JaxraceError(f"record field {name!r}: values beyond the range of {dt.name} "
                               f"(max {np.finfo(dt).max})")
        return out
    if a.dtype.kind == "f" and not np.array_equal(a, np.trunc(a)):
        raise JaxraceError(f"record field {name!r}: non-integer values for an {dt.name} field")
    lo, hi = a.min(), a.max()
    info = np.iinfo(dt)
    if lo < info.min or hi > info.max:
        raise JaxraceError(f"record field {name!r}: values in [{lo}, {hi}] do not fit {dt.name}")
    return np.asarray(a, dtype=dt, order="C")


def _prepare_records(records) -> dict[str, np.ndarray]:
    if not isinstance(records, dict):
        raise JaxraceError(f"records must be a dict of arrays, got {type(records).__name__}")
    missing = [n for n in F.CAR_FIELDS if n not in records]
    unknown = sorted(set(records) - set(F.CAR_FIELDS))
    if missing or unknown:
        raise JaxraceError(f"records do not match format {F.FORMAT_VERSION}: missing fields {missing}, "
                           f"unknown fields {unknown}")
    lead = None
    out = {}
    for name, spec in F.CAR_FIELDS.items():
        a = np.asarray(records[name])
        if a.ndim != 3 + len(spec.shape) or a.shape[3:] != spec.shape:
            raise JaxraceError(f"record field {name!r}: shape {a.shape}, expected (races, steps, cars)"
                               f"{'+' + str(spec.shape) if spec.shape else ''}")
        if lead is None:
            lead = a.shape[:3]
            if min(lead) < 1:
                raise JaxraceError(f"records need at least one race, step and car, got shape {lead}")
        elif a.shape[:3] != lead:
            raise JaxraceError(f"record field {name!r}: leading shape {a.shape[:3]}, "
                               f"field {next(iter(F.CAR_FIELDS))!r} has {lead}")
        out[name] = _cast(name, a, spec)
    return out


def _race_stats(race: dict[str, np.ndarray], meta: dict, shared_meta: dict, dt: float) -> dict[str, int]:
    """Counts of one race's records ((T, c, ...) per field), its interactions between cars included.

    The interactions (:func:`jaxrace.data.interactions.race_counts`) take the
    cars' lengths from the race's ``meta["vehicle_length"]`` (the AV-21's if
    it has none) and the lap length from ``shared_meta["length_m"]``.
    """
    active = race["active"] != 0  # (T, c)
    car_active = active.any(axis=0)  # (c,)
    laps = race["laps"].astype(np.int64)
    completed = np.clip(laps.max(axis=0) - laps[0], 0, None) * car_active
    stats = {
        "active_cars": int(car_active.sum()),
        "active_samples": int(np.count_nonzero(active)),
        "laps": int(completed.sum()),
        "contact_samples": int(np.count_nonzero((race["contact"] >= 0) & active)),
        "wall_samples": int(np.count_nonzero((race["wall"] != 0) & active)),
    }
    length = shared_meta.get("length_m")
    stats.update(interactions.race_counts(race, dt=dt, car_length_m=interactions.car_lengths(meta),
                                          track_length_m=float(length) if isinstance(length, (int, float)) else None))
    return stats


def _stored_cars(rec: dict[str, np.ndarray]) -> np.ndarray:
    """Per race, the car slots its messages hold: 1 + its last slot that is ever
    active or holds a value other than its field's fill (at least 1).

    The later slots are not written and read back as the fills, so nothing is
    lost. In a shard of races of 1-11 cars in 11 slots they are about half of
    the (R, T, C) records, and compressing them cost most of the writer's
    zstd and CRC time. Checking that they hold only fills is cheap: one count
    of nonzero bytes per field and race.
    """
    active = rec["active"].any(axis=1)  # (R, C)
    num_cars = active.shape[1]
    cars = np.where(active.any(axis=1), num_cars - np.argmax(active[:, ::-1], axis=1), 1)
    # Each field as bytes that are all zero exactly where it holds its fill
    # (bitwise: a float -0.0 is not the fill 0 and is kept).
    nonfill = [a.view(np.uint8).reshape(a.shape[:3] + (-1,)) if spec.fill == 0 else a != spec.fill
               for a, spec in ((rec[n], F.CAR_FIELDS[n]) for n in F.CAR_FIELDS)]

    def holds(k, lo, hi):
        return any(np.count_nonzero(v[k, :, lo:hi]) for v in nonfill)

    for k in np.flatnonzero(cars < num_cars):
        if holds(k, cars[k], num_cars):
            cars[k] = next(j + 1 for j in range(num_cars - 1, cars[k] - 1, -1) if holds(k, j, j + 1))
    return cars


def _steps_per_message(num_steps: int, num_cars: int) -> int:
    max_steps = max(1, MESSAGE_BYTES // (num_cars * F.RAW_BYTES_PER_SAMPLE))
    num_blocks = math.ceil(num_steps / max_steps)
    return math.ceil(num_steps / num_blocks)


class _HashingStream:
    """File wrapper for the MCAP writer: hashes and counts what it writes."""

    def __init__(self, fh):
        self._fh = fh
        self.sha256 = hashlib.sha256()
        self.count = 0

    def write(self, data) -> int:
        self.sha256.update(data)
        self.count += len(data)
        return self._fh.write(data)

    def tell(self) -> int:
        return self._fh.tell()


def _fsync_dir(folder: pathlib.Path) -> None:
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def write_shard(path, records: dict, race_meta: Sequence[dict], shared_meta: dict, *,
                dt: float = 1.0 / F.SAMPLE_RATE_HZ, config: dict | None = None) -> ShardInfo:
    """Writes one shard atomically (``path + ".tmp"``, fsync, rename).

    Args:
      path: final file name, usually :func:`shard_path`.
      records: every :data:`~jaxrace.data.format.CAR_FIELDS` name -> array
        (R, T, C, *shape); cast to the field's dtype (integers are range
        checked, float16 fields overflow checked; an active car's
        ``contact`` must name a slot of its race, as the interaction counts
        in the race's stats need). Each race's messages hold
        its slots up to the last one that is ever active or holds a value
        other than its field's fill (:func:`_stored_cars`); the later slots
        read back as the fills.
      race_meta: R JSON-able dicts (track name, seeds, active cars, vehicle
        and driver parameters as lists, summary metrics). NumPy values become
        JSON numbers and lists, non-finite floats null. ``summary()`` reads
        ``"track"`` and sums every numeric value.
      shared_meta: name -> NumPy array (track geometry: ``xy`` (N, 2),
        ``w_left``, ``w_right``, ``bank``, ``raceline_ey``, ``raceline_v``,
        stored with their own dtype) or a JSON-able value (e.g. the track name).
      dt: simulation step, s (message log times are ``step * dt`` in ns).
      config: the identity of the configuration that made the shard (a
        JSON-able dict, e.g. the generator's settings and the format
        version), stored in the shard's metadata with its SHA-256, so a
        resumed run or a verifying reader can tell whose shard it is.

    Returns:
      ShardInfo(path, races, samples = active car-steps, bytes, sha256).
    """
    rec = _prepare_records(records)
    cars = _stored_cars(rec)
    races = [{n: a[k, :, :cars[k]] for n, a in rec.items()} for k in range(len(cars))]
    return write_races(path, races, race_meta, shared_meta, num_cars=rec["x"].shape[2], dt=dt, config=config)


def _check_races(races, num_cars: int) -> int:
    """The step count of ``races`` (:func:`write_races`), after checking their fields, dtypes and shapes."""
    if not races:
        raise JaxraceError("a shard needs at least one race")
    num_steps = None
    for k, race in enumerate(races):
        if not isinstance(race, dict) or set(race) != set(F.CAR_FIELDS):
            got = sorted(race) if isinstance(race, dict) else type(race).__name__
            raise JaxraceError(f"race {k}: records must be a dict of every field of format "
                               f"{F.FORMAT_VERSION}, got {got}")
        shape = np.shape(race["x"])
        c = shape[1] if len(shape) >= 2 else 0
        for name, spec in F.CAR_FIELDS.items():
            a = race[name]
            if not isinstance(a, np.ndarray) or a.dtype != spec.np_dtype or a.ndim != 2 + len(spec.shape) \
                    or a.shape[1:] != (c,) + spec.shape:
                what = f"{a.dtype.str}{a.shape}" if isinstance(a, np.ndarray) else type(a).__name__
                raise JaxraceError(f"race {k}: field {name!r} is {what}, expected {spec.dtype} (steps, "
                                   f"{c}){'+' + str(spec.shape) if spec.shape else ''}")
        num_steps = race["x"].shape[0] if num_steps is None else num_steps
        if race["x"].shape[0] != num_steps or not 1 <= c <= num_cars or num_steps < 1:
            raise JaxraceError(f"race {k}: {race['x'].shape[0]} steps of {c} cars, the shard has "
                               f"{num_steps} steps of 1 to {num_cars} cars")
    return num_steps


def write_races(path, races: Sequence[dict[str, np.ndarray]], race_meta: Sequence[dict], shared_meta: dict, *,
                num_cars: int, dt: float = 1.0 / F.SAMPLE_RATE_HZ, config: dict | None = None) -> ShardInfo:
    """Writes one shard of races given race by race, as :func:`write_shard` stores them.

    ``races``: per race, every field name -> array (T, c, *shape) of the
    field's storage dtype (any strides: views into a larger array are fine),
    its car slots 0 to c - 1 of the shard's ``num_cars`` (1 <= c); the
    slots from c up read back as the fills. No cast and no range check: for
    callers that produce the storage dtypes themselves (the generator, from
    its packed worlds). Other arguments and the result as :func:`write_shard`.
    """
    path = pathlib.Path(path)
    races = list(races)
    num_steps = _check_races(races, num_cars)
    num_races = len(races)
    race_meta = list(race_meta)
    if len(race_meta) != num_races:
        raise JaxraceError(f"{len(race_meta)} race metadata dicts for {num_races} races")
    if not isinstance(shared_meta, dict):
        raise JaxraceError(f"shared_meta must be a dict, got {type(shared_meta).__name__}")
    race_json, stats = [], []
    for k, meta in enumerate(race_meta):
        if not isinstance(meta, dict):
            raise JaxraceError(f"race metadata {k} must be a dict, got {type(meta).__name__}")
        stats.append(_race_stats(races[k], meta, shared_meta, dt))
        try:
            race_json.append(F.dumps({"race": k, "meta": meta, "stats": stats[k]}).encode())
        except (JaxraceError, TypeError, ValueError) as e:
            raise JaxraceError(f"race metadata {k}: {e}") from e
    shared_bytes = F.encode_shared(shared_meta)
    samples = sum(s["active_samples"] for s in stats)
    block = _steps_per_message(num_steps, num_cars)
    header = {
        "format_version": str(F.FORMAT_VERSION),
        "package_version": jaxrace.__version__,
        "races": str(num_races),
        "steps": str(num_steps),
        "cars": str(num_cars),
        "samples": str(samples),
        "steps_per_message": str(block),
        "dt": repr(float(dt)),
        "fields": F.dumps(F.field_table()),
    }
    if config is not None:
        if not isinstance(config, dict):
            raise JaxraceError(f"config must be a dict, got {type(config).__name__}")
        header["config"] = F.dumps(config)
        header["config_sha256"] = config_sha256(config)
    schema_data = F.descriptor_set()

    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    try:
        with open(tmp, "wb") as fh:
            out = _HashingStream(fh)
            w = Writer(out, chunk_size=CHUNK_SIZE, compression=CompressionType.ZSTD, enable_data_crcs=True)
            w.start(profile="", library=f"jaxrace {jaxrace.__version__}; mcap-python {mcap.__version__}")
            w.add_metadata(METADATA_NAME, header)
            sid_cars = w.register_schema(F.CAR_STEPS_SCHEMA, "protobuf", schema_data)
            sid_shared = w.register_schema(F.SHARED_SCHEMA, "protobuf", schema_data)
            sid_race = w.register_schema(F.RACE_SCHEMA, "jsonschema", F.dumps(F.RACE_JSON_SCHEMA).encode())
            ch_shared = w.register_channel(TOPIC_SHARED, "protobuf", sid_shared, metadata={})
            ch_races = w.register_channel(TOPIC_RACES, "json", sid_race, metadata={})
            ch_cars = w.register_channel(TOPIC_CARS, "protobuf", sid_cars,
                                         metadata={"fields": header["fields"], "dt": header["dt"]})
            w.add_message(ch_shared, log_time=0, data=shared_bytes, publish_time=0, sequence=0)
            for k, data in enumerate(race_json):
                w.add_message(ch_races, log_time=0, data=data, publish_time=0, sequence=k)
            for k, race in enumerate(races):
                for t0 in range(0, num_steps, block):
                    t1 = min(t0 + block, num_steps)
                    data = F.encode_car_steps(k, t0, dt, {n: np.ascontiguousarray(a[t0:t1])
                                                          for n, a in race.items()})
                    t_ns = int(round(t0 * dt * 1e9))
                    w.add_message(ch_cars, log_time=t_ns, data=data, publish_time=t_ns, sequence=k)
            w.finish()
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)  # an error, not a kill: leave nothing behind
        raise
    _fsync_dir(path.parent)
    return ShardInfo(str(path), num_races, samples, out.count, out.sha256.hexdigest())


# ---------------------------------------------------------------------------
# Reading.


def _check_ends(path, size: int, head: bytes, tail: bytes) -> None:
    """The MCAP magic at both ends (``head``, ``tail``: the file's first and last bytes).

    The library reads the same bytes, but a file cut short and a foreign one
    both end there in a bare EndOfFile or InvalidMagic; this says which.
    """
    if size < MAGIC_SIZE or head[:MAGIC_SIZE] != MCAP0_MAGIC:
        raise JaxraceError(f"{path}: not an MCAP file (no MCAP magic at the start)")
    if size < 2 * MAGIC_SIZE + FOOTER_SIZE or tail[-MAGIC_SIZE:] != MCAP0_MAGIC:
        raise JaxraceError(f"{path}: truncated MCAP file (no MCAP magic at the end)")


def _check_summary(path, fh, size: int) -> Footer:
    """The footer (read by mcap's record reader) and the summary section's CRC, which no mcap reader checks.

    ``fh``: the shard opened for reading, ``size`` bytes. The CRC covers the
    summary section and the footer up to the CRC itself; it is checked
    before the library parses the summary, so a damaged summary is named as
    such rather than as whatever its parse trips over.
    """
    fh.seek(size - MAGIC_SIZE - FOOTER_SIZE)
    footer = next(StreamReader(fh, skip_magic=True).records, None)
    if not isinstance(footer, Footer):
        raise JaxraceError(f"{path}: corrupt MCAP file (bad footer)")
    end = size - MAGIC_SIZE - 4  # (the footer's last field is the CRC)
    if footer.summary_start == 0:
        raise JaxraceError(f"{path}: not a jaxrace shard (MCAP file without a summary section)")
    if not MAGIC_SIZE < footer.summary_start < end:
        raise JaxraceError(f"{path}: corrupt MCAP file (bad footer)")
    if footer.summary_crc:
        fh.seek(footer.summary_start)
        if zlib.crc32(fh.read(end - footer.summary_start)) != footer.summary_crc:
            raise JaxraceError(f"{path}: corrupt MCAP file (summary CRC mismatch)")
    fh.seek(0)
    return footer


def _open_shard(path):
    """The shard file opened for reading; a missing or unreadable file is a JaxraceError naming it."""
    try:
        return open(path, "rb")
    except FileNotFoundError:
        raise JaxraceError(f"{path}: shard file is missing") from None
    except OSError as e:
        raise JaxraceError(f"{path}: cannot read shard: {e}") from e


def _check_size(path, size: int, listed: int) -> None:
    if size != listed:
        raise JaxraceError(f"{path}: shard has {size} bytes, the manifest lists {listed} "
                           f"({'truncated' if size < listed else 'changed'})")


def _read_bytes(path, sha256: str | None = None, size: int | None = None) -> bytes:
    """The shard's bytes, checked against the manifest's size and sha256 when given."""
    with _open_shard(path) as fh:
        try:
            data = fh.read()
        except OSError as e:
            raise JaxraceError(f"{path}: cannot read shard: {e}") from e
    if size is not None:
        _check_size(path, len(data), size)
    if sha256 is not None:
        actual = hashlib.sha256(data).hexdigest()
        if actual != sha256:
            raise JaxraceError(f"{path}: sha256 checksum mismatch (file {actual}, manifest {sha256})")
    return data


class _Opened(NamedTuple):
    header: dict[str, str]
    num_races: int
    num_steps: int
    num_cars: int


def _versions() -> str:
    """The readable versions in words: "1, 2 and 3"."""
    v = [str(v) for v in F.READABLE_VERSIONS]
    return v[0] if len(v) == 1 else f"{', '.join(v[:-1])} and {v[-1]}"


def _check_header(path, header: dict[str, str] | None) -> _Opened:
    """The shard's ``jaxrace`` metadata record: there, and of a version this package reads."""
    if header is None:
        raise JaxraceError(f"{path}: an MCAP file but not a jaxrace shard (no '{METADATA_NAME}' metadata)")
    version = header.get("format_version")
    if version not in {str(v) for v in F.READABLE_VERSIONS}:
        raise JaxraceError(f"{path}: jaxrace shard of format version {version}, this jaxrace "
                           f"{jaxrace.__version__} reads versions {_versions()}")
    return _Opened(header, *(int(header[k]) for k in ("races", "steps", "cars")))


def _check_counts(path, op: _Opened, topics: dict[str, int], statistics: Statistics | None) -> None:
    """Every jaxrace channel is there with the number of messages the header implies."""
    for topic in (TOPIC_SHARED, TOPIC_RACES, TOPIC_CARS):
        if topic not in topics:
            raise JaxraceError(f"{path}: jaxrace shard without channel {topic}")
    counts = statistics.channel_message_counts if statistics else {}
    block = int(op.header["steps_per_message"])
    expect = {TOPIC_SHARED: 1, TOPIC_RACES: op.num_races,
              TOPIC_CARS: op.num_races * math.ceil(op.num_steps / block)}
    for topic, n in expect.items():
        if counts.get(topics[topic], 0) != n:
            raise JaxraceError(f"{path}: channel {topic} has {counts.get(topics[topic], 0)} "
                               f"messages, expected {n}")


def _wrap_errors(path, fn, *args):
    """Runs fn; any parse failure becomes a JaxraceError naming the file."""
    try:
        return fn(*args)
    except JaxraceError as e:
        if str(path) in str(e):
            raise
        raise JaxraceError(f"{path}: {e}") from e
    except (McapError, ValueError, KeyError, IndexError, struct.error, EOFError,
            MemoryError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise JaxraceError(f"{path}: corrupt jaxrace shard ({type(e).__name__}: {e})") from e
    except Exception as e:  # zstd and other decoder errors have their own types
        raise JaxraceError(f"{path}: corrupt jaxrace shard ({type(e).__name__}: {e})") from e


class _Metadata:
    """Collects the shared and per-race metadata messages of one shard."""

    def __init__(self, path, num_races: int):
        self.path = path
        self.race_meta: list[Any] = [None] * num_races
        self.race_stats: list[Any] = [None] * num_races
        self.shared = None

    def add(self, topic: str, data) -> None:
        if topic == TOPIC_SHARED:
            self.shared = F.decode_shared(data)
        else:
            obj = json.loads(data)
            k = obj["race"]
            self.race_meta[k], self.race_stats[k] = obj["meta"], obj["stats"]

    def result(self) -> tuple[list[dict], list[dict], dict[str, Any]]:
        if self.shared is None or any(m is None for m in self.race_meta):
            raise JaxraceError(f"{self.path}: shard lacks shared or per-race metadata")
        return self.race_meta, self.race_stats, self.shared


class _Records:
    """Decodes the CarSteps messages of one shard into (R, T, C, *shape) arrays, checking each fits."""

    def __init__(self, path, op: _Opened):
        self.path, self.op = path, op
        R, T, C = op.num_races, op.num_steps, op.num_cars
        self.out = {n: np.empty((R, T, C) + f.shape, f.np_dtype) for n, f in F.CAR_FIELDS.items()}
        self.covered = np.zeros(R, np.int64)

    def add(self, data) -> None:
        path, (R, T, C) = self.path, self.op[1:]
        head, arrays = F.decode_car_steps(data)
        k, t0, n, c = head["race"], head["step_start"], head["num_steps"], head["num_cars"]
        if set(arrays) != set(F.CAR_FIELDS) or not (k < R and t0 + n <= T and c <= C):
            raise JaxraceError(f"{path}: CarSteps message (race {k}, steps {t0}+{n}, {c} cars) does not "
                               f"fit the shard ({R} races, {T} steps, {C} cars, fields {sorted(arrays)})")
        for name, a in arrays.items():
            spec = F.CAR_FIELDS[name]
            if a.dtype != spec.np_dtype or a.shape != (n, c) + spec.shape:
                raise JaxraceError(f"{path}: field {name!r} stored as {a.dtype.str}{a.shape}, format "
                                   f"{F.FORMAT_VERSION} has {spec.dtype}{(n, c) + spec.shape}")
            self.out[name][k, t0:t0 + n, :c] = a
            self.out[name][k, t0:t0 + n, c:] = spec.fill  # slots without a car
        self.covered[k] += n

    def result(self) -> dict[str, np.ndarray]:
        T = self.op.num_steps
        if not np.all(self.covered == T):
            bad = int(np.flatnonzero(self.covered != T)[0])
            raise JaxraceError(f"{self.path}: race {bad} has {self.covered[bad]} of {T} steps")
        return self.out


class _Read(NamedTuple):
    """What :func:`_read_all` found in a shard (metadata and records None when not decoded)."""

    header: dict[str, str]
    num_races: int
    meta: tuple[list[dict], list[dict], dict[str, Any]] | None
    records: dict[str, np.ndarray] | None


def _read_all(path, data: bytes, decode: bool = True) -> _Read:
    """One pass of mcap's StreamReader over a whole shard, every CRC it knows checked.

    The reader checks the data-section CRC and, as it opens each chunk, the
    chunk's CRC; :func:`_check_ends` and :func:`_check_summary` add what it
    lacks. With ``decode`` the metadata and record messages are decoded as
    they come; without, the chunks stay compressed (their bytes are still
    covered by the data-section CRC).
    """
    _check_ends(path, len(data), data[:MAGIC_SIZE], data[-MAGIC_SIZE:])
    stream = io.BytesIO(data)
    _check_summary(path, stream, len(data))
    op = meta = records = statistics = None
    topics: dict[str, int] = {}
    by_id: dict[int, str] = {}
    for record in StreamReader(stream, validate_crcs=True, emit_chunks=not decode).records:
        if isinstance(record, Metadata) and record.name == METADATA_NAME:
            op = _check_header(path, dict(record.metadata))
            meta, records = _Metadata(path, op.num_races), _Records(path, op)
        elif isinstance(record, Channel):
            topics[record.topic], by_id[record.id] = record.id, record.topic
        elif isinstance(record, Message):
            if op is None:  # (the jaxrace metadata record precedes every message of a shard)
                _check_header(path, None)
            topic = by_id.get(record.channel_id)
            if topic == TOPIC_CARS:
                records.add(record.data)
            elif topic in (TOPIC_SHARED, TOPIC_RACES):
                meta.add(topic, record.data)
        elif isinstance(record, Statistics):
            statistics = record
    op = _check_header(path, None if op is None else op.header)
    _check_counts(path, op, topics, statistics)
    if not decode:
        return _Read(op.header, op.num_races, None, None)
    return _Read(op.header, op.num_races, meta.result(), records.result())


def _read_metadata(path, fh, size: int) -> tuple[dict[str, str], list[dict], list[dict], dict[str, Any]]:
    """(header, race metadata, race stats, shared metadata) by seeking in an open shard of ``size`` bytes.

    mcap's SeekingReader reads the summary and only the chunks of the shared
    and race channels, checking each chunk's CRC (by design not the
    data-section CRC, which covers the whole file); the summary's CRC is
    checked first (:func:`_check_summary`).
    """
    head = fh.read(MAGIC_SIZE)
    fh.seek(max(size - MAGIC_SIZE, 0))
    _check_ends(path, size, head, fh.read())
    _check_summary(path, fh, size)
    reader = SeekingReader(fh, validate_crcs=True)
    summary = reader.get_summary()
    header = next((dict(m.metadata) for m in reader.iter_metadata() if m.name == METADATA_NAME), None)
    op = _check_header(path, header)
    _check_counts(path, op, {c.topic: c.id for c in summary.channels.values()}, summary.statistics)
    meta = _Metadata(path, op.num_races)
    for _, channel, message in reader.iter_messages(topics=[TOPIC_SHARED, TOPIC_RACES], log_time_order=False):
        meta.add(channel.topic, message.data)
    return (op.header, *meta.result())


def read_shard(path, *, sha256: str | None = None, size: int | None = None) -> Shard:
    """Reads and decodes a whole shard, checking it on the way.

    Args:
      path: the shard file.
      sha256, size: expected checksum and length (from a manifest), if known.

    Raises:
      JaxraceError naming the file: missing, truncated, checksum mismatch,
      not MCAP, not a jaxrace shard, another format version, corrupt.
    """
    data = _read_bytes(path, sha256, size)
    got = _wrap_errors(path, _read_all, path, data)
    return Shard(got.records, *got.meta, got.header)


def shard_info(path, *, sha256: str | None = None) -> ShardInfo:
    """Checks a written shard and returns its ShardInfo (for a resumed run's manifest).

    Checks the MCAP structure (magic, footer, summary and data-section CRCs),
    the jaxrace metadata and message counts, and ``sha256`` if given. Does not
    decompress the records (the data-section CRC covers their bytes).
    """
    data = _read_bytes(path)
    digest = hashlib.sha256(data).hexdigest()
    if sha256 is not None and digest != sha256:
        raise JaxraceError(f"{path}: sha256 checksum mismatch (file {digest}, expected {sha256})")
    got = _wrap_errors(path, _read_all, path, data, False)
    return ShardInfo(str(path), got.num_races, int(got.header["samples"]), len(data), digest)


def shard_header(path) -> dict[str, str]:
    """The ``jaxrace`` metadata record of a shard (read by seeking; checked by the summary's CRC)."""
    with _open_shard(path) as fh:
        size = os.fstat(fh.fileno()).st_size
        return _wrap_errors(path, _read_metadata, path, fh, size)[0]


def shard_config(header: dict[str, str]) -> dict | None:
    """The configuration identity a shard's header carries (None: it carries none)."""
    text = header.get("config")
    if text is None:
        return None
    try:
        config = json.loads(text)
    except ValueError:
        return None
    return config if isinstance(config, dict) else None


def check_shard_config(path, config: dict) -> None:
    """Refuses the shard ``path`` unless it carries the configuration identity ``config``.

    Raises:
      JaxraceError: naming the shard, its folder and the settings that differ.
    """
    header = shard_header(path)
    if header.get("config_sha256") != config_sha256(config):
        raise JaxraceError(f"{path}: made with another configuration than this run "
                           f"({config_differences(shard_config(header), config)}); {pathlib.Path(path).parent} "
                           "holds another dataset: choose another --out or delete it")


def complete_shards(folder, config: dict | None = None) -> set[int]:
    """Indices of shards that exist under their final name and check out.

    A shard counts when :func:`shard_info` accepts it and, if ``manifest.json``
    lists it, its sha256 matches. Stale ``.tmp`` files are ignored (the next
    :func:`write_shard` overwrites them), and so is a shard that does not
    check out (a rerun writes it again).

    Args:
      folder: the dataset folder.
      config: the configuration identity of the run that resumes here (as
        :func:`write_shard` takes it): a complete shard made with another one
        (or with none) is refused, not reused.

    Raises:
      JaxraceError: naming the shard, the folder and the settings that
        differ, for a complete shard of another configuration.
    """
    folder = pathlib.Path(folder)
    expected: dict[str, str] = {}
    try:
        manifest = json.loads((folder / MANIFEST_NAME).read_text())
        expected = {s["file"]: s["sha256"] for s in manifest["shards"]}
    except (OSError, ValueError, KeyError, TypeError):
        pass
    done = set()
    for p in sorted(folder.glob("shard-*.mcap")):
        m = _SHARD_RE.fullmatch(p.name)
        if m is None or not p.is_file():
            continue
        try:
            shard_info(p, sha256=expected.get(p.name))
        except JaxraceError:
            continue
        if config is not None:
            check_shard_config(p, config)
        done.add(int(m.group(1)))
    return done


# ---------------------------------------------------------------------------
# Manifest.


def _atomic_write_text(path: pathlib.Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", encoding="utf-8") as fh:
        fh.write(text)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)
    _fsync_dir(path.parent)


def write_manifest(folder, config: dict, shards: Sequence[ShardInfo], extra: dict | None = None, *,
                   shard_config: dict | None = None) -> pathlib.Path:
    """Writes ``manifest.json`` atomically.

    Args:
      folder: the dataset folder.
      config: the full generation configuration (JSON-able).
      shards: ShardInfo of every shard, in order: files in ``folder`` named
        as :func:`shard_path` names them.
      extra: anything else to keep (under ``"extra"``); ``extra["seeds"]``,
        else ``config["seeds"]`` or ``config["seed"]``, is also stored as
        ``"seeds"``.
      shard_config: the configuration identity every shard carries
        (:func:`write_shard`'s ``config``), kept with its SHA-256 so that
        :meth:`Dataset.verify` checks each shard against it.

    Returns:
      The manifest path.
    """
    folder = pathlib.Path(folder)
    extra = dict(extra or {})
    entries = []
    for s in shards:
        s = ShardInfo(*s)
        p = pathlib.Path(s.path)
        if _SHARD_RE.fullmatch(p.name) is None or os.path.abspath(p.parent) != os.path.abspath(folder):
            raise JaxraceError(f"manifest for {folder}: shard {s.path} is not a file of the folder named as "
                               "shard_path names it (shard-00000.mcap)")
        entries.append({"file": p.name, "races": int(s.races), "samples": int(s.samples),
                        "bytes": int(s.bytes), "sha256": s.sha256})
    names = [e["file"] for e in entries]
    if len(set(names)) != len(names):
        raise JaxraceError(f"manifest for {folder}: shard listed twice in {names}")
    samples = sum(e["samples"] for e in entries)
    manifest = {
        "format": DATASET_FORMAT,
        "format_version": F.FORMAT_VERSION,
        "package_version": jaxrace.__version__,
        "sample_rate_hz": F.SAMPLE_RATE_HZ,
        "config": config,
        "seeds": extra.get("seeds", config.get("seeds", config.get("seed"))),
        "shards": entries,
        "totals": {
            "shards": len(entries),
            "races": sum(e["races"] for e in entries),
            "samples": samples,
            "car_hours": samples / F.SAMPLES_PER_CAR_HOUR,
            "bytes": sum(e["bytes"] for e in entries),
        },
        "fields": F.field_table(),
        "extra": extra,
    }
    if shard_config is not None:
        manifest["shard_config"] = shard_config
        manifest["shard_config_sha256"] = config_sha256(shard_config)
    path = folder / MANIFEST_NAME
    folder.mkdir(parents=True, exist_ok=True)
    _atomic_write_text(path, F.dumps(manifest, indent=1) + "\n")
    return path


def load_manifest(folder) -> dict:
    """Reads and checks ``manifest.json``; errors name the file."""
    path = pathlib.Path(folder) / MANIFEST_NAME
    try:
        manifest = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise JaxraceError(f"{path}: no dataset manifest (is {folder} a jaxrace dataset folder?)") from None
    except (OSError, ValueError) as e:
        raise JaxraceError(f"{path}: unreadable dataset manifest ({e})") from e
    if not isinstance(manifest, dict) or manifest.get("format") != DATASET_FORMAT:
        raise JaxraceError(f"{path}: not a jaxrace dataset manifest")
    version = manifest.get("format_version")
    if version not in F.READABLE_VERSIONS:
        raise JaxraceError(f"{path}: dataset format version {version}, this jaxrace "
                           f"{jaxrace.__version__} reads versions {_versions()}")
    _check_manifest(path, manifest)
    return manifest


def _count(value, low: int) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and value >= low


# What each manifest shard entry holds: name -> (check, what it must be).
_ENTRY_FIELDS = {
    "file": (lambda v: isinstance(v, str) and _SHARD_RE.fullmatch(v) is not None,
             "a shard file name as the writer gives it (shard-00000.mcap: no folder, nothing outside the dataset)"),
    "races": (lambda v: _count(v, 1), "an integer >= 1"),
    "samples": (lambda v: _count(v, 0), "an integer >= 0"),
    "bytes": (lambda v: _count(v, 1), "an integer >= 1"),
    "sha256": (lambda v: isinstance(v, str) and _SHA256_RE.fullmatch(v) is not None, "64 lower-case hex digits"),
}


def _totals_of(entries) -> dict[str, Any]:
    samples = sum(e["samples"] for e in entries)
    return {"shards": len(entries), "races": sum(e["races"] for e in entries), "samples": samples,
            "car_hours": samples / F.SAMPLES_PER_CAR_HOUR, "bytes": sum(e["bytes"] for e in entries)}


def _compare_totals(path, totals: dict, want: dict, what: str) -> None:
    """``totals`` (a manifest's) against ``want`` (recomputed); an error names each total that differs."""
    bad = []
    for key, value in want.items():
        got = totals.get(key)
        same = (isinstance(got, (int, float)) and not isinstance(got, bool)
                and (math.isclose(got, value, rel_tol=1e-9, abs_tol=1e-12) if key == "car_hours" else got == value))
        if not same:
            bad.append(f"{key} {got!r} (the {what} give {value!r})")
    if bad:
        raise JaxraceError(f"{path}: the manifest's totals do not match: {', '.join(bad)}")


def _check_manifest(path, manifest: dict) -> None:
    """Types and names of a manifest's shard entries, and totals equal to their sums."""
    entries = manifest.get("shards")
    if not isinstance(entries, list):
        raise JaxraceError(f"{path}: malformed manifest, 'shards' must be a list, got {type(entries).__name__}")
    for i, e in enumerate(entries):
        if not isinstance(e, dict):
            raise JaxraceError(f"{path}: malformed manifest, shard entry {i} must be an object, got "
                               f"{type(e).__name__}")
        for key, (ok, what) in _ENTRY_FIELDS.items():
            if key not in e:
                raise JaxraceError(f"{path}: malformed manifest, shard entry {i} has no {key!r}")
            if not ok(e[key]):
                raise JaxraceError(f"{path}: malformed manifest, shard entry {i}: {key!r} must be {what}, "
                                   f"got {e[key]!r}")
    names = [e["file"] for e in entries]
    twice = sorted({n for n in names if names.count(n) > 1})
    if twice:
        raise JaxraceError(f"{path}: malformed manifest, shards listed twice: {', '.join(twice)}")
    totals = manifest.get("totals")
    if not isinstance(totals, dict):
        raise JaxraceError(f"{path}: malformed manifest, 'totals' must be an object, got {type(totals).__name__}")
    _compare_totals(path, totals, _totals_of(entries), "shard entries")
    sha = manifest.get("shard_config_sha256")
    if sha is not None and not (isinstance(sha, str) and _SHA256_RE.fullmatch(sha)
                                and isinstance(manifest.get("shard_config"), dict)
                                and config_sha256(manifest["shard_config"]) == sha):
        raise JaxraceError(f"{path}: malformed manifest, 'shard_config_sha256' is not the SHA-256 of its "
                           "'shard_config'")


# ---------------------------------------------------------------------------
# Dataset.


def _numeric_leaves(obj: dict, prefix: str = "") -> Iterator[tuple[str, float]]:
    for key, value in obj.items():
        if not prefix and key == "start":  # where a race began, not an amount (summary counts the kinds)
            continue
        if isinstance(value, dict):
            yield from _numeric_leaves(value, f"{prefix}{key}.")
        elif isinstance(value, (int, float)) and not isinstance(value, bool) and "seed" not in key.lower():
            yield prefix + key, value


class Dataset:
    """A dataset folder opened for reading.

    Opening reads and checks the manifest (its entries' names and types, its
    totals against their sums) and that every listed shard exists with the
    listed size; a shard's sha256 is checked when its records are first read.
    ``verify=True`` runs :meth:`verify` (every shard read and compared with
    the manifest) before anything else. Metadata alone
    (:meth:`summary`, :meth:`race_meta`, :meth:`track`) is read by seeking:
    the footer, the summary section and the chunks of the shared and race
    channels, each checked by its MCAP CRC (about 1 % of the file). Races are numbered 0..len-1 across
    shards in manifest order. At most one decoded shard is cached; the small
    per-race and shared metadata of every shard read is kept.
    """

    def __init__(self, folder, verify: bool = False):
        self.folder = pathlib.Path(folder)
        self.manifest = load_manifest(self.folder)
        self._entries = self.manifest["shards"]
        for e in self._entries:
            p = self.folder / e["file"]
            if not p.is_file():
                raise JaxraceError(f"{p}: shard listed in {self.folder / MANIFEST_NAME} is missing")
            _check_size(p, p.stat().st_size, e["bytes"])
        self._first_race = np.concatenate([[0], np.cumsum([e["races"] for e in self._entries])]).astype(np.int64)
        self._verified: set[int] = set()
        self._meta: dict[int, tuple[dict, list, list, dict]] = {}
        self._cache: tuple[int, Shard] | None = None
        if verify:
            self.verify()

    @property
    def num_races(self) -> int:
        return int(self._first_race[-1])

    @property
    def num_shards(self) -> int:
        return len(self._entries)

    @property
    def car_hours(self) -> float:
        return self.manifest["totals"]["car_hours"]

    def __len__(self) -> int:
        return self.num_races

    def shard_file(self, index: int) -> pathlib.Path:
        return self.folder / self._entries[index]["file"]

    def locate(self, race: int) -> tuple[int, int]:
        """(shard index, race index within the shard) of global race ``race``."""
        if not -self.num_races <= race < self.num_races:
            raise JaxraceError(f"race {race} out of range: {self.folder} holds {self.num_races} races")
        race %= self.num_races
        shard = int(np.searchsorted(self._first_race, race, side="right") - 1)
        return shard, race - int(self._first_race[shard])

    def verify(self) -> dict[str, Any]:
        """Reads every shard and checks the manifest against what they hold.

        Per shard: its size and sha256, its MCAP structure and CRCs, its races
        and samples (counted from the decoded records: the active car-steps)
        against its manifest entry and its own header, every race's stored
        stats against its records (:meth:`check_stats`), and the
        configuration identity it carries against the manifest's
        ``shard_config_sha256`` (where the manifest has one). Then the
        manifest's totals against the sums over the shards.

        Returns:
          The totals recomputed from the shards (shards, races, samples,
          car_hours, bytes).

        Raises:
          JaxraceError: naming the shard (or the manifest) and what differs.
        """
        mpath = self.folder / MANIFEST_NAME
        want_config = self.manifest.get("shard_config_sha256")
        counted = []
        for i, e in enumerate(self._entries):
            path = self.shard_file(i)
            shard = self.shard(i)  # (its size, sha256, CRCs and structure checked on the way)
            header, race_stats = shard.header, shard.race_stats
            samples = int(np.count_nonzero(shard.records["active"]))
            races = int(shard.records["active"].shape[0])
            if samples != e["samples"] or races != e["races"]:
                raise JaxraceError(f"{path}: holds {races} races and {samples} samples, {mpath} lists "
                                   f"{e['races']} and {e['samples']}")
            if str(samples) != header.get("samples") or sum(st["active_samples"] for st in race_stats) != samples:
                raise JaxraceError(f"{path}: its header and race statistics do not count the {samples} samples "
                                   "its records hold")
            self._check_stats_of(i)
            if want_config is not None and header.get("config_sha256") != want_config:
                diffs = config_differences(shard_config(header), self.manifest["shard_config"], other="the manifest")
                raise JaxraceError(f"{path}: made with another configuration than {mpath} records ({diffs})")
            counted.append({"races": races, "samples": samples, "bytes": path.stat().st_size})
        totals = _totals_of(counted)
        _compare_totals(mpath, self.manifest["totals"], totals, "shards")
        return totals

    def _data(self, i: int) -> bytes:
        e = self._entries[i]
        sha = None if i in self._verified else e["sha256"]
        data = _read_bytes(self.shard_file(i), sha, e["bytes"])
        self._verified.add(i)
        return data

    def _shard_meta(self, i: int, meta=None):
        """Shard ``i``'s (header, race metadata, race stats, shared): ``meta`` as a whole read decoded it,
        or read by seeking (its chunks, not the whole file nor its sha256); kept once read."""
        if i not in self._meta:
            path = self.shard_file(i)
            if meta is None:
                with _open_shard(path) as fh:
                    size = os.fstat(fh.fileno()).st_size
                    _check_size(path, size, self._entries[i]["bytes"])
                    meta = _wrap_errors(path, _read_metadata, path, fh, size)
            header = meta[0]
            if int(header["races"]) != self._entries[i]["races"]:
                raise JaxraceError(f"{path}: holds {header['races']} races, the manifest lists "
                                   f"{self._entries[i]['races']}")
            self._meta[i] = meta
        return self._meta[i]

    def shard(self, i: int) -> Shard:
        """Decoded shard ``i`` (cached: the arrays are shared, do not modify them)."""
        if not 0 <= i < self.num_shards:
            raise JaxraceError(f"shard {i} out of range: {self.folder} has {self.num_shards} shards")
        if self._cache is not None and self._cache[0] == i:
            return self._cache[1]
        self._cache = None  # drop the old shard before decoding the new one
        path = self.shard_file(i)
        got = _wrap_errors(path, _read_all, path, self._data(i))
        header, race_meta, race_stats, shared = self._shard_meta(i, (got.header, *got.meta))
        shard = Shard(got.records, race_meta, race_stats, shared, header)
        self._cache = (i, shard)
        return shard

    def iter_shards(self) -> Iterator[Shard]:
        """Decoded shards in order, one at a time."""
        for i in range(self.num_shards):
            yield self.shard(i)

    def race(self, k: int) -> dict[str, Any]:
        """Race ``k``: field name -> array (T, C, *shape) (copies), plus ``"meta"``."""
        i, j = self.locate(k)
        shard = self.shard(i)
        out: dict[str, Any] = {name: a[j].copy() for name, a in shard.records.items()}
        out["meta"] = copy.deepcopy(shard.race_meta[j])
        return out

    def race_meta(self, k: int) -> dict:
        """Metadata of race ``k`` without decoding its records."""
        i, j = self.locate(k)
        return copy.deepcopy(self._shard_meta(i)[1][j])

    def track(self, race: int = 0) -> dict[str, Any]:
        """Shared metadata (track geometry arrays and scalars) of the shard holding ``race``."""
        shared = self._shard_meta(self.locate(race)[0])[3]
        return {k: (v.copy() if isinstance(v, np.ndarray) else copy.deepcopy(v)) for k, v in shared.items()}

    def summary(self) -> dict[str, Any]:
        """Totals over the dataset (reads every shard's metadata, not its records nor its sha256).

        Returns:
          dict: car_hours, samples, races, shards, bytes (on disk, shards),
          cars_per_race {active cars: races}, tracks {name: races},
          starts {kind: races} (``fresh`` rolling starts, ``continued``
          episodes of a race under way; races without a ``start`` in their
          metadata are fresh), total_laps (completed by active cars),
          contact_samples, wall_samples, interactions {track:
          :func:`jaxrace.data.interactions.rates` of its races, with their
          races, car_hours and laps}, metrics {key: sum} over every numeric
          value in the race metadata (nested keys joined with '.', keys with
          'seed' left out).

        A shard written before its races' interactions were counted when
        writing (format versions 1 and 2) is decoded and counted here.
        """
        cars = collections.Counter()
        tracks = collections.Counter()
        starts = collections.Counter()
        metrics: dict[str, float] = collections.defaultdict(float)
        per_track: dict[str, collections.Counter] = collections.defaultdict(collections.Counter)
        laps = contacts = walls = 0
        for i in range(self.num_shards):
            _, race_meta, race_stats, shared = self._shard_meta(i)
            default_track = shared.get("name", shared.get("track", "unknown"))
            if not all(key in stats for stats in race_stats for key in interactions.COUNT_KEYS):
                race_stats = self.recount(i)
            for meta, stats in zip(race_meta, race_stats):
                cars[stats["active_cars"]] += 1
                laps += stats["laps"]
                contacts += stats["contact_samples"]
                walls += stats["wall_samples"]
                track = str(meta.get("track", default_track))
                tracks[track] += 1
                start = meta.get("start")
                starts[str(start.get("kind")) if isinstance(start, dict) else "fresh"] += 1
                per_track[track].update({"races": 1, "samples": stats["active_samples"], "laps": stats["laps"],
                                         **{key: stats[key] for key in interactions.COUNT_KEYS}})
                for key, value in _numeric_leaves(meta):
                    metrics[key] += value
        inter = {}
        for track, sums in sorted(per_track.items()):
            inter[track] = {"races": sums["races"], "car_hours": sums["samples"] / F.SAMPLES_PER_CAR_HOUR,
                            "laps": sums["laps"],
                            **interactions.rates(sums, samples=sums["samples"], laps=sums["laps"],
                                                 sample_rate_hz=F.SAMPLE_RATE_HZ)}
        totals = self.manifest["totals"]
        return {
            "car_hours": totals["car_hours"],
            "samples": totals["samples"],
            "races": self.num_races,
            "shards": self.num_shards,
            "bytes": totals["bytes"],
            "cars_per_race": dict(sorted(cars.items())),
            "tracks": dict(sorted(tracks.items())),
            "starts": dict(sorted(starts.items())),
            "total_laps": laps,
            "contact_samples": contacts,
            "wall_samples": walls,
            "interactions": inter,
            "metrics": dict(sorted(metrics.items())),
        }

    def start_ids(self) -> np.ndarray:
        """(races,) int64: the global id of the race each race's start began with (its own for a fresh start).

        From each race's ``meta["start"]["from"]`` (``"<shard>/<race>"``, a
        race of the same shard); a race without it is a start of its own.
        Reads metadata only.
        """
        out = np.arange(self.num_races, dtype=np.int64)
        for i in range(self.num_shards):
            first = int(self._first_race[i])
            for j, meta in enumerate(self._shard_meta(i)[1]):
                start = meta.get("start")
                origin = start.get("from") if isinstance(start, dict) else None
                if isinstance(origin, str) and "/" in origin:
                    k = origin.rsplit("/", 1)[1]
                    if not k.isdigit() or int(k) > j:
                        raise JaxraceError(f"{self.shard_file(i)}: race {j} continues race {origin!r}, which "
                                           "is not an earlier race of its shard")
                    out[first + j] = first + int(k)
        return out

    def recount(self, i: int) -> list[dict]:
        """Shard ``i``'s race stats counted again from its records (what the writer stores).

        Decodes the shard (checking its sha256 once). ``inspect --verify``
        compares the result with the stats stored in the shard
        (:meth:`check_stats`).
        """
        shard = self.shard(i)
        dt = float(shard.header.get("dt", 1.0 / F.SAMPLE_RATE_HZ))
        out = []
        for j, meta in enumerate(shard.race_meta):
            # Every slot: those beyond the race's stored ones are inactive and count nothing.
            out.append(_race_stats({name: a[j] for name, a in shard.records.items()}, meta, shard.shared, dt))
        return out

    def check_stats(self) -> int:
        """Counts every shard's races again from their records and compares with the stored stats.

        Returns the number of races checked. Raises JaxraceError naming the
        shard file, the race and the counts that differ. Shards that hold no
        interaction counts (format versions 1 and 2) are compared on what
        they hold.
        """
        return sum(self._check_stats_of(i) for i in range(self.num_shards))

    def _check_stats_of(self, i: int) -> int:
        """:meth:`check_stats` of shard ``i``; returns its number of races."""
        stored = self._shard_meta(i)[2]
        for j, (want, got) in enumerate(zip(stored, self.recount(i))):
            bad = {k: (want[k], got[k]) for k in want if k in got and want[k] != got[k]}
            if bad:
                raise JaxraceError(f"{self.shard_file(i)}: race {j}: stored stats differ from its records "
                                   f"({', '.join(f'{k} {a} stored, {b} counted' for k, (a, b) in bad.items())})")
        return len(stored)


def _splitmix64(x: np.ndarray) -> np.ndarray:
    x = (x + np.uint64(0x9E3779B97F4A7C15)).astype(np.uint64)
    x = (x ^ (x >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    x = (x ^ (x >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    return x ^ (x >> np.uint64(31))


def split(ds: Dataset | int, val_fraction: float = 0.2, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Train/validation split by whole simulated races, deterministic in (race id, seed).

    The races that continue one start (:meth:`Dataset.start_ids`) are one
    simulated race cut into episodes, the end of one the beginning of the
    next: they go to the same side, so no validation race is the
    continuation of a training race. Each race gets the hash of (seed, id of
    the race its start began with); the races with the smallest hashes are
    validation, whole starts at a time, until they are at least
    round(val_fraction * n). A race's rank does not depend on how the dataset
    was read, and growing the dataset moves few races. Where every race is
    its own start (``ds`` a number, or datasets without continued races)
    this is exactly the round(val_fraction * n) races with the smallest
    hashes of their own ids.

    Args:
      ds: a Dataset, or the number of races.
      val_fraction: share of races for validation, in [0, 1].
      seed: split seed.

    Returns:
      (train_race_ids, val_race_ids), sorted int64 arrays.
    """
    if not 0.0 <= val_fraction <= 1.0:
        raise JaxraceError(f"val_fraction must be in [0, 1], got {val_fraction}")
    n = len(ds) if isinstance(ds, Dataset) else int(ds)
    ids = np.arange(n, dtype=np.uint64)
    starts = ds.start_ids().astype(np.uint64) if isinstance(ds, Dataset) else ids
    with np.errstate(over="ignore"):
        key = _splitmix64(np.array([seed & 0xFFFFFFFFFFFFFFFF], dtype=np.uint64))
        h = _splitmix64(starts ^ key)
    order = np.argsort(h, kind="stable")  # (races of one start share a hash: adjacent, in id order)
    num_val = int(round(val_fraction * n))
    if 0 < num_val < n:  # the whole start of the last validation race
        num_val = int(np.searchsorted(h[order], h[order[num_val - 1]], side="right"))
    return np.sort(order[num_val:]).astype(np.int64), np.sort(order[:num_val]).astype(np.int64)

"""Datasets: MCAP shards and a manifest, the generator, and readers."""

from jaxrace.data.format import CAR_FIELDS, FORMAT_VERSION, READABLE_VERSIONS, SAMPLES_PER_CAR_HOUR, FieldSpec
from jaxrace.data.store import (
    Dataset,
    Shard,
    ShardInfo,
    complete_shards,
    load_manifest,
    read_shard,
    shard_info,
    shard_path,
    split,
    write_manifest,
    write_races,
    write_shard,
)

__all__ = ["CAR_FIELDS", "FORMAT_VERSION", "READABLE_VERSIONS", "SAMPLES_PER_CAR_HOUR", "Dataset", "FieldSpec",
           "Shard", "ShardInfo", "complete_shards", "load_manifest", "read_shard", "shard_info", "shard_path",
           "split", "write_manifest", "write_races", "write_shard"]

"""Multi-host generation: two ``jax.distributed`` processes on loopback, each writing its own shards.

Shard k is made by process k % process_count, and process 0 writes the
manifest after a barrier; the folder must then equal what one process makes
with the same configuration: the same shard files, byte for byte, and a
manifest listing every shard.
"""

from __future__ import annotations

import hashlib
import json
import os
import pathlib
import socket
import subprocess
import sys

import pytest

from jaxrace.data import Dataset
from jaxrace.data.generate import GenerateConfig, generate

# Two small shards, one per process (the shapes of tests/test_generate.py, so
# the persistent compilation cache serves both).
CONFIG = GenerateConfig(hours=0.02, races_per_shard=6, episode_steps=150, episodes_per_start=3, seed=5)

WORKER = """
import json, sys
import jax
jax.config.update("jax_platforms", "cpu")
from jaxrace._cache import enable_compilation_cache
enable_compilation_cache()
# Generous heartbeat and shutdown timeouts: on a loaded 2-core machine one
# worker can starve long enough (compiling) for the defaults to declare it dead.
jax.distributed.initialize(coordinator_address=sys.argv[1], num_processes=2, process_id=int(sys.argv[2]),
                           initialization_timeout=300, heartbeat_timeout_seconds=600,
                           shutdown_timeout_seconds=600)
from jaxrace.data.generate import GenerateConfig, generate
config = GenerateConfig(**json.loads(sys.argv[4]))
manifest = generate(sys.argv[3], config, progress=False)
print(json.dumps({"process": jax.process_index(), "count": jax.process_count(),
                  "manifest": manifest is not None}))
jax.distributed.shutdown()
"""


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _digests(folder):
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(pathlib.Path(folder).glob("*.mcap"))}


def _config_json():
    import dataclasses

    return json.dumps(dataclasses.asdict(CONFIG))


@pytest.fixture(scope="module")
def two_process_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("two_hosts")
    address = f"127.0.0.1:{_free_port()}"
    env = dict(os.environ, PYTHONUNBUFFERED="1", JAX_PLATFORMS="cpu")
    env.pop("XLA_FLAGS", None)
    procs = [subprocess.Popen([sys.executable, "-c", WORKER, address, str(k), str(out), _config_json()], env=env,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for k in range(2)]
    results = []
    try:
        for p in procs:
            stdout, stderr = p.communicate(timeout=600)
            assert p.returncode == 0, stderr[-3000:]
            results.append(json.loads(stdout.strip().splitlines()[-1]))
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
    return out, results


def test_each_process_writes_its_shards_and_process_0_the_manifest(two_process_run):
    out, results = two_process_run
    assert CONFIG.num_shards() == 2
    assert sorted(r["process"] for r in results) == [0, 1]
    assert all(r["count"] == 2 for r in results)
    # Only process 0 returns (and writes) the manifest.
    assert {r["process"]: r["manifest"] for r in results} == {0: True, 1: False}
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["extra"]["processes"] == 2
    listed = [s["file"] for s in manifest["shards"]]
    assert sorted(listed) == ["shard-00000.mcap", "shard-00001.mcap"]
    assert sorted(_digests(out)) == sorted(listed)
    assert not list(out.glob("*.tmp"))
    ds = Dataset(out, verify=True)  # checksums and sample counts in the manifest hold
    assert ds.num_shards == 2


def test_two_processes_make_the_same_dataset_as_one(two_process_run, tmp_path):
    out, _ = two_process_run
    single = tmp_path / "one"
    manifest = generate(single, CONFIG, progress=False)
    assert _digests(single) == _digests(out)
    two = json.loads((out / "manifest.json").read_text())
    assert two["totals"] == manifest["totals"]
    assert [s["sha256"] for s in two["shards"]] == [s["sha256"] for s in manifest["shards"]]

"""Several hosts: two ``jax.distributed`` processes on loopback generate a dataset, then train on it.

Generation: shard k is made by process k % process_count, and process 0
writes the manifest after a barrier; the folder must then equal what one
process makes with the same configuration: the same shard files, byte for
byte, and a manifest listing every shard.

Training: the two processes train a tiny TPP on that dataset, data parallel
over their two devices (one each), every process computing only its rows
of each batch (motion dropout on) and process 0 writing the run folder; the
loss curve must be that of one process training on one device at the same
global batch (up to the order of float additions).
"""

from __future__ import annotations

import hashlib
import json
import os
import pathlib
import socket
import subprocess
import sys

import numpy as np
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


TRAIN_WORKER = """
import json, sys
import jax
jax.config.update("jax_platforms", "cpu")
from jaxrace._cache import enable_compilation_cache
enable_compilation_cache()
jax.distributed.initialize(coordinator_address=sys.argv[1], num_processes=2, process_id=int(sys.argv[2]),
                           initialization_timeout=300, heartbeat_timeout_seconds=600,
                           shutdown_timeout_seconds=600)
import numpy as np
from jaxrace.data.loader import Loader
from jaxrace.data.parallel import batch_mesh
from jaxrace.data.store import Dataset, split
from jaxrace.learn.tpp import config_from_dict, train
cfg = config_from_dict(json.loads(sys.argv[5]))
# This process's rows of the first training batches, from the loader train() builds.
ds = Dataset(sys.argv[3])
loader = Loader(ds, split(ds, cfg.val_fraction, cfg.split_seed)[0], cfg.features, batch_size=cfg.batch_size,
                seed=cfg.seed, kind="tpp", dropout=True, mesh=batch_mesh())
rows = {}
for k, b in zip(range(2), loader.epoch(0)):
    for path, x in jax.tree_util.tree_leaves_with_path(b.tpp):
        rows[f"{k}{jax.tree_util.keystr(path)}"] = np.asarray(x.addressable_data(0))
np.savez(f"{sys.argv[4]}/rows-{jax.process_index()}.npz", **rows)
result = train(sys.argv[3], sys.argv[4], cfg, progress=False)
print(json.dumps({"process": jax.process_index(), "step": result.fit.step,
                  "losses": [r["loss"] for r in result.fit.history if r["split"] == "train"]}))
jax.distributed.shutdown()
"""


def _tpp_config():
    """A tiny TPP, 4 steps of 8 samples (the sizes of tests/test_tpp.py's model)."""
    from jaxrace.data.features import FeatureConfig
    from jaxrace.learn.tpp import TPPConfig
    from jaxrace.learn.trainer import OptimConfig
    from jaxrace.models.mobilenet import MobileNetConfig
    from jaxrace.models.naf import NAFConfig
    from jaxrace.models.tpp import PlanConfig, TPPModelConfig

    model = TPPModelConfig(encoder=MobileNetConfig(width=0.25, num_blocks=3, head_channels=32, out_features=16,
                                                   divisor=4),
                           flow=NAFConfig(num_layers=2, hidden=32, num_units=4, init_scale=0.3),
                           plan=PlanConfig(num_starts=2, steps=5))
    features = FeatureConfig(past_s=0.1, ahead_m=20.0, ahead_step_m=2.0, horizons_s=(0.3, 0.5), motion_dropout=0.5)
    return TPPConfig(features=features, model=model, optim=OptimConfig(lr=3e-3, warmup_steps=1), steps=4,
                     batch_size=8, log_every=1, steps_per_call=2, eval_every=4, val_batches=1, eval_batch_size=8,
                     eval_batches=1, standardization_batches=2)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _digests(folder):
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(pathlib.Path(folder).glob("*.mcap"))}


def _config_json():
    import dataclasses

    return json.dumps(dataclasses.asdict(CONFIG))


def _two_processes(program, *args):
    """Runs ``program`` as processes 0 and 1 of a loopback job; the last stdout line of each, as JSON."""
    address = f"127.0.0.1:{_free_port()}"
    env = dict(os.environ, PYTHONUNBUFFERED="1", JAX_PLATFORMS="cpu")
    env.pop("XLA_FLAGS", None)
    procs = [subprocess.Popen([sys.executable, "-c", program, address, str(k), *map(str, args)], env=env,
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
    return results


@pytest.fixture(scope="module")
def two_process_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("two_hosts")
    return out, _two_processes(WORKER, out, _config_json())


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


@pytest.fixture(scope="module")
def two_process_training(two_process_run, tmp_path_factory):
    import dataclasses

    data, _ = two_process_run
    run = tmp_path_factory.mktemp("two_hosts_tpp")
    return data, run, _two_processes(TRAIN_WORKER, data, run, json.dumps(dataclasses.asdict(_tpp_config())))


def test_each_process_computes_its_rows_of_the_batches_of_one(two_process_training):
    import jax

    from jaxrace.data.loader import Loader
    from jaxrace.data.store import split

    data, run, _ = two_process_training
    cfg = _tpp_config()
    ds = Dataset(data)
    loader = Loader(ds, split(ds, cfg.val_fraction, cfg.split_seed)[0], cfg.features, batch_size=cfg.batch_size,
                    seed=cfg.seed, kind="tpp", dropout=True)
    with np.load(run / "rows-0.npz") as z0, np.load(run / "rows-1.npz") as z1:
        for k, b in zip(range(2), loader.epoch(0)):
            for path, x in jax.tree_util.tree_leaves_with_path(b.tpp):
                key = f"{k}{jax.tree_util.keystr(path)}"  # process 0 the first half of the rows, 1 the second
                np.testing.assert_array_equal(np.concatenate([z0[key], z1[key]]), np.asarray(x), err_msg=key)
        assert 0 < float(np.sum(z0["0.past_dropped"]) + np.sum(z1["0.past_dropped"])) < cfg.batch_size


def test_two_processes_train_the_loss_curve_of_one(two_process_training, tmp_path):
    import jax

    from jaxrace.learn.tpp import load_model, train
    from jaxrace.learn.trainer import read_metrics
    from jaxrace.models.checkpoint import Checkpointer

    data, run, results = two_process_training
    assert jax.process_count() == 1 and jax.device_count() == 1  # (the one-process run below)
    one = train(str(data), str(tmp_path / "one"), _tpp_config(), progress=False)
    curve = [r["loss"] for r in one.fit.history if r["split"] == "train"]
    assert len(curve) == 4 and one.fit.step == 4
    # The same batches and initial weights: the first loss agrees to float rounding. The losses after it
    # carry the updates, whose gradient means the two processes reduce in another order; Adam's first steps
    # move each weight by about lr whatever its gradient's size, so that order shows at the 1e-3 level.
    loose = dict(rtol=5e-3)
    by_process = {r["process"]: r for r in results}
    assert sorted(by_process) == [0, 1]
    for r in by_process.values():  # every process logs the same (global) losses
        assert r["step"] == 4
        np.testing.assert_allclose(r["losses"][0], curve[0], rtol=1e-5)
        np.testing.assert_allclose(r["losses"], curve, **loose)
    assert by_process[0]["losses"] == by_process[1]["losses"]
    # process 0 alone wrote the run folder: one set of metrics lines, the checkpoints and the model
    train_lines = [r for r in read_metrics(str(run)) if r["split"] == "train"]
    assert [r["step"] for r in train_lines] == [1, 2, 3, 4] and {r["devices"] for r in train_lines} == {2}
    np.testing.assert_allclose([r["loss"] for r in train_lines], curve, **loose)
    assert Checkpointer(str(run / "checkpoints")).latest_step() == 4
    _, cfg = load_model(str(run))
    assert cfg == _tpp_config()

"""The documentation's code runs: the dataset format's reader sketch decodes a shard as jaxrace does.

``docs/datasets.md`` is a specification a third party can write a reader
from; its minimal reader (the Python block that defines ``read_shard``)
uses only the ``mcap`` package, its protobuf decoder (``mcap-protobuf-support``)
and NumPy. Run on a shard that
:func:`jaxrace.data.store.write_shard` wrote, with races that store fewer
slots than the shard has (format version 2), it must give the same arrays,
dtypes and fills as :func:`jaxrace.data.store.read_shard`.
"""

from __future__ import annotations

import pathlib
import re

import numpy as np

from jaxrace.data import format as F
from jaxrace.data import store as S

DOCS = pathlib.Path(__file__).resolve().parents[1] / "docs"


def python_blocks(path: pathlib.Path) -> list[str]:
    return re.findall(r"```python\n(.*?)```", path.read_text(encoding="utf-8"), flags=re.S)


def _records(num_races=3, num_steps=3100, num_cars=5, seed=0):
    """Records in their storage dtypes; race k has k + 2 cars, the later slots hold the fills.

    3100 steps of 5 slots are more than one message holds (about 1 MiB), so each
    race is split into blocks and the reader must place them by ``step_start``.
    """
    rng = np.random.default_rng(seed)
    out = {}
    for name, f in F.CAR_FIELDS.items():
        shape = (num_races, num_steps, num_cars) + f.shape
        if f.np_dtype.kind == "f":
            out[name] = (rng.standard_normal(shape) * 100.0).astype(f.np_dtype)
        else:
            out[name] = rng.integers(0, 100, size=shape).astype(f.np_dtype)
    out["contact"] = rng.integers(-1, num_cars, out["contact"].shape).astype(np.int8)
    out["active"] = np.ones_like(out["active"])
    for k in range(num_races):
        contact = out["contact"][k]
        contact[contact >= k + 2] = -1  # (a partner is a car of the race)
        for name, f in F.CAR_FIELDS.items():
            out[name][k, :, k + 2:] = f.fill
    return out


def test_the_dataset_specs_reader_reads_a_shard_as_jaxrace_does(tmp_path):
    block = next(b for b in python_blocks(DOCS / "datasets.md") if "def read_shard" in b)
    namespace: dict = {}
    exec(compile(block, "docs/datasets.md", "exec"), namespace)
    records = _records()
    path = S.shard_path(tmp_path, 0)
    S.write_shard(path, records, [{"race": k} for k in range(3)], {"name": "test", "xy": np.zeros((8, 2), np.float32)})
    ours = namespace["read_shard"](str(path))
    theirs = S.read_shard(path).records
    assert sorted(ours) == sorted(F.CAR_FIELDS)
    for name, spec in F.CAR_FIELDS.items():
        assert ours[name].dtype == spec.np_dtype and ours[name].shape == theirs[name].shape, name
        np.testing.assert_array_equal(ours[name], theirs[name], err_msg=name)
        np.testing.assert_array_equal(ours[name], records[name], err_msg=name)
    # the races were stored with 2, 3 and 4 of the 5 slots, in two blocks each; the rest read as the fills
    assert int(S.read_shard(path).header["steps_per_message"]) < 3100
    assert (ours["contact"][0, :, 2:] == -1).all() and (ours["x"][1, :, 3:] == 0).all()

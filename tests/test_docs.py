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
from shard_records import synthetic_records

DOCS = pathlib.Path(__file__).resolve().parents[1] / "docs"


def python_blocks(path: pathlib.Path) -> list[str]:
    return re.findall(r"```python\n(.*?)```", path.read_text(encoding="utf-8"), flags=re.S)


def test_the_dataset_specs_reader_reads_a_shard_as_jaxrace_does(tmp_path):
    block = next(b for b in python_blocks(DOCS / "datasets.md") if "def read_shard" in b)
    namespace: dict = {}
    exec(compile(block, "docs/datasets.md", "exec"), namespace)
    records = synthetic_records()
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

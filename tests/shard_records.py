"""Synthetic dataset records shared by the tests of the shard format (tests/test_docs.py, tests/test_interop.py)."""

from __future__ import annotations

import numpy as np

from jaxrace.data import format as F


def synthetic_records(num_races=3, num_steps=3100, num_cars=5, seed=0):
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

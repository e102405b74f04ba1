"""Parameter folders: round trip, and the mismatch messages that name the leaf."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxrace.errors import JaxraceError
from jaxrace.models import checkpoint as C


def test_params_round_trip_and_mismatch(tmp_path):
    p = {"w": jnp.arange(6.0).reshape(3, 2), "inner": {"b": jnp.ones(4, jnp.int32)}}
    C.save_params(str(tmp_path / "w"), p)
    q = C.load_params(str(tmp_path / "w"), jax.tree.map(jnp.zeros_like, p))
    np.testing.assert_array_equal(np.asarray(q["w"]), np.asarray(p["w"]))
    assert q["inner"]["b"].dtype == jnp.int32
    with pytest.raises(JaxraceError, match="no such checkpoint folder"):
        C.load_params(str(tmp_path / "missing"), p)
    with pytest.raises(JaxraceError, match=r"does not match the model \(w: stored \(3, 2\) float32, "
                                           r"the model has \(5, 5\) float32\)"):
        C.load_params(str(tmp_path / "w"), {"w": jnp.zeros((5, 5)), "inner": {"b": jnp.ones(4, jnp.int32)}})
    with pytest.raises(JaxraceError, match=r"does not match the model \(inner/b: .*int32.*float32"):
        C.load_params(str(tmp_path / "w"), {"w": p["w"], "inner": {"b": jnp.ones(4)}})
    with pytest.raises(JaxraceError, match=r"model leaves \['v'\] not stored"):
        C.load_params(str(tmp_path / "w"), {**p, "v": jnp.ones(2)})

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


# ---------------------------------------------------------------------------
# Integrity: checksums of every file, the configuration, finite values.


def _flip(path, count=64):
    """Inverts ``count`` bytes in the middle of a file (all of them for a smaller file)."""
    data = bytearray(path.read_bytes())
    start = max(0, len(data) // 2 - count // 2)
    for k in range(start, min(len(data), start + count)):
        data[k] ^= 0xFF
    path.write_bytes(bytes(data))


def _weight_files(folder):
    return sorted(p for p in folder.rglob("*") if p.is_file() and p.name != C.CHECKSUMS_FILE)


PARAMS = {"w": jnp.arange(600.0).reshape(30, 20), "inner": {"b": jnp.ones(40)}}


def test_a_damaged_file_is_named_whichever_it_is(tmp_path):
    """64 bytes flipped in each file of the folder in turn: every one is caught, by name, before restoring."""
    folder = tmp_path / "w"
    C.save_params(str(folder), PARAMS, config={"widths": [30, 20]})
    files = _weight_files(folder)
    assert len(files) >= 4 and (folder / C.CHECKSUMS_FILE).is_file()
    for path in files:
        good = path.read_bytes()
        _flip(path)
        with pytest.raises(JaxraceError, match=f"{path}: sha256 checksum mismatch"):
            C.load_params(str(folder), PARAMS)
        path.write_bytes(good[: len(good) // 2])
        with pytest.raises(JaxraceError, match=f"{path}: {len(good) // 2} bytes, {len(good)} when"):
            C.load_params(str(folder), PARAMS)
        path.unlink()
        with pytest.raises(JaxraceError, match=f"{path}: missing from the checkpoint"):
            C.load_params(str(folder), PARAMS)
        path.write_bytes(good)
    got = C.load_params(str(folder), PARAMS, config={"widths": [30, 20]})  # all restored: loads again
    np.testing.assert_array_equal(np.asarray(got["w"]), np.asarray(PARAMS["w"]))


def test_the_configuration_recorded_with_the_weights_is_compared(tmp_path):
    folder = str(tmp_path / "w")
    C.save_params(folder, PARAMS, config={"hidden": (30, 20), "activation": "tanh"})
    C.load_params(folder, PARAMS, config={"activation": "tanh", "hidden": [30, 20]})  # the same, as JSON
    with pytest.raises(JaxraceError, match=r"model.json: not the configuration the weights in .* were saved with "
                                           r"\(activation tanh in the checkpoint, relu in model.json\)"):
        C.load_params(folder, PARAMS, config={"hidden": [30, 20], "activation": "relu"},
                      config_file=str(tmp_path / "model.json"))


def test_an_empty_or_foreign_folder_is_refused(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(JaxraceError, match="empty checkpoint folder"):
        C.load_params(str(tmp_path / "empty"), PARAMS)
    folder = tmp_path / "w"
    C.save_params(str(folder), PARAMS)
    (folder / C.CHECKSUMS_FILE).write_text('{"format": "something else"}')
    with pytest.raises(JaxraceError, match="not a jaxrace checkpoint checksum file"):
        C.load_params(str(folder), PARAMS)


def test_non_finite_weights_are_refused_even_without_checksums(tmp_path):
    """A checkpoint saved before checksums existed loads with a warning; NaN weights never load."""
    folder = tmp_path / "old"
    C.save_params(str(folder), PARAMS)
    (folder / C.CHECKSUMS_FILE).unlink()
    with pytest.warns(UserWarning, match="checkpoint without checksums .* loaded unverified"):
        got = C.load_params(str(folder), PARAMS)
    np.testing.assert_array_equal(np.asarray(got["inner"]["b"]), 1.0)
    bad = {"w": PARAMS["w"].at[3, 4].set(jnp.nan).at[5, 5].set(jnp.inf), "inner": PARAMS["inner"]}
    C.save_params(str(tmp_path / "nan"), bad)
    with pytest.raises(JaxraceError, match=r"nan: 2 non-finite values in 1 arrays \(\['w'\]\); the checkpoint is "
                                           r"damaged"):
        C.load_params(str(tmp_path / "nan"), PARAMS)


def test_step_checkpoints_of_a_run_are_checked_on_restore(tmp_path):
    ckpt = C.Checkpointer(str(tmp_path / "checkpoints"), config={"run": 1})
    ckpt.save(3, PARAMS)
    np.testing.assert_array_equal(np.asarray(ckpt.restore(3, PARAMS)["w"]), np.asarray(PARAMS["w"]))
    target = max(_weight_files(tmp_path / "checkpoints" / "3"), key=lambda p: p.stat().st_size)
    _flip(target)
    with pytest.raises(JaxraceError, match=f"{target}: sha256 checksum mismatch"):
        ckpt.restore(3, PARAMS)
    ckpt.close()


def test_malformed_model_files_are_named(tmp_path):
    """model.json, policy.json and planner.json: not JSON, the wrong shape, wrong types, edited after saving."""
    from jaxrace.models import rcp as M
    from jaxrace.models.registry import PLANNER_FILE, load_planner
    from jaxrace.policies.rcp import POLICY_FILE, Policy, load_policy, save_policy

    folder = tmp_path / "policy"
    save_policy(str(folder), Policy(model=M.make_rcp_model(M.RCPModelConfig(hidden=(4,)))))
    assert load_policy(str(folder)).model is not None
    model_json = folder / M.MODEL_FILE
    good = model_json.read_text()
    for text, words in (("{not json", "not valid JSON"), ("[1, 2]", "expected a JSON object, got list"),
                        ('{"hidden": "abc", "activation": "tanh"}', "'hidden' must be a list"),
                        ('{"hidden": [4], "activation": "swish"}', "RCPModelConfig.activation must be one of"),
                        ('{"hidden": [4], "activation": "gelu", "zero_init_output": true}',
                         "not the configuration the weights")):
        model_json.write_text(text)
        with pytest.raises(JaxraceError, match=f"{model_json}: .*{words}"):
            load_policy(str(folder))
    model_json.write_text(good)
    policy_json = folder / POLICY_FILE
    for text, words in (("", "not valid JSON"), ('{"model": "yes", "qr": false}', "'model' must be true or false"),
                        ('{"model": false, "qr": true, "qr_shape": "S"}', "'qr_shape' must be three positive")):
        policy_json.write_text(text)
        with pytest.raises(JaxraceError, match=f"{policy_json}: {words}"):
            load_policy(str(folder))
    planner = tmp_path / "planner"
    planner.mkdir()
    for text, words in (("{", "not valid JSON"), ('{"name": "bc"}', "lacks 'features', 'config'"),
                        ('{"name": 7, "features": {}, "config": {}}', "'name' must be a planner name"),
                        ('{"name": "nobody", "features": {}, "config": {}}', "unknown planner"),
                        ('{"name": "bc", "features": {"horizons_s": "x"}, "config": {}}',
                         "FeatureConfig.horizons_s must be a number")):
        (planner / PLANNER_FILE).write_text(text)
        with pytest.raises(JaxraceError, match=f"{planner / PLANNER_FILE}: {words}"):
            load_planner(str(planner))

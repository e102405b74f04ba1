"""The checkpoints shipped in the package: small, pickle-free, described by their recipe, and driving lvms."""

import functools
import json
import os

import jax
import jax.random as jr
import numpy as np
import pytest

from jaxrace import pretrained
from jaxrace.control.forward import forward_driver
from jaxrace.drivers.registry import make_driver
from jaxrace.models.registry import PLANNER_FILE
from jaxrace.race.grid import race_params, rolling_grid
from jaxrace.race.rollout import rollout
from jaxrace.race.tracks import race_track
from jaxrace.vehicle.params import av21

PICKLE_MAGIC = tuple(bytes([0x80, p]) for p in range(2, 6))  # protocols 2-5 start with PROTO <n>


def _files(folder):
    return [os.path.join(d, f) for d, _, fs in os.walk(folder) for f in fs]


def test_lvms_is_shipped_small_and_without_pickles():
    assert "lvms" in pretrained.tracks()
    files = _files(os.path.join(pretrained.ROOT, "lvms"))
    assert sum(os.path.getsize(f) for f in files) <= 20 * 2**20
    for path in files:
        assert not path.endswith((".pkl", ".pickle", ".npy")), path
        with open(path, "rb") as f:
            assert not f.read(2).startswith(PICKLE_MAGIC), f"{path} is a pickle"


def test_the_recipe_describes_the_shipped_models():
    recipe = pretrained.recipe("lvms")
    assert recipe["command"].startswith("python train/pretrained.py")
    assert recipe["track"] == "lvms"
    assert recipe["tpp"]["dataset"]["car_hours"] >= 10.0  # the floor
    assert recipe["tpp"]["run"]["step"] == recipe["tpp"]["config"]["steps"]  # trained to its last step
    with open(os.path.join(pretrained.folder("lvms", "tpp"), PLANNER_FILE)) as f:
        shipped = json.load(f)
    assert shipped["name"] == "tpp"
    assert json.loads(json.dumps(recipe["tpp"]["config"]["model"])) == shipped["config"]  # the config it was trained with
    assert all(v > 0 for v in recipe["seconds"].values())


@pytest.fixture(scope="module")
def drives():
    """Eight seconds of a solo car from a 60 m/s rolling start: the default learned driver and the forward controller."""
    track = race_track("lvms")
    params = race_params(track, av21(), 1)
    state = rolling_grid(params, 1, 1, 60.0)
    rec = lambda r: (r.s, r.ey, r.vx)  # noqa: E731
    run = jax.jit(functools.partial(rollout, num_steps=800, record=rec), static_argnames=("driver",))
    out = {}
    for name, drv in (("learned", make_driver("learned", track)), ("forward", forward_driver(track))):
        carry, r = run(params, state, drv, drv.init(None, params, state), jr.PRNGKey(0))
        out[name] = (carry, tuple(np.asarray(x[:, 0]) for x in r))
    return track, out


def test_the_default_learned_driver_drives_lvms_with_the_shipped_models(drives):
    track, out = drives
    carry, (s, ey, vx) = out["learned"]
    _, (s_f, _, _) = out["forward"]
    assert int(carry.driver.num_plans[0]) == 80  # 10 Hz planning
    assert np.all(np.isfinite(s)) and np.all(np.isfinite(ey))
    i = np.round(s / float(track.ds)).astype(int) % len(track.w_left)  # the nearest track point
    w_left, w_right = np.asarray(track.w_left)[i], np.asarray(track.w_right)[i]
    assert np.all(ey < w_left) and np.all(ey > -w_right)  # on the track throughout
    assert np.min(vx) > 40.0  # no spin, no stop
    assert s[-1] - s[0] > 0.9 * (s_f[-1] - s_f[0])  # at racing pace: within 10 % of the forward controller


def test_the_recipe_refuses_too_little_data_before_any_work(tmp_path):
    import importlib.util
    import pathlib

    from jaxrace.errors import JaxraceError
    from jaxrace.eval.rcp_eval import prepare_policies

    path = pathlib.Path(__file__).resolve().parents[1] / "train" / "pretrained.py"
    spec = importlib.util.spec_from_file_location("train_pretrained", path)
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    with pytest.raises(JaxraceError, match="--hours must be at least 10 car-hours"):
        script.main(["--work", str(tmp_path / "w"), "--hours", "5"])
    assert not (tmp_path / "w").exists()
    with pytest.raises(JaxraceError, match="stages must be among"):
        prepare_policies("lvms", str(tmp_path / "t"), stages=("rcp_learned_qr",))

"""The shared training harness: schedule, fit, resume, checkpoints, metrics."""

from __future__ import annotations

import json
import os

import jax.numpy as jnp
import jax.random as jr
import numpy as np
import pytest

from jaxrace.errors import JaxraceError
from jaxrace.learn import trainer as T
from jaxrace.models import checkpoint as C

W_TRUE = np.array([[1.5], [-2.0], [0.5]], np.float32)


def batches(start_step, batch=32, stop_at=None):
    """Noisy linear-regression batches; batch n depends only on n."""
    n = start_step
    while True:
        if stop_at is not None and n >= stop_at:
            raise KeyboardInterrupt  # a run killed before step ``stop_at``
        rng = np.random.default_rng(n)
        x = rng.normal(size=(batch, 3)).astype(np.float32)
        y = x @ W_TRUE + 0.01 * rng.normal(size=(batch, 1)).astype(np.float32)
        yield {"x": x, "y": y}
        n += 1


def loss_fn(params, batch, key):
    # a key-dependent term: resume must reproduce the step keys too
    noise = 1e-3 * jr.normal(key, ())
    pred = batch["x"] @ params["w"] + params["b"]
    mse = jnp.mean((pred - batch["y"]) ** 2)
    return mse + 1e-6 * noise ** 2, {"mse": mse}


def init():
    return {"w": jnp.zeros((3, 1)), "b": jnp.zeros((1,))}


CFG = T.FitConfig(steps=60, seed=3, optim=T.OptimConfig(lr=0.2, warmup_steps=5), eval_every=20,
                  log_every=5, steps_per_call=5, progress=False)


def evaluate(params):
    return {"w_err": float(jnp.max(jnp.abs(params["w"] - W_TRUE)))}


def test_schedule_warms_up_then_decays():
    sched = T.learning_rate(T.OptimConfig(lr=1e-2, warmup_steps=10, end_lr_ratio=0.1), 200)
    assert float(sched(0)) == 0.0
    np.testing.assert_allclose(float(sched(10)), 1e-2, rtol=1e-6)
    np.testing.assert_allclose(float(sched(200)), 1e-3, rtol=1e-5)
    vals = [float(sched(s)) for s in range(10, 201, 10)]
    assert all(a >= b for a, b in zip(vals, vals[1:]))


def test_fit_learns_and_logs(tmp_path):
    start = init()
    res = T.fit(str(tmp_path / "run"), start, loss_fn, batches, config=CFG, eval_fn=evaluate,
                run_config={"model": "linear"})
    # the caller's initial arrays were not donated
    np.testing.assert_array_equal(np.asarray(start["w"]), 0.0)
    assert res.step == 60
    np.testing.assert_allclose(np.asarray(res.params["w"]), W_TRUE, atol=0.05)
    recs = T.read_metrics(str(tmp_path / "run"))
    train = [r for r in recs if r["split"] == "train"]
    val = [r for r in recs if r["split"] == "val"]
    assert [r["step"] for r in train] == list(range(5, 61, 5))
    assert [r["step"] for r in val] == [20, 40, 60]
    assert train[-1]["mse"] < 0.1 * train[0]["mse"]
    assert val[-1]["w_err"] < val[0]["w_err"]
    for r in train:
        assert {"loss", "mse", "lr", "grad_norm", "samples_per_s"} <= set(r)
    cfg = json.load(open(tmp_path / "run" / "config.json"))
    assert cfg["run"] == {"model": "linear"} and cfg["fit"]["steps"] == 60
    assert sorted(os.listdir(tmp_path / "run" / "checkpoints"))[-1] == "60"


def test_resume_after_kill_equals_uninterrupted(tmp_path):
    ref = T.fit(str(tmp_path / "a"), init(), loss_fn, batches, config=CFG, eval_fn=evaluate)
    with pytest.raises(KeyboardInterrupt):
        T.fit(str(tmp_path / "b"), init(), loss_fn, lambda s: batches(s, stop_at=27), config=CFG, eval_fn=evaluate)
    assert C.Checkpointer(str(tmp_path / "b" / "checkpoints")).latest_step() == 20
    res = T.fit(str(tmp_path / "b"), init(), loss_fn, batches, config=CFG, eval_fn=evaluate)
    for k in ("w", "b"):
        np.testing.assert_array_equal(np.asarray(res.params[k]), np.asarray(ref.params[k]))
    strip = lambda rs: [{k: v for k, v in r.items() if k != "samples_per_s"} for r in rs]  # noqa: E731
    assert strip(T.read_metrics(str(tmp_path / "b"))) == strip(T.read_metrics(str(tmp_path / "a")))


def test_steps_per_call_matches_single_steps(tmp_path):
    one = T.fit(str(tmp_path / "one"), init(), loss_fn, batches,
                config=T.FitConfig(**{**CFG.__dict__, "steps_per_call": 1}))
    five = T.fit(str(tmp_path / "five"), init(), loss_fn, batches, config=CFG)
    np.testing.assert_allclose(np.asarray(one.params["w"]), np.asarray(five.params["w"]), rtol=1e-5, atol=1e-6)


def test_resume_with_other_config_is_refused(tmp_path):
    T.fit(str(tmp_path / "r"), init(), loss_fn, batches, config=CFG, run_config={"hidden": 8})
    with pytest.raises(JaxraceError, match="different configuration"):
        T.fit(str(tmp_path / "r"), init(), loss_fn, batches, config=CFG, run_config={"hidden": 16})


def test_non_finite_loss_is_reported(tmp_path):
    bad = lambda p, b, k: (jnp.log(-1.0 - jnp.sum(p["w"] ** 2)), {})  # noqa: E731
    with pytest.raises(JaxraceError, match="non-finite training loss"):
        T.fit(str(tmp_path / "nan"), init(), bad, batches, config=CFG)


@pytest.mark.parametrize("kwargs, match", [
    ({"steps": 0}, "FitConfig.steps"),
    ({"steps": 10, "steps_per_call": 0}, "FitConfig.steps_per_call"),
    ({"steps": 10, "eval_every": -1}, "FitConfig.eval_every"),
])
def test_config_errors(kwargs, match):
    with pytest.raises(JaxraceError, match=match):
        T.FitConfig(**kwargs)
    with pytest.raises(JaxraceError, match="OptimConfig.lr"):
        T.OptimConfig(lr=float("nan"))


def _events(run_dir):
    """Every TensorBoard event of ``run_dir``'s event files, in file order (TFRecord framing:
    length, its CRC, an Event message, its CRC)."""
    import struct

    from tensorboardX.proto import event_pb2

    for name in sorted(os.listdir(run_dir)):
        if name.startswith("events.out.tfevents."):
            data = open(os.path.join(run_dir, name), "rb").read()
            pos = 0
            while pos < len(data):
                (n,) = struct.unpack_from("<Q", data, pos)
                yield event_pb2.Event.FromString(data[pos + 12:pos + 12 + n])
                pos += 12 + n + 4


def _purges(run_dir):
    return [e.step for e in _events(run_dir) if e.HasField("session_log") and e.session_log.status == 1]


def _scalars(run_dir):
    """{tag: {step: value}} as TensorBoard shows them: a purge (START) at step n hides the events from n on."""
    out: dict[str, dict[int, float]] = {}
    for event in _events(run_dir):
        if event.HasField("session_log") and event.session_log.status == event.session_log.START:
            for series in out.values():
                for step in [s for s in series if s >= event.step]:
                    del series[step]
        for v in event.summary.value:
            out.setdefault(v.tag, {})[event.step] = v.simple_value
    return out


def test_metrics_also_go_to_tensorboard_and_a_resume_purges_what_it_redoes(tmp_path):
    T.fit(str(tmp_path / "a"), init(), loss_fn, batches, config=CFG, eval_fn=evaluate)
    recs = T.read_metrics(str(tmp_path / "a"))
    board = _scalars(str(tmp_path / "a"))
    train = {r["step"]: r for r in recs if r["split"] == "train"}
    assert board["train/loss"] == pytest.approx({s: r["loss"] for s, r in train.items()}, rel=1e-6)
    assert board["train/mse"] == pytest.approx({s: r["mse"] for s, r in train.items()}, rel=1e-6)
    assert board["val/w_err"] == pytest.approx({r["step"]: r["w_err"] for r in recs if r["split"] == "val"},
                                               rel=1e-6)
    assert _purges(str(tmp_path / "a")) == []
    # killed after the checkpoint at 20 and resumed: step 25, logged before the kill, is purged and redone
    with pytest.raises(KeyboardInterrupt):
        T.fit(str(tmp_path / "b"), init(), loss_fn, lambda s: batches(s, stop_at=27), config=CFG, eval_fn=evaluate)
    T.fit(str(tmp_path / "b"), init(), loss_fn, batches, config=CFG, eval_fn=evaluate)
    assert _purges(str(tmp_path / "b")) == [21]
    resumed = _scalars(str(tmp_path / "b"))
    assert sorted(resumed["train/loss"]) == sorted(train)
    assert resumed["train/loss"] == pytest.approx(board["train/loss"], rel=1e-6)

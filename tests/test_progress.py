"""The progress bar (jaxrace.progress): drawn on a terminal, silent in a pipe and with --quiet."""

from __future__ import annotations

import io

import jax.numpy as jnp
import numpy as np

from jaxrace.learn import trainer as T
from jaxrace.progress import bar, wanted


class Terminal(io.StringIO):
    def isatty(self):
        return True


def _drive(stream, enabled=True):
    with bar(10, "work", enabled=enabled, unit="chunk", stream=stream) as b:
        for _ in range(5):
            b.update(2)
            b.set_postfix(loss="0.5")
    return stream.getvalue()


def test_a_terminal_gets_the_bar():
    text = _drive(Terminal())
    assert "work" in text and "10/10" in text and "loss=0.5" in text and "chunk" in text


def test_a_pipe_or_file_gets_nothing():
    assert not wanted(True, io.StringIO())
    assert _drive(io.StringIO()) == ""


def test_quiet_silences_a_terminal_too():
    assert not wanted(False, Terminal())
    assert _drive(Terminal(), enabled=False) == ""


def test_training_writes_nothing_to_a_captured_stderr(tmp_path, capfd):
    """fit with progress on, stderr not a terminal (as under CI or a pipe): no bar lines."""
    def batches(start):
        n = start
        while True:
            x = np.random.default_rng(n).normal(size=(8, 2)).astype(np.float32)
            yield {"x": x, "y": x.sum(axis=1, keepdims=True)}
            n += 1

    def loss(p, b, key):
        mse = jnp.mean((b["x"] @ p["w"] - b["y"]) ** 2)
        return mse, {}

    cfg = T.FitConfig(steps=6, log_every=3, steps_per_call=3, progress=True)
    T.fit(str(tmp_path / "run"), {"w": jnp.zeros((2, 1))}, loss, batches, config=cfg)
    assert capfd.readouterr().err == ""

"""The config field checks (bounds, types, the messages) and command-line options built from config fields."""

from __future__ import annotations

import argparse
import dataclasses
import importlib.util
import math
import pathlib

import numpy as np
import pytest

from jaxrace import config as C
from jaxrace.errors import JaxraceError

REPO = pathlib.Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("value, low, high, none, message", [
    (0, 1, None, False, "X.n must be a positive integer, got 0"),
    (True, 1, None, False, "X.n must be a positive integer, got True"),
    (2.0, 1, None, False, "X.n must be a positive integer, got 2.0"),
    (-1, 0, None, False, "X.n must be an integer >= 0, got -1"),
    (33, 1, 32, False, "X.n must be an integer in 1..32, got 33"),
    ("3", 1, None, True, "X.n must be a positive integer or None, got '3'"),
])
def test_integer_refuses_with_the_field_and_the_value(value, low, high, none, message):
    with pytest.raises(JaxraceError) as e:
        C.integer("X.n", value, low, high, none=none)
    assert str(e.value) == message


def test_integer_accepts_and_normalises():
    assert C.integer("n", np.int64(3)) == 3 and type(C.integer("n", np.int64(3))) is int
    assert C.integer("n", 0, 0) == 0 and C.integer("n", 32, 1, 32) == 32
    assert C.integer("n", None, none=True) is None
    with pytest.raises(JaxraceError, match="n must be an integer >= 1, got 0"):
        C.integer("n", 0, what="an integer >= 1")


@pytest.mark.parametrize("value, kwargs, message", [
    (0.0, dict(low=0, low_open=True), "x must be > 0, got 0.0"),
    (-1, dict(low=0), "x must be >= 0, got -1"),
    (1.0, dict(low=0, high=1, high_open=True), "x must be in [0, 1), got 1.0"),
    (0.0, dict(low=0, high=1, low_open=True, high_open=True), "x must be in (0, 1), got 0.0"),
    (2, dict(low=0, high=1), "x must be in [0, 1], got 2"),
    (math.inf, dict(low=0), "x must be >= 0, got inf"),
    (math.nan, dict(), "x must be a finite number, got nan"),
    (False, dict(low=0), "x must be >= 0, got False"),
    ("1", dict(low=0, none=True), "x must be >= 0 or None, got '1'"),
])
def test_number_refuses_with_the_bound_it_broke(value, kwargs, message):
    with pytest.raises(JaxraceError) as e:
        C.number("x", value, **kwargs)
    assert str(e.value) == message


def test_number_accepts_the_bounds_it_includes():
    assert C.number("x", 0, 0) == 0.0 and C.number("x", 1, 0, 1) == 1.0
    assert C.number("x", np.float32(0.5), 0, 1, high_open=True) == 0.5
    assert C.number("x", None, 0, none=True) is None


def test_choices_types_flags_and_tuples():
    assert C.one_of("s", "pack", ("pack", "rolling")) == "pack"
    with pytest.raises(JaxraceError, match=r"^s must be one of pack, rolling, got 'x'$"):
        C.one_of("s", "x", ("pack", "rolling"))
    with pytest.raises(JaxraceError, match=r"^s must be one of pack, rolling, got \[1\]$"):
        C.one_of("s", [1], ("pack", "rolling"))  # unhashable: refused, not a TypeError
    with pytest.raises(JaxraceError, match=r"^c.optim must be an OptimConfig, got int$"):
        C.instance("c.optim", 1, type("OptimConfig", (), {}))
    with pytest.raises(JaxraceError, match=r"^c.f must be a FeatureConfig, got str$"):
        C.instance("c.f", "x", type("FeatureConfig", (), {}))
    assert C.flag("b", np.True_) is True
    with pytest.raises(JaxraceError, match="b must be True or False, got 1"):
        C.flag("b", 1)
    assert C.int_tuple("h", [64, 32]) == (64, 32) and C.int_tuple("h", (), empty=True) == ()
    with pytest.raises(JaxraceError, match=r"^h must be a tuple of positive integers, got \(\)$"):
        C.int_tuple("h", ())
    with pytest.raises(JaxraceError, match=r"^h must be a positive integer, got 0$"):  # the bad item named
        C.int_tuple("h", (3, 0))
    with pytest.raises(JaxraceError, match=r"^h must be a non-empty tuple, got \(3, 0\)$"):
        C.int_tuple("h", (3, 0), what="a non-empty tuple")


@dataclasses.dataclass(frozen=True)
class Inner:
    """Inner settings.

    Attributes:
      lr: learning rate. More text that the help leaves out.
      widths: layer widths.
    """

    lr: float = 1e-3
    widths: tuple[int, ...] = (8, 8)


@dataclasses.dataclass(frozen=True)
class Outer:
    """Outer settings.

    Attributes:
      steps, seed: run length and seed.
      limit: optional cap, m.
      raceline: use the race line.
      inner: the inner part.
    """

    steps: int = 10
    seed: int = 0
    limit: float | None = None
    raceline: bool = True
    inner: Inner = Inner()


OPTIONS = {"steps": "steps", "lr": "inner.lr", "widths": "inner.widths", "limit": "limit", "raceline": "raceline"}


def test_options_round_trip_nested_fields():
    p = argparse.ArgumentParser()
    C.add_options(p, Outer, OPTIONS)
    base = Outer(seed=4)
    assert C.apply_options(base, p.parse_args([]), OPTIONS) == base  # nothing given: the base unchanged
    got = C.apply_options(base, p.parse_args(["--steps", "3", "--lr", "0.5", "--widths", "4,2", "--limit", "none",
                                              "--no-raceline"]), OPTIONS)
    assert got == Outer(steps=3, seed=4, limit=None, raceline=False, inner=Inner(lr=0.5, widths=(4, 2)))
    assert C.apply_options(base, p.parse_args(["--limit", "2.5"]), OPTIONS).limit == 2.5
    assert C.option_values(got, OPTIONS) == {"steps": 3, "lr": 0.5, "widths": (4, 2), "limit": None,
                                             "raceline": False}
    text = p.format_help()
    assert "run length and seed (default 10)" in text and "learning rate (default 0.001)" in text
    assert "More text" not in text and "layer widths (default 8,8)" in text


def test_an_unknown_field_path_is_named():
    with pytest.raises(JaxraceError, match="Inner has no field 'rate'"):
        C.add_options(argparse.ArgumentParser(), Outer, {"rate": "inner.rate"})


def test_run_command_turns_a_config_error_into_one_line(capsys):
    p = argparse.ArgumentParser(prog="prog")
    C.add_options(p, Outer, OPTIONS)

    def run(args):
        C.integer("Outer.steps", C.apply_options(Outer(), args, OPTIONS).steps)

    assert C.run_command(p, run, ["--steps", "3"]) == 0
    assert C.run_command(p, run, ["--steps", "0"]) == 2
    # The form of the jaxrace command, with the field named by the option the user typed.
    assert capsys.readouterr().err == "jaxrace: error: --steps must be a positive integer, got 0\n"


def _script(name):
    spec = importlib.util.spec_from_file_location(f"train_{name}", REPO / "train" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_train_scripts_build_their_configs_from_the_library_dataclasses(tmp_path):
    from jaxrace.learn.rcp import RCPConfig
    from jaxrace.learn.tpp import PRESETS

    d, o = str(tmp_path), str(tmp_path / "o")  # (--data must exist, --out be writable)
    tpp = _script("tpp")
    args = tpp.parser().parse_args(["--data", d, "--out", o, "--preset", "cpu", "--steps", "7", "--lr", "0.01",
                                    "--no-raceline", "--future-rate-hz", "20"])
    cfg = tpp.apply_options(PRESETS[args.preset](), args, tpp.OPTIONS)
    want = PRESETS["cpu"]()
    want = dataclasses.replace(want, steps=7, optim=dataclasses.replace(want.optim, lr=0.01),
                               features=dataclasses.replace(want.features, use_raceline=False, future_rate_hz=20.0))
    assert cfg == want
    rcp = _script("rcp")
    args = rcp.parser().parse_args(["--data", d, "--out", o, "--batch", "64", "--hidden", "32,16"])
    assert rcp.apply_options(RCPConfig(), args, rcp.OPTIONS) == dataclasses.replace(
        RCPConfig(), batch_size=64, model=dataclasses.replace(RCPConfig().model, hidden=(32, 16)))

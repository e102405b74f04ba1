"""Results files (jaxrace.results): the conditions on each line, JSON-safe rows, appends, and clear errors."""

from __future__ import annotations

import json
import pathlib

import pytest

from jaxrace import results
from jaxrace.cli import main
from jaxrace.errors import JaxraceError

CONDITION_FIELDS = ("command", "version", "commit", "dirty", "jax", "backend", "device_kind", "device_count",
                    "cpu", "cores", "python", "loadavg_1min", "date")


def test_conditions_name_what_a_figure_depends_on():
    import jax

    cond = results.conditions(["benchmarks/sim_throughput.py", "--races", "8", "--cars", "2"])
    assert set(CONDITION_FIELDS) <= set(cond)
    assert cond["command"] == "python benchmarks/sim_throughput.py --races 8 --cars 2"
    assert cond["jax"] == jax.__version__ and cond["backend"] == jax.default_backend()
    assert cond["cores"] >= 1 and cond["device_count"] == len(jax.devices())
    assert cond["cpu"]


def test_save_appends_rows_with_their_name_and_conditions(tmp_path):
    first = results.save("demo", [{"x": 1.5, "label": "a"}], argv=["jaxrace", "race"], folder=tmp_path)
    results.save("demo", [{"x": 2.5, "label": "b"}, {"x": 3.5, "label": "c"}], argv=["jaxrace", "race"],
                 folder=tmp_path)
    rows = results.load(first)
    assert first == tmp_path / "demo.jsonl"
    assert [(r["bench"], r["x"], r["label"]) for r in rows] == [("demo", 1.5, "a"), ("demo", 2.5, "b"),
                                                                 ("demo", 3.5, "c")]
    assert all(r["conditions"]["command"] == "jaxrace race" for r in rows)


def test_non_finite_numbers_are_written_as_null(tmp_path):
    import numpy as np

    path = results.save("nan", [{"a": float("nan"), "b": [1.0, float("inf")], "c": np.float32(2.0),
                                 "d": {"e": -float("inf")}}], argv=["x"], folder=tmp_path)
    text = path.read_text()
    assert "NaN" not in text and "Infinity" not in text
    row = json.loads(text)
    assert row["a"] is None and row["b"] == [1.0, None] and row["c"] == 2.0 and row["d"] == {"e": None}


def test_a_rows_own_bench_label_is_kept_as_row(tmp_path):
    path = results.save("store_throughput", [{"bench": "store_write", "samples": 3}], argv=["x"], folder=tmp_path)
    row = results.load(path)[0]
    assert row["bench"] == "store_throughput" and row["row"] == "store_write"


@pytest.mark.parametrize("name", ["Sim", "sim-throughput", "../x", "", "1x"])
def test_a_bad_results_name_is_refused(name, tmp_path):
    with pytest.raises(JaxraceError, match="results name"):
        results.save(name, [{"x": 1}], folder=tmp_path)
    assert list(tmp_path.iterdir()) == []


def test_an_unwritable_folder_is_a_clear_error_before_any_work(tmp_path):
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    with pytest.raises(JaxraceError, match=r"--save: cannot write results to .*a_file/results"):
        results.check_writable("demo", blocker / "results")
    with pytest.raises(JaxraceError, match="cannot write results"):
        results.Rows("demo", True, folder=blocker / "results")
    (tmp_path / "folder").mkdir()
    (tmp_path / "folder" / "demo.jsonl").mkdir()  # the results file's name taken by a folder
    with pytest.raises(JaxraceError, match="demo.jsonl is not a writable file"):
        results.check_writable("demo", tmp_path / "folder")
    assert blocker.read_text() == "not a folder"


def test_load_names_the_line_that_is_not_json(tmp_path):
    path = tmp_path / "bad.jsonl"
    path.write_text('{"a": 1}\n{"a": \n')
    with pytest.raises(JaxraceError, match=r"bad.jsonl:2: not a JSON line"):
        results.load(path)


def test_rows_print_what_they_save(tmp_path, capsys):
    out = results.Rows("demo", True, argv=["prog"], folder=tmp_path)
    out.print({"a": 1})
    assert not (tmp_path / "demo.jsonl").exists()  # (held until save)
    out.emit({"a": 2})
    printed = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    saved = results.load(tmp_path / "demo.jsonl")
    assert printed == [{"a": 1}, {"a": 2}]
    assert [{k: v for k, v in r.items() if k not in ("bench", "conditions")} for r in saved] == printed
    assert results.Rows("demo", False, folder=tmp_path / "never").emit({"a": 3}) is None
    assert not (tmp_path / "never").exists()


def test_run_program_turns_a_user_mistake_into_one_line(capsys):
    def bad():
        raise JaxraceError("--races must be >= 1")

    assert results.run_program(bad, prog="bench.py") == 2
    assert capsys.readouterr().err == "bench.py: error: --races must be >= 1\n"
    assert results.run_program(lambda: None) == 0


def test_cli_save_on_a_broken_folder_fails_before_racing(tmp_path, monkeypatch, capsys):
    import jaxrace.eval.races as races

    def no_racing(*args, **kwargs):
        raise AssertionError("the race ran before the results folder was checked")

    monkeypatch.setattr(races, "run_races", no_racing)
    (tmp_path / "f").write_text("")
    monkeypatch.setenv(results.RESULTS_ENV, str(tmp_path / "f" / "results"))
    assert main(["race", "--races", "1", "--cars", "1", "--json", "--save"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("jaxrace: error: --save: cannot write results to ") and err.count("\n") == 1
    assert results.RESULTS_ENV in err


def test_cli_race_save_stores_the_printed_row(tmp_path, monkeypatch, capsys):
    import jaxrace.eval.races as races

    summary = {"races": 1, "cars": 1, "track": "lvms", "driver": "expert", "laps": 1, "start": "solo",
               "mean_lap_s": 31.2, "non_finite": 0}
    monkeypatch.setattr(races, "run_races", lambda *a, **k: (dict(summary), None))
    monkeypatch.setenv(results.RESULTS_ENV, str(tmp_path))
    argv = ["race", "--races", "1", "--cars", "1", "--laps", "1", "--start", "solo", "--json", "--save"]
    assert main(argv) == 0
    printed = json.loads(capsys.readouterr().out)
    (row,) = results.load(pathlib.Path(tmp_path) / "race.jsonl")
    assert printed == summary
    assert {k: v for k, v in row.items() if k not in ("bench", "conditions")} == summary
    assert row["bench"] == "race"
    assert row["conditions"]["command"] == "jaxrace " + " ".join(argv)

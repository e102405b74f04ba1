"""benchmarks/report.py: the committed results page and README block are what the results files make,
the tables on a small synthetic results folder, and the README's test command is the one CI runs."""

from __future__ import annotations

import importlib.util
import json
import pathlib
import re
import shlex
import sys

import pytest

from jaxrace.errors import JaxraceError

ROOT = pathlib.Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def report():
    spec = importlib.util.spec_from_file_location("jaxrace_report", ROOT / "benchmarks" / "report.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # (its dataclasses look their module up while it loads)
    spec.loader.exec_module(module)
    yield module
    sys.modules.pop(spec.name, None)


# ---------------------------------------------------------------------------
# The committed files cannot drift from the results files.


def test_the_committed_results_page_and_readme_block_are_what_the_report_makes(report):
    files = report.outputs(ROOT / "benchmarks" / "results", ROOT / "docs" / "results.md", ROOT / "README.md")
    for path, text in files.items():
        assert path.read_text() == text, f"{path.relative_to(ROOT)} differs: run python benchmarks/report.py"


def test_the_committed_figures_are_drawn_from_the_committed_results(report):
    from jaxrace.viz.results_plots import data_hash, png_data_hash

    figures = report.figure_outputs(ROOT / "benchmarks" / "results", ROOT / "docs" / "results.md")
    assert figures, "the committed results draw no figure"
    for path, (name, data) in figures.items():
        assert png_data_hash(path) == data_hash(data), f"{path.relative_to(ROOT)} is stale: run python benchmarks/report.py"


def test_check_names_the_file_that_differs(report, tmp_path, capsys):
    results, docs, readme = _synthetic(tmp_path)
    args = ["--results", str(results), "--docs", str(docs), "--readme", str(readme)]
    assert report.main(args) == 0
    assert report.main(args + ["--check"]) == 0
    docs.write_text(docs.read_text().replace("6.00", "6.50"))
    capsys.readouterr()
    assert report.main(args + ["--check"]) == 1
    err = capsys.readouterr().err
    assert str(docs) in err and str(readme) not in err
    assert report.main(args) == 0 and report.main(args + ["--check"]) == 0


# ---------------------------------------------------------------------------
# The tables, on a synthetic results folder.

CPU_A = {"device_kind": "cpu", "cpu": "Test CPU A", "cores": 2, "backend": "cpu", "jax": "0.10.2",
         "device_count": 2, "date": "2031-04-05T06:07:08+00:00", "commit": "0123456789abcdef0123456789abcdef01234567",
         "dirty": False, "version": "0.1.0", "python": "3.11.7"}
CPU_B = {**CPU_A, "cpu": "Test CPU B", "cores": 8}
SIM_COMMAND = "python benchmarks/sim_throughput.py --races 4096 --cars 11 --save"


def _row(bench, cond, command, **fields):
    return {"bench": bench, **fields, "conditions": {**cond, "command": command}}


def _write(folder: pathlib.Path, name: str, rows):
    folder.mkdir(parents=True, exist_ok=True)
    with open(folder / f"{name}.jsonl", "a") as f:
        for row in rows:
            f.write(json.dumps(row) + "\n")


def _synthetic(tmp_path):
    results = tmp_path / "results"
    sim = dict(steps=200, devices=2, block=256, ratio=30.0, compile_s=12.0)
    _write(results, "sim_throughput", [
        _row("sim_throughput", CPU_A, SIM_COMMAND, races=4096, cars=11, car_steps_per_s=4.0e6, **sim),
        _row("sim_throughput", CPU_A, "python benchmarks/sim_throughput.py --quick --save", races=64, cars=1,
             car_steps_per_s=2.0e6, **sim),
        _row("sim_throughput", CPU_B, SIM_COMMAND, races=4096, cars=11, car_steps_per_s=9.0e6, **sim),
        _row("sim_throughput", CPU_A, SIM_COMMAND, races=4096, cars=11, car_steps_per_s=6.0e6, **sim),
    ])
    _write(results, "generate", [_row("generate", CPU_A, "python benchmarks/generate.py --hours 60 --save",
                                      hours_requested=60.0, seconds=75.0, bytes=1.2e9, devices=2,
                                      races_per_shard=512, episode_steps=1000, cold_cache=True)])
    _write(results, "new_bench", [
        _row("new_bench", CPU_A, "python benchmarks/new_bench.py", mode="a", x=1.5, ok=True),
        _row("new_bench", CPU_A, "python benchmarks/new_bench.py", mode="b", x=3, ok=True),
        _row("new_bench", CPU_A, "python benchmarks/new_bench.py", mode="a", x=2.5, ok=True, nested={"y": 1}),
    ])
    readme = tmp_path / "README.md"
    readme.write_text(f"# demo\n\nintro\n\n{report_markers()}\n\nafter\n")
    return results, tmp_path / "docs" / "results.md", readme


def report_markers():
    return "<!-- results:begin -->\nstale text\n<!-- results:end -->"


def _section(markdown: str, name: str) -> str:
    start = markdown.index(f"\n## {name}\n")
    end = markdown.find("\n## ", start + 1)
    return markdown[start:end if end > 0 else None]


def _table_rows(section: str) -> list[list[str]]:
    return [[c.strip() for c in line.strip("|").split("|")] for line in section.splitlines()
            if line.startswith("| ") and not line.startswith("|---")]


def test_latest_result_per_configuration_and_the_spread_of_repeats_on_one_machine(report, tmp_path):
    results, docs, readme = _synthetic(tmp_path)
    files = report.outputs(results, docs, readme)
    sim = _section(files[docs], "sim_throughput")
    on_a, on_b = sim.split("On cpu (JAX backend cpu")[1:3]  # one table per machine, each with its conditions
    assert "CPU Test CPU A, 2 cores" in on_a and "JAX 0.10.2" in on_a and "CPU Test CPU B, 8 cores" in on_b
    header, *body = _table_rows(on_a)
    assert header[:2] == ["races", "cars"] and header[-1] == "M car-steps/s: spread (min-max, n)"
    by_config = {(r[0], r[1]): r for r in body}
    assert set(by_config) == {("4096", "11"), ("64", "1")}
    big = by_config[("4096", "11")]
    assert big[header.index("M car-steps/s")] == "6.00"  # the latest, not the best or the first
    assert big[-1] == "4.00-6.00 (n = 2)"  # the other machine's 9.00 is not a repeat of this one
    assert by_config[("64", "1")][-1] == ""
    (only_b,) = _table_rows(on_b)[1:]
    assert only_b[header.index("M car-steps/s")] == "9.00" and "spread" not in on_b
    assert f"`{SIM_COMMAND}`" in on_a and "--quick --save`" in on_a


def test_a_results_file_without_a_spec_gets_a_generic_table(report, tmp_path):
    results, docs, readme = _synthetic(tmp_path)
    section = _section(report.outputs(results, docs, readme)[docs], "new_bench")
    header, *body = _table_rows(section)
    assert header == ["mode", "ok", "x"]
    assert body == [["a", "yes", "2.5"], ["b", "yes", "3"]]


def test_targets_say_how_far_the_latest_figure_is_from_the_bar(report, tmp_path):
    results, docs, readme = _synthetic(tmp_path)
    targets = _section(report.outputs(results, docs, readme)[docs], "Targets")
    rows = {r[0]: r for r in _table_rows(targets)[1:]}
    sim = rows["simulator at 4096 races x 11 cars"]
    # the 8-core machine's 9.0 M is the better figure, but each configuration is checked on each machine
    # and the worst latest one is shown: 6.0 M on the 2-core machine
    assert sim[2:5] == ["6.00 M car-steps/s (30.0 x NumPy)", "+1.00 M car-steps/s (1.20 x)",
                        "met (2 of 2 configurations)"]
    gen = rows["60 car-hours generated, cold start"]
    assert gen[2:5] == ["75.0 s", "+15.0 s (1.25 x)", "not met"]
    assert rows["60 car-hours dataset size"][4] == "met"
    assert rows["TPP training, paper-size model, batch 512"][2] == "no result yet"


def test_the_markdown_carries_no_dates_commits_or_hosts(report, tmp_path):
    results, docs, readme = _synthetic(tmp_path)
    for text in report.outputs(results, docs, readme).values():
        assert "2031" not in text and "0123456789abcdef" not in text
        assert not re.search(r"\b\d{1,2}:\d{2}\b", text)


def test_the_readme_block_is_rewritten_between_the_markers_only(report, tmp_path):
    results, docs, readme = _synthetic(tmp_path)
    text = report.outputs(results, docs, readme)[readme]
    head, block = text.split("<!-- results:begin -->\n")
    block, tail = block.split("\n<!-- results:end -->")
    assert head == "# demo\n\nintro\n\n" and tail == "\n\nafter\n"
    assert "stale text" not in block
    sim = next(line for line in block.splitlines() if "sim_throughput" in line)
    assert "6.00 M car-steps/s, 30.0 x the NumPy reference" in sim and f"`{SIM_COMMAND}`" in sim
    assert "(docs/results.md#sim_throughput)" in sim
    gen = next(line for line in block.splitlines() if "#generate" in line)
    assert "75.0 s, 1.20 GB" in gen


@pytest.mark.parametrize("readme_text", ["# no markers\n", "<!-- results:end -->\n<!-- results:begin -->\n",
                                         "<!-- results:begin -->\n<!-- results:begin -->\n<!-- results:end -->\n"])
def test_a_readme_without_its_markers_is_a_clear_error(report, tmp_path, capsys, readme_text):
    results, docs, readme = _synthetic(tmp_path)
    readme.write_text(readme_text)
    with pytest.raises(JaxraceError, match="must hold the marker lines <!-- results:begin --> and <!-- results:end"):
        report.outputs(results, docs, readme)
    assert report.main(["--results", str(results), "--docs", str(docs), "--readme", str(readme)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("report: error: ") and str(readme) in err
    assert not docs.exists() and readme.read_text() == readme_text  # nothing half-written


def test_every_spec_has_a_section_even_without_results(report, tmp_path):
    results, docs, readme = _synthetic(tmp_path)
    page = report.outputs(results, docs, readme)[docs]
    for name, spec in report.SPECS.items():
        assert f"\n## {name}\n" in page
    assert f"No results yet: `{report.SPECS['rcp_table'].command}`" in _section(page, "rcp_table")


# ---------------------------------------------------------------------------
# The README's test command is the one CI runs.


def _readme_test_commands() -> list[str]:
    text = (ROOT / "README.md").read_text()
    blocks = re.findall(r"```(?:bash|sh|console)?\n(.*?)```", text, re.S)
    return [line.strip() for block in blocks for line in block.splitlines() if "pytest" in line]


def _ci_test_commands() -> list[str]:
    lines = (ROOT / ".ci" / "run").read_text().splitlines()
    return [line.strip() for line in lines if "pytest" in line and not line.lstrip().startswith("#")]


def test_the_readme_test_command_is_the_one_ci_runs():
    readme, ci = _readme_test_commands(), _ci_test_commands()
    assert len(readme) == 1, f"the README should show one test command, found {readme}"
    assert len(ci) == 1, f".ci/run should run one test command, found {ci}"
    assert shlex.split(readme[0]) == shlex.split(ci[0])


def test_a_bar_set_by_another_row_is_read_from_the_same_run(report, tmp_path):
    def rows(ego, courtesy, opponents_courtesy):
        cmd = f"jaxrace evaluate closed-loop --ego {ego} --races 1000 --laps 5 --save"
        common = dict(ego=ego, track="lvms", races=1000, laps=5)
        return [_row("closed_loop", CPU_A, cmd, driver=ego, courtesy=courtesy, **common),
                _row("closed_loop", CPU_A, cmd, driver="builtin_ai (opponents)", courtesy=opponents_courtesy,
                     **common)]

    results, docs, readme = _synthetic(tmp_path)
    # the learned driver's own race has opponents at 50; an expert ego's race, saved later, at 80
    _write(results, "closed_loop", rows("learned", 60.0, 50.0) + rows("expert", 85.0, 80.0))
    targets = _section(report.outputs(results, docs, readme)[docs], "Targets")
    line = next(r for r in _table_rows(targets) if r[0] == "learned driver: courtesy at least the experts'")
    assert line[1:5] == [">= the opponents' score", "60.0", "+10.0", "met"]


# ---------------------------------------------------------------------------
# The figures, on a small synthetic results folder.


def _figure_rows(results):
    gen = "python benchmarks/generate.py --hours 2 --save"
    _write(results, "generate", [_row("generate", CPU_A, gen, hours_requested=2.0, seconds=50.0, devices=2,
                                      races_per_shard=512, episode_steps=1000, cold_cache=True,
                                      phases_s={"setup": 5.0, "compile": 20.0, "simulate": 15.0, "write": 2.0})])
    tables = "jaxrace evaluate tables --json --save"
    run = dict(preset="cpu", dataset_sha256="ab" * 32, seconds=900.0, conditions={**CPU_A, "command": tables})
    _write(results, "tables", [{"bench": "tables", "table": "table1", "scene": scene, "model": model,
                                "rmse_1s": 0.4 + k / 10, "rmse_1.5s": 0.9 + k / 10, "nll_1s": -1.0 + k,
                                "nll_1.5s": -0.5 + k, **run}
                               for scene in ("solo", "four_player") for k, model in enumerate(("bc", "tpp"))])
    _write(results, "training_curves", [
        {"bench": "training_curves", "model": model, "preset": "cpu", "steps": [50, 100, 150], "loss": [3.0, 2.0, 1.5],
         "val_steps": [150], "val": {"rmse_1s": [0.7]}, "final_step": 150, "final_loss": 1.5,
         "conditions": {**CPU_A, "command": tables}} for model in ("bc", "tpp")])
    closed = "jaxrace evaluate closed-loop --ego expert --races 16 --laps 5 --json --save"
    _write(results, "closed_loop", [
        _row("closed_loop", CPU_A, closed, ego="expert", driver=driver, track="lvms", races=16, laps=5, cars=11,
             clean_finish_rate=1.0, position_change=0.2, overtakes_made=0.4, overtakes_suffered=0.3,
             contacts_caused=0.0, courtesy=85.0) for driver in ("expert", "builtin_ai (opponents)")])


def test_the_figures_are_drawn_shown_and_checked(report, tmp_path, capsys):
    from jaxrace.viz import results_plots as P

    results, docs, readme = _synthetic(tmp_path)
    _figure_rows(results)
    args = ["--results", str(results), "--docs", str(docs), "--readme", str(readme)]
    assert report.main(args) == 0
    folder = docs.parent / "figures"
    names = {f.name for f in report.FIGURES}
    assert {p.stem for p in folder.glob("*.png")} == names
    page = docs.read_text()
    for fig in report.FIGURES:
        path = folder / f"{fig.name}.png"
        assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and path.stat().st_size < 200_000
        # the picture sits in the section of the file it is drawn from
        assert f"![{fig.caption}](figures/{fig.name}.png)" in _section(page, fig.bench)
    assert report.main(args + ["--check"]) == 0
    capsys.readouterr()

    # new data: the picture of it is stale, and --check names it (drawn data, not pixels, decide)
    _write(results, "sim_throughput", [_row("sim_throughput", CPU_A, SIM_COMMAND, races=1024, cars=11,
                                            car_steps_per_s=5.0e6, steps=200, devices=2, block=256, ratio=30.0)])
    assert report.main(args + ["--check"]) == 1
    err = capsys.readouterr().err
    assert str(folder / "sim_throughput.png") in err and str(folder / "closed_loop.png") not in err
    assert report.main(args) == 0 and report.main(args + ["--check"]) == 0
    # the latest run of each configuration, in order of races (the load is not in these synthetic rows)
    assert P.sim_throughput_data(report.read_results(results)["sim_throughput"])["cars"]["11"] == [
        [1024, 5.0, None], [4096, 6.0, None]]
    # a picture without the hash (say, redrawn by hand) does not pass for the data's
    (folder / "table1.png").write_bytes((folder / "closed_loop.png").read_bytes())
    assert report.main(args + ["--check"]) == 1
    assert str(folder / "table1.png") in capsys.readouterr().err


def test_a_results_file_with_nothing_to_draw_draws_nothing(report, tmp_path):
    from jaxrace.viz import results_plots as P

    results, docs, readme = _synthetic(tmp_path)  # generate without phases, no tables, curves or closed loop
    assert report.main(["--results", str(results), "--docs", str(docs), "--readme", str(readme)]) == 0
    assert {p.stem for p in (docs.parent / "figures").glob("*.png")} == {"sim_throughput"}
    assert "figures/generate_phases.png" not in docs.read_text()
    for data_fn, _ in P.FIGURES.values():
        assert data_fn([]) is None

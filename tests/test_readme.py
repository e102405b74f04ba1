"""The README is a user's front door: its Python example runs, it fits its budget, its links and CLI table hold.

The example is the README's one Python block, run as a user would paste it,
in a temporary working folder (it writes ``data/example``), at its own small
size: a batch of 4 races of 5 cars for 300 steps and a 0.005 car-hour dataset.
"""

from __future__ import annotations

import argparse
import pathlib
import re

import numpy as np

from jaxrace.cli import build_parser

ROOT = pathlib.Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
README_BUDGET_BYTES = 12 * 1024
# Written by benchmarks/report.py from benchmarks/results/ (tests/test_report.py
# checks it is what the report makes); its sections are named after the results files.
GENERATED = {ROOT / "docs" / "results.md"}


def python_blocks(path: pathlib.Path) -> list[str]:
    return re.findall(r"```python\n(.*?)```", path.read_text(encoding="utf-8"), flags=re.S)


def test_the_python_example_runs_and_prints_what_it_made(tmp_path, monkeypatch, capsys):
    blocks = python_blocks(README)
    assert len(blocks) == 1, "the README has one Python example"
    monkeypatch.chdir(tmp_path)
    ns: dict = {"__name__": "__main__"}
    exec(compile(blocks[0], "README.md", "exec"), ns)
    out = capsys.readouterr().out.splitlines()
    assert out[0].startswith("lvms: 2462 m, race line lap ")
    # The races: every car of every race moved forward at racing speed for 3 s.
    rec, final, state = ns["rec"], ns["final"], ns["state"]
    assert rec.x.shape == (4, 300, 5) and out[1].startswith("records (4, 300, 5)")
    assert np.isfinite(np.asarray(rec.x)).all() and np.isfinite(np.asarray(rec.vx)).all()
    progress = np.asarray(final.race.s - state.s)
    assert (progress > 3.0 * 30.0).all() and (progress < 3.0 * 95.0).all()
    # The dataset: what the manifest promises, read back from the shards.
    ds, race = ns["ds"], ns["race"]
    assert (tmp_path / "data" / "example" / "manifest.json").is_file()
    assert ds.car_hours >= 0.005 and ds.num_races >= 1
    n = race["meta"]["cars"]
    assert race["x"].shape == (300, 5) and race["fwd_steer"].shape == (300, 5, 4)
    assert race["active"][0, :n].all() and not race["active"][:, n:].any()
    assert out[2] == (f"{ds.num_races} races, {ds.car_hours:.4f} car-hours; race 0: {n} cars, "
                      f"x (300, 5), fwd_steer (300, 5, 4)")


def test_the_readme_fits_its_budget():
    size = README.stat().st_size
    assert size <= README_BUDGET_BYTES, f"README.md is {size} bytes, the budget is {README_BUDGET_BYTES}"


def _slug(heading: str) -> str:
    """GitHub's anchor for a Markdown heading: lower case, punctuation but '-' and '_' dropped, spaces to '-'."""
    return re.sub(r" ", "-", re.sub(r"[^\w\- ]", "", heading.strip().lower()))


def test_relative_links_of_the_readme_and_docs_reach_their_files_and_headings():
    pages = [README, ROOT / "notebooks" / "README.md", ROOT / "train" / "README.md",
             *sorted((ROOT / "docs").glob("*.md"))]
    broken = []
    for page in pages:
        if page in GENERATED:
            continue
        for target in re.findall(r"\]\(([^)\s]+)\)", page.read_text(encoding="utf-8")):
            if re.match(r"[a-z]+:", target):
                continue  # an address outside the repository
            file, _, anchor = target.partition("#")
            path = (page.parent / file).resolve() if file else page
            if path in GENERATED:
                continue  # (tests/test_report.py checks the generated page)
            if not path.exists():
                broken.append(f"{page.relative_to(ROOT)}: {target} (no such file)")
            elif anchor and path.suffix == ".md":
                headings = re.findall(r"^#+ (.+)$", path.read_text(encoding="utf-8"), flags=re.M)
                if anchor not in {_slug(h) for h in headings}:
                    broken.append(f"{page.relative_to(ROOT)}: {target} (no such heading)")
    assert not broken, "broken links:\n" + "\n".join(broken)


def _commands(parser: argparse.ArgumentParser, prefix=("jaxrace",)):
    """Every leaf subcommand of the CLI, e.g. ('jaxrace', 'evaluate', 'rcp')."""
    subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    if not subs:
        yield prefix
        return
    for name, sub in subs[0].choices.items():
        yield from _commands(sub, prefix + (name,))


def test_the_cli_table_lists_every_subcommand():
    text = README.read_text(encoding="utf-8")
    rows = [line for line in text.splitlines() if line.startswith("| `jaxrace ")]
    missing = [" ".join(c) for c in _commands(build_parser())
               if not any(row.startswith(f"| `{' '.join(c)} ") or row.startswith(f"| `{' '.join(c)}`")
                          for row in rows)]
    assert not missing, f"README's command table lacks {missing}"

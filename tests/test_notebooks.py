"""The notebooks run top to bottom at small scale.

Each code cell is executed in order in one namespace, in a temporary working
directory, with ``JAXRACE_NOTEBOOK_SCALE=test`` (the notebooks read it to
shrink datasets and training) and the non-interactive matplotlib backend. No
Jupyter kernel is needed; a failing cell fails the test with its index.
"""

from __future__ import annotations

import json
import pathlib

import pytest

NOTEBOOKS = pathlib.Path(__file__).resolve().parent.parent / "notebooks"


def code_cells(path: pathlib.Path) -> list[str]:
    nb = json.loads(path.read_text())
    assert nb.get("nbformat") == 4, f"{path.name}: not an nbformat 4 notebook"
    cells = []
    for cell in nb["cells"]:
        if cell["cell_type"] == "code":
            src = cell["source"]
            cells.append("".join(src) if isinstance(src, list) else src)
    return cells


def run_notebook(path: pathlib.Path, workdir: pathlib.Path, monkeypatch) -> dict:
    import matplotlib

    matplotlib.use("Agg")
    monkeypatch.setenv("JAXRACE_NOTEBOOK_SCALE", "test")
    monkeypatch.chdir(workdir)
    ns: dict = {"__name__": "__main__"}
    for i, src in enumerate(code_cells(path)):
        lines = [ln for ln in src.splitlines() if not ln.lstrip().startswith(("%", "!"))]  # no IPython magics
        try:
            exec(compile("\n".join(lines), f"{path.name}[cell {i}]", "exec"), ns)
        except Exception as e:  # noqa: BLE001 (re-raised with the cell named)
            raise AssertionError(f"{path.name}: cell {i} failed: {type(e).__name__}: {e}") from e
    return ns


@pytest.mark.parametrize("name", ["quickstart.ipynb", "paper_figures.ipynb"])
def test_notebook_runs(name, tmp_path, monkeypatch):
    path = NOTEBOOKS / name
    assert path.exists(), f"notebooks/{name} is missing"
    ns = run_notebook(path, tmp_path, monkeypatch)
    # every notebook ends by saving the figures it promises; they are real images
    figures = ns.get("FIGURES", [])
    assert figures, f"{name} saved no figure (it lists them in FIGURES)"
    for fig in figures:
        p = pathlib.Path(fig)
        assert p.exists() and p.stat().st_size > 5_000, f"{name}: {fig} missing or empty"
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", f"{name}: {fig} is not a PNG"

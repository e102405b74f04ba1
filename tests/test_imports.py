"""Imports go one way: each layer imports only the layers below it, and every module imports alone.

The layers, lowest first, are :data:`LAYERS` (the one place the order is
written down); a module's layer is the sub-package it lives in
(``jaxrace.race.step`` is in ``race``, ``jaxrace.cli`` is ``cli``). The
top-level modules other than the CLI (``errors``, ``constants``,
``results``, ``resources``, ``pretrained``, ``_cache``, ``_runtime``) sit outside the layers: any module
may import them, and they import none of the layers.
"""

from __future__ import annotations

import ast
import json
import os
import pathlib
import subprocess
import sys
import textwrap

import pytest

LAYERS = ("track", "vehicle", "race", "control", "drivers", "data", "models", "policies", "learn", "eval", "envs",
          "viz", "cli")
# Where function-level imports of the package are allowed: the CLI imports each command's modules when the
# command runs, so that `jaxrace --help` and a typo answer at once.
LAZY_IMPORTS_ALLOWED = ("jaxrace.cli",)

REPO = pathlib.Path(__file__).resolve().parents[1]
PACKAGE = REPO / "jaxrace"


def _module_name(path: pathlib.Path) -> str:
    parts = path.relative_to(REPO).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


MODULES = {_module_name(p): p for p in sorted(PACKAGE.rglob("*.py"))}


def layer(module: str) -> int | None:
    """Index of ``module``'s layer in :data:`LAYERS`, None outside the layers."""
    parts = module.split(".")
    if len(parts) < 2:
        return None  # the package itself (its __init__ holds the version only)
    return LAYERS.index(parts[1]) if parts[1] in LAYERS else None


def _is_package(module: str) -> bool:
    return MODULES.get(module, pathlib.Path()).name == "__init__.py"


def _targets(node: ast.Import | ast.ImportFrom, source: str) -> list[str]:
    """The package modules an import statement loads (``from p import m`` names module p.m when it is one)."""
    if isinstance(node, ast.Import):
        return [a.name for a in node.names if a.name.split(".")[0] == "jaxrace"]
    if node.level:  # relative: resolve against the importing module's package
        base = source.split(".") if _is_package(source) else source.split(".")[:-1]
        base = base[:len(base) - (node.level - 1)]
        name = ".".join(base + ([node.module] if node.module else []))
    else:
        name = node.module or ""
    if name.split(".")[0] != "jaxrace":
        return []
    subs = [f"{name}.{a.name}" for a in node.names if f"{name}.{a.name}" in MODULES]
    return subs or [name]


def _imports(module: str):
    """(target, line, at module level) for every import of the package in ``module``."""
    tree = ast.parse(MODULES[module].read_text(encoding="utf-8"), filename=str(MODULES[module]))
    out = []

    def walk(node, nested):
        for child in ast.iter_child_nodes(node):
            if isinstance(child, (ast.Import, ast.ImportFrom)):
                out.extend((t, child.lineno, not nested) for t in _targets(child, module))
            walk(child, nested or isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)))

    walk(tree, False)
    return out


IMPORTS = {m: _imports(m) for m in MODULES}


def _where(module: str, line: int) -> str:
    return f"{MODULES[module].relative_to(REPO)}:{line}"


def test_every_layer_is_known():
    """Every sub-package is a layer, so a new one cannot slip past the checks below."""
    packages = {m.split(".")[1] for m in MODULES if m.count(".") >= 1 and _is_package(m)}
    assert packages <= set(LAYERS), f"sub-packages without a place in LAYERS: {sorted(packages - set(LAYERS))}"


def test_layers_import_only_the_layers_below():
    bad = []
    for module, imports in IMPORTS.items():
        own = layer(module)
        for target, line, _ in imports:
            other = layer(target)
            if own is None and other is not None:
                bad.append(f"{_where(module, line)}: {module} (outside the layers) imports {target} "
                           f"(layer {LAYERS[other]})")
            elif own is not None and other is not None and other > own:
                bad.append(f"{_where(module, line)}: {module} (layer {LAYERS[own]}) imports {target} "
                           f"(layer {LAYERS[other]}, above it)")
    assert not bad, "imports against the layer order:\n" + "\n".join(bad)


def test_imports_at_the_top_of_modules():
    """A function-level import hides a dependency (and a cycle); only the CLI defers its imports."""
    bad = [f"{_where(m, line)}: {m} imports {t} inside a function"
           for m, imports in IMPORTS.items() if m not in LAZY_IMPORTS_ALLOWED
           for t, line, top in imports if not top]
    assert not bad, "\n".join(bad)


def test_no_import_cycle():
    """The graph of module-level imports (with the packages whose __init__ an import runs) is acyclic."""
    graph = {}
    for module, imports in IMPORTS.items():
        edges = set()
        for target, _, top in imports:
            if not top:
                continue
            parts = target.split(".")
            for k in range(2, len(parts) + 1):  # importing a.b.c runs a.b's __init__ first
                name = ".".join(parts[:k])
                if name in MODULES and not module.startswith(name + ".") and name != module:
                    edges.add(name)
        graph[module] = sorted(edges)
    state, stack, cycles = {}, [], []

    def visit(m):
        state[m] = "open"
        stack.append(m)
        for n in graph.get(m, ()):
            if state.get(n) == "open":
                cycles.append(stack[stack.index(n):] + [n])
            elif n not in state:
                visit(n)
        stack.pop()
        state[m] = "done"

    for m in sorted(graph):
        if m not in state:
            visit(m)
    assert not cycles, "import cycles:\n" + "\n".join(" -> ".join(c) for c in cycles)


# Run in a subprocess: import each module on its own, with no other module of the package loaded.
_ISOLATED = textwrap.dedent("""
    import importlib, json, sys, traceback
    modules, layers = json.loads(sys.argv[1]), json.loads(sys.argv[2])

    def layer(m):
        parts = m.split(".")
        return layers.index(parts[1]) if len(parts) > 1 and parts[1] in layers else None

    problems = []
    for module in modules:
        for name in [k for k in sys.modules if k == "jaxrace" or k.startswith("jaxrace.")]:
            del sys.modules[name]
        try:
            importlib.import_module(module)
        except Exception:
            problems.append(f"{module}: " + traceback.format_exc(limit=-3))
            continue
        own = layer(module)
        above = sorted(k for k in sys.modules if k.startswith("jaxrace.") and layer(k) is not None
                       and (own is None or layer(k) > own))
        if above:
            problems.append(f"{module}: importing it alone also loads {', '.join(above)}")
    print(json.dumps(problems))
""")


def test_every_module_imports_alone():
    """Each module, imported with no other module of the package loaded, loads and loads nothing above it.

    A fresh interpreter per module would pay for importing JAX, flax, orbax
    and brax again each time (seconds each, for some seventy modules). One
    interpreter instead, before importing each module, drops every
    ``jaxrace`` module from ``sys.modules``: the module then runs its whole
    chain of package imports from nothing, exactly as in a fresh
    interpreter, while the third-party libraries (not what is checked here)
    stay loaded. An import that works only after another module of the
    package was imported (a cycle broken by import order, a registration it
    relies on) fails here, and so does a module that loads one of a higher
    layer while it is imported (which the static checks cannot see through
    ``importlib``). It runs in a subprocess, not in the test process, whose
    modules other tests hold; bytecode goes to a temporary cache, so each
    file is compiled once even where the environment disables ``.pyc``
    files.
    """
    modules = sorted(MODULES)
    env = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}
    env["PYTHONPATH"] = os.pathsep.join([str(REPO)] + ([env["PYTHONPATH"]] if env.get("PYTHONPATH") else []))
    env["PYTHONPYCACHEPREFIX"] = str(pathlib.Path(os.environ.get("TMPDIR", "/tmp")) / f"jaxrace-pyc-{os.getuid()}")
    proc = subprocess.run([sys.executable, "-c", _ISOLATED, json.dumps(modules), json.dumps(LAYERS)], cwd=REPO,
                          env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    problems = json.loads(proc.stdout.strip().splitlines()[-1])
    assert not problems, "\n".join(problems)


@pytest.mark.parametrize("source, expected", [
    ("from jaxrace.models import rcp as M", ["jaxrace.models.rcp"]),
    ("from jaxrace.errors import JaxraceError", ["jaxrace.errors"]),
    ("import jaxrace.envs", ["jaxrace.envs"]),
    ("from . import history", ["jaxrace.data.history"]),
    ("from .features import FeatureConfig", ["jaxrace.data.features"]),
    ("import numpy as np", []),
])
def test_import_statements_are_resolved(source, expected):
    """The checks above see an import however it is spelled (here as if written in jaxrace/data/store.py)."""
    node = ast.parse(source).body[0]
    assert _targets(node, "jaxrace.data.store") == expected

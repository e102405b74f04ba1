"""Checkpoints shipped with the package: a TPP and an RCP per track, with the recipe that made them.

Layout, one folder per track under ``jaxrace/checkpoints/``::

    <track>/tpp/        a registry planner folder (planner.json, weights/: orbax, no pickle)
    <track>/rcp/        an RCP policy folder (policy.json, the residual model)
    <track>/recipe.json the training command, its configurations, the datasets' recipes and
                        manifests' SHA-256, the wall time of each stage and the machine it ran on

``train/pretrained.py`` writes them; the learned driver
(:func:`jaxrace.policies.learned.learned_from_options`) loads them when it is
given no checkpoint. Importable from every layer (it only names files).
A track name is the :class:`~jaxrace.track.track.Track`'s ``name``.
"""

from __future__ import annotations

import json
import os

from jaxrace.errors import JaxraceError

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "checkpoints")
KINDS = ("tpp", "rcp")
RECIPE_FILE = "recipe.json"
DEFAULT = "pretrained"  # the option value that names the shipped checkpoint


def tracks() -> list[str]:
    """The tracks with shipped checkpoints."""
    if not os.path.isdir(ROOT):
        return []
    return sorted(d for d in os.listdir(ROOT) if os.path.isfile(os.path.join(ROOT, d, RECIPE_FILE)))


def folder(track: str, kind: str) -> str:
    """The shipped ``kind`` ("tpp" or "rcp") checkpoint folder of ``track``.

    Raises:
      JaxraceError: ``kind`` is unknown, or nothing is shipped for ``track``
        (naming the tracks that have checkpoints).
    """
    if kind not in KINDS:
        raise JaxraceError(f"shipped checkpoints are {' and '.join(KINDS)}, not {kind!r}")
    path = os.path.join(ROOT, str(track), kind)
    if not os.path.isdir(path):
        have = ", ".join(tracks()) or "none"
        raise JaxraceError(f"no shipped {kind.upper()} checkpoint for track {track!r} (shipped: {have}); "
                           f"give one (planner=DIR, rcp=DIR) or make one with train/pretrained.py")
    return path


def recipe(track: str) -> dict:
    """The recipe record of ``track``'s shipped checkpoints (``recipe.json``)."""
    path = os.path.join(ROOT, str(track), RECIPE_FILE)
    if not os.path.isfile(path):
        raise JaxraceError(f"no shipped checkpoints for track {track!r} (shipped: {', '.join(tracks()) or 'none'})")
    with open(path) as f:
        return json.load(f)

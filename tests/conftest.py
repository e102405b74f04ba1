"""Shared test fixtures.

Third-party track files live outside the repository (LGPL-3.0 data): they are
found through ``JAXRACE_TRACKS_DIR``, by default ``../shared/tracks`` beside
the checkout. Only when that folder is absent (a user's own clone) do the tests
that need it skip, and they say why.
"""

from __future__ import annotations

import os
import pathlib

import pytest

# Tests share the persistent compilation cache (a repeat run skips most compiles).
os.environ.setdefault("JAXRACE_CACHE_DIR", str(pathlib.Path.home() / ".cache" / "jaxrace" / "xla-tests"))
from jaxrace._cache import enable_compilation_cache  # noqa: E402

enable_compilation_cache()

REPO_ROOT = pathlib.Path(__file__).resolve().parents[1]
DEFAULT_TRACKS_DIR = REPO_ROOT.parent / "shared" / "tracks"


def tracks_dir() -> pathlib.Path:
    return pathlib.Path(os.environ.get("JAXRACE_TRACKS_DIR", DEFAULT_TRACKS_DIR))


@pytest.fixture(scope="session")
def shared_tracks() -> pathlib.Path:
    """Folder of the TUMFTM track files (tracks/, racelines/, tum_sim_vehicle_dynamics/)."""
    path = tracks_dir()
    if not (path / "tracks").is_dir():
        pytest.skip(
            f"third-party track files not found at {path}; set JAXRACE_TRACKS_DIR "
            "to a copy of TUMFTM racetrack-database to run this test"
        )
    return path

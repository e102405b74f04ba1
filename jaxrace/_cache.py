"""The JAX persistent compilation cache.

Compiling a race step takes seconds; the cache makes the second run of a
command start almost at once. The CLI turns it on by default in a user cache
folder (``$XDG_CACHE_HOME/jaxrace/xla`` or ``~/.cache/jaxrace/xla``);
``JAXRACE_CACHE_DIR`` moves it and ``JAXRACE_CACHE_DIR=off`` disables it.
"""

from __future__ import annotations

import os
import pathlib


def default_cache_dir() -> pathlib.Path:
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return pathlib.Path(base) / "jaxrace" / "xla"


def enable_compilation_cache(path: str | os.PathLike | None = None) -> pathlib.Path | None:
    """Turns on the persistent compilation cache; returns its folder or None if disabled."""
    import jax

    setting = os.environ.get("JAXRACE_CACHE_DIR", "")
    if path is None:
        if setting.lower() in ("off", "0", "none", "false"):
            return None
        path = setting or default_cache_dir()
    folder = pathlib.Path(path)
    folder.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(folder))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.2)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return folder

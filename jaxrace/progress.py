"""Progress bars: one implementation (tqdm) for generation, training, fine-tuning and evaluation.

A bar is drawn on stderr only when progress is wanted (no ``--quiet``) and
stderr is a terminal; in a pipe, a log file or CI nothing is written, so
captured output holds the results only. Callers update it from Python once
per jitted chunk (a shard, a block of training steps, a chunk of race
steps), never per step from inside jit: a host callback costs tens of
microseconds per step, and the bar needs no device value to count.
"""

from __future__ import annotations

import sys
from typing import IO

from tqdm import tqdm


def wanted(enabled: bool = True, stream: IO | None = None) -> bool:
    """True when a bar would be drawn: ``enabled`` and ``stream`` (default stderr) is a terminal."""
    stream = sys.stderr if stream is None else stream
    isatty = getattr(stream, "isatty", None)
    try:
        return bool(enabled and isatty is not None and isatty())
    except ValueError:  # (a closed stream)
        return False


def bar(total: float, desc: str, *, enabled: bool = True, unit: str = "step", stream: IO | None = None,
        **kwargs) -> tqdm:
    """A tqdm bar of ``total`` units, silent unless :func:`wanted`.

    Args:
      total: units of work (steps, shards, chunks).
      desc: the label before the bar.
      enabled: False for ``--quiet`` (and library calls with ``progress=False``).
      unit: what one unit is, for the rate tqdm shows.
      stream: where to draw (default stderr).
      **kwargs: other tqdm options (``unit_scale``, ``initial``...).

    Returns:
      The tqdm object: ``update(n)`` per chunk, ``set_postfix(...)`` for
      figures such as the loss, ``close()`` at the end (or use it as a
      context manager). A disabled bar accepts the same calls and writes
      nothing.
    """
    stream = sys.stderr if stream is None else stream
    return tqdm(total=total, desc=desc, unit=unit, file=stream, disable=not wanted(enabled, stream),
                dynamic_ncols=True, leave=True, **kwargs)

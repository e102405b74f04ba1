"""Track pictures: edges, centre line, race line coloured by speed, start line, scale bar."""

from __future__ import annotations

import pathlib

import numpy as np

from jaxrace.paths import atomic_file


def _mpl():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _closed(a):
    return np.concatenate([a, a[:1]], axis=0)


def draw_track(ax, track, *, raceline=True, colorbar=True):
    """Draws a track on a matplotlib axis; returns the race line collection (or None)."""
    from matplotlib.collections import LineCollection

    left = np.asarray(track.left_edge())
    right = np.asarray(track.right_edge())
    centre = np.asarray(track.xy)
    ax.fill(np.concatenate([left[:, 0], right[::-1, 0]]), np.concatenate([left[:, 1], right[::-1, 1]]),
            color="0.88", zorder=0, lw=0)
    ax.plot(*_closed(left).T, color="0.2", lw=1.0)
    ax.plot(*_closed(right).T, color="0.2", lw=1.0)
    ax.plot(*_closed(centre).T, color="0.55", lw=0.6, ls=(0, (6, 6)))
    # Start/finish line across the track at s = 0, and an arrow for the direction.
    ax.plot([left[0, 0], right[0, 0]], [left[0, 1], right[0, 1]], color="k", lw=2.5, zorder=4)
    k = max(1, len(centre) // 60)
    ax.annotate("", xy=centre[3 * k], xytext=centre[0],
                arrowprops=dict(arrowstyle="->", color="k", lw=1.2), zorder=5)
    collection = None
    if raceline and track.has_raceline:
        rl = _closed(np.asarray(track.raceline_xy()))
        v = np.asarray(track.raceline_v)
        segs = np.stack([rl[:-1], rl[1:]], axis=1)
        collection = LineCollection(segs, cmap="turbo", linewidths=1.8, zorder=3)
        collection.set_array(v * 3.6)
        ax.add_collection(collection)
        if colorbar:
            cb = ax.figure.colorbar(collection, ax=ax, shrink=0.7, pad=0.02)
            cb.set_label("race line speed (km/h)")
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    _scale_bar(ax, np.ptp(centre[:, 0]))
    return collection


def _scale_bar(ax, span):
    nice = [10, 20, 50, 100, 200, 500, 1000, 2000]
    length = next((n for n in nice if n >= span / 8), nice[-1])
    x0, x1 = ax.get_xlim()
    y0, y1 = ax.get_ylim()
    xs = x0 + 0.05 * (x1 - x0)
    ys = y0 + 0.05 * (y1 - y0)
    ax.plot([xs, xs + length], [ys, ys], color="k", lw=3, solid_capstyle="butt", zorder=6)
    ax.text(xs + length / 2, ys + 0.015 * (y1 - y0), f"{length} m", ha="center", va="bottom", fontsize=8)


def save_track_png(track, path, *, title=None) -> pathlib.Path:
    """Writes a picture of the track to ``path`` (PNG); returns the path."""
    plt = _mpl()
    centre = np.asarray(track.xy)
    span = np.ptp(centre, axis=0)
    aspect = float(np.clip(span[1] / max(span[0], 1.0), 0.35, 1.6))
    fig, ax = plt.subplots(figsize=(10, 10 * aspect * 0.85 + 1.2), dpi=130)
    draw_track(ax, track)
    lap = track.lap_time_estimate()
    lap_text = f", race line lap {lap:.2f} s" if np.isfinite(lap) else ""
    ax.set_title(title or f"{track.name}: {float(track.length):.0f} m{lap_text}")
    ax.margins(0.04)
    return save_figure(fig, path)


def save_figure(fig, path) -> pathlib.Path:
    """Saves and closes a figure atomically (a temporary name, then rename)."""
    plt = _mpl()
    fig.tight_layout()
    path = pathlib.Path(path)
    try:
        with atomic_file(path, ".png") as tmp:
            fig.savefig(tmp)
    finally:
        plt.close(fig)
    return path

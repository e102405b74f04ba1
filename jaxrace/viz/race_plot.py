"""Pictures of a race: the track with every car's path, contacts marked."""

from __future__ import annotations

import pathlib

import numpy as np

from jaxrace.viz.track_plot import _mpl, draw_track, save_figure


def save_race_png(track, records, path, *, title=None, every=5) -> pathlib.Path:
    """Draws one race from stacked StepRecords (leaves (T, C)) to a PNG."""
    plt = _mpl()
    x = np.asarray(records.x)
    y = np.asarray(records.y)
    active = np.asarray(records.active)[0]
    contact = np.asarray(records.contact) >= 0
    fig, ax = plt.subplots(figsize=(11, 8), dpi=120)
    draw_track(ax, track, raceline=False, colorbar=False)
    colors = plt.get_cmap("tab20")(np.linspace(0, 1, max(int(active.sum()), 1)))
    for k, c in enumerate(np.flatnonzero(active)):
        ax.plot(x[::every, c], y[::every, c], lw=0.8, color=colors[k], label=f"car {c}")
        ax.plot(x[-1, c], y[-1, c], "o", ms=5, color=colors[k])
        hit = contact[:, c]
        if hit.any():
            ax.plot(x[hit, c], y[hit, c], "x", ms=5, color="k")
    ax.legend(loc="upper right", fontsize=7, ncol=2)
    ax.set_title(title or f"{track.name}: {x.shape[0] * 0.01:.0f} s, x = contact")
    return save_figure(fig, path)

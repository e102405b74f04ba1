"""The TPP's qualitative figure: its predicted density over the track near the ego.

One scene, ego frame (x forward, y left, metres): the track edges and race
line ahead (from the features' environment channels), the opponents' recent
paths and positions, the demonstrated future path, the planned (most likely)
path, and under them the predicted density: a 2-D histogram, on a log
colour scale, of every point of ``num_samples`` future paths drawn from
q(. | c) (:meth:`jaxrace.models.tpp.TPP.sample`).

Usage::

    from jaxrace.viz.density_plot import save_density_png
    save_density_png(model, batch.tpp, "density.png", index=0)
"""

from __future__ import annotations

import pathlib

import jax
import jax.random as jr
import numpy as np
from flax import nnx

from jaxrace.config import integer
from jaxrace.data.features import TPPFeatures
from jaxrace.errors import JaxraceError
from jaxrace.viz.track_plot import _mpl, save_figure


def _scene(features: TPPFeatures, index: int) -> TPPFeatures:
    b = int(np.shape(features.future)[0])
    if not isinstance(index, (int, np.integer)) or not 0 <= index < b:
        raise JaxraceError(f"scene index must be in 0..{b - 1}, got {index!r}")
    return jax.tree.map(lambda x: x[index:index + 1], features)


def predicted_paths(model, features: TPPFeatures, num_samples: int, seed: int = 0):
    """Planned path (H, 2) and ``num_samples`` sampled paths (num_samples, H, 2) of a one-scene batch."""
    graphdef, state = nnx.split(model)

    @jax.jit
    def run(state, f, key):
        m = nnx.merge(graphdef, state)
        c = m.context(f)
        plan, _ = m.plan(f, context=c)
        cond = m.flow.condition(c)
        return plan[0], m.destandardize(m.flow.sample(key, cond, (num_samples,)), m.base_path(f))[:, 0]

    plan, samples = run(state, features, jr.PRNGKey(seed))
    return np.asarray(plan), np.asarray(samples)


def save_density_png(model, features: TPPFeatures, path, *, index: int = 0, num_samples: int = 256,
                     seed: int = 0, bins: int = 120, title: str | None = None) -> pathlib.Path:
    """Draw one scene's predicted density, demonstration and plan to a PNG.

    Args:
      model: a trained :class:`~jaxrace.models.tpp.TPP`.
      features: a batch of TPP features (the scene is ``index``).
      path: the PNG to write.
      index: which sample of the batch.
      num_samples: paths drawn from the density.
      seed: key of the draws.
      bins: histogram bins along x (along y in proportion, square cells).
      title: figure title (default: a description).

    Returns:
      the path written.
    """
    integer("num_samples", num_samples)
    f = _scene(features, index)
    plan, samples = predicted_paths(model, f, num_samples, seed)
    demo = np.asarray(f.future[0])
    env = np.asarray(f.env[0])
    channels = model.features.env_channels
    opp = np.asarray(f.opponents[0])
    mask = np.asarray(f.opponents_mask[0]) > 0

    plt = _mpl()
    from matplotlib.colors import LogNorm

    fig, ax = plt.subplots(figsize=(12, 5), dpi=120)
    pts = samples.reshape(-1, 2)
    pts = pts[np.all(np.isfinite(pts), axis=-1)]
    xs = np.concatenate([env[:, 0::2].ravel(), demo[:, 0], plan[:, 0], [0.0]])
    ys = np.concatenate([env[:, 1::2].ravel(), demo[:, 1], plan[:, 1], [0.0]])
    if mask.any():
        xs = np.concatenate([xs, opp[mask, :, 0].ravel()])
        ys = np.concatenate([ys, opp[mask, :, 1].ravel()])
    pad = 5.0
    xlim = (xs.min() - pad, xs.max() + pad)
    ylim = (ys.min() - pad, ys.max() + pad)
    ny = max(8, int(round(bins * (ylim[1] - ylim[0]) / (xlim[1] - xlim[0]))))  # square cells
    hist, xe, ye = np.histogram2d(pts[:, 0], pts[:, 1], bins=(bins, ny), range=(xlim, ylim), density=True)
    if np.any(hist > 0):
        mesh = ax.pcolormesh(xe, ye, np.where(hist > 0, hist, np.nan).T, cmap="viridis",
                             norm=LogNorm(vmin=hist[hist > 0].min(), vmax=hist.max()), shading="auto")
        fig.colorbar(mesh, ax=ax, shrink=0.6, label="density of future points (1/m$^2$)")
    for name, style in (("left", "k-"), ("right", "k-"), ("raceline", "c--")):
        if f"{name}_x" in channels:
            j = channels.index(f"{name}_x")
            ax.plot(env[:, j], env[:, j + 1], style, lw=1.2 if name != "raceline" else 0.8,
                    label="track edges" if name == "left" else ("race line" if name == "raceline" else None))
    for k in np.flatnonzero(mask):
        ax.plot(opp[k, :, 0], opp[k, :, 1], "-", color="tab:red", lw=1.5)
        ax.plot(opp[k, -1, 0], opp[k, -1, 1], "s", color="tab:red", ms=7,
                label="opponents" if k == np.flatnonzero(mask)[0] else None)
    ax.plot(0.0, 0.0, ">", color="tab:orange", ms=9, label="ego")
    ax.plot(demo[:, 0], demo[:, 1], "o-", color="white", mec="k", ms=3.5, lw=1.2, label="demonstrated path")
    ax.plot(plan[:, 0], plan[:, 1], "x-", color="tab:orange", ms=4.5, lw=1.5, label="planned path")
    ax.set_xlim(*xlim)
    ax.set_ylim(*ylim)
    ax.set_aspect("equal")
    ax.set_xlabel("x ahead (m)")
    ax.set_ylabel("y left (m)")
    ax.legend(loc="upper left", fontsize=7)
    ax.set_title(title or f"TPP predicted density, {num_samples} sampled paths, "
                          f"{len(demo) / model.features.future_rate_hz:g} s ahead")
    return save_figure(fig, path)

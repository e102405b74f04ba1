"""Replays of a dataset race: a Foxglove-viewable MCAP, a PNG, an animated GIF.

The MCAP replay has three JSON channels with registered JSON schemas:

* ``/scene`` (``foxglove.SceneUpdate``): every car as a cube of its body size
  with a text label (slot, speed), downsampled to ``rate_hz`` (25-50 Hz);
* ``/track`` (``foxglove.SceneUpdate``, once): the track edges and the race
  line as line strips;
* ``/telemetry`` (``jaxrace.Telemetry``): plain numbers per car (s, ey,
  speed, steer, commands, tactic, contact).

Log time is simulation time. Written atomically (temporary name, rename).
"""

from __future__ import annotations

import json
import os
import pathlib

import numpy as np
from mcap.writer import Writer

from jaxrace.data.features import track_from_shared
from jaxrace.errors import JaxraceError
from jaxrace.paths import atomic_file
from jaxrace.vehicle.params import av21
from jaxrace.viz.track_plot import _mpl, draw_track

_SCENE_SCHEMA = {
    "title": "foxglove.SceneUpdate", "type": "object",
    "properties": {"deletions": {"type": "array"}, "entities": {"type": "array"}},
}
_TELEMETRY_SCHEMA = {
    "title": "jaxrace.Telemetry", "type": "object",
    "properties": {"t": {"type": "number"}, "cars": {"type": "array", "items": {"type": "object"}}},
}


def _time(t_s: float) -> dict:
    sec = int(t_s)
    return {"sec": sec, "nsec": int(round((t_s - sec) * 1e9))}


def _pose(x, y, yaw, z=0.5):
    return {"position": {"x": float(x), "y": float(y), "z": z},
            "orientation": {"x": 0.0, "y": 0.0, "z": float(np.sin(yaw / 2)), "w": float(np.cos(yaw / 2))}}


def _palette(i):
    cols = [(0.12, 0.47, 0.71), (1.0, 0.5, 0.05), (0.17, 0.63, 0.17), (0.84, 0.15, 0.16), (0.58, 0.4, 0.74),
            (0.55, 0.34, 0.29), (0.89, 0.47, 0.76), (0.5, 0.5, 0.5), (0.74, 0.74, 0.13), (0.09, 0.75, 0.81),
            (0.0, 0.0, 0.0)]
    r, g, b = cols[i % len(cols)]
    return {"r": r, "g": g, "b": b, "a": 1.0}


def _line(points, color, width=0.3):
    pts = [{"x": float(x), "y": float(y), "z": 0.0} for x, y in points]
    return {"pose": _pose(0, 0, 0, 0.0), "thickness": width, "scale_invariant": False, "points": pts,
            "color": color, "type": 0, "indices": []}


def write_replay_mcap(race: dict, shared: dict, path, *, rate_hz: float = 25.0, dt: float = 0.01) -> pathlib.Path:
    """Writes the Foxglove replay of one race (arrays (T, C) as ``Dataset.race`` gives)."""
    if not 1.0 <= rate_hz <= 100.0:
        raise JaxraceError(f"--rate must be between 1 and 100 Hz, got {rate_hz}")
    path = pathlib.Path(path)
    step = max(1, int(round(1.0 / (rate_hz * dt))))
    active = race["active"].astype(bool)
    cars = np.flatnonzero(active.any(axis=0))
    xy = np.asarray(shared["xy"], np.float64)
    heading = np.asarray(shared["heading"], np.float64)
    normal = np.stack([-np.sin(heading), np.cos(heading)], axis=1)
    left = xy + np.asarray(shared["w_left"])[:, None] * normal
    right = xy - np.asarray(shared["w_right"])[:, None] * normal
    line = xy + np.asarray(shared["raceline_ey"])[:, None] * normal
    close = lambda a: np.concatenate([a, a[:1]])  # noqa: E731
    body = av21()  # the dataset does not record body sizes; every car has the AV-21's (randomize leaves it)
    size = {"x": float(body.length), "y": float(body.width), "z": 1.0}
    with atomic_file(path) as tmp, open(tmp, "wb") as f:
        w = Writer(f)
        w.start(profile="", library="jaxrace")
        scene = w.register_schema("foxglove.SceneUpdate", "jsonschema", json.dumps(_SCENE_SCHEMA).encode())
        tele = w.register_schema("jaxrace.Telemetry", "jsonschema", json.dumps(_TELEMETRY_SCHEMA).encode())
        ch_scene = w.register_channel("/scene", "json", scene)
        ch_track = w.register_channel("/track", "json", scene)
        ch_tele = w.register_channel("/telemetry", "json", tele)
        grey, blue = {"r": 0.2, "g": 0.2, "b": 0.2, "a": 1.0}, {"r": 0.1, "g": 0.3, "b": 0.9, "a": 0.8}
        track_msg = {"deletions": [], "entities": [{
            "timestamp": _time(0.0), "frame_id": "world", "id": "track", "lifetime": {"sec": 0, "nsec": 0},
            "frame_locked": False, "metadata": [], "arrows": [], "cubes": [], "spheres": [], "cylinders": [],
            "lines": [_line(close(left), grey), _line(close(right), grey), _line(close(line), blue, 0.15)],
            "triangles": [], "texts": [], "models": []}]}
        w.add_message(ch_track, log_time=0, publish_time=0, data=json.dumps(track_msg).encode())
        for t in range(0, race["x"].shape[0], step):
            ts = t * dt
            ns = int(round(ts * 1e9))
            entities, tele_cars = [], []
            for c in cars:
                if not active[t, c]:
                    continue
                x, y, yaw = race["x"][t, c], race["y"][t, c], race["yaw"][t, c]
                color = _palette(int(c))
                if race["contact"][t, c] >= 0:
                    color = {"r": 1.0, "g": 0.0, "b": 0.0, "a": 1.0}
                entities.append({
                    "timestamp": _time(ts), "frame_id": "world", "id": f"car{c}",
                    "lifetime": {"sec": 0, "nsec": 0}, "frame_locked": False, "metadata": [],
                    "arrows": [], "spheres": [], "cylinders": [], "lines": [], "triangles": [], "models": [],
                    "cubes": [{"pose": _pose(x, y, yaw), "size": size,
                               "color": color}],
                    "texts": [{"pose": _pose(x, y, 0.0, 2.5), "billboard": True, "font_size": 14.0,
                               "scale_invariant": True, "color": color,
                               "text": f"{c}: {race['vx'][t, c] * 3.6:.0f} km/h"}]})
                tele_cars.append({k: float(race[k][t, c]) for k in
                                  ("s", "ey", "vx", "steer", "steer_cmd", "accel_cmd", "fwd_accel")}
                                 | {"car": int(c), "tactic": int(race["tactic"][t, c]),
                                    "contact": int(race["contact"][t, c])})
            w.add_message(ch_scene, log_time=ns, publish_time=ns,
                          data=json.dumps({"deletions": [], "entities": entities}).encode())
            w.add_message(ch_tele, log_time=ns, publish_time=ns,
                          data=json.dumps({"t": ts, "cars": tele_cars}).encode())
        w.finish()
        f.flush()
        os.fsync(f.fileno())
    return path


def write_replay_gif(race: dict, shared: dict, path, *, rate_hz: float = 10.0, dt: float = 0.01) -> pathlib.Path:
    """An animated GIF of one race (matplotlib + Pillow), the cars as dots on the track."""
    from matplotlib.animation import FuncAnimation, PillowWriter

    plt = _mpl()
    track = track_from_shared(shared)
    step = max(1, int(round(1.0 / (rate_hz * dt))))
    active = race["active"].astype(bool)
    cars = np.flatnonzero(active.any(axis=0))
    fig, ax = plt.subplots(figsize=(8, 6), dpi=90)
    draw_track(ax, track, raceline=False, colorbar=False)
    dots = ax.scatter(race["x"][0, cars], race["y"][0, cars], s=18, c=[(_palette(int(c))["r"], _palette(int(c))["g"],
                                                                         _palette(int(c))["b"]) for c in cars])
    title = ax.set_title("")

    def frame(k):
        t = k * step
        dots.set_offsets(np.stack([race["x"][t, cars], race["y"][t, cars]], axis=1))
        title.set_text(f"t = {t * dt:.1f} s")
        return dots, title

    frames = race["x"].shape[0] // step
    anim = FuncAnimation(fig, frame, frames=frames, blit=False)
    path = pathlib.Path(path)
    try:
        with atomic_file(path, ".gif") as tmp:
            anim.save(tmp, writer=PillowWriter(fps=rate_hz))
    finally:
        plt.close(fig)
    return path

"""Replays of a dataset race: a Foxglove-viewable MCAP, a PNG, an animated GIF.

The MCAP replay is written with Foxglove's published protobuf schemas (the
``foxglove-schemas-protobuf`` package, each channel's schema the package's
own ``FileDescriptorSet``), so Foxglove, or any MCAP reader with those
schemas, shows it without jaxrace:

* ``/track`` (``foxglove.SceneUpdate``, once at time 0): the entity
  ``track``, its edges and the race line as closed line loops, in the
  ``world`` frame;
* ``/scene`` (``foxglove.SceneUpdate``): every active car as the entity
  ``car<slot>``, a box of the car's size at its pose with a text label
  (slot, speed), red while in contact; a car that leaves the race is
  deleted;
* ``/tf`` (``foxglove.FrameTransforms``): ``world`` to ``car<slot>`` for
  every active car, so a 3D panel can follow any car;
* ``/cars/<slot>/telemetry`` (JSON, JSON schema ``jaxrace.CarTelemetry``):
  one flat object per car and frame (progress, lateral offset, speed,
  steering, commands, tactic, contact), each a number a Plot panel draws.

Frames are downsampled to ``rate_hz`` (1-100 Hz); log time = publish time
= simulation time. Written atomically (temporary name, rename).
"""

from __future__ import annotations

import json
import os
import pathlib

import numpy as np
from foxglove_schemas_protobuf import (Color_pb2, CubePrimitive_pb2, FrameTransforms_pb2, LinePrimitive_pb2, Point3_pb2,
                                       Pose_pb2, Quaternion_pb2, SceneEntity_pb2, SceneEntityDeletion_pb2,
                                       SceneUpdate_pb2, TextPrimitive_pb2, Vector3_pb2)
from mcap.writer import Writer
from mcap_protobuf.schema import register_schema

from jaxrace.data.features import track_from_shared
from jaxrace.errors import JaxraceError
from jaxrace.paths import atomic_file
from jaxrace.vehicle.params import av21
from jaxrace.viz.track_plot import _mpl, draw_track

CAR_HEIGHT_M = 1.0  # the box drawn for a car; its length and width are the AV-21's
WORLD_FRAME = "world"
TELEMETRY_SCHEMA = {
    "title": "jaxrace.CarTelemetry",
    "description": "One car of a jaxrace replay at one frame; log time = simulation time.",
    "type": "object",
    "properties": {
        "t_s": {"type": "number", "description": "simulation time, s"},
        "car": {"type": "integer", "description": "car slot"},
        "s_m": {"type": "number", "description": "progress along the centre line counting laps, m"},
        "ey_m": {"type": "number", "description": "lateral offset from the centre line, left positive, m"},
        "speed_mps": {"type": "number", "description": "longitudinal velocity, body frame, m/s"},
        "speed_kph": {"type": "number", "description": "the same in km/h"},
        "steer_rad": {"type": "number", "description": "road-wheel steering angle, left positive, rad"},
        "steer_cmd_rad": {"type": "number", "description": "the expert's steering command, rad"},
        "accel_cmd_mps2": {"type": "number", "description": "the expert's acceleration command, m/s^2"},
        "fwd_accel_mps2": {"type": "number", "description": "the forward controller's acceleration command, m/s^2"},
        "tactic": {"type": "integer", "description": "the expert's tactic id"},
        "contact": {"type": "integer", "description": "slot of the car in contact, -1 for none"},
        "wall": {"type": "integer", "description": "1 while touching a wall"},
    },
}
_TELEMETRY_FIELDS = (("s_m", "s"), ("ey_m", "ey"), ("speed_mps", "vx"), ("steer_rad", "steer"),
                     ("steer_cmd_rad", "steer_cmd"), ("accel_cmd_mps2", "accel_cmd"), ("fwd_accel_mps2", "fwd_accel"))
_PALETTE = ((0.12, 0.47, 0.71), (1.0, 0.5, 0.05), (0.17, 0.63, 0.17), (0.84, 0.15, 0.16), (0.58, 0.4, 0.74),
            (0.55, 0.34, 0.29), (0.89, 0.47, 0.76), (0.5, 0.5, 0.5), (0.74, 0.74, 0.13), (0.09, 0.75, 0.81),
            (0.0, 0.0, 0.0))
CONTACT_RGBA = (1.0, 0.0, 0.0, 1.0)


def _palette(i: int) -> tuple[float, float, float]:
    return _PALETTE[i % len(_PALETTE)]


def telemetry_topic(car: int) -> str:
    """The telemetry channel of car slot ``car``."""
    return f"/cars/{car}/telemetry"


def write_replay_mcap(race: dict, shared: dict, path, *, rate_hz: float = 25.0, dt: float = 0.01) -> pathlib.Path:
    """Writes the Foxglove replay of one race.

    Args:
      race: field -> array (T, C) as :meth:`jaxrace.data.Dataset.race` gives.
      shared: the shard's track geometry (:meth:`jaxrace.data.Dataset.track`).
      path: the ``.mcap`` file to write.
      rate_hz: frames per simulated second, 1 to 100.
      dt: the records' step, s.

    Returns:
      The path written.
    """
    Color, Cube, Line, Point3 = Color_pb2.Color, CubePrimitive_pb2.CubePrimitive, LinePrimitive_pb2.LinePrimitive, \
        Point3_pb2.Point3
    Pose, Quaternion, Vector3, Text = Pose_pb2.Pose, Quaternion_pb2.Quaternion, Vector3_pb2.Vector3, \
        TextPrimitive_pb2.TextPrimitive
    SceneEntity, Deletion, SceneUpdate = SceneEntity_pb2.SceneEntity, SceneEntityDeletion_pb2.SceneEntityDeletion, \
        SceneUpdate_pb2.SceneUpdate
    FrameTransforms = FrameTransforms_pb2.FrameTransforms
    if not 1.0 <= rate_hz <= 100.0:
        raise JaxraceError(f"--rate must be between 1 and 100 Hz, got {rate_hz}")
    path = pathlib.Path(path)
    step = max(1, int(round(1.0 / (rate_hz * dt))))
    active = race["active"].astype(bool)
    cars = [int(c) for c in np.flatnonzero(active.any(axis=0))]
    xy = np.asarray(shared["xy"], np.float64)
    heading = np.asarray(shared["heading"], np.float64)
    normal = np.stack([-np.sin(heading), np.cos(heading)], axis=1)
    left = xy + np.asarray(shared["w_left"])[:, None] * normal
    right = xy - np.asarray(shared["w_right"])[:, None] * normal
    line = xy + np.asarray(shared["raceline_ey"])[:, None] * normal
    body = av21()  # the dataset does not record body sizes; every car has the AV-21's (randomize leaves it)
    size = Vector3(x=float(body.length), y=float(body.width), z=CAR_HEIGHT_M)

    def turn(yaw):  # a rotation by yaw about +z
        return Quaternion(z=float(np.sin(yaw / 2)), w=float(np.cos(yaw / 2)))

    def pose(x, y, yaw, z):
        return Pose(position=Vector3(x=float(x), y=float(y), z=z), orientation=turn(yaw))

    def loop(points, rgba, width):
        return Line(type=Line.LINE_LOOP, pose=pose(0, 0, 0, 0.0), thickness=width, scale_invariant=False,
                    points=[Point3(x=float(x), y=float(y)) for x, y in points], color=Color(r=rgba[0], g=rgba[1],
                                                                                          b=rgba[2], a=rgba[3]))

    with atomic_file(path) as tmp, open(tmp, "wb") as f:
        w = Writer(f)
        w.start(profile="", library="jaxrace")
        scene_schema = register_schema(w, SceneUpdate)
        ch_track = w.register_channel("/track", "protobuf", scene_schema)
        ch_scene = w.register_channel("/scene", "protobuf", scene_schema)
        ch_tf = w.register_channel("/tf", "protobuf", register_schema(w, FrameTransforms))
        tele_schema = w.register_schema(TELEMETRY_SCHEMA["title"], "jsonschema", json.dumps(TELEMETRY_SCHEMA).encode())
        ch_tele = {c: w.register_channel(telemetry_topic(c), "json", tele_schema) for c in cars}

        track = SceneUpdate(entities=[SceneEntity(
            frame_id=WORLD_FRAME, id="track",
            lines=[loop(left, (0.2, 0.2, 0.2, 1.0), 0.3), loop(right, (0.2, 0.2, 0.2, 1.0), 0.3),
                   loop(line, (0.1, 0.3, 0.9, 0.8), 0.15)])])
        track.entities[0].timestamp.FromNanoseconds(0)
        w.add_message(ch_track, log_time=0, publish_time=0, data=track.SerializeToString())
        shown: set[int] = set()
        for t in range(0, race["x"].shape[0], step):
            ts = t * dt
            ns = int(round(ts * 1e9))
            now = {c for c in cars if active[t, c]}
            update = SceneUpdate(deletions=[Deletion(type=Deletion.MATCHING_ID, id=f"car{c}")
                                            for c in sorted(shown - now)])
            for d in update.deletions:
                d.timestamp.FromNanoseconds(ns)
            transforms = FrameTransforms()
            for c in sorted(now):
                x, y, yaw = (float(race[k][t, c]) for k in ("x", "y", "yaw"))
                rgb = _palette(c)
                rgba = CONTACT_RGBA if race["contact"][t, c] >= 0 else (*rgb, 1.0)
                color = Color(r=rgba[0], g=rgba[1], b=rgba[2], a=rgba[3])
                entity = update.entities.add(frame_id=WORLD_FRAME, id=f"car{c}")
                entity.timestamp.FromNanoseconds(ns)
                entity.cubes.append(Cube(pose=pose(x, y, yaw, CAR_HEIGHT_M / 2), color=color, size=size))
                entity.texts.append(Text(pose=pose(x, y, 0.0, 2.5), billboard=True, font_size=14.0,
                                         scale_invariant=True, color=color,
                                         text=f"{c}: {float(race['vx'][t, c]) * 3.6:.0f} km/h"))
                tf = transforms.transforms.add(parent_frame_id=WORLD_FRAME, child_frame_id=f"car{c}",
                                               translation=Vector3(x=x, y=y), rotation=turn(yaw))
                tf.timestamp.FromNanoseconds(ns)
            shown = now
            w.add_message(ch_scene, log_time=ns, publish_time=ns, data=update.SerializeToString())
            w.add_message(ch_tf, log_time=ns, publish_time=ns, data=transforms.SerializeToString())
            for c in sorted(now):
                tele = {"t_s": ts, "car": c, **{k: float(race[f][t, c]) for k, f in _TELEMETRY_FIELDS},
                        "speed_kph": float(race["vx"][t, c]) * 3.6, "tactic": int(race["tactic"][t, c]),
                        "contact": int(race["contact"][t, c]), "wall": int(race["wall"][t, c])}
                w.add_message(ch_tele[c], log_time=ns, publish_time=ns, data=json.dumps(tele).encode())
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
    dots = ax.scatter(race["x"][0, cars], race["y"][0, cars], s=18, c=[_palette(int(c)) for c in cars])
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

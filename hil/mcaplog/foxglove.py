"""Foxglove's own message types beside the ``hil.*`` channels: the vehicle and its reference path in one 3D frame.

Foxglove (app.foxglove.dev, the desktop app) draws a 3D panel from its
well-known schemas without any set-up, so the logger writes, besides the
signal channels, a few ``foxglove.*`` channels (JSON, with Foxglove's own JSON
Schemas, shipped unmodified in ``hil/data/foxglove/``):

``/tf`` (``foxglove.FrameTransform``)
    ``world`` -> ``vehicle``: the centre of gravity ``(X, Y)`` of every
    ``VEHICLE_POSE`` frame on the plant's segment (100 Hz) and the yaw ``PSI``
    of the latest ``VEHICLE_STATE`` there (the plant sends them one step
    apart), as translation and a rotation about z.
``/vehicle/pose`` (``foxglove.PoseInFrame``)
    The same pose in ``world`` (the 3D panel draws its history as a trail).
``/scene/path`` (``foxglove.SceneUpdate``)
    The scenario's reference path as a line strip in ``world``, once, when
    the log is opened.
``/scene/vehicle`` (``foxglove.SceneUpdate``)
    The vehicle as a box (wheelbase + 1 m long, 1.8 m wide) and an arrow to
    the preview point ``l_s = K V`` ahead, where ``e_y`` is measured (Eq. 3),
    in the ``vehicle`` frame and locked to it, once: it moves with ``/tf``.

The frames are ``world`` (the path's x/y plane, z up) and ``vehicle`` (x
forward, y left, at the centre of gravity). Messages are made from templates
(like :class:`hil.mcaplog.layout.FrameEncoder`): 2 of them per 10 ms, about
1 % of what the logger writes at the rig's line rate.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from functools import cache
from pathlib import Path
from typing import Any

__all__ = ["SCHEMA_DIR", "WORLD_FRAME", "VEHICLE_FRAME", "TF_TOPIC", "POSE_TOPIC", "PATH_TOPIC", "VEHICLE_TOPIC",
           "TOPICS", "official_schema", "SceneChannels", "path_points", "VehicleShape"]

#: Foxglove's JSON Schemas as published (``@foxglove/schemas``), see its README.
SCHEMA_DIR = Path(__file__).resolve().parents[1] / "data" / "foxglove"
WORLD_FRAME = "world"
VEHICLE_FRAME = "vehicle"
TF_TOPIC = "/tf"
POSE_TOPIC = "/vehicle/pose"
PATH_TOPIC = "/scene/path"
VEHICLE_TOPIC = "/scene/vehicle"
#: Topic -> Foxglove schema name.
TOPICS = {TF_TOPIC: "foxglove.FrameTransform", POSE_TOPIC: "foxglove.PoseInFrame",
          PATH_TOPIC: "foxglove.SceneUpdate", VEHICLE_TOPIC: "foxglove.SceneUpdate"}
#: Topics written once, when the log opens (channel metadata ``latched = true``).
LATCHED = (PATH_TOPIC, VEHICLE_TOPIC)
#: Most points of the path's line strip (a 1 km path at 0.25 m).
MAX_PATH_POINTS = 4000


@cache
def official_schema(name: str) -> dict[str, Any]:
    """Foxglove's JSON Schema of ``name`` (``"foxglove.SceneUpdate"``), as shipped in :data:`SCHEMA_DIR`."""
    short = name.removeprefix("foxglove.")
    schema = json.loads((SCHEMA_DIR / f"{short}.json").read_text(encoding="utf-8"))
    if schema.get("title") != name:
        raise ValueError(f"{SCHEMA_DIR / short}.json is not the schema of {name}")
    return schema


def _time(ns: int) -> dict[str, int]:
    sec, nsec = divmod(int(ns), 1_000_000_000)
    return {"sec": sec, "nsec": nsec}


def _pose(x: float = 0.0, y: float = 0.0, z: float = 0.0, yaw: float = 0.0) -> dict:
    return {"position": {"x": x, "y": y, "z": z},
            "orientation": {"x": 0.0, "y": 0.0, "z": math.sin(yaw / 2), "w": math.cos(yaw / 2)}}


def _color(r: float, g: float, b: float, a: float = 1.0) -> dict[str, float]:
    return {"r": r, "g": g, "b": b, "a": a}


def _entity(t_ns: int, frame_id: str, entity_id: str, *, frame_locked: bool = False, **prims) -> dict:
    """A ``foxglove.SceneEntity`` with every field its schema requires (empty lists for unused primitives)."""
    ent = {"timestamp": _time(t_ns), "frame_id": frame_id, "id": entity_id, "lifetime": {"sec": 0, "nsec": 0},
           "frame_locked": frame_locked, "metadata": [{"key": "source", "value": "hil"}]}
    for kind in ("arrows", "cubes", "spheres", "cylinders", "lines", "triangles", "texts", "models"):
        ent[kind] = prims.get(kind, [])
    return ent


def path_points(path, max_points: int = MAX_PATH_POINTS) -> list[tuple[float, float]]:
    """``(x, y)`` of the reference path every 0.25 m (at most ``max_points``), both ends included."""
    import numpy as np

    n = int(min(max_points, max(2, math.ceil(path.length_m / 0.25) + 1)))
    x, y, _ = path.pose_at(np.linspace(0.0, path.length_m, n))
    return [(float(a), float(b)) for a, b in zip(x, y)]


class VehicleShape:
    """What the vehicle entity is drawn from: the model's CG distances and the preview distance [m]."""

    def __init__(self, l_f_m: float = 1.3008, l_r_m: float = 1.5453, preview_m: float = 5.0,
                 width_m: float = 1.8, height_m: float = 1.5) -> None:
        self.l_f_m, self.l_r_m, self.preview_m = float(l_f_m), float(l_r_m), float(preview_m)
        self.width_m, self.height_m = float(width_m), float(height_m)

    @classmethod
    def from_scenario(cls, scenario) -> "VehicleShape":
        p = scenario.plant_params
        return cls(p.l_f_m, p.l_r_m, p.preview_gain_s * scenario.plant_speed_mps)


def scene_path(t_ns: int, points: list[tuple[float, float]]) -> bytes:
    """The ``/scene/path`` message: the path as one line strip in ``world``."""
    line = {"type": 0, "pose": _pose(), "thickness": 0.15, "scale_invariant": False,
            "points": [{"x": x, "y": y, "z": 0.0} for x, y in points], "color": _color(0.1, 0.1, 0.1, 0.9),
            "colors": [], "indices": []}
    msg = {"deletions": [], "entities": [_entity(t_ns, WORLD_FRAME, "reference_path", lines=[line])]}
    return json.dumps(msg, separators=(",", ":")).encode()


def scene_vehicle(t_ns: int, shape: VehicleShape) -> bytes:
    """The ``/scene/vehicle`` message: box and preview arrow in ``vehicle``, locked to that frame."""
    length = shape.l_f_m + shape.l_r_m + 1.0
    box = {"pose": _pose(x=(shape.l_f_m - shape.l_r_m) / 2, z=shape.height_m / 2),
           "size": {"x": length, "y": shape.width_m, "z": shape.height_m}, "color": _color(0.12, 0.47, 0.71, 0.8)}
    arrow = {"pose": _pose(z=shape.height_m + 0.1), "shaft_length": max(0.1, shape.preview_m - 0.6),
             "shaft_diameter": 0.12, "head_length": 0.6, "head_diameter": 0.4, "color": _color(1.0, 0.5, 0.05, 1.0)}
    msg = {"deletions": [], "entities": [_entity(t_ns, VEHICLE_FRAME, "vehicle", frame_locked=True, cubes=[box],
                                                 arrows=[arrow])]}
    return json.dumps(msg, separators=(",", ":")).encode()


class SceneChannels:
    """Writes the ``foxglove.*`` channels of one log from its decoded ``VEHICLE_POSE``/``VEHICLE_STATE`` frames.

    Parameters
    ----------
    register_schema, register_channel, add_message
        The MCAP writer's (:class:`hil.mcaplog.mcapfile.McapWriter` signatures).
    t_ns
        Log time of the static scene messages [ns since the epoch] (the log's start).
    path_xy
        The reference path's points (:func:`path_points`); ``None``: no path entity.
    shape
        The vehicle entity's dimensions.
    """

    _TF = ('{"timestamp":{"sec":%d,"nsec":%d},"parent_frame_id":"' + WORLD_FRAME + '","child_frame_id":"'
           + VEHICLE_FRAME + '","translation":{"x":%r,"y":%r,"z":0.0},"rotation":{"x":0.0,"y":0.0,"z":%r,"w":%r}}')
    _POSE = ('{"timestamp":{"sec":%d,"nsec":%d},"frame_id":"' + WORLD_FRAME + '","pose":{"position":{"x":%r,"y":%r,'
             '"z":0.0},"orientation":{"x":0.0,"y":0.0,"z":%r,"w":%r}}}')

    def __init__(self, register_schema: Callable, register_channel: Callable, add_message: Callable, *, t_ns: int,
                 path_xy: list[tuple[float, float]] | None, shape: VehicleShape, schema_encoding: str,
                 message_encoding: str) -> None:
        sids = {}
        for name in sorted(set(TOPICS.values())):
            data = json.dumps(official_schema(name), separators=(",", ":"), ensure_ascii=False).encode()
            sids[name] = register_schema(name, schema_encoding, data)
        meta = {"source": "hil", "frames": f"{WORLD_FRAME}->{VEHICLE_FRAME}"}
        # written once: a live server logs them again for a client that subscribes later (hil.run.live)
        latched = dict(meta, latched="true")
        self.ids = {t: register_channel(t, message_encoding, sids[s], latched if t in LATCHED else meta)
                    for t, s in TOPICS.items()}
        self._add = add_message
        self._tf_id, self._pose_id = self.ids[TF_TOPIC], self.ids[POSE_TOPIC]
        self._seq = 0
        #: Yaw [rad] of the latest ``VEHICLE_STATE`` (0 until one arrives).
        self.psi_rad = 0.0
        if path_xy:
            add_message(self.ids[PATH_TOPIC], t_ns, scene_path(t_ns, path_xy), t_ns, 0)
        add_message(self.ids[VEHICLE_TOPIC], t_ns, scene_vehicle(t_ns, shape), t_ns, 0)

    def on_state(self, log_ns: int, values) -> None:
        """A decoded ``VEHICLE_STATE``: keep its yaw ``PSI`` [rad]."""
        self.psi_rad = float(values["PSI"])

    def on_pose(self, log_ns: int, values) -> None:
        """A decoded ``VEHICLE_POSE``: write ``/tf`` and ``/vehicle/pose`` at its receive time."""
        sec, nsec = divmod(log_ns, 1_000_000_000)
        half = 0.5 * self.psi_rad
        args = (sec, nsec, float(values["X"]), float(values["Y"]), math.sin(half), math.cos(half))
        seq = self._seq & 0xFFFFFFFF
        self._add(self._tf_id, log_ns, (self._TF % args).encode(), log_ns, seq)
        self._add(self._pose_id, log_ns, (self._POSE % args).encode(), log_ns, seq)
        self._seq += 1

"""Trajectories as MCAP for Foxglove and ROS 2 tools: poses with covariance, and the anchors as a 3-D scene.

Channels (each a type the Foxglove 3-D panel draws natively):

- ``/oluc/pose`` (one tag without an id) or ``/oluc/<tag>/pose``: ``geometry_msgs/msg/PoseWithCovarianceStamped``,
  ROS 2 CDR with its ``ros2msg`` schema, in frame ``site``; one message per estimate, log time = the estimate's
  host time. Orientation: identity (UWB gives none), its variance :data:`UNKNOWN_ROTATION_VAR` ("not estimated").
  Position covariance: the estimate's diagonal; an estimate without one has covariance[0] = -1 (ROS: unknown).
- ``/oluc/anchors``: one ``foxglove.SceneUpdate`` (JSON): per anchor a sphere and its id, at the first pose's time.

:class:`McapTrajectoryWriter` writes one message at a time. Live (no stream given: ``oluc track --mcap``) every message
is appended and flushed as it is made, as a whole record through :class:`calib.io.appender.Appender` (a full disk holds
it in memory and retries, like the recording); the summary and footer come at close, and a file cut before them
(a crash) is still read by a streaming MCAP reader up to its last whole record.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Mapping
from pathlib import Path
from types import TracebackType
from typing import IO, Any

import numpy as np
from numpy.typing import NDArray

from calib.errors import InputError, OutputError
from calib.io.appender import Appender, AppendStatus
from calib.io.atomic import atomic_file, make_dirs, output_errors

POSE_TYPE = "geometry_msgs/msg/PoseWithCovarianceStamped"
SCENE_SCHEMA_NAME = "foxglove.SceneUpdate"
ANCHOR_TOPIC = "/oluc/anchors"
FRAME_ID = "site"
UNKNOWN_ROTATION_VAR = 1e6  # rad^2: orientation is not estimated
ANCHOR_DIAMETER_M = 0.2

# The part of Foxglove's SceneUpdate JSON schema this writer fills (every other field is optional there).
_TIME = {"type": "object", "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}}}
_VEC3 = {"type": "object", "properties": {k: {"type": "number"} for k in "xyz"}}
_QUAT = {"type": "object", "properties": {k: {"type": "number"} for k in "xyzw"}}
_POSE = {"type": "object", "properties": {"position": _VEC3, "orientation": _QUAT}}
_COLOR = {"type": "object", "properties": {k: {"type": "number"} for k in "rgba"}}
_SPHERE = {"type": "object", "properties": {"pose": _POSE, "size": _VEC3, "color": _COLOR}}
_TEXT = {"type": "object", "properties": {"pose": _POSE, "billboard": {"type": "boolean"},
                                          "font_size": {"type": "number"}, "scale_invariant": {"type": "boolean"},
                                          "color": _COLOR, "text": {"type": "string"}}}
_ENTITY = {"type": "object", "properties": {
    "timestamp": _TIME, "frame_id": {"type": "string"}, "id": {"type": "string"}, "lifetime": _TIME,
    "frame_locked": {"type": "boolean"}, "spheres": {"type": "array", "items": _SPHERE},
    "texts": {"type": "array", "items": _TEXT}}}
SCENE_JSON_SCHEMA = {"title": SCENE_SCHEMA_NAME, "type": "object", "properties": {
    "deletions": {"type": "array", "items": {"type": "object"}}, "entities": {"type": "array", "items": _ENTITY}}}


def pose_topic(tag: str) -> str:
    """``/oluc/pose``, or ``/oluc/<tag>/pose`` with the characters a ROS name may not hold replaced by ``_``."""
    if not tag:
        return "/oluc/pose"
    name = re.sub(r"[^A-Za-z0-9_]", "_", tag)
    return f"/oluc/{'t' + name if name[0].isdigit() else name}/pose"


def _ns(t_s: float) -> int:
    if not (math.isfinite(t_s) and t_s >= 0):
        raise ValueError(f"time {t_s} s cannot be an MCAP log time (needs a finite time >= 0)")
    return int(round(t_s * 1e9))


def pose_covariance(cov_site: NDArray | None) -> list[float]:
    """The 6x6 row-major covariance (x, y, z, rot x, rot y, rot z) of a position estimate with diagonal ``cov_site``
    (m^2; None or NaN: unknown)."""
    c = [0.0] * 36
    if cov_site is None or not np.all(np.isfinite(cov_site)):
        c[0] = -1.0
        return c
    for i in range(3):
        c[7 * i] = float(cov_site[i])
    for i in range(3, 6):
        c[7 * i] = UNKNOWN_ROTATION_VAR
    return c


def _stamp(ns: int) -> dict[str, int]:
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def scene_update(anchors: Mapping[str, NDArray], t_ns: int) -> dict[str, Any]:
    """A foxglove.SceneUpdate: one entity per anchor (a sphere at its position and its id above it)."""
    ident = {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}
    entities = []
    for name, p in anchors.items():
        pos = {"x": float(p[0]), "y": float(p[1]), "z": float(p[2])}
        above = {**pos, "z": pos["z"] + ANCHOR_DIAMETER_M}
        entities.append({
            "timestamp": _stamp(t_ns), "frame_id": FRAME_ID, "id": f"anchor/{name}", "lifetime": _stamp(0),
            "frame_locked": False, "metadata": [], "arrows": [], "cubes": [], "cylinders": [], "lines": [],
            "triangles": [], "models": [],
            "spheres": [{"pose": {"position": pos, "orientation": ident},
                         "size": {k: ANCHOR_DIAMETER_M for k in "xyz"}, "color": {"r": 1.0, "g": 0.5, "b": 0.0,
                                                                                  "a": 1.0}}],
            "texts": [{"pose": {"position": above, "orientation": ident}, "billboard": True, "font_size": 14.0,
                       "scale_invariant": True, "color": {"r": 1.0, "g": 1.0, "b": 1.0, "a": 1.0}, "text": name}],
        })
    return {"deletions": [], "entities": entities}


class _AppendStream:
    """The file-like object the MCAP writer writes to: bytes gather until :meth:`flush`, which appends them as one
    whole entry (a record or a few) to the :class:`Appender`."""

    def __init__(self, appender: Appender) -> None:
        self._appender = appender
        self._buf = bytearray()
        self._pos = 0

    def write(self, data: bytes) -> int:
        self._buf += data
        self._pos += len(data)
        return len(data)

    def tell(self) -> int:
        return self._pos

    def flush(self) -> None:
        if self._buf:
            self._appender.append(bytes(self._buf))
            self._buf.clear()


class McapTrajectoryWriter:
    """Writes estimates as MCAP (see the module doc). ``anchors``: {id: (3,) m, site frame} for the scene, or None.
    Into ``stream`` (chunked; the caller closes it), or live into ``path`` (``retry``: appended and flushed per
    message; a full disk never raises, ``status()`` tells)."""

    def __init__(self, path: str | Path, *, anchors: Mapping[str, NDArray] | None = None,
                 stream: IO[bytes] | None = None) -> None:
        from mcap.writer import CompressionType, Writer

        self.path = Path(path)
        self._appender: Appender | None = None
        if stream is None:
            make_dirs(self.path.parent, shown=self.path)
            if self.path.exists() and self.path.stat().st_size > 0:
                # An MCAP has one header and one footer: it cannot be appended to, and a recording is not replaced.
                raise OutputError("exists; an MCAP file cannot be appended to: give a new path", path=self.path)
            with output_errors(self.path):
                self._appender = Appender(self.path)
            self._stream: Any = _AppendStream(self._appender)
        else:
            self._stream = stream
        self._writer = Writer(self._stream, compression=CompressionType.NONE, use_chunking=self._appender is None)
        self._writer.start(profile="ros2", library="oluc")
        self._anchors = anchors
        self._pose_schema = self._register_pose_schema()
        self._channels: dict[str, int] = {}
        self._scene_written = False
        self._closed = False
        self.messages = 0
        self._flush()

    def _register_pose_schema(self) -> int:
        """The ros2msg schema as rosbag2 writes it: the type's definition and each type it uses, concatenated."""
        from rosbags.typesys import Stores, get_typestore

        self._store = get_typestore(Stores.ROS2_HUMBLE)  # geometry_msgs is the same in every ROS 2 release
        msgdef, _ = self._store.generate_msgdef(POSE_TYPE, ros_version=2)
        return self._writer.register_schema(POSE_TYPE, "ros2msg", msgdef.encode())

    def _flush(self) -> None:
        if self._appender is not None:
            self._stream.flush()

    def _channel(self, tag: str) -> int:
        if tag not in self._channels:
            topic = pose_topic(tag)
            other = next((t for t in self._channels if pose_topic(t) == topic), None)
            if other is not None:
                raise InputError(f"tags '{other}' and '{tag}' would share the topic {topic}: rename one",
                                 path=self.path, column="tag")
            self._channels[tag] = self._writer.register_channel(topic, "cdr", self._pose_schema)
        return self._channels[tag]

    def _write_scene(self, t_ns: int) -> None:
        self._scene_written = True
        if not self._anchors:
            return
        schema = self._writer.register_schema(SCENE_SCHEMA_NAME, "jsonschema",
                                              json.dumps(SCENE_JSON_SCHEMA).encode())
        ch = self._writer.register_channel(ANCHOR_TOPIC, "json", schema)
        data = json.dumps(scene_update(self._anchors, t_ns)).encode()
        self._writer.add_message(ch, log_time=t_ns, publish_time=t_ns, data=data)
        self.messages += 1

    def _pose_cdr(self, t_ns: int, p_site: NDArray, cov_site: NDArray | None) -> bytes:
        T = self._store.types
        header = T["std_msgs/msg/Header"](
            stamp=T["builtin_interfaces/msg/Time"](sec=t_ns // 1_000_000_000, nanosec=t_ns % 1_000_000_000),
            frame_id=FRAME_ID)
        pose = T["geometry_msgs/msg/Pose"](
            position=T["geometry_msgs/msg/Point"](x=float(p_site[0]), y=float(p_site[1]), z=float(p_site[2])),
            orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0))
        msg = T[POSE_TYPE](header=header, pose=T["geometry_msgs/msg/PoseWithCovariance"](
            pose=pose, covariance=np.asarray(pose_covariance(cov_site), dtype=np.float64)))
        return bytes(self._store.serialize_cdr(msg, POSE_TYPE))

    def write(self, t_s: float, p_site: NDArray, cov_site: NDArray | None = None, tag: str = "") -> None:
        """One estimate: t_s host clock, s; p_site (3,) m; cov_site (3,) m^2 diagonal or None."""
        if self._closed:
            raise ValueError(f"{self.path}: write after close")
        t_ns = _ns(t_s)
        if not self._scene_written:
            self._write_scene(t_ns)
        ch = self._channel(tag)
        self._writer.add_message(ch, log_time=t_ns, publish_time=t_ns, data=self._pose_cdr(t_ns, p_site, cov_site))
        self.messages += 1
        self._flush()

    def status(self) -> AppendStatus | None:
        """Live: what was written, failed, is pending or was lost; else None."""
        return None if self._appender is None else self._appender.status()

    def close(self) -> None:
        """The summary and footer (then, live, the file closed). Safe to call twice."""
        if self._closed:
            return
        if not self._scene_written:
            self._write_scene(0)
        self._closed = True  # before finishing: a failed finish is not tried again
        with output_errors(self.path):
            self._writer.finish()
            self._flush()
        if self._appender is not None:
            self._appender.close()

    def __enter__(self) -> "McapTrajectoryWriter":
        return self

    def __exit__(self, et: type[BaseException] | None, ev: BaseException | None, tb: TracebackType | None) -> None:
        self.close()


def write_trajectory_mcap(path: str | Path, t_s: NDArray, p_site: NDArray, cov_site: NDArray | None = None,
                          tags: NDArray | None = None, *, anchors: Mapping[str, NDArray] | None = None) -> int:
    """A whole trajectory as one MCAP file, written atomically (whole or not at all); returns the message count.
    t_s (N,) s; p_site (N, 3) m; cov_site (N, 3) m^2 or None; tags (N,) str or None."""
    with atomic_file(path, "wb", encoding=None) as fh:
        w = McapTrajectoryWriter(path, anchors=anchors, stream=fh)
        for i in range(len(t_s)):
            w.write(float(t_s[i]), p_site[i], None if cov_site is None else cov_site[i],
                    "" if tags is None else str(tags[i]))
        w.close()
        return w.messages

"""The flight record as MCAP, for Foxglove and the robotics tools (``--record FILE.mcap``).

:class:`McapRecorder` is a record sink (:class:`cade.runtime.record.RecordSink`): it gets the
same records as ``decisions.jsonl`` (decision and event records, in order) plus the pictures
behind each decision, and writes them as JSON messages with Foxglove's well-known schemas, so
Foxglove shows images, poses and plots with no set-up (``docs/flight-record.md``):

* ``/camera/image`` (``foxglove.CompressedImage``, JPEG): the camera frame;
* ``/perception/mask`` (``foxglove.CompressedImage``, PNG): the 128x128 water mask;
* ``/perception/patches`` (``foxglove.CompressedImage``, PNG): the 16x16 patch grid the
  policy saw;
* ``/cade/decision`` (``cade.Decision``, JSON): the decision record line, exactly as in JSONL;
* ``/cade/event`` (``cade.Event``, JSON): watchdog / operator / stop records, as in JSONL;
* ``/cade/pose`` (``foxglove.PoseInFrame``): the vehicle pose (live: telemetry; open loop: the
  dead-reckoned base pose of the decision);
* ``/cade/waypoint``, ``/cade/setpoint`` (``foxglove.PoseInFrame``): the decision's waypoint,
  the commanded setpoint (live flight);
* ``/cade/log`` (``foxglove.Log``): one line per event and per faulted decision.

Poses are in frame ``map``: x east, y north, z up (ENU, Foxglove's convention; the runtime's
local NED origin), orientation from the yaw. Every message's log time is the record's
``t_wall``. The ``sequence`` of ``/cade/decision`` and ``/cade/event`` messages is the record's
index, so :func:`read_mcap_records` returns the records in the order of the JSONL file, with
the same text: ``cade-runtime replay run.mcap`` reproduces the run like ``decisions.jsonl``.

The file is written in zstd chunks and indexed when it is closed; after a crash the records up
to the last complete chunk are readable (:func:`read_mcap_records` reads the file as a stream
and stops at a torn end). ``decisions.jsonl`` stays the crash-safe record (flushed per line).
"""

from __future__ import annotations

import base64
import json
import logging
import math
import queue
import struct
import threading
import time
from collections.abc import Mapping
from pathlib import Path
from typing import IO, Any

import cv2
import numpy as np
from mcap.exceptions import McapError
from mcap.records import Channel, Message
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from cade.runtime.record import View, decode_obs, read_records, record_line
from cade.runtime.visual import patch_panel

log = logging.getLogger("cade.runtime.mcap")
MCAP_MAGIC = b"\x89MCAP"
LIBRARY = "cade"
JPEG_QUALITY = 90
"""Camera frames in the MCAP record (the runtime perceives the frame before this encoding)."""
CHUNK_SIZE = 256 * 1024
"""Bytes per chunk: after a crash at most this much of the MCAP file is lost."""
DECISION_TOPIC, EVENT_TOPIC = "/cade/decision", "/cade/event"
FRAME_ID = "map"

_TIME = {"type": "object", "properties": {"sec": {"type": "integer", "minimum": 0},
                                          "nsec": {"type": "integer", "minimum": 0}}}
_VEC3 = {"type": "object", "properties": {k: {"type": "number"} for k in "xyz"}}
_QUAT = {"type": "object", "properties": {k: {"type": "number"} for k in "xyzw"}}
FOXGLOVE_SCHEMAS: dict[str, dict[str, Any]] = {
    "foxglove.CompressedImage": {
        "title": "foxglove.CompressedImage", "description": "A compressed image",
        "type": "object", "properties": {
            "timestamp": _TIME, "frame_id": {"type": "string"},
            "data": {"type": "string", "contentEncoding": "base64"},
            "format": {"type": "string"}}},
    "foxglove.PoseInFrame": {
        "title": "foxglove.PoseInFrame", "description": "A timestamped pose in a named frame",
        "type": "object", "properties": {
            "timestamp": _TIME, "frame_id": {"type": "string"},
            "pose": {"type": "object", "properties": {"position": _VEC3,
                                                      "orientation": _QUAT}}}},
    "foxglove.Log": {
        "title": "foxglove.Log", "description": "A log message", "type": "object",
        "properties": {
            "timestamp": _TIME, "level": {"type": "integer", "enum": [0, 1, 2, 3, 4, 5]},
            "message": {"type": "string"}, "name": {"type": "string"},
            "file": {"type": "string"}, "line": {"type": "integer", "minimum": 0}}},
    "cade.Decision": {
        "title": "cade.Decision", "type": "object",
        "description": "One decision of the cade runtime (docs/contracts.md, decision record)",
        "properties": {k: {} for k in (
            "record_version", "frame", "t_capture", "t_wall", "obs", "water_fraction",
            "frame_health", "policy", "shield", "action", "action_names", "pose", "inputs",
            "waypoint", "latency_ms", "faults")}},
    "cade.Event": {
        "title": "cade.Event", "type": "object",
        "description": "A non-decision record of the cade runtime (watchdog, operator, stop)",
        "properties": {"event": {"type": "string"}, "t_wall": {"type": "number"}}},
}
TOPICS: dict[str, str] = {
    "/camera/image": "foxglove.CompressedImage",
    "/perception/mask": "foxglove.CompressedImage",
    "/perception/patches": "foxglove.CompressedImage",
    DECISION_TOPIC: "cade.Decision",
    EVENT_TOPIC: "cade.Event",
    "/cade/pose": "foxglove.PoseInFrame",
    "/cade/waypoint": "foxglove.PoseInFrame",
    "/cade/setpoint": "foxglove.PoseInFrame",
    "/cade/log": "foxglove.Log",
}
LOG_INFO, LOG_WARNING, LOG_ERROR = 2, 3, 4


def stamp(t: float) -> dict[str, int]:
    ns = int(round(t * 1e9))
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def enu_pose(p: dict[str, Any]) -> dict[str, Any]:
    """A record pose (north, east, altitude, yaw_deg: 0 north, clockwise) as a Foxglove pose
    in ENU (x east, y north, z up; yaw counter-clockwise from east)."""
    theta = math.radians(90.0 - float(p["yaw_deg"]))
    return {"position": {"x": float(p["east"]), "y": float(p["north"]),
                         "z": float(p["altitude"])},
            "orientation": {"x": 0.0, "y": 0.0, "z": math.sin(theta / 2),
                            "w": math.cos(theta / 2)}}


def _encode(img: np.ndarray, fmt: str) -> bytes:
    ext = ".jpg" if fmt == "jpeg" else ".png"
    params = [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY] if fmt == "jpeg" else []
    ok, buf = cv2.imencode(ext, img, params)
    if not ok:
        raise ValueError(f"cannot encode a {img.shape} image as {fmt}")
    return buf.tobytes()


class McapRecorder:
    """Record sink writing ``path`` as MCAP (see the module docstring for the topics).

    The record line is made in the caller's thread (so later changes to the record dict do not
    reach the file); encoding the pictures and writing happen in the ``mcap-writer`` thread,
    in order, so the decision loop does not wait for JPEG encoding. A write error stops the
    writer: :attr:`error` says why and is logged; the JSONL record is not affected."""

    def __init__(self, path: str | Path, queue_depth: int = 64) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._f: IO[bytes] = open(self.path, "wb")  # noqa: SIM115 (closed in close())
        self._w = Writer(self._f, chunk_size=CHUNK_SIZE, compression=CompressionType.ZSTD)
        self._w.start(profile="", library=LIBRARY)
        schema_ids = {name: self._w.register_schema(name, "jsonschema",
                                                    json.dumps(schema).encode())
                      for name, schema in FOXGLOVE_SCHEMAS.items()}
        self._channels = {topic: self._w.register_channel(topic, "json", schema_ids[schema])
                          for topic, schema in TOPICS.items()}
        self.records = 0
        self.error: str | None = None
        self._closed = False
        self._q: queue.Queue[tuple[int, dict[str, Any], str, View | None] | None] = \
            queue.Queue(maxsize=queue_depth)
        self._thread = threading.Thread(target=self._run, name="mcap-writer", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while (item := self._q.get()) is not None:
            if self.error is not None:
                continue  # keep draining so that writers never block on a dead thread
            try:
                self._write(*item)
            except Exception as e:  # disk full, encoder failure: stop writing, say why
                self.error = f"{type(e).__name__}: {e}"
                log.error("MCAP record %s: writing stopped: %s", self.path, self.error)

    def _add(self, topic: str, t: float, payload: dict[str, Any] | str,
             sequence: int = 0) -> None:
        data = payload if isinstance(payload, str) else json.dumps(payload,
                                                                    separators=(",", ":"))
        ns = int(round(t * 1e9))
        self._w.add_message(self._channels[topic], log_time=ns, data=data.encode(),
                            publish_time=ns, sequence=sequence)

    def _image(self, topic: str, t: float, img: np.ndarray, fmt: str) -> None:
        self._add(topic, t, {"timestamp": stamp(t), "frame_id": "camera",
                             "data": base64.b64encode(_encode(img, fmt)).decode("ascii"),
                             "format": fmt})

    def _pose(self, topic: str, t: float, p: dict[str, Any] | None) -> None:
        if p is not None and all(p.get(k) is not None for k in
                                 ("north", "east", "altitude", "yaw_deg")):
            self._add(topic, t, {"timestamp": stamp(t), "frame_id": FRAME_ID,
                                 "pose": enu_pose(p)})

    def _log(self, t: float, level: int, name: str, message: str) -> None:
        self._add("/cade/log", t, {"timestamp": stamp(t), "level": level, "message": message,
                                   "name": name, "file": "", "line": 0})

    def write(self, record: Mapping[str, Any], view: View | None = None) -> None:
        if self._closed:
            raise ValueError(f"MCAP record {self.path} is closed")
        line = record_line(record)
        self._q.put((self.records, json.loads(line), line, view))
        self.records += 1

    def _write(self, seq: int, record: dict[str, Any], line: str, view: View | None) -> None:
        t = float(record.get("t_wall") or time.time())
        if "obs" not in record:  # an event record
            self._add(EVENT_TOPIC, t, line, seq)
            self._event(t, record)
            return
        if view is not None and view.rgb is not None:
            self._image("/camera/image", t, cv2.cvtColor(view.rgb, cv2.COLOR_RGB2BGR), "jpeg")
        if view is not None and view.mask is not None:
            self._image("/perception/mask", t,
                        ((np.asarray(view.mask) > 0) * 255).astype(np.uint8), "png")
        self._image("/perception/patches", t,
                    cv2.cvtColor(patch_panel(decode_obs(record["obs"])), cv2.COLOR_RGB2BGR),
                    "png")
        self._add(DECISION_TOPIC, t, line, seq)
        vehicle = record.get("vehicle") or {}
        self._pose("/cade/pose", t, vehicle.get("pose") or record.get("pose"))
        self._pose("/cade/waypoint", t, record.get("waypoint"))
        self._pose("/cade/setpoint", t, record.get("setpoint"))
        if record.get("faults"):
            self._log(t, LOG_ERROR, "decision",
                      f"frame {record.get('frame')}: faults {', '.join(record['faults'])}; "
                      "executed the no-op")

    def _event(self, t: float, record: dict[str, Any]) -> None:
        kind = str(record.get("event"))
        self._pose("/cade/pose", t, record.get("pose"))
        level = LOG_WARNING if kind == "watchdog" else LOG_INFO
        detail = {k: v for k, v in record.items() if k not in ("event", "t_wall", "pose")}
        self._log(t, level, kind, record_line(detail))

    def close(self) -> None:
        """Write what is queued, index the file and close it."""
        if not self._closed:
            self._closed = True
            self._q.put(None)
            self._thread.join()
            try:
                self._w.finish()
            finally:
                self._f.close()

    def __enter__(self) -> McapRecorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def is_mcap(path: str | Path) -> bool:
    with open(path, "rb") as f:
        return f.read(len(MCAP_MAGIC)) == MCAP_MAGIC


def iter_mcap_messages(path: str | Path, topics: set[str] | None = None
                       ) -> list[tuple[Channel, Message]]:
    """(channel, message) of ``topics`` (all when None) in file order, read as a stream: a
    file cut short (a crash) yields the messages before the cut."""
    out: list[tuple[Channel, Message]] = []
    channels: dict[int, Channel] = {}
    with open(path, "rb") as f:
        try:
            for rec in StreamReader(f).records:
                if isinstance(rec, Channel):
                    channels[rec.id] = rec
                elif isinstance(rec, Message):
                    ch = channels.get(rec.channel_id)
                    if ch is not None and (topics is None or ch.topic in topics):
                        out.append((ch, rec))
        except (McapError, EOFError, ValueError, struct.error) as e:  # a torn end
            if not out and not channels:
                raise ValueError(f"{path}: not a readable MCAP file ({e})") from None
    return out


def read_mcap_records(path: str | Path) -> list[dict[str, Any]]:
    """The decision and event records of an MCAP record, in the order they were written."""
    msgs = iter_mcap_messages(path, {DECISION_TOPIC, EVENT_TOPIC})
    msgs.sort(key=lambda cm: cm[1].sequence)
    out = []
    for ch, m in msgs:
        try:
            out.append(json.loads(m.data))
        except (json.JSONDecodeError, UnicodeDecodeError):
            raise ValueError(f"{path}: message {m.sequence} on {ch.topic} is not JSON") from None
    return out


def load_records(path: str | Path) -> list[dict[str, Any]]:
    """The records of a record file: MCAP (by its magic bytes) or JSON Lines."""
    p = Path(path)
    if p.is_file() and p.stat().st_size >= len(MCAP_MAGIC) and is_mcap(p):
        return read_mcap_records(p)
    return read_records(p)

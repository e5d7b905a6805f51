"""Frames from an MCAP file / ROS 2 bag: a compressed-image topic for open-loop evaluation.

    cade-runtime --mcap flight.mcap --topic /camera/image/compressed

:class:`McapImageSource` is a frame source like :class:`cade.runtime.sources.VideoSource`
(same outputs downstream). It reads the messages of one topic in log-time order and decodes
each image (JPEG/PNG) with OpenCV after checking its header against the image limits
(``--max-pixels``; :mod:`cade.runtime.imageio`). Accepted schemas:

* ``sensor_msgs/msg/CompressedImage`` in ROS 2 CDR (a ``ros2 bag record`` in MCAP storage), and
  ``foxglove_msgs/msg/CompressedImage`` in CDR — decoded with ``mcap-ros2-support``;
* ``foxglove.CompressedImage`` in JSON (``data`` base64), as cade's own ``--record`` writes it.

The capture time of a frame is its header stamp (``header.stamp`` / ``timestamp``) relative to
the first frame, or the message's log time when the stamp is zero. ``--fps`` keeps the first
frame at or after each tick ``k / fps`` of that time. Bad input raises
:class:`~cade.runtime.sources.SourceError` with one line: not an MCAP file, no such topic (the
message lists the image topics there are), a schema or encoding we cannot decode, an image
that does not decode.
"""

from __future__ import annotations

import base64
import json
import math
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import IO, Any

import cv2
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Channel, Schema
from mcap_ros2.decoder import DecoderFactory

from cade.runtime.imageio import ImageError, ImageLimits, decode_image_bytes
from cade.runtime.sources import DEFAULT_FPS, Frame, SourceError

ROS_SCHEMAS = ("sensor_msgs/msg/CompressedImage", "foxglove_msgs/msg/CompressedImage")
FOXGLOVE_SCHEMA = "foxglove.CompressedImage"
IMAGE_SCHEMAS = (*ROS_SCHEMAS, FOXGLOVE_SCHEMA)


def _ros_fields(msg: Any) -> tuple[float, bytes, str]:
    """(stamp s, image bytes, format) of a decoded ROS 2 CompressedImage."""
    if hasattr(msg, "header"):
        st = msg.header.stamp
        t = st.sec + st.nanosec * 1e-9
    else:  # foxglove_msgs/msg/CompressedImage
        t = msg.timestamp.sec + msg.timestamp.nanosec * 1e-9
    return t, bytes(msg.data), str(msg.format)


def _foxglove_json(data: bytes) -> tuple[float, bytes, str]:
    m = json.loads(data)
    ts = m.get("timestamp") or {}
    t = float(ts.get("sec", 0)) + float(ts.get("nsec", 0)) * 1e-9
    return t, base64.b64decode(m["data"]), str(m.get("format", ""))


class McapImageSource:
    """A compressed-image topic of an MCAP file as frames (see the module docstring)."""

    def __init__(self, path: str | Path, topic: str | None = None,
                 fps: float | None = None, limits: ImageLimits | None = None) -> None:
        self.path = Path(path)
        self.limits = limits or ImageLimits()
        if fps is not None and not (math.isfinite(fps) and fps > 0):
            raise SourceError(f"--fps must be a positive number, got {fps}")
        if not self.path.is_file():
            raise SourceError(f"{self.path}: no such file" if not self.path.exists()
                              else f"{self.path}: not a file")
        self._f: IO[bytes] | None = open(self.path, "rb")  # noqa: SIM115 (closed in close())
        try:
            self._reader = make_reader(self._f)
            summary = self._reader.get_summary()
        except (McapError, ValueError, EOFError) as e:
            self.close()
            raise SourceError(f"{self.path}: not a readable MCAP file ({e})") from None
        if summary is None:
            self.close()
            raise SourceError(f"{self.path}: MCAP file without a summary (not closed cleanly?)"
                              "; re-index it with `mcap recover`")
        self.channel, self.schema = self._pick(summary.channels, summary.schemas, topic)
        self.topic = self.channel.topic
        counts = summary.statistics.channel_message_counts if summary.statistics else {}
        self.messages = int(counts.get(self.channel.id, 0))
        self._decode = self._decoder(self.channel, self.schema)
        self.target_fps = fps
        self.decoded = 0
        self._last: Frame | None = None
        self.fps_estimated = self._estimate_fps()

    def _estimate_fps(self, n: int = 10) -> float | None:
        """The topic's frame rate from the stamps of its first ``n`` messages."""
        times = []
        try:
            for _, _, m in self._reader.iter_messages(topics=[self.topic], log_time_order=True):
                stamp = self._decode(m.data)[0]
                times.append(stamp if stamp > 0 else m.log_time * 1e-9)
                if len(times) >= n:
                    break
        except Exception:  # reported with the message's index when the frames are read
            return None
        span = times[-1] - times[0] if len(times) > 1 else 0.0
        return (len(times) - 1) / span if span > 0 else None

    def _pick(self, channels: dict[int, Channel], schemas: dict[int, Schema],
              topic: str | None) -> tuple[Channel, Schema]:
        images = {c.topic: (c, schemas[c.schema_id]) for c in channels.values()
                  if c.schema_id in schemas and schemas[c.schema_id].name in IMAGE_SCHEMAS}
        if topic is None:
            if len(images) != 1:
                found = ", ".join(sorted(images)) or "none"
                self.close()
                raise SourceError(f"{self.path}: pass --topic (compressed-image topics: "
                                  f"{found})")
            return next(iter(images.values()))
        if topic not in images:
            known = {c.topic: schemas.get(c.schema_id) for c in channels.values()}
            self.close()
            if topic in known:
                s = known[topic]
                raise SourceError(f"{self.path}: topic {topic} has schema "
                                  f"{s.name if s else 'none'}, not a compressed image "
                                  f"({', '.join(IMAGE_SCHEMAS)})")
            raise SourceError(f"{self.path}: no topic {topic} (compressed-image topics: "
                              f"{', '.join(sorted(images)) or 'none'})")
        return images[topic]

    def _decoder(self, channel: Channel,
                 schema: Schema) -> Callable[[bytes], tuple[float, bytes, str]]:
        enc = channel.message_encoding
        if schema.name in ROS_SCHEMAS and enc == "cdr":
            decode = DecoderFactory().decoder_for(enc, schema)
            if decode is not None:
                return lambda data: _ros_fields(decode(data))
        if schema.name == FOXGLOVE_SCHEMA and enc == "json":
            return _foxglove_json
        self.close()
        raise SourceError(f"{self.path}: topic {channel.topic}: {schema.name} in {enc!r} "
                          "encoding is not supported (ROS 2 CDR or Foxglove JSON)")

    def __iter__(self) -> Iterator[Frame]:
        if self._f is None:
            raise SourceError(f"{self.path}: source already consumed or closed")
        t0: float | None = None
        next_tick = 0.0
        try:
            msgs = self._reader.iter_messages(topics=[self.topic], log_time_order=True)
            for i, (_, _, m) in enumerate(msgs):
                try:
                    stamp, data, fmt = self._decode(m.data)
                except Exception as e:  # a malformed message: the whole input is suspect
                    raise SourceError(f"{self.path}: message {i} on {self.topic} cannot be "
                                      f"decoded ({type(e).__name__})") from None
                t_abs = stamp if stamp > 0 else m.log_time * 1e-9
                t0 = t_abs if t0 is None else t0
                t = t_abs - t0
                if self.target_fps is not None:
                    if t < next_tick - 1e-9:
                        continue
                    next_tick = (math.floor(t * self.target_fps + 1e-9) + 1) / self.target_fps
                try:
                    bgr = decode_image_bytes(data, self.limits, cv2.IMREAD_COLOR,
                                             what=f"message {i} on {self.topic}")
                except ImageError as e:
                    raise SourceError(f"{self.path}: message {i} on {self.topic} (format "
                                      f"{fmt!r}): {e}") from None
                self.decoded += 1
                frame = Frame(i, t, cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB),
                              meta={"source": "mcap", "log_time_ns": m.log_time})
                self._last = frame
                yield frame
        except (McapError, EOFError) as e:
            raise SourceError(f"{self.path}: MCAP read failed after {self.decoded} frames "
                              f"({e})") from None
        finally:
            self.close()

    def latest(self) -> Frame | None:
        return self._last

    def expected_frames(self) -> int | None:
        if not self.messages:
            return None
        if self.target_fps is None or self.fps_estimated is None:
            return self.messages
        return max(1, math.ceil(self.messages * min(1.0, self.target_fps / self.fps_estimated)))

    def info(self) -> dict[str, Any]:
        return {"kind": "mcap", "path": str(self.path), "topic": self.topic,
                "schema": self.schema.name, "encoding": self.channel.message_encoding,
                "messages": self.messages, "decoded": self.decoded,
                "fps_used": self.target_fps or self.fps_estimated or DEFAULT_FPS,
                "resample_fps": self.target_fps, "truncated": False}

    def close(self) -> None:
        if self._f is not None:
            self._f.close()
            self._f = None

"""Zenoh camera streaming and runtime publications (DESIGN.md §6 "Zenoh").

One module holds the whole Zenoh wire contract, so the camera publishers (``cade-sim
publish``, ``cade-sim camera``) and the runtime's subscriber cannot disagree:

* **Settings** — :class:`ZenohSettings` (peer mode by default, listen / connect endpoints,
  multicast scouting off by default, vehicle and camera names, image encoding), layered
  defaults -> JSON/TOML file -> command-line flags (:func:`add_zenoh_arguments`,
  :func:`settings_from_args`), turned into a ``zenoh.Config`` by :meth:`ZenohSettings.to_config`.
* **Keys** — :func:`camera_key` ``cade/<vehicle>/camera/<name>/jpeg`` (or ``/raw``),
  :func:`mask_key` ``cade/<vehicle>/camera/<name>/mask`` (the simulator's ground-truth water
  mask), :func:`decision_key` ``cade/<vehicle>/decision``, :func:`status_key`
  ``cade/<vehicle>/status`` and the liveliness token :func:`runtime_token_key`
  ``cade/<vehicle>/runtime``.
* **Frame attachment** — :class:`FrameHeader`, a fixed 28-byte little-endian struct that starts
  with a version byte: version, encoding, channels, width, height, sequence number, capture
  time (wall clock, seconds since the epoch). Raw payloads are ``height*width*channels``
  uint8 bytes, row-major (RGB for images, 0/1 for masks).
* :class:`CameraPublisher` — puts frames (JPEG or raw) and masks with their headers.
* :class:`ZenohFrameSource` — the runtime's :class:`~runtime.sources.FrameSource`: a
  ``RingChannel(1)`` subscriber (the newest frame wins, nothing queues up); every bit of work
  (JPEG decode, checks, counters) happens in the consumer's thread in :meth:`latest`, never on
  Zenoh's callback thread. Corrupt payloads are dropped and counted; the loop goes on.
* :class:`DecisionPublisher` — decision records and rate-limited status as JSON, and the
  runtime's liveliness token.

Open sessions with :func:`open_session` (or ``with open_session(...) as s``) and close them:
an open Zenoh session can keep a script from exiting.
"""

from __future__ import annotations

import argparse
import json
import math
import socket
import struct
import threading
import time
import tomllib
from collections.abc import Iterator
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import zenoh

from cade.runtime.record import finite_or_none, json_default
from cade.runtime.sources import Frame

# --- settings ----------------------------------------------------------------------------------

MODES = ("peer", "client")
"""Zenoh session modes we support (a router is a separate ``zenohd`` process)."""
ENCODINGS = ("jpeg", "raw")
"""Camera image encodings: JPEG (compact, lossy) or raw RGB bytes (no codec, large)."""
DEFAULT_VEHICLE = "uav0"
"""Vehicle name in the keys when none is given."""
DEFAULT_CAMERA = "front"
"""Camera name in the keys when none is given."""
DEFAULT_JPEG_QUALITY = 85
"""JPEG quality of published frames (OpenCV's 0-100 scale)."""
DEFAULT_STATUS_HZ = 2.0
"""Most status publications per second (the loop may offer one per tick)."""
_BAD_NAME_CHARS = set("/*$?#")
"""Characters a vehicle or camera name must not contain (key separators and wildcards)."""


@dataclass(frozen=True)
class ZenohSettings:
    """How to join the Zenoh network and which keys to use (file -> flags, see module doc)."""

    mode: str = "peer"
    """Session mode: "peer" (default; talks to other peers directly) or "client" (through a
    router given in ``connect``)."""
    listen: tuple[str, ...] | None = None
    """Endpoints to listen on, e.g. ``tcp/127.0.0.1:7447``; None keeps Zenoh's default (all
    interfaces, a random port), ``()`` listens nowhere."""
    connect: tuple[str, ...] = ()
    """Endpoints to connect to, e.g. ``tcp/192.168.1.10:7447``."""
    multicast: bool = False
    """Multicast scouting (automatic discovery on the LAN). Off by default: a flight vehicle
    should only talk to the endpoints it was told about, and tests must stay on loopback."""
    vehicle: str = DEFAULT_VEHICLE
    """Vehicle name: the ``<vehicle>`` of every key."""
    camera: str = DEFAULT_CAMERA
    """Camera name: the ``<name>`` of the camera and mask keys."""
    encoding: str = "jpeg"
    """Camera image encoding, "jpeg" or "raw" (the last part of the camera key)."""
    jpeg_quality: int = DEFAULT_JPEG_QUALITY
    """JPEG quality of published frames (1-100)."""
    status_hz: float = DEFAULT_STATUS_HZ
    """Most status publications per second."""

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"zenoh mode must be one of {', '.join(MODES)}, got {self.mode!r}")
        if self.encoding not in ENCODINGS:
            raise ValueError(
                f"encoding must be one of {', '.join(ENCODINGS)}, got {self.encoding!r}"
            )
        for name in ("vehicle", "camera"):
            check_name(getattr(self, name), name)
        for name in ("listen", "connect"):
            value = getattr(self, name)
            if value is None:
                continue
            if isinstance(value, str) or not all(isinstance(e, str) for e in value):
                raise ValueError(f"{name} must be a list of endpoint strings, got {value!r}")
            object.__setattr__(self, name, tuple(value))
            for ep in value:
                if "/" not in ep or ep.startswith("/") or ep.endswith("/"):
                    raise ValueError(
                        f"{name} endpoint must look like tcp/127.0.0.1:7447, got {ep!r}"
                    )
        if self.mode == "client" and not self.connect and not self.multicast:
            raise ValueError("zenoh client mode needs a router: give --connect or --multicast")
        if isinstance(self.jpeg_quality, bool) or not 1 <= int(self.jpeg_quality) <= 100:
            raise ValueError(f"jpeg_quality must be in 1..100, got {self.jpeg_quality!r}")
        if not (math.isfinite(self.status_hz) and self.status_hz > 0):
            raise ValueError(f"status_hz must be a positive number, got {self.status_hz!r}")

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ZenohSettings:
        """Settings from a mapping of field names (unknown keys are an error)."""
        names = {f.name for f in fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise ValueError(f"unknown zenoh setting(s) {sorted(unknown)}; valid: {sorted(names)}")
        return cls(**d)

    @classmethod
    def from_file(cls, path: str | Path) -> ZenohSettings:
        """Settings from a ``.json`` or ``.toml`` file holding the field names as keys."""
        p = Path(path)
        if not p.is_file():
            raise ValueError(f"zenoh settings file {str(p)!r} does not exist")
        try:
            if p.suffix.lower() == ".toml":
                data = tomllib.loads(p.read_text(encoding="utf-8"))
            elif p.suffix.lower() == ".json":
                data = json.loads(p.read_text(encoding="utf-8"))
            else:
                raise ValueError(f"zenoh settings file must end in .json or .toml, got {str(p)!r}")
        except (json.JSONDecodeError, tomllib.TOMLDecodeError) as e:
            raise ValueError(f"zenoh settings file {str(p)!r} is not valid: {e}") from None
        if not isinstance(data, dict):
            raise ValueError(f"zenoh settings file {str(p)!r} must hold an object of settings")
        return cls.from_dict(data)

    def with_overrides(self, **overrides: Any) -> ZenohSettings:
        """A copy with the given fields replaced; None values are ignored (flag not given)."""
        return replace(self, **{k: v for k, v in overrides.items() if v is not None})

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        for name in ("listen", "connect"):
            if d[name] is not None:
                d[name] = list(d[name])
        return d

    def to_config(self) -> zenoh.Config:
        """The ``zenoh.Config`` of these settings (JSON5 values through ``insert_json5``)."""
        c = zenoh.Config()
        c.insert_json5("mode", json.dumps(self.mode))
        if self.listen is not None:
            c.insert_json5("listen/endpoints", json.dumps(list(self.listen)))
        if self.connect:
            c.insert_json5("connect/endpoints", json.dumps(list(self.connect)))
        c.insert_json5("scouting/multicast/enabled", json.dumps(self.multicast))
        return c


def check_name(name: str, what: str = "name") -> str:
    """A vehicle or camera name must be one non-empty key chunk without wildcards."""
    if not isinstance(name, str) or not name or _BAD_NAME_CHARS & set(name) or name.strip() != name:
        raise ValueError(
            f"{what} must be a non-empty name without spaces at the ends or any of "
            f"{''.join(sorted(_BAD_NAME_CHARS))}, got {name!r}"
        )
    return name


def add_zenoh_arguments(parser: argparse.ArgumentParser | Any, camera: bool = True) -> None:
    """Register the Zenoh flags (all default to None = "not given", see :func:`settings_from_args`).

    ``camera=False`` leaves out the camera name and encoding flags (for tools without a camera).
    """
    g = parser.add_argument_group("zenoh")
    g.add_argument("--zenoh-config", type=Path, default=None, metavar="FILE",
                   help="zenoh settings file (.json or .toml, keys as the flags below); "
                        "flags override it")
    g.add_argument("--zenoh-mode", choices=MODES, default=None, help="session mode (default peer)")
    g.add_argument("--listen", action="append", default=None, metavar="ENDPOINT",
                   help="listen endpoint, e.g. tcp/127.0.0.1:7447 (repeatable; default: "
                        "zenoh's, all interfaces)")
    g.add_argument("--connect", action="append", default=None, metavar="ENDPOINT",
                   help="endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable)")
    g.add_argument("--multicast", action=argparse.BooleanOptionalAction, default=None,
                   help="multicast scouting on the LAN (default off)")
    g.add_argument("--vehicle", default=None, help=f"vehicle name in the keys "
                                                   f"(default {DEFAULT_VEHICLE})")
    if camera:
        g.add_argument("--camera", default=None, help=f"camera name in the keys "
                                                      f"(default {DEFAULT_CAMERA})")
        g.add_argument("--encoding", choices=ENCODINGS, default=None,
                       help="camera image encoding (default jpeg)")


def settings_from_args(args: argparse.Namespace) -> ZenohSettings:
    """Defaults, then ``--zenoh-config``, then the flags given (ValueError on bad values)."""
    path = getattr(args, "zenoh_config", None)
    base = ZenohSettings.from_file(path) if path is not None else ZenohSettings()
    listen = getattr(args, "listen", None)
    connect = getattr(args, "connect", None)
    return base.with_overrides(
        mode=getattr(args, "zenoh_mode", None),
        listen=None if listen is None else tuple(listen),
        connect=None if connect is None else tuple(connect),
        multicast=getattr(args, "multicast", None),
        vehicle=getattr(args, "vehicle", None),
        camera=getattr(args, "camera", None),
        encoding=getattr(args, "encoding", None),
    )


class ZenohOpenError(ValueError):
    """The session could not be opened (bad endpoint, port in use, ...); one-line message."""


def free_tcp_port() -> int:
    """A TCP port on 127.0.0.1 that is free right now (for loopback sessions and tests)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def loopback_pair(port: int | None = None, **common: Any) -> tuple[ZenohSettings, ZenohSettings]:
    """Settings of two peers on loopback, scouting off: the first listens on ``127.0.0.1:port``
    (a free port by default), the second listens nowhere and connects to it."""
    p = free_tcp_port() if port is None else port
    ep = f"tcp/127.0.0.1:{p}"
    return (ZenohSettings(listen=(ep,), multicast=False, **common),
            ZenohSettings(listen=(), connect=(ep,), multicast=False, **common))


def wait_connected(session: zenoh.Session, timeout_s: float = 5.0) -> bool:
    """Wait until the session has at least one peer or router; False after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        info = session.info
        if list(info.peers_zid()) or list(info.routers_zid()):
            return True
        time.sleep(0.01)
    return False


def open_session(settings: ZenohSettings) -> zenoh.Session:
    """Open a session (use it as a context manager, or ``close()`` it)."""
    try:
        return zenoh.open(settings.to_config())
    except zenoh.ZError as e:
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise ZenohOpenError(f"cannot open the zenoh session: {first}") from None


# --- keys --------------------------------------------------------------------------------------

KEY_ROOT = "cade"
"""First chunk of every key."""


def camera_key(vehicle: str, camera: str, encoding: str = "jpeg") -> str:
    """``cade/<vehicle>/camera/<camera>/<encoding>``."""
    if encoding not in ENCODINGS:
        raise ValueError(f"encoding must be one of {', '.join(ENCODINGS)}, got {encoding!r}")
    return f"{KEY_ROOT}/{check_name(vehicle, 'vehicle')}/camera/{check_name(camera, 'camera')}/" \
           f"{encoding}"


def mask_key(vehicle: str, camera: str) -> str:
    """``cade/<vehicle>/camera/<camera>/mask``: ground-truth water mask (simulator only)."""
    return f"{KEY_ROOT}/{check_name(vehicle, 'vehicle')}/camera/{check_name(camera, 'camera')}/mask"


def decision_key(vehicle: str) -> str:
    """``cade/<vehicle>/decision``: one JSON decision record per decision."""
    return f"{KEY_ROOT}/{check_name(vehicle, 'vehicle')}/decision"


def status_key(vehicle: str) -> str:
    """``cade/<vehicle>/status``: the runtime status JSON (rate-limited)."""
    return f"{KEY_ROOT}/{check_name(vehicle, 'vehicle')}/status"


def runtime_token_key(vehicle: str) -> str:
    """``cade/<vehicle>/runtime``: liveliness token held while a runtime runs."""
    return f"{KEY_ROOT}/{check_name(vehicle, 'vehicle')}/runtime"


# --- frame attachment --------------------------------------------------------------------------

HEADER_VERSION = 1
"""Version byte of :class:`FrameHeader`; a receiver drops frames of another version."""
_HEADER = struct.Struct("<BBBxIIQd")
"""version u8, encoding u8, channels u8, pad, width u32, height u32, seq u64, t_capture f64."""
ENCODING_CODES = {"jpeg": 0, "raw": 1}
"""Encoding byte of the header."""
_CODE_ENCODINGS = {v: k for k, v in ENCODING_CODES.items()}


class FrameFormatError(ValueError):
    """A frame's attachment or payload cannot be decoded (the frame is dropped)."""


@dataclass(frozen=True)
class FrameHeader:
    """The attachment of every camera and mask sample."""

    seq: int
    """Sequence number, +1 per published frame of a stream (a restart begins at 0 again)."""
    t_capture: float
    """Capture time, wall clock seconds since the epoch (comparable across machines only as
    far as their clocks agree)."""
    encoding: str
    """"jpeg" or "raw"."""
    width: int
    """Image width in pixels."""
    height: int
    """Image height in pixels."""
    channels: int
    """3 for RGB images, 1 for masks."""

    SIZE = _HEADER.size
    """Encoded size in bytes (28)."""

    def to_bytes(self) -> bytes:
        return _HEADER.pack(HEADER_VERSION, ENCODING_CODES[self.encoding], self.channels,
                            self.width, self.height, self.seq, self.t_capture)

    @classmethod
    def from_bytes(cls, data: bytes) -> FrameHeader:
        if len(data) != _HEADER.size:
            raise FrameFormatError(f"attachment of {len(data)} bytes, expected {_HEADER.size}")
        version, code, channels, width, height, seq, t = _HEADER.unpack(data)
        if version != HEADER_VERSION:
            raise FrameFormatError(f"attachment version {version}, expected {HEADER_VERSION}")
        if code not in _CODE_ENCODINGS:
            raise FrameFormatError(f"unknown encoding code {code}")
        if channels not in (1, 3) or width == 0 or height == 0:
            raise FrameFormatError(f"bad image shape {width}x{height}x{channels}")
        return cls(seq, t, _CODE_ENCODINGS[code], width, height, channels)

    @property
    def raw_size(self) -> int:
        return self.width * self.height * self.channels


def encode_image(img: np.ndarray, encoding: str, jpeg_quality: int = DEFAULT_JPEG_QUALITY,
                 seq: int = 0, t_capture: float | None = None) -> tuple[bytes, FrameHeader]:
    """Payload and header of an RGB ``(H, W, 3)`` or mask ``(H, W)`` uint8/bool image."""
    a = np.asarray(img)
    if a.dtype == np.bool_:
        a = a.astype(np.uint8)
    if a.dtype != np.uint8 or a.ndim not in (2, 3) or (a.ndim == 3 and a.shape[2] != 3):
        raise ValueError(f"image must be uint8 (H, W, 3) RGB or (H, W) mask, got "
                         f"{a.dtype} {a.shape}")
    channels = 1 if a.ndim == 2 else 3
    h, w = a.shape[:2]
    if encoding == "raw":
        payload = np.ascontiguousarray(a).tobytes()
    elif encoding == "jpeg":
        ok, buf = cv2.imencode(".jpg", a if channels == 1 else cv2.cvtColor(a, cv2.COLOR_RGB2BGR),
                               [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)])
        if not ok:
            raise ValueError(f"cannot JPEG-encode an image of shape {a.shape}")
        payload = buf.tobytes()
    else:
        raise ValueError(f"encoding must be one of {', '.join(ENCODINGS)}, got {encoding!r}")
    header = FrameHeader(seq, time.time() if t_capture is None else t_capture, encoding, w, h,
                         channels)
    return payload, header


def decode_image(payload: bytes, header: FrameHeader) -> np.ndarray:
    """The image of a payload: RGB ``(H, W, 3)`` or mask ``(H, W)`` uint8; FrameFormatError."""
    shape = (header.height, header.width) + ((3,) if header.channels == 3 else ())
    if header.encoding == "raw":
        if len(payload) != header.raw_size:
            raise FrameFormatError(f"raw payload of {len(payload)} bytes, expected "
                                   f"{header.raw_size} for {header.width}x{header.height}x"
                                   f"{header.channels}")
        return np.frombuffer(payload, dtype=np.uint8).reshape(shape)
    flag = cv2.IMREAD_GRAYSCALE if header.channels == 1 else cv2.IMREAD_COLOR
    img = cv2.imdecode(np.frombuffer(payload, dtype=np.uint8), flag) if payload else None
    if img is None:
        raise FrameFormatError(f"corrupt JPEG payload ({len(payload)} bytes)")
    if img.shape[:2] != shape[:2]:
        raise FrameFormatError(f"JPEG of {img.shape[1]}x{img.shape[0]}, header says "
                               f"{header.width}x{header.height}")
    return img if header.channels == 1 else cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


# --- camera publisher --------------------------------------------------------------------------


class CameraPublisher:
    """Publishes camera frames on :func:`camera_key` and masks on :func:`mask_key`.

    Frames and masks share one sequence counter: a mask published with a frame carries the
    frame's sequence number and capture time.
    """

    def __init__(self, session: zenoh.Session, settings: ZenohSettings) -> None:
        self.settings = settings
        self.key = camera_key(settings.vehicle, settings.camera, settings.encoding)
        self.mask_key = mask_key(settings.vehicle, settings.camera)
        enc = zenoh.Encoding.IMAGE_JPEG if settings.encoding == "jpeg" else \
            zenoh.Encoding.APPLICATION_OCTET_STREAM
        # camera frames: drop under congestion (a stale frame is worthless), send at once
        self._pub = session.declare_publisher(
            self.key, encoding=enc, congestion_control=zenoh.CongestionControl.DROP, express=True)
        self._mask_pub = session.declare_publisher(
            self.mask_key, encoding=zenoh.Encoding.APPLICATION_OCTET_STREAM,
            congestion_control=zenoh.CongestionControl.DROP, express=True)
        self.seq = 0
        """Sequence number of the next frame."""
        self.published = 0
        self.bytes_published = 0

    def publish(self, rgb: np.ndarray, t_capture: float | None = None,
                mask: np.ndarray | None = None) -> int:
        """Put one RGB frame (and its ground-truth mask, raw 0/1); returns its sequence number."""
        t = time.time() if t_capture is None else t_capture
        seq = self.seq
        payload, header = encode_image(rgb, self.settings.encoding, self.settings.jpeg_quality,
                                       seq, t)
        if header.channels != 3:
            raise ValueError(f"camera frames must be RGB (H, W, 3), got shape {np.shape(rgb)}")
        if mask is not None:
            mpay, mhead = encode_image(np.asarray(mask) > 0, "raw", seq=seq, t_capture=t)
            self._mask_pub.put(mpay, attachment=mhead.to_bytes())
        self._pub.put(payload, attachment=header.to_bytes())
        self.seq += 1
        self.published += 1
        self.bytes_published += len(payload)
        return seq

    def close(self) -> None:
        self._pub.undeclare()
        self._mask_pub.undeclare()


# --- frame source ------------------------------------------------------------------------------

STREAMS = ("camera", "mask")
"""What a :class:`ZenohFrameSource` subscribes to: camera images, or ground-truth masks."""
POLL_S = 0.002
"""Sleep between polls of the ring channel while iterating."""


@dataclass
class SourceCounters:
    received: int = 0
    """Samples taken from the ring channel (older ones it overwrote are not counted here)."""
    decoded: int = 0
    """Samples decoded into frames."""
    dropped_corrupt: int = 0
    """Samples dropped: bad attachment, corrupt JPEG, wrong-size raw payload."""
    seq_gaps: int = 0
    """Frames missing between consecutive received sequence numbers (ring overwrite when the
    consumer is slower than the camera, or loss)."""
    seq_resets: int = 0
    """Times the sequence number went backwards (publisher restarted)."""
    last_error: str | None = None
    """Why the last dropped sample was dropped."""


@dataclass
class _Latest:
    frame: Frame | None = None
    mono_receive: float | None = None
    last_seq: int | None = None


class ZenohFrameSource:
    """A live :class:`~runtime.sources.FrameSource` on a Zenoh camera (or mask) key.

    ``latest()`` takes the newest sample from the ring channel (if a new one arrived), decodes
    it in the caller's thread and returns the newest good frame (None before the first). A
    corrupt sample is dropped and counted and the previous frame is returned again, so its age
    grows. Frames: ``id`` = sequence number, ``t_capture`` = capture time (wall clock),
    ``meta`` with ``seq``, ``t_receive`` (wall clock when taken from the channel), ``key``.
    For ``stream="mask"`` the frame's ``mask`` is the bool water mask and ``rgb`` its picture.
    """

    def __init__(self, session: zenoh.Session, settings: ZenohSettings, stream: str = "camera",
                 own_session: bool = False) -> None:
        if stream not in STREAMS:
            raise ValueError(f"stream must be one of {', '.join(STREAMS)}, got {stream!r}")
        self.settings = settings
        self.stream = stream
        self.key = (camera_key(settings.vehicle, settings.camera, settings.encoding)
                    if stream == "camera" else mask_key(settings.vehicle, settings.camera))
        self._session = session
        self._own_session = own_session
        self._sub = session.declare_subscriber(self.key, zenoh.handlers.RingChannel(1))
        self._lock = threading.Lock()
        self._state = _Latest()
        self.counters = SourceCounters()
        self._closed = False

    @classmethod
    def open(cls, settings: ZenohSettings, stream: str = "camera") -> ZenohFrameSource:
        """A source on its own session (closed with the source)."""
        session = open_session(settings)
        try:
            return cls(session, settings, stream, own_session=True)
        except Exception:
            session.close()
            raise

    def _take(self) -> None:
        """Decode the newest sample, if a new one arrived (caller holds the lock)."""
        sample = self._sub.try_recv()
        if sample is None:
            return
        mono, wall = time.monotonic(), time.time()
        c = self.counters
        c.received += 1
        try:
            att = sample.attachment
            if att is None:
                raise FrameFormatError("sample without attachment")
            header = FrameHeader.from_bytes(att.to_bytes())
            expected = 3 if self.stream == "camera" else 1
            if header.channels != expected:
                raise FrameFormatError(f"{header.channels}-channel image on the {self.stream} "
                                       f"key, expected {expected}")
            img = decode_image(sample.payload.to_bytes(), header)
        except FrameFormatError as e:
            c.dropped_corrupt += 1
            c.last_error = str(e)
            return
        st = self._state
        if st.last_seq is not None:
            if header.seq > st.last_seq + 1:
                c.seq_gaps += header.seq - st.last_seq - 1
            elif header.seq <= st.last_seq:
                c.seq_resets += 1
        st.last_seq = header.seq
        meta = {"source": "zenoh", "key": self.key, "seq": header.seq, "t_receive": wall,
                "encoding": header.encoding}
        if self.stream == "camera":
            frame = Frame(header.seq, header.t_capture, img, meta=meta)
        else:
            mask = img > 0
            vis = np.repeat((mask * np.uint8(255))[..., None], 3, axis=2)
            frame = Frame(header.seq, header.t_capture, vis, mask=mask, meta=meta)
        st.frame, st.mono_receive = frame, mono
        c.decoded += 1

    def latest(self) -> Frame | None:
        """The newest decoded frame (decoding a newly arrived sample first); None before any."""
        with self._lock:
            if not self._closed:
                self._take()
            return self._state.frame

    def frame_age_s(self, now: float | None = None) -> float | None:
        """Seconds from the newest good frame's capture (sender's clock) to ``now`` (wall)."""
        f = self._state.frame
        return None if f is None else (time.time() if now is None else now) - f.t_capture

    def receive_age_s(self) -> float | None:
        """Seconds (local monotonic clock) since the newest good frame was received.

        As of the last :meth:`latest` call: the watchdog calls ``latest()`` every tick.
        """
        m = self._state.mono_receive
        return None if m is None else time.monotonic() - m

    def wait_frame(self, timeout_s: float) -> Frame | None:
        """Poll until a frame newer than the current one arrives, or ``timeout_s`` passes."""
        before = self._state.frame
        deadline = time.monotonic() + timeout_s
        while True:
            f = self.latest()
            if f is not None and f is not before:
                return f
            if time.monotonic() >= deadline or self._closed:
                return None
            time.sleep(POLL_S)

    def __iter__(self) -> Iterator[Frame]:
        """Each new frame as it arrives (the newest; older ones are skipped) until closed."""
        while not self._closed:
            f = self.wait_frame(timeout_s=0.1)
            if f is not None:
                yield f

    def info(self) -> dict[str, Any]:
        age = self.frame_age_s()
        rage = self.receive_age_s()
        return {"kind": "zenoh", "key": self.key, "stream": self.stream,
                "settings": self.settings.to_dict(), **asdict(self.counters),
                "last_seq": self._state.last_seq,
                "frame_age_s": age, "receive_age_s": rage, "truncated": False}

    def close(self) -> None:
        with self._lock:
            if self._closed:
                return
            self._closed = True
            self._sub.undeclare()
            if self._own_session:
                self._session.close()


# --- runtime publications ----------------------------------------------------------------------


def to_json_bytes(obj: Any) -> bytes:
    """Compact JSON of a record (numpy values converted, non-finite floats as null)."""
    try:
        text = json.dumps(obj, default=json_default, separators=(",", ":"), allow_nan=False)
    except ValueError:  # NaN/inf somewhere: same rule as the decision record
        text = json.dumps(finite_or_none(json.loads(json.dumps(obj, default=json_default))),
                          separators=(",", ":"), allow_nan=False)
    return text.encode("utf-8")


class DecisionPublisher:
    """Puts decision records on :func:`decision_key` and status on :func:`status_key`.

    Holds the liveliness token :func:`runtime_token_key` from construction to :meth:`close`,
    so monitors see whether a runtime is up (:func:`live_runtimes`).
    """

    def __init__(self, session: zenoh.Session, settings: ZenohSettings) -> None:
        self.settings = settings
        self.decision_key = decision_key(settings.vehicle)
        self.status_key = status_key(settings.vehicle)
        self.token_key = runtime_token_key(settings.vehicle)
        js = zenoh.Encoding.APPLICATION_JSON
        self._decision = session.declare_publisher(self.decision_key, encoding=js)
        self._status = session.declare_publisher(self.status_key, encoding=js)
        self._token = session.liveliness().declare_token(self.token_key)
        self.min_status_interval_s = 1.0 / settings.status_hz
        self._last_status: float | None = None
        self.decisions_published = 0
        self.statuses_published = 0
        self._closed = False

    def publish_decision(self, record: dict[str, Any]) -> None:
        """One decision record (``Decision.record()``) as JSON."""
        self._decision.put(to_json_bytes(record))
        self.decisions_published += 1

    def publish_status(self, status: dict[str, Any], force: bool = False,
                       now: float | None = None) -> bool:
        """Status JSON, at most ``status_hz`` per second unless ``force``; True when sent."""
        t = time.monotonic() if now is None else now
        if not force and self._last_status is not None and \
                t - self._last_status < self.min_status_interval_s:
            return False
        self._status.put(to_json_bytes(status))
        self._last_status = t
        self.statuses_published += 1
        return True

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._token.undeclare()
        self._decision.undeclare()
        self._status.undeclare()


def live_runtimes(session: zenoh.Session, timeout_s: float = 1.0) -> list[str]:
    """Vehicle names whose runtime liveliness token is currently declared."""
    replies = session.liveliness().get(f"{KEY_ROOT}/*/runtime", timeout=timeout_s)
    out = []
    for reply in replies:
        if reply.ok is not None:
            out.append(str(reply.ok.key_expr).split("/")[1])
    return sorted(set(out))


def parse_json_sample(sample: zenoh.Sample) -> dict[str, Any]:
    """The JSON object of a decision or status sample."""
    return json.loads(sample.payload.to_bytes())

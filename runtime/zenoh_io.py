"""Zenoh camera streaming and runtime publications (docs/zenoh.md, docs/contracts.md §4).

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
import hashlib
import hmac
import json
import math
import socket
import stat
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

from cade.runtime.imageio import (
    DEFAULT_MAX_PIXELS,
    ImageError,
    ImageLimits,
    decode_image_bytes,
)
from cade.runtime.imageio import read_header as read_image_header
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
DEFAULT_MAX_PAYLOAD_BYTES = 8 * 1024 * 1024
"""Largest camera payload accepted (a 1920x1080 raw RGB frame is 6.2 MB)."""
ATTACHMENT_MARGIN_BYTES = 64 * 1024
"""Room above ``max_payload_bytes`` for the attachment and Zenoh's own framing when the
session's receive limit (``transport/link/rx/max_message_size``) is derived from it."""
DEFAULT_FRAME_MAX_AGE_S = 2.0
"""With frame authentication: a signed frame captured longer ago than this (or this far in the
future), by the receiver's wall clock, is refused as a replay."""
MIN_FRAME_KEY_BYTES = 32
"""Shortest frame-authentication key (HMAC-SHA256 wants at least its 32-byte output size)."""
PATH_SETTINGS = ("frame_key_file", "tls_root_ca", "tls_certificate", "tls_private_key",
                 "password_file", "credentials_file")
"""Settings that name files; relative paths in a settings file are relative to that file."""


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
    max_payload_bytes: int = DEFAULT_MAX_PAYLOAD_BYTES
    """Camera payloads over this size are dropped unread; the session's receive limit is set
    from it too, so Zenoh never reassembles a larger message."""
    max_pixels: int = DEFAULT_MAX_PIXELS
    """Camera frames of more pixels (from the frame header and the JPEG header, before
    decoding) are dropped."""
    frame_key_file: str | None = None
    """Frame authentication: a file holding a secret key (at least 32 bytes, readable by its
    owner only). Publishers sign every frame (HMAC-SHA256 over key, attachment and payload);
    the runtime drops unsigned, forged and replayed frames and counts them."""
    frame_max_age_s: float = DEFAULT_FRAME_MAX_AGE_S
    """With frame authentication: signed frames captured longer ago (or further ahead) than
    this by the receiver's wall clock are refused as replays."""
    tls_root_ca: str | None = None
    """TLS: the certificate authority (PEM) that signed every node's certificate. Setting the
    three ``tls_*`` files turns on TLS with mutual authentication: every endpoint must then be
    ``tls/...`` and a peer without a certificate of this CA cannot connect."""
    tls_certificate: str | None = None
    """TLS: this node's certificate (PEM; its common name is the node's identity in
    ``access_control``)."""
    tls_private_key: str | None = None
    """TLS: this node's private key (PEM)."""
    user: str | None = None
    """User/password authentication: this node's user name (with ``password_file``)."""
    password_file: str | None = None
    """User/password authentication: a file holding this node's password."""
    credentials_file: str | None = None
    """User/password authentication on a listening node: a file of ``user:password`` lines,
    the only credentials it accepts."""
    access_control: dict[str, Any] | None = None
    """Zenoh's ``access_control`` object (rules, subjects, policies), passed verbatim: which
    peer may put or subscribe on which keys (example in configs/zenoh/)."""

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
        self._check_security()

    def _check_security(self) -> None:
        for name in ("max_payload_bytes", "max_pixels"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"{name} must be a positive integer, got {v!r}")
        if not (isinstance(self.frame_max_age_s, int | float) and
                math.isfinite(self.frame_max_age_s) and self.frame_max_age_s > 0):
            raise ValueError(f"frame_max_age_s must be a positive number, got "
                             f"{self.frame_max_age_s!r}")
        for name in PATH_SETTINGS + ("user",):
            v = getattr(self, name)
            if v is not None and (not isinstance(v, str) or not v):
                raise ValueError(f"{name} must be a non-empty string, got {v!r}")
        tls = [self.tls_root_ca, self.tls_certificate, self.tls_private_key]
        if any(tls) and not all(tls):
            raise ValueError("TLS needs all of tls_root_ca, tls_certificate and tls_private_key")
        if all(tls):
            plain = [ep for ep in (self.listen or ()) + self.connect if not ep.startswith("tls/")]
            if plain:
                raise ValueError(f"with TLS every endpoint must be tls/..., got {plain}")
        if (self.user is None) != (self.password_file is None):
            raise ValueError("user/password authentication needs both user and password_file")
        if self.credentials_file is not None and self.user is None:
            raise ValueError("credentials_file needs this node's own user and password_file")
        if self.access_control is not None and not isinstance(self.access_control, dict):
            raise ValueError("access_control must be an object (Zenoh's access_control "
                             "section: rules, subjects, policies)")

    @property
    def tls(self) -> bool:
        """TLS with mutual authentication is configured."""
        return self.tls_root_ca is not None

    def frame_key(self) -> bytes | None:
        """The frame-authentication key (None without ``frame_key_file``); ValueError."""
        return None if self.frame_key_file is None else load_frame_key(self.frame_key_file)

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
        for name in PATH_SETTINGS:  # relative to the settings file
            v = data.get(name)
            if isinstance(v, str) and v and not Path(v).is_absolute():
                data[name] = str(p.parent / v)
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
        # Zenoh reassembles fragmented messages up to 1 GiB by default: bound it by our limit
        c.insert_json5("transport/link/rx/max_message_size",
                       json.dumps(self.max_payload_bytes + ATTACHMENT_MARGIN_BYTES))
        try:
            self._insert_security(c)
        except zenoh.ZError as e:
            raise ValueError(f"zenoh security settings refused: {e}") from None
        return c

    def _insert_security(self, c: zenoh.Config) -> None:
        """TLS (mutual), user/password and access control into ``c``; ValueError naming a
        missing file."""
        for name in PATH_SETTINGS:
            v = getattr(self, name)
            if v is not None and not Path(v).is_file():
                raise ValueError(f"{name} {v!r} does not exist or is not a file")
        self.frame_key()  # a bad key file fails the session's opening, not its first frame
        if self.tls:
            tls = {"root_ca_certificate": self.tls_root_ca, "enable_mtls": True,
                   "verify_name_on_connect": True,
                   "listen_certificate": self.tls_certificate,
                   "listen_private_key": self.tls_private_key,
                   "connect_certificate": self.tls_certificate,
                   "connect_private_key": self.tls_private_key}
            c.insert_json5("transport/link/tls", json.dumps(tls))
            c.insert_json5("transport/link/protocols", json.dumps(["tls"]))
        if self.user is not None:
            assert self.password_file is not None
            password = Path(self.password_file).read_text(encoding="utf-8").strip()
            if not password:
                raise ValueError(f"password_file {self.password_file!r} is empty")
            usrpwd: dict[str, Any] = {"user": self.user, "password": password}
            if self.credentials_file is not None:
                usrpwd["dictionary_file"] = self.credentials_file
            c.insert_json5("transport/auth/usrpwd", json.dumps(usrpwd))
        if self.access_control is not None:
            c.insert_json5("access_control", json.dumps(self.access_control))


def check_name(name: str, what: str = "name") -> str:
    """A vehicle or camera name must be one non-empty key chunk without wildcards."""
    if not isinstance(name, str) or not name or _BAD_NAME_CHARS & set(name) or name.strip() != name:
        raise ValueError(
            f"{what} must be a non-empty name without spaces at the ends or any of "
            f"{''.join(sorted(_BAD_NAME_CHARS))}, got {name!r}"
        )
    return name


def load_frame_key(path: str | Path) -> bytes:
    """The secret key in ``path`` (surrounding whitespace stripped); ValueError with one line
    when the file is missing, too short, or readable by group or others."""
    p = Path(path)
    try:
        mode = p.stat().st_mode
        key = p.read_bytes().strip()
    except OSError as e:
        raise ValueError(f"frame key file {str(p)!r}: {e.strerror or e}") from None
    if mode & (stat.S_IRWXG | stat.S_IRWXO):
        raise ValueError(f"frame key file {str(p)!r} is accessible by group or others "
                         f"(mode {stat.S_IMODE(mode):o}): chmod 600 it")
    if len(key) < MIN_FRAME_KEY_BYTES:
        raise ValueError(f"frame key file {str(p)!r} holds {len(key)} bytes, at least "
                         f"{MIN_FRAME_KEY_BYTES} are needed (e.g. 64 hex digits)")
    return key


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
    g.add_argument("--frame-key-file", default=None, metavar="FILE",
                   help="frame authentication key (HMAC-SHA256; >= 32 bytes, mode 600): "
                        "publishers sign frames, the runtime drops unsigned/forged/replayed ones")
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
        frame_key_file=getattr(args, "frame_key_file", None),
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
        if not math.isfinite(t):
            raise FrameFormatError(f"capture time {t!r} is not a finite number")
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


def decode_image(payload: bytes, header: FrameHeader,
                 limits: ImageLimits | None = None) -> np.ndarray:
    """The image of a payload: RGB ``(H, W, 3)`` or mask ``(H, W)`` uint8; FrameFormatError.

    The header's size is checked against ``limits`` first; a JPEG payload must be a JPEG of
    exactly the header's size (read from the JPEG header, before decoding).
    """
    lim = limits or ImageLimits()
    shape = (header.height, header.width) + ((3,) if header.channels == 3 else ())
    try:
        lim.check_size(header.width, header.height, "frame")
        if header.encoding == "raw":
            if len(payload) != header.raw_size:
                raise FrameFormatError(f"raw payload of {len(payload)} bytes, expected "
                                       f"{header.raw_size} for {header.width}x{header.height}x"
                                       f"{header.channels}")
            return np.frombuffer(payload, dtype=np.uint8).reshape(shape)
        flag = cv2.IMREAD_GRAYSCALE if header.channels == 1 else cv2.IMREAD_COLOR
        img = decode_image_bytes(payload, lim, flag, expect_format="jpeg",
                                 expect_size=(header.width, header.height), what="payload")
    except ImageError as e:
        raise FrameFormatError(str(e)) from None
    return img if header.channels == 1 else cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


# --- frame authentication ----------------------------------------------------------------------

FRAME_TAG_SIZE = 32
"""Bytes of the HMAC-SHA256 tag that follows the frame header in a signed attachment."""
_MAC_CONTEXT = b"cade-frame-v1\x00"
"""Domain separation: a cade frame tag cannot be taken for any other use of the key."""


def frame_tag(key: bytes, key_expr: str, header: bytes, payload: bytes) -> bytes:
    """HMAC-SHA256 over the key expression, the 28-byte header and the payload.

    The key expression is covered so a signed mask cannot be replayed as a camera frame (or
    one vehicle's frames on another's key); the header covers sequence number and capture
    time, which the receiver's replay check relies on.
    """
    mac = hmac.new(key, _MAC_CONTEXT, hashlib.sha256)
    mac.update(key_expr.encode("utf-8") + b"\x00")
    mac.update(header)
    mac.update(payload)
    return mac.digest()


def split_attachment(att: bytes) -> tuple[FrameHeader, bytes, bytes | None]:
    """``(header, header bytes, tag or None)`` of an attachment: the header, optionally
    followed by a 32-byte tag (FrameFormatError for any other length)."""
    if len(att) == FrameHeader.SIZE:
        return FrameHeader.from_bytes(att), att, None
    if len(att) == FrameHeader.SIZE + FRAME_TAG_SIZE:
        head = att[:FrameHeader.SIZE]
        return FrameHeader.from_bytes(head), head, att[FrameHeader.SIZE:]
    raise FrameFormatError(f"attachment of {len(att)} bytes, expected {FrameHeader.SIZE} "
                           f"(or {FrameHeader.SIZE + FRAME_TAG_SIZE} signed)")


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
        self._key = settings.frame_key()
        self.signed = self._key is not None
        """Frames carry an HMAC tag (``frame_key_file`` is set)."""

    def _attachment(self, key_expr: str, payload: bytes, header: FrameHeader) -> bytes:
        head = header.to_bytes()
        return head if self._key is None else head + frame_tag(self._key, key_expr, head, payload)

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
            self._mask_pub.put(mpay, attachment=self._attachment(self.mask_key, mpay, mhead))
        self._pub.put(payload, attachment=self._attachment(self.key, payload, header))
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
"""Sleep between polls for a new frame while iterating."""
MAX_SEQ_GAP = 10_000
"""A forward jump of the sequence number larger than this counts once as a ``seq_jump``, not
as that many lost frames (one forged frame must not poison ``seq_gaps``)."""


@dataclass
class SourceCounters:
    received: int = 0
    """Samples that arrived on the key (every one is screened, see ``dropped_*``)."""
    decoded: int = 0
    """Samples decoded into frames."""
    dropped_corrupt: int = 0
    """Samples dropped: no or bad attachment, wrong encoding or channels for the key, not a
    JPEG of the header's size, corrupt JPEG, wrong-size raw payload."""
    dropped_oversize: int = 0
    """Samples dropped unread: payload over ``max_payload_bytes``, or an image over
    ``max_pixels`` or the aspect limit (by the frame header and the JPEG header)."""
    dropped_forged: int = 0
    """With frame authentication: samples without a tag, or whose tag does not verify."""
    dropped_replayed: int = 0
    """With frame authentication: correctly signed samples not newer than the last accepted
    one, or captured outside ``frame_max_age_s`` of the receiver's clock."""
    overwritten: int = 0
    """Accepted samples replaced by a newer one before ``latest()`` took them."""
    seq_gaps: int = 0
    """Frames missing between consecutive decoded sequence numbers (overwrites when the
    consumer is slower than the camera, or loss)."""
    seq_resets: int = 0
    """Times the sequence number went backwards (publisher restarted)."""
    seq_jumps: int = 0
    """Times the sequence number jumped forward by more than ``MAX_SEQ_GAP``."""
    last_error: str | None = None
    """Why the last dropped sample was dropped."""


class _Drop(Exception):
    """A sample refused by the screening; ``kind`` names the counter."""

    def __init__(self, kind: str, message: str) -> None:
        super().__init__(message)
        self.kind = kind


@dataclass
class _Candidate:
    """A sample that passed the screening, waiting for ``latest()`` to decode it."""

    header: FrameHeader
    payload: bytes
    mono: float
    wall: float


@dataclass
class _Latest:
    frame: Frame | None = None
    mono_receive: float | None = None
    last_seq: int | None = None


class ZenohFrameSource:
    """A live :class:`~runtime.sources.FrameSource` on a Zenoh camera (or mask) key.

    Two stages. **Screening**, in the subscriber callback on Zenoh's network thread, does only
    bounded work: payload size, attachment, encoding and channels for the key, pixel and aspect
    limits, the JPEG header's size (no decoding), and with a frame key the HMAC tag and the
    replay window. A refused sample is counted and never replaces the newest accepted one, so
    a flood of garbage, oversized or forged samples cannot starve the good frames. **Decoding**
    of the newest accepted sample happens in :meth:`latest`, in the caller's thread.

    ``latest()`` returns the newest good frame (None before the first); a sample that fails to
    decode is counted and the previous frame is returned again, so its age grows. Frames:
    ``id`` = sequence number, ``t_capture`` = capture time (wall clock), ``meta`` with ``seq``,
    ``t_receive`` (wall clock on arrival), ``key``, ``encoding``, ``authenticated``. For
    ``stream="mask"`` the frame's ``mask`` is the bool water mask and ``rgb`` its picture.
    """

    def __init__(self, session: zenoh.Session, settings: ZenohSettings, stream: str = "camera",
                 own_session: bool = False) -> None:
        if stream not in STREAMS:
            raise ValueError(f"stream must be one of {', '.join(STREAMS)}, got {stream!r}")
        self.settings = settings
        self.stream = stream
        self.key = (camera_key(settings.vehicle, settings.camera, settings.encoding)
                    if stream == "camera" else mask_key(settings.vehicle, settings.camera))
        self._encoding = settings.encoding if stream == "camera" else "raw"
        self._channels = 3 if stream == "camera" else 1
        self.limits = ImageLimits(max_pixels=settings.max_pixels,
                                  max_bytes=settings.max_payload_bytes)
        self._frame_key = settings.frame_key()
        self._last_order: tuple[float, int] | None = None
        self._session = session
        self._own_session = own_session
        self._lock = threading.Lock()  # consumers (latest) against each other and close
        self._inbox_lock = threading.Lock()  # the callback against the consumer
        self._pending: _Candidate | None = None
        self._state = _Latest()
        self.counters = SourceCounters()
        self._closed = False
        self._sub = session.declare_subscriber(
            self.key, zenoh.handlers.Callback(self._on_sample, indirect=False))

    @property
    def authenticated(self) -> bool:
        """Frames must carry a valid HMAC tag (``frame_key_file`` is set)."""
        return self._frame_key is not None

    @classmethod
    def open(cls, settings: ZenohSettings, stream: str = "camera") -> ZenohFrameSource:
        """A source on its own session (closed with the source)."""
        session = open_session(settings)
        try:
            return cls(session, settings, stream, own_session=True)
        except Exception:
            session.close()
            raise

    # --- screening (Zenoh's network thread: bounded work only) -------------------------------

    def _on_sample(self, sample: zenoh.Sample) -> None:
        mono, wall = time.monotonic(), time.time()
        try:
            cand = self._screen(sample, mono, wall)
        except _Drop as e:
            kind, why = e.kind, str(e)
        except Exception as e:  # nothing may escape into Zenoh's thread
            kind, why = "corrupt", f"{type(e).__name__}: {e}"
        else:
            with self._inbox_lock:
                self.counters.received += 1
                if self._pending is not None:
                    self.counters.overwritten += 1
                self._pending = cand
            return
        with self._inbox_lock:
            c = self.counters
            c.received += 1
            setattr(c, f"dropped_{kind}", getattr(c, f"dropped_{kind}") + 1)
            c.last_error = why

    def _screen(self, sample: zenoh.Sample, mono: float, wall: float) -> _Candidate:
        size = len(sample.payload)
        if size > self.settings.max_payload_bytes:
            raise _Drop("oversize", f"payload of {size} bytes is over the limit of "
                                    f"{self.settings.max_payload_bytes} bytes")
        att = sample.attachment
        if att is None:
            raise _Drop("corrupt", "sample without attachment")
        try:
            header, head, tag = split_attachment(att.to_bytes())
        except FrameFormatError as e:
            raise _Drop("corrupt", str(e)) from None
        if header.channels != self._channels or header.encoding != self._encoding:
            raise _Drop("corrupt", f"{header.encoding} {header.channels}-channel image on the "
                                   f"{self.stream} key, expected {self._encoding} "
                                   f"{self._channels}-channel")
        try:
            self.limits.check_size(header.width, header.height, "frame")
        except ImageError as e:
            raise _Drop("oversize", str(e)) from None
        payload = sample.payload.to_bytes()
        if self._frame_key is not None:
            self._authenticate(header, head, tag, payload, wall)
        if header.encoding == "raw" and len(payload) != header.raw_size:
            raise _Drop("corrupt", f"raw payload of {len(payload)} bytes, expected "
                                   f"{header.raw_size} for {header.width}x{header.height}x"
                                   f"{header.channels}")
        if header.encoding == "jpeg":
            try:
                head_img = read_image_header(payload)
            except ImageError as e:
                raise _Drop("corrupt", f"payload: {e}") from None
            if head_img.format != "jpeg" or (head_img.width, head_img.height) != \
                    (header.width, header.height):
                raise _Drop("corrupt", f"payload is a {head_img.format.upper()} of "
                                       f"{head_img.width}x{head_img.height}, the header says "
                                       f"JPEG of {header.width}x{header.height}")
        return _Candidate(header, payload, mono, wall)

    def _authenticate(self, header: FrameHeader, head: bytes, tag: bytes | None,
                      payload: bytes, wall: float) -> None:
        """HMAC tag, then the replay window: signed, fresh and newer than the last accepted."""
        assert self._frame_key is not None
        if tag is None:
            raise _Drop("forged", "unsigned frame (frame authentication is on)")
        if not hmac.compare_digest(tag, frame_tag(self._frame_key, self.key, head, payload)):
            raise _Drop("forged", "frame tag does not verify")
        age = wall - header.t_capture
        if not abs(age) <= self.settings.frame_max_age_s:
            raise _Drop("replayed", f"signed frame captured {age:.3f} s ago, outside "
                                    f"{self.settings.frame_max_age_s:g} s")
        order = (header.t_capture, header.seq)
        if self._last_order is not None and order <= self._last_order:
            raise _Drop("replayed", f"signed frame {header.seq} is not newer than the last "
                                    f"accepted one")
        self._last_order = order

    # --- decoding (the consumer's thread) ----------------------------------------------------

    def _take(self) -> None:
        """Decode the newest accepted sample, if a new one arrived (caller holds ``_lock``)."""
        with self._inbox_lock:
            cand, self._pending = self._pending, None
        if cand is None:
            return
        header = cand.header
        try:
            img = decode_image(cand.payload, header, self.limits)
        except FrameFormatError as e:
            with self._inbox_lock:
                self.counters.dropped_corrupt += 1
                self.counters.last_error = str(e)
            return
        st = self._state
        c = self.counters
        if st.last_seq is not None:
            gap = header.seq - st.last_seq - 1
            if gap > MAX_SEQ_GAP:
                c.seq_jumps += 1
            elif gap > 0:
                c.seq_gaps += gap
            elif gap < 0:
                c.seq_resets += 1
        st.last_seq = header.seq
        meta = {"source": "zenoh", "key": self.key, "seq": header.seq, "t_receive": cand.wall,
                "encoding": header.encoding, "authenticated": self.authenticated}
        if self.stream == "camera":
            frame = Frame(header.seq, header.t_capture, img, meta=meta)
        else:
            mask = img > 0
            vis = np.repeat((mask * np.uint8(255))[..., None], 3, axis=2)
            frame = Frame(header.seq, header.t_capture, vis, mask=mask, meta=meta)
        st.frame, st.mono_receive = frame, cand.mono
        c.decoded += 1

    def latest(self) -> Frame | None:
        """The newest decoded frame (decoding a newly accepted sample first); None before any."""
        with self._lock:
            if not self._closed:
                self._take()
            return self._state.frame

    def frame_age_s(self, now: float | None = None) -> float | None:
        """Seconds from the newest good frame's capture (sender's clock) to ``now`` (wall)."""
        f = self._state.frame
        return None if f is None else (time.time() if now is None else now) - f.t_capture

    def receive_age_s(self) -> float | None:
        """Seconds (local monotonic clock) since the newest good frame arrived.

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
        with self._inbox_lock:
            counters = asdict(self.counters)
        return {"kind": "zenoh", "key": self.key, "stream": self.stream,
                "settings": self.settings.to_dict(), **counters,
                "authenticated": self.authenticated, "tls": self.settings.tls,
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

"""Bounded image decoding: the size of an image is read from its header before any decoding.

One implementation for every image the runtime decodes — files and folders
(:mod:`cade.runtime.sources`) and Zenoh camera payloads (:mod:`cade.runtime.zenoh_io`):

* :func:`read_header` parses the format, width and height of a JPEG (the first SOF marker),
  PNG (IHDR) or BMP (BITMAPINFOHEADER) from the first bytes, without decoding pixels. Anything
  else (TIFF, WebP, GIF, garbage, a truncated header) is refused: OpenCV would decode far more
  formats than the runtime needs, each one more attack surface.
* :class:`ImageLimits` bounds what may be decoded: the encoded size in bytes, the pixel count
  (width x height) and the aspect ratio. The aspect bound matters as much as the pixel count:
  a 1x20000 PNG is only 20 000 pixels, but every picture of it drawn at a fixed panel height is
  3.8 million pixels wide (the "decompression bomb" of a 173-byte file).
* :func:`decode_image_bytes` checks the header against the limits (and, when given, against the
  expected format and size: a PNG on the JPEG key, or a JPEG whose size differs from the frame
  header, is refused before decoding), decodes, and checks that the decoded size is the one
  the header promised.
* :func:`read_image_file` checks the file size before reading it, then decodes the bytes.

Errors are :class:`ImageError` (a ``ValueError``) with a one-line message.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

FORMATS = ("jpeg", "png", "bmp")
"""Image formats the runtime decodes."""
DEFAULT_MAX_PIXELS = 3840 * 2160
"""Default pixel limit (width x height): a 4K UHD frame. The runtime resizes every frame to
128x128, so larger inputs only cost decoding time and memory."""
DEFAULT_MAX_ASPECT = 16.0
"""Default limit of max(width, height) / min(width, height); cameras are at most ~2.4:1."""
DEFAULT_MAX_FILE_BYTES = 64 * 1024 * 1024
"""Default limit of an image file's size in bytes."""

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_PNG_CHANNELS = {0: 1, 2: 3, 3: 3, 4: 2, 6: 4}
"""PNG colour type -> channels (palette images decode to 3 channels)."""
_JPEG_SOF = frozenset({0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE,
                       0xCF})
"""Start-of-frame markers (baseline, extended, progressive, lossless, arithmetic)."""
_JPEG_STANDALONE = frozenset({0x01, *range(0xD0, 0xD8)})
"""Markers without a length field (TEM, RST0-7)."""


class ImageError(ValueError):
    """An image that is not decoded: unknown format, bad header, over a limit, corrupt."""


@dataclass(frozen=True)
class ImageLimits:
    """What an image may cost to decode (checked on the header, before decoding)."""

    max_pixels: int = DEFAULT_MAX_PIXELS
    """Most pixels (width x height)."""
    max_aspect: float = DEFAULT_MAX_ASPECT
    """Largest ratio of the longer to the shorter side."""
    max_bytes: int = DEFAULT_MAX_FILE_BYTES
    """Largest encoded size in bytes."""

    def __post_init__(self) -> None:
        for name in ("max_pixels", "max_bytes"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"{name} must be a positive integer, got {v!r}")
        a = self.max_aspect
        if isinstance(a, bool) or not isinstance(a, int | float) or not 1.0 <= a < float("inf"):
            raise ValueError(f"max_aspect must be a finite number >= 1, got {a!r}")

    def check_size(self, width: int, height: int, what: str = "image") -> None:
        """ImageError when a ``width x height`` image is over the pixel or aspect limit."""
        if width < 1 or height < 1:
            raise ImageError(f"{what} of {width}x{height} pixels: empty")
        if width * height > self.max_pixels:
            raise ImageError(f"{what} of {width}x{height} = {width * height} pixels is over the "
                             f"limit of {self.max_pixels} pixels")
        if max(width, height) > self.max_aspect * min(width, height):
            raise ImageError(f"{what} of {width}x{height} pixels has an aspect ratio over "
                             f"{self.max_aspect:g}:1")

    def check_bytes(self, n: int, what: str = "image") -> None:
        if n > self.max_bytes:
            raise ImageError(f"{what} of {n} bytes is over the limit of {self.max_bytes} bytes")


@dataclass(frozen=True)
class ImageHeader:
    """What the first bytes of an image say about it."""

    format: str
    """"jpeg", "png" or "bmp"."""
    width: int
    height: int
    channels: int
    """Channels as stored (1 grey, 2 grey + alpha, 3 colour, 4 colour + alpha)."""


def _jpeg_header(data: bytes) -> ImageHeader:
    """Walk the JPEG markers to the first start-of-frame (never past the data)."""
    i, n = 2, len(data)
    while True:
        while i < n and data[i] != 0xFF:  # tolerate garbage between segments, as decoders do
            i += 1
        while i < n and data[i] == 0xFF:  # fill bytes
            i += 1
        if i >= n:
            raise ImageError("JPEG without a frame header (SOF marker)")
        marker = data[i]
        i += 1
        if marker in _JPEG_STANDALONE:
            continue
        if marker in (0xD9, 0xDA):  # end of image / start of scan before any frame header
            raise ImageError("JPEG without a frame header before its scan data")
        if i + 2 > n:
            raise ImageError("JPEG truncated inside a marker segment")
        length = struct.unpack_from(">H", data, i)[0]
        if length < 2:
            raise ImageError(f"JPEG marker segment of length {length}")
        if marker in _JPEG_SOF:
            if length < 8 or i + 8 > n:
                raise ImageError("JPEG frame header truncated")
            height, width = struct.unpack_from(">HH", data, i + 3)
            channels = data[i + 7]
            if height == 0:
                raise ImageError("JPEG with height 0 (size given later by a DNL marker)")
            return ImageHeader("jpeg", width, height, channels)
        i += length


def _png_header(data: bytes) -> ImageHeader:
    if len(data) < 33:
        raise ImageError("PNG truncated before its IHDR chunk")
    length, kind = struct.unpack_from(">I4s", data, 8)
    if kind != b"IHDR" or length != 13:
        raise ImageError("PNG does not start with an IHDR chunk")
    width, height, _depth, colour = struct.unpack_from(">IIBB", data, 16)
    if colour not in _PNG_CHANNELS:
        raise ImageError(f"PNG with unknown colour type {colour}")
    return ImageHeader("png", width, height, _PNG_CHANNELS[colour])


def _bmp_header(data: bytes) -> ImageHeader:
    if len(data) < 30:
        raise ImageError("BMP truncated before its info header")
    info_size, width, height, _planes, bits = struct.unpack_from("<IiiHH", data, 14)
    if info_size < 40:
        raise ImageError(f"BMP with an unsupported info header of {info_size} bytes")
    return ImageHeader("bmp", abs(width), abs(height), max(1, bits // 8))


def read_header(data: bytes) -> ImageHeader:
    """Format and size of a JPEG, PNG or BMP image from its first bytes (ImageError if none)."""
    if data[:3] == b"\xff\xd8\xff":
        return _jpeg_header(data)
    if data[:8] == _PNG_SIGNATURE:
        return _png_header(data)
    if data[:2] == b"BM":
        return _bmp_header(data)
    raise ImageError("not a JPEG, PNG or BMP image")


def decode_image_bytes(data: bytes, limits: ImageLimits, flags: int = cv2.IMREAD_UNCHANGED,
                       expect_format: str | None = None,
                       expect_size: tuple[int, int] | None = None,
                       what: str = "image") -> np.ndarray:
    """Decode ``data`` (OpenCV's channel order, BGR) after checking its header.

    ``expect_format`` refuses another format; ``expect_size`` ``(width, height)`` refuses an
    image of another size — both before decoding. The decoded array must have the header's size.
    """
    limits.check_bytes(len(data), what)
    head = read_header(data)
    if expect_format is not None and head.format != expect_format:
        raise ImageError(f"{what} is a {head.format.upper()}, expected {expect_format.upper()}")
    if expect_size is not None and (head.width, head.height) != tuple(expect_size):
        raise ImageError(f"{head.format.upper()} of {head.width}x{head.height}, expected "
                         f"{expect_size[0]}x{expect_size[1]}")
    limits.check_size(head.width, head.height, what)
    if flags != cv2.IMREAD_UNCHANGED:
        flags |= cv2.IMREAD_IGNORE_ORIENTATION  # the header's size is the decoded size
    img = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), flags)
    if img is None or img.size == 0:
        raise ImageError(f"corrupt {head.format.upper()} ({len(data)} bytes)")
    if img.shape[:2] != (head.height, head.width):
        raise ImageError(f"{head.format.upper()} decoded to {img.shape[1]}x{img.shape[0]}, its "
                         f"header says {head.width}x{head.height}")
    return img


def read_image_file(path: str | Path, limits: ImageLimits,
                    flags: int = cv2.IMREAD_UNCHANGED) -> np.ndarray:
    """Read and decode an image file within ``limits`` (ImageError naming the file)."""
    p = Path(path)
    try:
        size = p.stat().st_size
        limits.check_bytes(size, str(p))
        with p.open("rb") as f:
            data = f.read(limits.max_bytes + 1)
    except OSError as e:
        raise ImageError(f"{p}: cannot be read ({e.strerror or e})") from None
    try:
        return decode_image_bytes(data, limits, flags)
    except ImageError as e:
        raise ImageError(f"{p}: {e}") from None

"""Hostile images for the bounded-decoding tests: tiny files that claim huge sizes."""

from __future__ import annotations

import struct
import zlib

import cv2
import numpy as np


def _chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))


def png_bomb(width: int, height: int, rows: int | None = None) -> bytes:
    """A valid RGB PNG of ``width x height`` zeros, or (``rows`` given) one whose pixel data
    stops after that many rows: a few hundred bytes either way for thin images."""
    n = height if rows is None else rows
    raw = (b"\x00" + b"\x00" * (3 * width)) * n
    return (b"\x89PNG\r\n\x1a\n"
            + _chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0))
            + _chunk(b"IDAT", zlib.compress(raw, 9)) + _chunk(b"IEND", b""))


def jpeg_with_size(width: int, height: int, real: tuple[int, int] = (16, 16)) -> bytes:
    """A small real JPEG whose frame header (SOF0) is patched to claim ``width x height``."""
    ok, buf = cv2.imencode(".jpg", np.full((real[1], real[0], 3), 90, np.uint8))
    assert ok
    data = bytearray(buf.tobytes())
    i = data.index(b"\xff\xc0")
    struct.pack_into(">HH", data, i + 5, height, width)
    return bytes(data)


def jpeg(width: int, height: int, seed: int = 0) -> bytes:
    """A real JPEG of ``width x height`` (noise, so it is not trivially small)."""
    rng = np.random.default_rng(seed)
    ok, buf = cv2.imencode(".jpg", rng.integers(0, 255, (height, width, 3), dtype=np.uint8))
    assert ok
    return buf.tobytes()

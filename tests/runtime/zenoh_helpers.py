"""What the Zenoh tests share: two connected loopback peers and a smooth test image."""

from __future__ import annotations

import time
from collections.abc import Iterator

import numpy as np
import pytest
import zenoh

from cade.runtime import zenoh_io as z
from cade.runtime.sources import Frame

RECV_TIMEOUT_S = 5.0


@pytest.fixture()
def sessions() -> Iterator[tuple[zenoh.Session, zenoh.Session, z.ZenohSettings]]:
    """(publisher side, subscriber side, settings) of two connected loopback peers."""
    listen, connect = z.loopback_pair()
    a = z.open_session(listen)
    b = z.open_session(connect)
    try:
        assert z.wait_connected(b, RECV_TIMEOUT_S)
        yield a, b, connect
    finally:
        b.close()
        a.close()


def smooth_image(h: int = 48, w: int = 64, seed: int = 0) -> np.ndarray:
    """A smooth RGB image (JPEG keeps it close)."""
    yy, xx = np.mgrid[0:h, 0:w]
    base = np.stack([xx * 255 / w, yy * 255 / h, np.full((h, w), 40 + seed * 10)], axis=2)
    return base.astype(np.uint8)


def warm(pub: z.CameraPublisher, src: z.ZenohFrameSource) -> Frame:
    """Publish until the source has a frame (the subscription has reached the publisher)."""
    deadline = time.monotonic() + RECV_TIMEOUT_S
    while time.monotonic() < deadline:
        pub.publish(smooth_image())
        f = src.wait_frame(0.05)
        if f is not None:
            return f
    raise AssertionError("no frame arrived")

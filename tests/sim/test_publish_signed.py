"""``cade-sim publish`` with a frame key: the real command signs, an authenticated runtime
source accepts its frames and refuses the same video published without the key."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from cade.runtime import zenoh_io as z
from tests.runtime.media import write_video

pytestmark = pytest.mark.timeout(120)


def _publish(video: Path, endpoint: str, *extra: str) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-m", "cade.sim.cli", "publish", "--video", str(video), "--fps", "20",
           "--frames", "20", "--listen", "tcp/127.0.0.1:0", "--connect", endpoint,
           "--no-multicast", *extra]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=90)


def test_publish_signs_frames_with_a_frame_key(tmp_path: Path) -> None:
    key = tmp_path / "frame.key"
    key.write_bytes(os.urandom(32).hex().encode())
    key.chmod(0o600)
    video = write_video(tmp_path / "v.avi", frames=20, fourcc="MJPG")
    listen, _ = z.loopback_pair()
    settings = listen.with_overrides(frame_key_file=str(key))
    with z.open_session(settings) as s:
        src = z.ZenohFrameSource(s, settings)
        signed = _publish(video, listen.listen[0], "--frame-key-file", str(key))
        assert signed.returncode == 0, signed.stderr
        assert "signed (frame key)" in signed.stderr
        time.sleep(0.2)
        c = src.counters
        assert src.latest() is not None and c.received >= 10 and c.dropped_forged == 0, c
        received, decoded = c.received, c.decoded
        unsigned = _publish(video, listen.listen[0])
        assert unsigned.returncode == 0, unsigned.stderr
        time.sleep(0.2)
        src.latest()
        assert c.decoded == decoded and c.dropped_forged == c.received - received >= 10, c
        src.close()

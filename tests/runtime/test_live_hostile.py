"""Hostile camera input against the live loop on the loopback rig (issue 12, finding 4):
a garbage flood no longer starves the loop into HOLD and LAND, and with frame authentication
injected frames get no decision. The rig is the one of ``tests/rig.py``
(``cade-sim vehicle`` + ``cade-sim camera`` processes, the live runtime in a thread)."""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np
import pytest

from cade.runtime.supervisor import Fault, FlightState, SupervisorConfig
from cade.runtime.zenoh_io import FrameHeader, encode_image, open_session
from tests.rig import Rig, RigOptions
from tests.runtime.bombs import jpeg, png_bomb
from tests.runtime.bundle_factory import make_bundle, policy_onnx

pytestmark = pytest.mark.timeout(180)
SPEEDUP = 2.0
FLOOD_S = 4.0
"""Wall seconds of flooding: 8 s of simulated flight, four times the LAND delay below."""
LAND_AFTER_S = 2.0


@pytest.fixture(scope="module")
def forward_bundle(tmp_path_factory: pytest.TempPathFactory) -> Path:
    bias = np.zeros(12)
    bias[[1, 4, 6, 10]] = 10.0  # vertical hold, yaw hold, forward, lateral hold
    return make_bundle(tmp_path_factory.mktemp("bundle") / "b",
                       policy=policy_onnx(logit_bias=bias))


def _rig(tmp: Path, bundle: Path, key: Path | None = None) -> Rig:
    opts = RigOptions(bundle, difficulty="easy", seed=1003, speedup=SPEEDUP, gt_mask=True,
                      shield=False, frame_key_file=key,
                      watchdog=SupervisorConfig(frame_age_limit_s=0.5, land_after_s=LAND_AFTER_S))
    return Rig(tmp, opts).start()


def _hostile(seq: int) -> list[tuple[bytes, bytes | None]]:
    """Garbage, wrong-format and wrong-size samples for the (raw, 1-channel) mask key."""
    head = FrameHeader(seq, time.time(), "raw", 128, 128, 1).to_bytes()
    return [(b"\x00" * 100, head), (b"x" * 500, None), (png_bomb(128, 128), head),
            (jpeg(32, 32), FrameHeader(seq, time.time(), "jpeg", 32, 32, 1).to_bytes()),
            (b"\x00" * 100, b"\x01" * 28),
            (b"", FrameHeader(seq, time.time(), "raw", 40000, 40000, 1).to_bytes())]


def _flood(rig: Rig, samples, seconds: float) -> int:
    sent = 0
    with open_session(rig.settings.with_overrides(listen=(), connect=rig.settings.listen)) as s:
        pub = s.declare_publisher(rig.source.key)
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            for payload, att in samples(sent):
                pub.put(payload, attachment=att)
                sent += 1
            time.sleep(0.002)
    return sent


def test_garbage_flood_does_not_starve_the_live_loop(tmp_path: Path,
                                                    forward_bundle: Path) -> None:
    """Before: corrupt samples replaced the newest good frame, the loop held on a stale feed
    and a 10 s flood forced a LAND. Now the flood is screened out on arrival."""
    rig = _rig(tmp_path, forward_bundle)
    try:
        rig.wait_flying()
        rig.wait_until(lambda: rig.runner.stats.waypoints >= 2, 20, "two waypoints")
        n_tr, wps = len(rig.runner.supervisor.transitions), rig.runner.stats.waypoints
        sent = _flood(rig, lambda n: _hostile(10_000 + n), FLOOD_S)
        new = list(rig.runner.supervisor.transitions)[n_tr:]
        assert not [t for t in new if Fault.FRAME_STALE in t.faults], new
        assert rig.runner.supervisor.state != FlightState.LAND
        assert rig.runner.stats.waypoints > wps
        c = rig.source.counters
        dropped = c.dropped_corrupt + c.dropped_oversize
        assert sent > 1000 and dropped >= 0.9 * sent, (sent, c)
    finally:
        rig.close()


def test_injected_frames_get_no_decision_with_frame_authentication(
        tmp_path: Path, forward_bundle: Path) -> None:
    """Before: 601 decisions were made on injected frames. With a frame key, well-formed but
    unsigned masks (an all-water view, sequence numbers from 10**9) are dropped and counted,
    and every decision is on a signed camera frame."""
    key = tmp_path / "frame.key"
    key.write_bytes(os.urandom(32).hex().encode())
    key.chmod(0o600)
    rig = _rig(tmp_path, forward_bundle, key)
    water = np.ones((128, 128), np.uint8)

    def injected(n: int) -> list[tuple[bytes, bytes]]:
        payload, head = encode_image(water, "raw", seq=10**9 + n)
        return [(payload, head.to_bytes())]

    try:
        rig.wait_flying()
        rig.wait_until(lambda: rig.runner.stats.waypoints >= 2, 20, "two waypoints")
        sent = _flood(rig, injected, 2.0)
        decisions = rig.runner.stats.decisions
        rig.wait_until(lambda: rig.runner.stats.decisions > decisions, 10, "decisions go on")
        camera = rig.state.status()["source"]["camera"]  # what /status shows
    finally:
        rig.close()
    c = rig.source.counters
    assert c.dropped_forged >= 0.9 * sent and sent > 100, (sent, c)
    assert camera["authenticated"] and camera["dropped_forged"] >= 0.9 * sent
    frames = [r["frame"] for r in rig.records() if "event" not in r and "frame" in r]
    assert frames and max(frames) < 10**9

"""Hostile input on the Zenoh camera key (issue 12, finding 4) and frame authentication.

Loopback sessions, scouting off. The screening tests feed samples through real sessions; the
fuzz tests call the source's sample callback directly with hypothesis-made payloads and
attachments (same code path, no network, a few hundred cases each).
"""

from __future__ import annotations

import os
import struct
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cade.runtime import zenoh_io as z
from tests.runtime.bombs import jpeg, jpeg_with_size, png_bomb
from tests.runtime.zenoh_helpers import RECV_TIMEOUT_S
from tests.runtime.zenoh_helpers import smooth_image as _image
from tests.runtime.zenoh_helpers import warm as _warm

pytestmark = pytest.mark.timeout(60)

FUZZ = settings(max_examples=300, deadline=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])


def _wait(cond, what: str, timeout_s: float = RECV_TIMEOUT_S) -> None:
    deadline = time.monotonic() + timeout_s
    while not cond():
        assert time.monotonic() < deadline, what
        time.sleep(0.005)


def _header(w: int, h: int, seq: int = 10_000, t: float | None = None,
            encoding: str = "jpeg", channels: int = 3) -> bytes:
    return z.FrameHeader(seq, time.time() if t is None else t, encoding, w, h,
                         channels).to_bytes()


# --- finding 4: oversized, wrong-format and garbage payloads -------------------------------


def test_huge_jpeg_refused_from_its_header_without_decoding(sessions) -> None:
    """12000x12000 JPEGs stalled the loop for 2.65 s each (decoded in full, even when not the
    expected size). Now both a lying and an honest 12000x12000 header are refused unread."""
    a, b, settings = sessions
    src = z.ZenohFrameSource(b, settings)
    pub = z.CameraPublisher(a, settings)
    try:
        good = _warm(pub, src)
        decoded, received = src.counters.decoded, src.counters.received
        big = jpeg_with_size(12000, 12000)
        a.put(src.key, big, attachment=_header(64, 48))            # header says 64x48
        a.put(src.key, big, attachment=_header(12000, 12000))      # header agrees: too many px
        _wait(lambda: src.counters.received >= received + 2, "both samples screened")
        t0 = time.perf_counter()
        assert src.latest() is good
        assert time.perf_counter() - t0 < 0.05
        c = src.counters
        assert c.decoded == decoded and c.dropped_corrupt == 1 and c.dropped_oversize == 1
        assert "over the limit" in (c.last_error or "")
    finally:
        src.close()
        pub.close()


def test_png_on_the_jpeg_key_and_oversized_payloads_are_dropped(sessions) -> None:
    a, b, settings = sessions
    src = z.ZenohFrameSource(b, settings.with_overrides(max_payload_bytes=100_000))
    raw = z.ZenohFrameSource(b, settings.with_overrides(encoding="raw"))
    pub = z.CameraPublisher(a, settings)
    try:
        good = _warm(pub, src)
        a.put(src.key, png_bomb(64, 48), attachment=_header(64, 48))
        _wait(lambda: src.counters.dropped_corrupt == 1, "PNG dropped")
        assert "payload is a PNG" in (src.counters.last_error or "")
        a.put(src.key, b"\xff\xd8\xff" + bytes(200_000), attachment=_header(64, 48))
        _wait(lambda: src.counters.dropped_oversize == 1, "oversized payload dropped")
        assert "200003 bytes is over the limit of 100000" in (src.counters.last_error or "")
        a.put(src.key, jpeg(64, 48), attachment=_header(64, 48, encoding="raw"))
        _wait(lambda: src.counters.dropped_corrupt == 2, "raw header on the jpeg key")
        assert src.latest() is good
        # raw frames: the pixel limit holds before the payload is looked at
        a.put(raw.key, b"", attachment=_header(5000, 5000, encoding="raw"))
        _wait(lambda: raw.counters.dropped_oversize == 1, "raw frame over max_pixels")
        assert raw.latest() is None
    finally:
        src.close()
        raw.close()
        pub.close()


def test_garbage_flood_does_not_starve_good_frames(sessions) -> None:
    """Corrupt frames at 20 Hz starved the loop into HOLD (the ring channel kept the newest
    sample, garbage or not). Screened garbage no longer replaces the newest good frame."""
    a, b, settings = sessions
    src = z.ZenohFrameSource(b, settings)
    pub = z.CameraPublisher(a, settings)
    garbage = [(b"\xff\xd8 not a jpeg", _header(64, 48)), (b"x" * 500, None),
               (png_bomb(64, 48), _header(64, 48)), (jpeg(32, 32), _header(64, 48)),
               (b"\x00" * 100, b"\x01" * 28)]
    try:
        _warm(pub, src)
        got = 0
        for i in range(20):
            received = src.counters.received
            seq = pub.publish(_image(seed=i % 5))
            for payload, att in garbage * 2:  # ten hostile samples after every good one
                a.put(src.key, payload, attachment=att,
                      congestion_control=zenoh.CongestionControl.BLOCK)
            _wait(lambda r=received: src.counters.received >= r + 11, "flood screened")
            f = src.latest()
            got += f is not None and f.id == seq
        assert got == 20
        assert src.counters.dropped_corrupt >= 200
    finally:
        src.close()
        pub.close()


def test_non_finite_capture_time_is_refused() -> None:
    head = bytearray(_header(64, 48))
    for t in (float("nan"), float("inf")):
        struct.pack_into("<d", head, 20, t)
        with pytest.raises(z.FrameFormatError, match="not a finite number"):
            z.FrameHeader.from_bytes(bytes(head))


def test_sequence_counters_cannot_be_poisoned(sessions) -> None:
    """One forged frame with a huge sequence number added 2**63 to ``seq_gaps``; a jump over
    MAX_SEQ_GAP now counts once as ``seq_jumps``."""
    a, b, settings = sessions
    src = z.ZenohFrameSource(b, settings)
    pub = z.CameraPublisher(a, settings)
    try:
        _warm(pub, src)
        gaps = src.counters.seq_gaps
        payload, head = z.encode_image(_image(), "jpeg", seq=2**63)
        a.put(src.key, payload, attachment=head.to_bytes())
        f = src.wait_frame(RECV_TIMEOUT_S)
        assert f is not None and f.id == 2**63
        assert src.counters.seq_gaps == gaps and src.counters.seq_jumps == 1
        pub.publish(_image())
        assert src.wait_frame(RECV_TIMEOUT_S) is not None
        assert src.counters.seq_resets == 1 and src.counters.seq_gaps == gaps
    finally:
        src.close()
        pub.close()


# --- frame authentication ------------------------------------------------------------------


def write_key(path: Path, key: bytes | None = None) -> Path:
    path.write_bytes(key if key is not None else os.urandom(32).hex().encode() + b"\n")
    path.chmod(0o600)
    return path


def test_frame_key_file_checks(tmp_path: Path) -> None:
    key = write_key(tmp_path / "k")
    assert len(z.load_frame_key(key)) == 64
    key.chmod(0o644)
    with pytest.raises(ValueError, match="accessible by group or others.*chmod 600"):
        z.load_frame_key(key)
    short = write_key(tmp_path / "s", b"short\n")
    with pytest.raises(ValueError, match="holds 5 bytes, at least 32"):
        z.load_frame_key(short)
    with pytest.raises(ValueError, match="frame key file .*missing"):
        z.load_frame_key(tmp_path / "missing")
    with pytest.raises(ValueError, match="frame key file"):
        z.ZenohSettings(frame_key_file=str(tmp_path / "missing")).frame_key()


def test_signed_frames_pass_forged_and_replayed_ones_are_dropped_and_counted(
        sessions, tmp_path: Path) -> None:
    a, b, settings = sessions
    signed = settings.with_overrides(frame_key_file=str(write_key(tmp_path / "key")))
    other = settings.with_overrides(frame_key_file=str(write_key(tmp_path / "other")))
    src = z.ZenohFrameSource(b, signed)
    spy = a.declare_subscriber(src.key, zenoh.handlers.FifoChannel(64))  # a recording attacker
    cam = z.CameraPublisher(a, signed)
    try:
        assert cam.signed and src.authenticated
        f = _warm(cam, src)
        assert f.meta["authenticated"] is True
        assert src.info()["authenticated"] is True
        recorded = spy.recv()
        c = src.counters
        # unsigned, signed with another key, tampered payload, tampered header
        z.CameraPublisher(a, settings).publish(_image())
        z.CameraPublisher(a, other).publish(_image())
        att = recorded.attachment.to_bytes()
        a.put(src.key, recorded.payload.to_bytes()[:-1] + b"\x00", attachment=att)
        tampered = bytearray(att)
        tampered[12] ^= 1  # the sequence number
        a.put(src.key, recorded.payload.to_bytes(), attachment=bytes(tampered))
        _wait(lambda: c.dropped_forged == 4, f"four forged frames counted: {c}")
        # replays: the recorded frame again (not newer), and a validly signed stale frame
        a.put(src.key, recorded.payload.to_bytes(), attachment=att)
        _wait(lambda: c.dropped_replayed == 1, "replay counted")
        cam.publish(_image(), t_capture=time.time() - 60)
        _wait(lambda: c.dropped_replayed == 2, "stale frame counted")
        assert "outside 2 s" in (c.last_error or "")
        assert src.latest() is f
        # the real camera goes on
        seq = cam.publish(_image())
        g = src.wait_frame(RECV_TIMEOUT_S)
        assert g is not None and g.id == seq
        info = src.info()
        assert info["dropped_forged"] == 4 and info["dropped_replayed"] == 2
    finally:
        spy.undeclare()
        src.close()
        cam.close()


def test_the_tag_covers_the_key_expression(tmp_path: Path) -> None:
    key = z.load_frame_key(write_key(tmp_path / "k"))
    head = _header(64, 48)
    t1 = z.frame_tag(key, "cade/uav0/camera/front/jpeg", head, b"payload")
    assert len(t1) == z.FRAME_TAG_SIZE
    assert t1 != z.frame_tag(key, "cade/uav1/camera/front/jpeg", head, b"payload")
    assert t1 == z.frame_tag(key, "cade/uav0/camera/front/jpeg", head, b"payload")


# --- fuzzing the screening and decoding ----------------------------------------------------


class _FakeSample:
    def __init__(self, payload: bytes, attachment: bytes | None) -> None:
        self.payload = zenoh.ZBytes(payload)
        self.attachment = None if attachment is None else zenoh.ZBytes(attachment)


_DROPS = ("dropped_corrupt", "dropped_oversize", "dropped_forged", "dropped_replayed")


@pytest.fixture(scope="module")
def fuzz_session() -> Iterator[zenoh.Session]:
    with z.open_session(z.ZenohSettings(listen=())) as s:
        yield s


def _feed(src: z.ZenohFrameSource, payload: bytes, attachment: bytes | None) -> None:
    c = src.counters
    before = (c.received, sum(getattr(c, k) for k in _DROPS), c.decoded)
    src._on_sample(_FakeSample(payload, attachment))  # the subscriber callback, directly
    f = src.latest()
    assert c.received == before[0] + 1
    # every sample ends up decoded or dropped, exactly once
    assert c.decoded + sum(getattr(c, k) for k in _DROPS) == before[1] + before[2] + 1
    if f is not None and f.rgb is not None:
        h, w = f.rgb.shape[:2]
        assert h * w <= src.limits.max_pixels


_headers = st.builds(
    lambda v, e, ch, w, h, seq, t: struct.pack("<BBBxIIQd", v, e, ch, w, h, seq, t),
    st.sampled_from([1, 1, 1, 0, 2, 255]), st.sampled_from([0, 0, 1, 7]),
    st.sampled_from([3, 3, 1, 0, 4]), st.integers(0, 2**32 - 1) | st.sampled_from([64, 48]),
    st.integers(0, 2**32 - 1) | st.sampled_from([48, 64]), st.integers(0, 2**64 - 1),
    st.floats(allow_nan=True, allow_infinity=True))
_payloads = st.one_of(st.binary(max_size=300), st.sampled_from(
    [jpeg(64, 48), png_bomb(64, 48), jpeg_with_size(12000, 12000), bytes(64 * 48 * 3)]))


@FUZZ
@given(_payloads, st.one_of(st.none(), st.binary(max_size=80), _headers,
                            st.builds(lambda h, t: h + t, _headers, st.binary(min_size=32,
                                                                             max_size=32))))
def test_fuzz_payloads_and_attachments(fuzz_session: zenoh.Session, payload: bytes,
                                       attachment: bytes | None) -> None:
    src = z.ZenohFrameSource(fuzz_session, z.ZenohSettings(listen=(), max_pixels=640 * 480))
    try:
        _feed(src, payload, attachment)
    finally:
        src.close()


@pytest.fixture(scope="module")
def key_file(tmp_path_factory) -> Path:
    return write_key(tmp_path_factory.mktemp("key") / "key")


@FUZZ
@given(_payloads, _headers, st.binary(min_size=0, max_size=40))
def test_fuzz_authenticated_source_refuses_every_unsigned_or_forged_sample(
        fuzz_session: zenoh.Session, key_file: Path, payload: bytes, head: bytes,
        tail: bytes) -> None:
    src = z.ZenohFrameSource(fuzz_session, z.ZenohSettings(listen=(),
                                                           frame_key_file=str(key_file)))
    try:
        _feed(src, payload, head + tail)
        assert src.counters.decoded == 0 and src.latest() is None
    finally:
        src.close()

"""Zenoh wire contract, frame source and publishers over loopback sessions (scouting off)."""

from __future__ import annotations

import argparse
import json
import math
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from cade.runtime import zenoh_io as z
from tests.runtime.zenoh_helpers import RECV_TIMEOUT_S
from tests.runtime.zenoh_helpers import smooth_image as _image
from tests.runtime.zenoh_helpers import warm as _warm

pytestmark = pytest.mark.timeout(60)



# --- settings ----------------------------------------------------------------------------------


def test_settings_defaults_and_config() -> None:
    s = z.ZenohSettings()
    assert (s.mode, s.listen, s.connect, s.multicast, s.encoding) == ("peer", None, (), False,
                                                                      "jpeg")
    c = z.ZenohSettings(listen=("tcp/127.0.0.1:7447",), connect=("tcp/127.0.0.1:7448",)) \
        .to_config()
    assert json.loads(c.get_json("mode")) == "peer"
    assert json.loads(c.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7447"]
    assert json.loads(c.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7448"]
    assert json.loads(c.get_json("scouting/multicast/enabled")) is False


def test_settings_file_then_flags(tmp_path: Path) -> None:
    f = tmp_path / "z.toml"
    f.write_text('vehicle = "hawk"\nconnect = ["tcp/10.0.0.2:7447"]\nencoding = "raw"\n')
    parser = argparse.ArgumentParser()
    z.add_zenoh_arguments(parser)
    args = parser.parse_args(["--zenoh-config", str(f), "--encoding", "jpeg", "--listen",
                              "tcp/127.0.0.1:7000", "--listen", "tcp/127.0.0.1:7001"])
    s = z.settings_from_args(args)
    assert s.vehicle == "hawk"  # from the file
    assert s.connect == ("tcp/10.0.0.2:7447",)
    assert s.encoding == "jpeg"  # the flag wins
    assert s.listen == ("tcp/127.0.0.1:7000", "tcp/127.0.0.1:7001")
    j = tmp_path / "z.json"
    j.write_text(json.dumps({"camera": "down", "multicast": True}))
    s2 = z.settings_from_args(parser.parse_args(["--zenoh-config", str(j), "--no-multicast"]))
    assert (s2.camera, s2.multicast) == ("down", False)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"mode": "router"}, "zenoh mode"),
        ({"encoding": "png"}, "encoding"),
        ({"vehicle": "a/b"}, "vehicle"),
        ({"camera": "*"}, "camera"),
        ({"vehicle": ""}, "vehicle"),
        ({"listen": ("127.0.0.1:7447",)}, "listen endpoint"),
        ({"connect": "tcp/127.0.0.1:7447"}, "connect must be a list"),
        ({"mode": "client"}, "client mode needs a router"),
        ({"jpeg_quality": 0}, "jpeg_quality"),
        ({"status_hz": 0.0}, "status_hz"),
    ],
)
def test_settings_reject_bad_values(kwargs: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        z.ZenohSettings(**kwargs)


def test_settings_file_errors(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="does not exist"):
        z.ZenohSettings.from_file(tmp_path / "missing.json")
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(ValueError, match="not valid"):
        z.ZenohSettings.from_file(bad)
    unknown = tmp_path / "u.json"
    unknown.write_text('{"vehicel": "x"}')
    with pytest.raises(ValueError, match="unknown zenoh setting"):
        z.ZenohSettings.from_file(unknown)
    yaml = tmp_path / "z.yaml"
    yaml.write_text("mode: peer")
    with pytest.raises(ValueError, match=r"\.json or \.toml"):
        z.ZenohSettings.from_file(yaml)


def test_open_session_bad_endpoint_is_one_line_error() -> None:
    s = z.ZenohSettings(listen=("tcp/127.0.0.1:notaport",))
    with pytest.raises(z.ZenohOpenError, match="cannot open the zenoh session") as e:
        z.open_session(s)
    assert "\n" not in str(e.value)


# --- keys and attachment -----------------------------------------------------------------------


def test_keys() -> None:
    assert z.camera_key("uav0", "front") == "cade/uav0/camera/front/jpeg"
    assert z.camera_key("uav0", "front", "raw") == "cade/uav0/camera/front/raw"
    assert z.mask_key("uav0", "front") == "cade/uav0/camera/front/mask"
    assert z.decision_key("uav0") == "cade/uav0/decision"
    assert z.status_key("uav0") == "cade/uav0/status"
    assert z.runtime_token_key("uav0") == "cade/uav0/runtime"


def test_header_round_trip_and_rejects() -> None:
    h = z.FrameHeader(seq=2**40 + 3, t_capture=1765700000.125, encoding="raw", width=640,
                      height=480, channels=3)
    b = h.to_bytes()
    assert len(b) == z.FrameHeader.SIZE == 28
    assert b[0] == z.HEADER_VERSION
    assert z.FrameHeader.from_bytes(b) == h
    with pytest.raises(z.FrameFormatError, match="28"):
        z.FrameHeader.from_bytes(b[:-1])
    with pytest.raises(z.FrameFormatError, match="version"):
        z.FrameHeader.from_bytes(bytes([9]) + b[1:])
    with pytest.raises(z.FrameFormatError, match="encoding code"):
        z.FrameHeader.from_bytes(b[:1] + bytes([7]) + b[2:])


def test_encode_decode_images() -> None:
    img = _image()
    payload, h = z.encode_image(img, "raw", seq=5, t_capture=1.5)
    assert (h.width, h.height, h.channels, h.seq, h.t_capture) == (64, 48, 3, 5, 1.5)
    np.testing.assert_array_equal(z.decode_image(payload, h), img)
    payload, h = z.encode_image(img, "jpeg", jpeg_quality=95)
    assert len(payload) < img.nbytes
    assert np.abs(z.decode_image(payload, h).astype(int) - img).mean() < 3
    mask = np.eye(48, 64, dtype=bool)
    payload, h = z.encode_image(mask, "raw")
    assert h.channels == 1
    np.testing.assert_array_equal(z.decode_image(payload, h) > 0, mask)
    with pytest.raises(z.FrameFormatError, match="raw payload"):
        z.decode_image(payload[:-1], h)
    with pytest.raises(ValueError, match="uint8"):
        z.encode_image(np.zeros((4, 4, 3), np.float32), "raw")


# --- frame source ------------------------------------------------------------------------------


@pytest.mark.parametrize("encoding", ["jpeg", "raw"])
def test_frames_round_trip_with_attachment(sessions, encoding: str) -> None:
    a, b, settings = sessions
    settings = settings.with_overrides(encoding=encoding)
    src = z.ZenohFrameSource(b, settings)
    pub = z.CameraPublisher(a, settings)
    try:
        assert src.key == f"cade/uav0/camera/front/{encoding}"
        assert src.latest() is None
        _warm(pub, src)
        img = _image(seed=3)
        t_cap = time.time() - 0.25
        seq = pub.publish(img, t_capture=t_cap)
        f = src.wait_frame(RECV_TIMEOUT_S)
        assert f is not None
        assert f.id == seq == f.meta["seq"]
        assert f.t_capture == t_cap
        assert f.meta["t_receive"] >= t_cap
        assert f.rgb is not None and f.rgb.shape == (48, 64, 3) and f.mask is None
        if encoding == "raw":
            np.testing.assert_array_equal(f.rgb, img)
        else:
            assert np.abs(f.rgb.astype(int) - img).mean() < 4
        assert 0.25 <= src.frame_age_s() < 5.0  # type: ignore[operator]
        info = src.info()
        assert info["kind"] == "zenoh" and info["decoded"] >= 2 and info["dropped_corrupt"] == 0
    finally:
        src.close()
        pub.close()


def test_newest_frame_wins(sessions) -> None:
    a, b, settings = sessions
    src = z.ZenohFrameSource(b, settings)
    pub = z.CameraPublisher(a, settings)
    try:
        first = _warm(pub, src)
        decoded = src.counters.decoded
        seqs = [pub.publish(_image(seed=i)) for i in range(5)]
        time.sleep(0.3)  # all five have arrived; the ring channel kept only the last
        f = src.latest()
        assert f is not None and f.id == seqs[-1]
        assert src.counters.decoded == decoded + 1
        assert src.counters.seq_gaps >= 4  # the four overwritten frames show as a gap
        assert src.latest() is f  # nothing new: the same frame again, no decode
        assert src.counters.decoded == decoded + 1
        assert first.id < f.id
    finally:
        src.close()
        pub.close()


def test_corrupt_payloads_dropped_and_counted(sessions) -> None:
    a, b, settings = sessions
    raw_settings = settings.with_overrides(encoding="raw")
    jpeg_src = z.ZenohFrameSource(b, settings)
    raw_src = z.ZenohFrameSource(b, raw_settings)
    pub = z.CameraPublisher(a, settings)
    try:
        good = _warm(pub, jpeg_src)
        # a corrupt JPEG with a valid header
        _, h = z.encode_image(_image(), "jpeg", seq=good.id + 1)
        a.put(jpeg_src.key, b"\xff\xd8 not a jpeg", attachment=h.to_bytes())
        # a sample without attachment, and one with a bad attachment
        deadline = time.monotonic() + RECV_TIMEOUT_S
        while jpeg_src.counters.dropped_corrupt < 1 and time.monotonic() < deadline:
            assert jpeg_src.latest() is good  # the last good frame stays the newest
            time.sleep(0.01)
        a.put(jpeg_src.key, b"x")
        while jpeg_src.counters.dropped_corrupt < 2 and time.monotonic() < deadline:
            jpeg_src.latest()
            time.sleep(0.01)
        assert jpeg_src.counters.dropped_corrupt == 2
        assert "attachment" in (jpeg_src.counters.last_error or "")
        # the stream goes on
        seq = pub.publish(_image())
        f = jpeg_src.wait_frame(RECV_TIMEOUT_S)
        assert f is not None and f.id == seq
        # raw payload of the wrong size
        payload, h = z.encode_image(_image(), "raw", seq=0)
        a.put(raw_src.key, payload[:-7], attachment=h.to_bytes())
        while raw_src.counters.dropped_corrupt < 1 and time.monotonic() < deadline:
            assert raw_src.latest() is None
            time.sleep(0.01)
        assert raw_src.counters.dropped_corrupt == 1 and raw_src.counters.decoded == 0
        assert "raw payload" in (raw_src.counters.last_error or "")
        a.put(raw_src.key, payload, attachment=h.to_bytes())
        f = raw_src.wait_frame(RECV_TIMEOUT_S)
        assert f is not None and f.rgb is not None and f.rgb.shape == (48, 64, 3)
    finally:
        jpeg_src.close()
        raw_src.close()
        pub.close()


def test_frame_age_grows_when_publisher_stops(sessions) -> None:
    a, b, settings = sessions
    src = z.ZenohFrameSource(b, settings)
    pub = z.CameraPublisher(a, settings)
    try:
        assert src.frame_age_s() is None and src.receive_age_s() is None
        _warm(pub, src)
        age0, rage0 = src.frame_age_s(), src.receive_age_s()
        assert age0 is not None and rage0 is not None
        time.sleep(0.3)
        assert src.latest() is not None
        assert src.frame_age_s() >= age0 + 0.3  # type: ignore[operator]
        assert src.receive_age_s() >= rage0 + 0.3  # type: ignore[operator]
    finally:
        src.close()
        pub.close()


def test_mask_stream_and_sequence_reset(sessions) -> None:
    a, b, settings = sessions
    src = z.ZenohFrameSource(b, settings, stream="mask")
    cam = z.ZenohFrameSource(b, settings)
    pub = z.CameraPublisher(a, settings)
    try:
        _warm(pub, cam)
        mask = np.zeros((128, 128), bool)
        mask[40:90, 10:70] = True
        seq = pub.publish(_image(), mask=mask, t_capture=123.0)
        f = src.wait_frame(RECV_TIMEOUT_S)
        assert f is not None and f.mask is not None and f.id == seq and f.t_capture == 123.0
        np.testing.assert_array_equal(f.mask, mask)
        assert f.rgb is not None and f.rgb.shape == (128, 128, 3)
        pub.seq = 0  # the publisher restarts
        pub.publish(_image(), mask=mask)
        assert src.wait_frame(RECV_TIMEOUT_S) is not None
        assert src.counters.seq_resets == 1
    finally:
        src.close()
        cam.close()
        pub.close()


def test_iteration_yields_frames_and_ends_on_close(sessions) -> None:
    a, b, settings = sessions
    src = z.ZenohFrameSource(b, settings)
    pub = z.CameraPublisher(a, settings)
    got: list[int] = []

    def consume() -> None:
        for f in src:
            got.append(f.id)

    t = threading.Thread(target=consume, daemon=True)
    t.start()
    try:
        deadline = time.monotonic() + RECV_TIMEOUT_S
        while len(got) < 3 and time.monotonic() < deadline:
            pub.publish(_image())
            time.sleep(0.02)
        assert len(got) >= 3 and got == sorted(got)
    finally:
        src.close()
        pub.close()
    t.join(timeout=2.0)
    assert not t.is_alive()


def test_source_open_owns_its_session() -> None:
    listen, connect = z.loopback_pair()
    with z.open_session(listen) as a:
        src = z.ZenohFrameSource.open(connect)
        pub = z.CameraPublisher(a, listen)
        try:
            _warm(pub, src)
        finally:
            pub.close()
            src.close()
        assert src._session.is_closed()
        assert src.latest() is not None  # closed: the last frame, no receive


# --- publications ------------------------------------------------------------------------------


def test_decision_and_status_publications(sessions) -> None:
    a, b, settings = sessions
    dsub = b.declare_subscriber(z.decision_key(settings.vehicle), zenoh.handlers.FifoChannel(16))
    ssub = b.declare_subscriber(z.status_key(settings.vehicle), zenoh.handlers.FifoChannel(16))
    pub = z.DecisionPublisher(a, settings)
    try:
        record = {"frame": 7, "action": np.array([1, 0, 1, 1]), "cost": np.float32(0.25),
                  "bad": math.nan}
        deadline = time.monotonic() + RECV_TIMEOUT_S
        sample = None
        while sample is None and time.monotonic() < deadline:  # until the route is up
            pub.publish_decision(record)
            sample = _recv(dsub, 0.05)
        assert sample is not None
        assert str(sample.key_expr) == "cade/uav0/decision"
        assert z.parse_json_sample(sample) == {"frame": 7, "action": [1, 0, 1, 1],
                                               "cost": 0.25, "bad": None}
        assert pub.publish_status({"mode": "live"}, now=100.0)
        assert not pub.publish_status({"mode": "late"}, now=100.1)  # 2 Hz: too soon
        assert pub.publish_status({"mode": "forced"}, now=100.2, force=True)
        assert pub.publish_status({"mode": "next"}, now=100.8)
        got = []
        while len(got) < 3 and time.monotonic() < deadline:
            s = _recv(ssub, 0.1)
            if s is not None:
                got.append(z.parse_json_sample(s)["mode"])
        assert got == ["live", "forced", "next"]
        assert pub.statuses_published == 3
    finally:
        pub.close()
        dsub.undeclare()
        ssub.undeclare()


def _recv(sub: zenoh.Subscriber, timeout_s: float) -> zenoh.Sample | None:
    deadline = time.monotonic() + timeout_s
    while True:
        s = sub.try_recv()
        if s is not None or time.monotonic() >= deadline:
            return s
        time.sleep(0.005)


def test_liveliness_token_visible_while_publisher_open(sessions) -> None:
    a, b, settings = sessions
    watcher = b.liveliness().declare_subscriber("cade/*/runtime", zenoh.handlers.FifoChannel(8))
    pub = z.DecisionPublisher(a, settings.with_overrides(vehicle="hawk"))
    try:
        s = _recv(watcher, RECV_TIMEOUT_S)
        assert s is not None and s.kind == zenoh.SampleKind.PUT
        assert str(s.key_expr) == "cade/hawk/runtime"
        assert z.live_runtimes(b) == ["hawk"]
    finally:
        pub.close()
    s = _recv(watcher, RECV_TIMEOUT_S)
    assert s is not None and s.kind == zenoh.SampleKind.DELETE
    assert z.live_runtimes(b) == []
    watcher.undeclare()


def test_connector_started_before_listener_connects_later() -> None:
    """Start order does not matter: a peer keeps retrying its connect endpoints."""
    listen, connect = z.loopback_pair()
    with z.open_session(connect) as b:
        src = z.ZenohFrameSource(b, connect)
        time.sleep(0.3)
        assert not list(b.info.peers_zid())
        with z.open_session(listen) as a:
            assert z.wait_connected(b, 15.0)
            pub = z.CameraPublisher(a, listen)
            try:
                assert _warm(pub, src).rgb is not None
            finally:
                pub.close()
                src.close()

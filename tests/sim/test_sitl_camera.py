"""The simulated camera on Zenoh, its MAVLink pose input, and ``cade-sim publish`` / ``camera``."""

from __future__ import annotations

import math
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np
import pytest
import zenoh
from pymavlink import mavutil

from cade.contract import MASK_SIZE, Pose
from cade.runtime import zenoh_io as z
from cade.sim.cli import main as cli_main
from cade.sim.river.camera import Camera
from cade.sim.river.world import RiverWorld
from cade.sim.sitl.camera import MavlinkPoseReader, SimCamera, pose_from_ned

pytestmark = pytest.mark.timeout(90)

RECV_TIMEOUT_S = 10.0
CLI_TIMEOUT_S = 60.0
ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def world() -> RiverWorld:
    return RiverWorld.generate(2021, "medium")


@pytest.fixture()
def listener() -> Iterator[tuple[zenoh.Session, z.ZenohSettings, str]]:
    """A listening loopback session (the test's side), its settings and its endpoint."""
    listen, _ = z.loopback_pair()
    s = z.open_session(listen)
    try:
        yield s, listen, listen.listen[0]  # type: ignore[index]
    finally:
        s.close()


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_sitl_imports_neither_torch_nor_onnxruntime() -> None:
    code = (
        "import sys, importlib\n"
        "sys.modules['torch'] = None\n"
        "sys.modules['onnxruntime'] = None\n"
        "for m in ('cade.sim.sitl', 'cade.sim.sitl.camera', 'cade.sim.sitl.publish',"
        " 'cade.runtime.zenoh_io',"
        " 'cade.sim.cli'):\n"
        "    importlib.import_module(m)\n"
        "print('ok')\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT,
                       timeout=CLI_TIMEOUT_S)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "ok"


def test_pose_from_ned_maps_local_frame_to_river_frame() -> None:
    p = pose_from_ned(3.0, -4.0, -5.5, math.radians(190.0))
    assert (p.north, p.east, p.altitude) == (3.0, -4.0, 5.5)
    assert p.yaw_deg == pytest.approx(-170.0)


@pytest.mark.parametrize("encoding", ["raw", "jpeg"])
def test_sim_camera_publishes_frame_and_ground_truth_mask(
    world: RiverWorld, listener, encoding: str
) -> None:
    a, listen, endpoint = listener
    settings = listen.with_overrides(encoding=encoding)
    sub_settings = z.ZenohSettings(listen=(), connect=(endpoint,), encoding=encoding)
    camera = Camera()
    pose = world.start_pose()
    with z.open_session(sub_settings) as b:
        assert z.wait_connected(b, RECV_TIMEOUT_S)
        rgb_src = z.ZenohFrameSource(b, sub_settings)
        mask_src = z.ZenohFrameSource(b, sub_settings, stream="mask")
        pub = z.CameraPublisher(a, settings)
        sim = SimCamera(world, pub, camera, size=(96, 64))
        try:
            deadline = time.monotonic() + RECV_TIMEOUT_S
            frame = mask = None
            while (frame is None or mask is None) and time.monotonic() < deadline:
                seq = sim.publish_pose(pose, t_capture=42.0)
                frame = rgb_src.wait_frame(0.1) or frame
                mask = mask_src.wait_frame(0.1) or mask
            assert frame is not None and mask is not None
            assert frame.id == mask.id == seq and frame.t_capture == mask.t_capture == 42.0
            expected_mask = camera.render_mask(world, pose, MASK_SIZE)
            assert 0.05 < expected_mask.mean() < 0.95  # the view holds water and banks
            np.testing.assert_array_equal(mask.mask, expected_mask)
            expected_rgb = camera.render_rgb(world, pose, 96, 64)
            assert frame.rgb is not None and frame.rgb.shape == (64, 96, 3)
            if encoding == "raw":
                np.testing.assert_array_equal(frame.rgb, expected_rgb)
            else:
                assert np.abs(frame.rgb.astype(int) - expected_rgb).mean() < 6
            # another pose gives another mask
            other = Pose(pose.north, pose.east, pose.altitude, pose.yaw_deg + 90.0)
            seq2 = sim.publish_pose(other)
            m2 = mask_src.wait_frame(RECV_TIMEOUT_S)
            assert m2 is not None and m2.id == seq2
            np.testing.assert_array_equal(m2.mask, camera.render_mask(world, other, MASK_SIZE))
        finally:
            rgb_src.close()
            mask_src.close()
            pub.close()


def test_mavlink_pose_reader_follows_telemetry() -> None:
    port = _free_udp_port()
    reader = MavlinkPoseReader(f"udpin:127.0.0.1:{port}", rate_hz=20.0)
    vehicle = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=1,
                                         source_component=1)
    m = mavutil.mavlink
    try:
        assert reader.poll() is None
        deadline = time.monotonic() + RECV_TIMEOUT_S
        pose = None
        while pose is None and time.monotonic() < deadline:
            vehicle.mav.heartbeat_send(m.MAV_TYPE_QUADROTOR, m.MAV_AUTOPILOT_PX4, 0, 0,
                                       m.MAV_STATE_ACTIVE)
            vehicle.mav.local_position_ned_send(1000, 12.5, -3.0, -6.0, 0.0, 0.0, 0.0)
            vehicle.mav.attitude_send(1000, 0.0, 0.0, math.radians(-45.0), 0.0, 0.0, 0.0)
            time.sleep(0.02)
            pose = reader.poll()
        assert pose is not None
        assert (pose.north, pose.east) == pytest.approx((12.5, -3.0))
        assert pose.altitude == pytest.approx(6.0)
        assert pose.yaw_deg == pytest.approx(-45.0, abs=1e-4)
        # the reader asked the vehicle for both messages at the camera rate ...
        asked = set()
        while len(asked) < 2 and time.monotonic() < deadline:
            msg = vehicle.recv_match(type="COMMAND_LONG", blocking=True, timeout=0.2)
            if msg is not None and msg.command == m.MAV_CMD_SET_MESSAGE_INTERVAL:
                asked.add((int(msg.param1), int(msg.param2)))
            reader.poll()
        assert asked == {(32, 50_000), (30, 50_000)}
        # ... and it follows the newest position
        vehicle.mav.local_position_ned_send(1100, 20.0, 1.0, -4.0, 0.0, 0.0, 0.0)
        while time.monotonic() < deadline:
            time.sleep(0.02)
            pose = reader.poll()
            if pose is not None and pose.north == pytest.approx(20.0):
                break
        assert pose is not None and (pose.north, pose.altitude) == pytest.approx((20.0, 4.0))
    finally:
        reader.close()
        vehicle.close()


# --- through the real command line -------------------------------------------------------------


def _cade_sim(*argv: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "cade.sim.cli", *argv], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _tiny_video(path: Path, frames: int = 12, size: tuple[int, int] = (64, 48)) -> None:
    w, h = size
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 30.0, (w, h))
    assert writer.isOpened()
    for i in range(frames):
        img = np.zeros((h, w, 3), np.uint8)
        img[:, : (i + 1) * w // frames] = (0, 160, 255)
        writer.write(img)
    writer.release()


def test_cade_sim_publish_streams_a_video(tmp_path: Path, listener) -> None:
    a, listen, endpoint = listener
    video = tmp_path / "tiny.mp4"
    _tiny_video(video)
    src = z.ZenohFrameSource(a, listen.with_overrides(vehicle="boat", camera="bow"))
    proc = _cade_sim("publish", "--video", str(video), "--fps", "30", "--loop", "--frames", "90",
                     "--vehicle", "boat", "--camera", "bow", "--connect", endpoint,
                     "--listen", "tcp/127.0.0.1:0")
    try:
        seen: list[int] = []
        deadline = time.monotonic() + CLI_TIMEOUT_S
        while len(seen) < 5 and time.monotonic() < deadline and proc.poll() is None:
            f = src.wait_frame(0.2)
            if f is not None:
                assert f.rgb is not None and f.rgb.shape == (48, 64, 3)
                seen.append(f.id)
        out, err = proc.communicate(timeout=CLI_TIMEOUT_S)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        src.close()
    assert proc.returncode == 0, err
    assert len(seen) >= 5 and seen == sorted(seen)
    assert "published 90 frames" in out and "cade/boat/camera/bow/jpeg" in out  # looped
    assert src.counters.dropped_corrupt == 0


def test_cade_sim_camera_at_fixed_pose(world: RiverWorld, listener) -> None:
    a, listen, endpoint = listener
    pose = world.start_pose()
    mask_src = z.ZenohFrameSource(a, listen, stream="mask")
    rgb_src = z.ZenohFrameSource(a, listen)
    arg = f"{pose.north},{pose.east},{pose.altitude},{pose.yaw_deg}"
    proc = _cade_sim("camera", "--pose", arg, "--seed", "2021", "--difficulty", "medium",
                     "--size", "64x64", "--rate", "20", "--frames", "40", "--clean",
                     "--connect", endpoint, "--listen", "tcp/127.0.0.1:0")
    try:
        mask = rgb_src_frame = None
        deadline = time.monotonic() + CLI_TIMEOUT_S
        while (mask is None or rgb_src_frame is None) and time.monotonic() < deadline \
                and proc.poll() is None:
            mask = mask_src.wait_frame(0.1) or mask
            rgb_src_frame = rgb_src.wait_frame(0.1) or rgb_src_frame
        out, err = proc.communicate(timeout=CLI_TIMEOUT_S)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        mask_src.close()
        rgb_src.close()
    assert proc.returncode == 0, err
    assert "published 40 frames" in out
    assert mask is not None and rgb_src_frame is not None
    assert rgb_src_frame.rgb is not None and rgb_src_frame.rgb.shape == (64, 64, 3)
    # the CLI parsed the pose from text: compare with the mask at that (rounded) pose
    np.testing.assert_array_equal(mask.mask, Camera().render_mask(world, pose, MASK_SIZE))


def test_cade_sim_camera_stops_cleanly_on_sigterm(world: RiverWorld, listener) -> None:
    """SIGTERM (a service manager, a test rig) ends the camera like the end of --frames."""
    a, listen, endpoint = listener
    src = z.ZenohFrameSource(a, listen, stream="mask")
    pose = world.start_pose()
    proc = _cade_sim("camera", "--pose", f"{pose.north},{pose.east},{pose.altitude},0",
                     "--seed", "2021", "--size", "64x64", "--rate", "20",
                     "--connect", endpoint, "--listen", "tcp/127.0.0.1:0")
    try:
        assert src.wait_frame(CLI_TIMEOUT_S) is not None, "no frame from the camera"
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=CLI_TIMEOUT_S)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        src.close()
    assert proc.returncode == 0, err
    assert "published" in out and "Traceback" not in err


def test_cade_sim_camera_follows_mavlink_telemetry(world: RiverWorld, listener) -> None:
    a, listen, endpoint = listener
    port = _free_udp_port()
    target = world.random_safe_pose(np.random.default_rng(4))
    mask_src = z.ZenohFrameSource(a, listen, stream="mask")
    proc = _cade_sim("camera", "--mavlink", f"udpin:127.0.0.1:{port}", "--size", "32x32",
                     "--frames", "30", "--clean", "--connect", endpoint,
                     "--listen", "tcp/127.0.0.1:0")
    vehicle = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=1,
                                         source_component=1)
    m = mavutil.mavlink
    try:
        mask = None
        deadline = time.monotonic() + CLI_TIMEOUT_S
        while mask is None and time.monotonic() < deadline and proc.poll() is None:
            vehicle.mav.heartbeat_send(m.MAV_TYPE_QUADROTOR, m.MAV_AUTOPILOT_PX4, 0, 0,
                                       m.MAV_STATE_ACTIVE)
            vehicle.mav.local_position_ned_send(0, target.north, target.east, -target.altitude,
                                                0.0, 0.0, 0.0)
            vehicle.mav.attitude_send(0, 0.0, 0.0, math.radians(target.yaw_deg), 0.0, 0.0, 0.0)
            mask = mask_src.wait_frame(0.05)
        while proc.poll() is None and time.monotonic() < deadline:  # keep feeding to the end
            vehicle.mav.local_position_ned_send(0, target.north, target.east, -target.altitude,
                                                0.0, 0.0, 0.0)
            time.sleep(0.05)
        out, err = proc.communicate(timeout=CLI_TIMEOUT_S)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        vehicle.close()
        mask_src.close()
    assert proc.returncode == 0, err
    assert "published 30 frames" in out
    assert mask is not None
    # the camera saw the river at the vehicle's pose (home = river start, altitude = -down)
    expected = Camera().render_mask(world, target, MASK_SIZE)
    assert expected.mean() > 0.05
    assert (mask.mask != expected).mean() < 0.002  # float32 telemetry rounds the pose a little


@pytest.mark.parametrize(
    ("argv", "status", "message"),
    [
        (["publish", "--video", "missing.mp4", "--listen", "tcp/127.0.0.1:0"], 2,
         "no such file"),
        (["publish", "--video", "x.mp4", "--vehicle", "a/b"], 2, "vehicle must be"),
        (["camera", "--pose", "1,2,3", "--listen", "tcp/127.0.0.1:0"], 2, "pose must look like"),
        (["camera", "--pose", "1,2,3,4", "--seed", "-1", "--listen", "tcp/127.0.0.1:0"], 2,
         "--seed"),
        (["camera", "--pose", "1,2,3,4", "--listen", "tcp/127.0.0.1:x"], 2,
         "cannot open the zenoh session"),
    ],
)
def test_cli_bad_input_is_one_line_error(
    argv: list[str], status: int, message: str, capsys: pytest.CaptureFixture[str]
) -> None:
    try:
        code = cli_main(argv)
    except SystemExit as e:  # argparse's usage errors
        code = e.code
    err = capsys.readouterr().err
    assert code == status
    assert "Traceback" not in err
    assert message in err.strip().splitlines()[-1]  # one line (after argparse's usage)

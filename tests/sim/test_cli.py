import subprocess
import sys

import cv2
import numpy as np
import pytest

from cade.exit_codes import ExitCode
from cade.sim.cli import main
from cade.sim.river.camera import Camera
from cade.sim.river.world import RiverWorld


def _frames(path) -> list[np.ndarray]:
    cap = cv2.VideoCapture(str(path))
    assert cap.isOpened(), path
    frames = []
    while True:
        ok, frame = cap.read()
        if not ok:
            break
        frames.append(frame)
    cap.release()
    return frames


def test_video_command_writes_rgb_mask_and_map(tmp_path):
    out, mask_out, map_out = tmp_path / "river.mp4", tmp_path / "mask.mp4", tmp_path / "map.png"
    cmd = [sys.executable, "-m", "cade.sim.cli", "video", "--difficulty", "medium", "--seed", "3"]
    cmd += ["--size", "96x64", "--fps", "10", "--steps", "6", "--out", str(out)]
    cmd += ["--mask-out", str(mask_out), "--map-out", str(map_out)]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert "wrote 6 frames" in done.stdout
    rgb, masks = _frames(out), _frames(mask_out)
    assert len(rgb) == len(masks) == 6
    assert rgb[0].shape == (64, 96, 3) and masks[0].shape == (64, 96, 3)
    # the first mask frame is the start pose's water mask at the video size
    world = RiverWorld.generate(3, "medium")
    _, expect = Camera().render_pair(world, world.start_pose(), 96, 64)
    assert ((masks[0][:, :, 1] > 127) == expect).mean() > 0.95
    # frames show the sky at the top and differ as the UAV moves
    assert rgb[0][:5].mean() > 120
    assert not np.array_equal(rgb[0], rgb[-1])
    assert cv2.imread(str(map_out)) is not None


def test_video_command_stops_at_the_rivers_end(tmp_path, capsys):
    out = tmp_path / "end.mp4"
    args = ["video", "--difficulty", "easy", "--seed", "0", "--size", "32x32", "--clean"]
    assert main([*args, "--steps", "1000", "--out", str(out)]) == 0
    stdout = capsys.readouterr().out
    assert "flight ended: success" in stdout
    assert 250 < len(_frames(out)) < 500


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--size", "10x"], "size must look like"),
        (["--size", "8x8"], "at least"),
        (["--fps", "0"], "must be positive"),
        (["--steps", "-2"], "must be positive"),
        (["--difficulty", "nightmare"], "invalid choice"),
    ],
)
def test_video_command_rejects_bad_arguments(tmp_path, capsys, extra, message):
    with pytest.raises(SystemExit) as exc:
        main(["video", "--out", str(tmp_path / "a.mp4"), *extra])
    assert exc.value.code != 0
    assert message in capsys.readouterr().err


@pytest.mark.parametrize(
    "out, message",
    [
        ("missing/a.mp4", "does not exist"),
        ("a.avi", "must end in .mp4"),
        ("folder.mp4", "cannot write video"),
    ],
)
def test_video_command_fails_cleanly_on_unwritable_output(tmp_path, capsys, out, message):
    (tmp_path / "folder.mp4").mkdir()
    code = main(["video", "--steps", "2", "--size", "32x32", "--out", str(tmp_path / out)])
    assert code == ExitCode.USAGE
    err = capsys.readouterr().err.strip()
    assert message in err and "Traceback" not in err
    assert len(err.splitlines()) == 1


def test_bad_camera_pitch_is_one_line_error(tmp_path, capsys):
    args = ["video", "--steps", "1", "--pitch", "120", "--out", str(tmp_path / "a.mp4")]
    assert main(args) == ExitCode.USAGE
    err = capsys.readouterr().err.strip()
    assert "pitch" in err and len(err.splitlines()) == 1


def test_sample_video_is_shipped_at_720x480():
    from cade.sim.assets import SAMPLE_VIDEO

    cap = cv2.VideoCapture(str(SAMPLE_VIDEO))
    assert cap.isOpened()
    size = (cap.get(cv2.CAP_PROP_FRAME_WIDTH), cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
    frames, fps = cap.get(cv2.CAP_PROP_FRAME_COUNT), cap.get(cv2.CAP_PROP_FPS)
    ok, frame = cap.read()
    cap.release()
    assert ok and frame.shape == (480, 720, 3) and size == (720, 480)
    assert 10 <= frames / fps <= 20
    assert SAMPLE_VIDEO.stat().st_size < 5_000_000


def test_sigint_stops_the_simulator_even_when_started_with_it_ignored() -> None:
    """A background job of a non-interactive shell inherits SIGINT ignored; ``cade-sim`` still
    stops on SIGINT (scripts and the test rigs stop the stand-in vehicle and camera with it)."""
    import signal
    import socket
    import time

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    proc = subprocess.Popen(
        [sys.executable, "-m", "cade.sim.cli", "vehicle", "--connect",
         f"udpout:127.0.0.1:{port}"], stderr=subprocess.PIPE, text=True,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN))
    try:
        deadline = time.monotonic() + 60
        assert proc.stderr is not None
        line = proc.stderr.readline()  # "PX4 stand-in on ...": the vehicle runs
        assert "stand-in" in line and time.monotonic() < deadline, line
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=20) == ExitCode.INTERRUPTED
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()

"""MCAP: the record sink (``--record run.mcap``) and the compressed-image input (``--mcap``).

The tests write their MCAP inputs themselves: a ROS 2 bag (``sensor_msgs/msg/CompressedImage``
in CDR, written with ``mcap-ros2-support``) and a Foxglove JSON topic.
"""

from __future__ import annotations

import base64
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import Writer
from mcap_ros2.writer import Writer as Ros2Writer

from cade.cli.runtime import main
from cade.exit_codes import ExitCode
from cade.runtime.mcap_record import (
    FOXGLOVE_SCHEMAS,
    TOPICS,
    McapRecorder,
    enu_pose,
    load_records,
)
from cade.runtime.mcap_source import McapImageSource
from cade.runtime.record import read_records
from cade.runtime.sources import SourceError, VideoSource

COMPRESSED_IMAGE_MSGDEF = """std_msgs/Header header
string format
uint8[] data
================================================================================
MSG: std_msgs/Header
builtin_interfaces/Time stamp
string frame_id
================================================================================
MSG: builtin_interfaces/Time
int32 sec
uint32 nanosec
"""


def video_frames(video: Path) -> list[np.ndarray]:
    """The video's frames as the runtime decodes them (RGB)."""
    return [f.rgb for f in VideoSource(video) if f.rgb is not None]


def png(rgb: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    assert ok
    return buf.tobytes()


def write_ros2_bag(path: Path, frames: list[np.ndarray], topic: str, fps: float = 10.0) -> Path:
    with open(path, "wb") as f:
        w = Ros2Writer(f)
        schema = w.register_msgdef("sensor_msgs/msg/CompressedImage", COMPRESSED_IMAGE_MSGDEF)
        t0 = 1_700_000_000 * 10**9
        for i, rgb in enumerate(frames):
            ns = t0 + round(i * 1e9 / fps)
            w.write_message(topic, schema, {
                "header": {"stamp": {"sec": ns // 10**9, "nanosec": ns % 10**9},
                           "frame_id": "camera"},
                "format": "png", "data": png(rgb)}, log_time=ns, publish_time=ns, sequence=i)
        w.finish()
    return path


def write_foxglove_json(path: Path, frames: list[np.ndarray], topic: str,
                        fps: float = 10.0) -> Path:
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        sid = w.register_schema("foxglove.CompressedImage", "jsonschema",
                                json.dumps(FOXGLOVE_SCHEMAS["foxglove.CompressedImage"]).encode())
        cid = w.register_channel(topic, "json", sid)
        other = w.register_channel("/chatter", "json", 0)
        for i, rgb in enumerate(frames):
            ns = 5 * 10**9 + round(i * 1e9 / fps)
            msg = {"timestamp": {"sec": ns // 10**9, "nsec": ns % 10**9}, "frame_id": "camera",
                   "format": "png", "data": base64.b64encode(png(rgb)).decode()}
            w.add_message(cid, ns, json.dumps(msg).encode(), ns)
            w.add_message(other, ns, b'{"text": "not an image"}', ns)
        w.finish()
    return path


def decisions(path: Path) -> list[dict]:
    """The compared part of each decision (times and file names differ between inputs)."""
    keep = ("frame", "obs", "policy", "shield", "action", "waypoint", "faults")
    return [{k: r.get(k) for k in keep} for r in read_records(path)]


def run(*argv: str) -> int:
    return main([*argv, "--quiet", "--no-video-out"])


@pytest.mark.parametrize("encoding", ["ros2", "foxglove-json"])
def test_mcap_topic_gives_the_decisions_of_the_same_frames_in_a_video(
        small_bundle: Path, clip: Path, tmp_path: Path, encoding: str) -> None:
    frames = video_frames(clip)
    topic = "/camera/image/compressed"
    writer = write_ros2_bag if encoding == "ros2" else write_foxglove_json
    bag = writer(tmp_path / "in.mcap", frames, topic)
    assert run("--video", str(clip), "--bundle", str(small_bundle), "--out",
               str(tmp_path / "v")) == 0
    assert run("video", "--mcap", str(bag), "--topic", topic, "--bundle", str(small_bundle),
               "--out", str(tmp_path / "m")) == 0
    from_video = decisions(tmp_path / "v" / "decisions.jsonl")
    from_mcap = decisions(tmp_path / "m" / "decisions.jsonl")
    assert len(from_mcap) == len(frames) == 12
    assert from_mcap == from_video
    s = json.loads((tmp_path / "m" / "summary.json").read_text())
    assert s["source"]["kind"] == "mcap" and s["source"]["topic"] == topic
    assert s["source"]["fps_used"] == pytest.approx(10.0)


def test_mcap_input_times_and_resampling(clip: Path, tmp_path: Path) -> None:
    bag = write_ros2_bag(tmp_path / "in.mcap", video_frames(clip), "/cam", fps=10.0)
    src = McapImageSource(bag)  # the only image topic: no --topic needed
    got = list(src)
    assert [f.id for f in got] == list(range(12))
    assert [round(f.t_capture, 6) for f in got] == [round(i / 10, 6) for i in range(12)]
    kept = [f.id for f in McapImageSource(bag, fps=2.0)]
    assert kept == [0, 5, 10]  # the first frame at or after 0, 0.5, 1.0 s


def test_mcap_input_errors_are_one_line(clip: Path, tmp_path: Path, small_bundle: Path,
                                        capsys: pytest.CaptureFixture[str]) -> None:
    bag = write_foxglove_json(tmp_path / "in.mcap", video_frames(clip)[:2], "/cam")
    with pytest.raises(SourceError, match=r"no topic /nope \(compressed-image topics: /cam\)"):
        McapImageSource(bag, topic="/nope")
    with pytest.raises(SourceError, match="/chatter has schema none"):
        McapImageSource(bag, topic="/chatter")
    (tmp_path / "junk.mcap").write_bytes(b"not mcap at all" * 10)
    code = run("--mcap", str(tmp_path / "junk.mcap"), "--bundle", str(small_bundle))
    err = capsys.readouterr().err
    assert code == ExitCode.USAGE and "not a readable MCAP file" in err
    assert len(err.strip().splitlines()) == 1


def test_record_mcap_holds_every_decision_and_replays(small_bundle: Path, clip: Path,
                                                      tmp_path: Path,
                                                      capsys: pytest.CaptureFixture[str]
                                                      ) -> None:
    out = tmp_path / "o"
    rec = tmp_path / "run.mcap"
    assert run("--video", str(clip), "--bundle", str(small_bundle), "--out", str(out),
               "--record", str(rec)) == 0
    jsonl_lines = (out / "decisions.jsonl").read_text().splitlines()
    with open(rec, "rb") as f:  # mcap's own reader, with the summary it indexes
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        schemas = {c.topic: summary.schemas[c.schema_id].name
                   for c in summary.channels.values()}
        assert schemas == TOPICS
        counts = {summary.channels[i].topic: n
                  for i, n in summary.statistics.channel_message_counts.items()}
        texts = [m.data.decode() for _, _, m in reader.iter_messages(topics=["/cade/decision"])]
    assert texts == jsonl_lines  # the same lines, byte for byte
    for topic in ("/camera/image", "/perception/mask", "/perception/patches", "/cade/pose",
                  "/cade/waypoint"):
        assert counts[topic] == 12, topic
    assert load_records(rec) == read_records(out / "decisions.jsonl")
    capsys.readouterr()
    assert main(["replay", str(rec), "--bundle", str(small_bundle), "--quiet"]) == 0
    assert "identical: every decision reproduced" in capsys.readouterr().out


def test_record_mcap_images_and_events(tmp_path: Path) -> None:
    rgb = np.zeros((48, 64, 3), np.uint8)
    rgb[..., 2] = 200
    mask = np.zeros((128, 128), np.uint8)
    mask[:, :64] = 1
    decision = {"frame": 3, "t_wall": 10.5, "obs": "ff" * 32, "faults": ["policy output not "
                "finite"], "pose": {"north": 1.0, "east": 2.0, "altitude": 5.0, "yaw_deg": 90.0},
                "waypoint": None}
    event = {"event": "watchdog", "t_wall": 11.0, "old": "NOMINAL", "new": "HOLD",
             "faults": ["frame_stale"], "pose": None}
    from cade.runtime.record import View

    with McapRecorder(tmp_path / "r.mcap") as r:
        r.write(decision, View(rgb, mask))
        r.write(event)
    assert load_records(tmp_path / "r.mcap") == [decision, event]
    with open(tmp_path / "r.mcap", "rb") as f:
        msgs = {c.topic: json.loads(m.data) for _, c, m in make_reader(f).iter_messages()}
    img = cv2.imdecode(np.frombuffer(base64.b64decode(msgs["/camera/image"]["data"]), np.uint8),
                       cv2.IMREAD_COLOR)
    assert img.shape == (48, 64, 3) and msgs["/camera/image"]["format"] == "jpeg"
    assert abs(int(img[..., 0].mean()) - 200) < 5  # RGB blue -> BGR channel 0
    m = cv2.imdecode(np.frombuffer(base64.b64decode(msgs["/perception/mask"]["data"]), np.uint8),
                     cv2.IMREAD_GRAYSCALE)
    assert (m[:, :64] == 255).all() and (m[:, 64:] == 0).all()
    assert msgs["/cade/log"]["level"] == 3 and "HOLD" in msgs["/cade/log"]["message"]
    assert msgs["/cade/pose"]["pose"]["position"] == {"x": 2.0, "y": 1.0, "z": 5.0}
    assert msgs["/cade/decision"]["frame"] == 3


def test_enu_pose_orientation() -> None:
    north = enu_pose({"north": 0, "east": 0, "altitude": 1, "yaw_deg": 0.0})["orientation"]
    east = enu_pose({"north": 0, "east": 0, "altitude": 1, "yaw_deg": 90.0})["orientation"]
    # yaw 0 (north) is +90 deg about z in ENU; yaw 90 (east) is 0
    assert north["z"] == pytest.approx(np.sin(np.pi / 4)) and north["w"] == pytest.approx(
        np.cos(np.pi / 4))
    assert east["z"] == pytest.approx(0.0) and east["w"] == pytest.approx(1.0)


def test_torn_mcap_record_keeps_the_complete_records(tmp_path: Path) -> None:
    p = tmp_path / "r.mcap"
    with McapRecorder(p) as rec:
        for i in range(3000):  # several chunks
            rec.write({"frame": i, "t_wall": 1.0 + i, "obs": f"{i:064x}", "faults": []})
    data = p.read_bytes()
    (tmp_path / "torn.mcap").write_bytes(data[: len(data) // 2])  # a crash mid-run
    got = load_records(tmp_path / "torn.mcap")
    assert 0 < len(got) < 3000
    assert [r["frame"] for r in got] == list(range(len(got)))

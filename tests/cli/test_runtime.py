"""``cade-runtime`` through its real entry point: outputs, bad input, exit codes, faults."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from cade.cli.runtime import main
from cade.exit_codes import ExitCode
from cade.runtime.record import decode_obs, read_records
from tests.runtime.bundle_factory import make_bundle, policy_onnx
from tests.runtime.media import write_images, write_masks, write_video


@pytest.fixture
def bundle(small_bundle: Path) -> Path:
    """The session's small test bundle (tests/conftest.py)."""
    return small_bundle


@pytest.fixture
def video(clip: Path) -> Path:
    """The session's 12-frame test clip (tests/conftest.py)."""
    return clip


def _run(capsys, *argv: str) -> tuple[int, str, str]:
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def test_video_run_writes_all_outputs(bundle: Path, video: Path, tmp_path: Path, capsys) -> None:
    out = tmp_path / "out"
    code, stdout, _ = _run(capsys, "--video", str(video), "--bundle", str(bundle),
                           "--out", str(out), "--quiet")
    assert code == 0
    for name in ("decisions.jsonl", "summary.json", "annotated.mp4", "contact_sheet.png"):
        assert (out / name).stat().st_size > 0, name
    recs = read_records(out / "decisions.jsonl")
    assert [r["frame"] for r in recs] == list(range(12))
    r = recs[0]
    assert decode_obs(r["obs"]).shape == (256,)
    assert 0 < r["water_fraction"] < 1  # the blue band is segmented as water
    assert r["shield"]["reason"] == "kept" and len(r["policy"]["probs"]) == 4
    assert set(r["latency_ms"]) == {"perception", "policy", "shield", "total"}
    s = json.loads((out / "summary.json").read_text())
    assert s["frames"] == 12 and s["exit_code"] == 0
    assert sum(s["action_histogram"].values()) == 12
    assert s["latency_ms"]["total"]["p99"] is not None
    assert "frames 12" in stdout and "p99" in stdout
    import cv2

    cap = cv2.VideoCapture(str(out / "annotated.mp4"))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == 12


def test_fps_resampling_and_shield_off(bundle: Path, video: Path, tmp_path: Path,
                                       capsys) -> None:
    out = tmp_path / "out"
    code, _, _ = _run(capsys, "--video", str(video), "--bundle", str(bundle), "--out", str(out),
                      "--fps", "2", "--shield", "off", "--no-video-out", "--quiet")
    assert code == 0
    recs = read_records(out / "decisions.jsonl")
    # 12 frames at 10 fps = 1.2 s of video; ticks at 0, 0.5, 1.0 s
    assert [r["frame"] for r in recs] == [0, 5, 10]
    assert all(r["shield"] is None for r in recs)
    assert not (out / "annotated.mp4").exists()


def test_image_and_mask_folders(bundle: Path, tmp_path: Path, capsys) -> None:
    imgs = write_images(tmp_path / "imgs", frames=4, width=333, height=177)  # odd size
    code, _, _ = _run(capsys, "--images", str(imgs), "--bundle", str(bundle),
                      "--out", str(tmp_path / "o1"), "--quiet", "--no-video-out")
    assert code == 0
    assert len(read_records(tmp_path / "o1" / "decisions.jsonl")) == 4
    masks = write_masks(tmp_path / "masks", frames=3)
    code, _, _ = _run(capsys, "--masks", str(masks), "--bundle", str(bundle),
                      "--out", str(tmp_path / "o2"), "--quiet", "--carry-gru")
    assert code == 0
    recs = read_records(tmp_path / "o2" / "decisions.jsonl")
    assert [r["file"] for r in recs] == ["m000.png", "m001.png", "m002.png"]
    obs = decode_obs(recs[0]["obs"]).reshape(16, 16)
    np.testing.assert_array_equal(obs[:, 5:10], 1.0)  # mask columns 40..80 -> patches 5..9


def test_one_frame_video(bundle: Path, tmp_path: Path, capsys) -> None:
    v = write_video(tmp_path / "one.mp4", frames=1)
    code, _, _ = _run(capsys, "--video", str(v), "--bundle", str(bundle), "--out",
                      str(tmp_path / "o"), "--quiet")
    assert code == 0
    assert len(read_records(tmp_path / "o" / "decisions.jsonl")) == 1


@pytest.mark.parametrize("case", ["missing", "empty", "text", "directory"])
def test_bad_video_inputs(bundle: Path, tmp_path: Path, capsys, case: str) -> None:
    p = tmp_path / "bad.mp4"
    if case == "empty":
        p.write_bytes(b"")
    elif case == "text":
        p.write_text("this is not a video\n" * 50)
    elif case == "directory":
        p.mkdir()
    code, _, err = _run(capsys, "--video", str(p), "--bundle", str(bundle), "--out",
                        str(tmp_path / "o"), "--quiet")
    assert code == ExitCode.USAGE
    assert len(err.strip().splitlines()) == 1
    expected = {"missing": "no such file", "empty": "empty file", "text": "video",
                "directory": "is a directory"}[case]
    assert expected in err and "Traceback" not in err


def test_truncated_mp4_is_refused_in_one_line(bundle: Path, tmp_path: Path, capsys) -> None:
    full = write_video(tmp_path / "full.mp4", frames=30).read_bytes()
    cut = tmp_path / "cut.mp4"
    cut.write_bytes(full[: len(full) // 2])  # mp4v keeps its index at the end: gone
    code, _, err = _run(capsys, "--video", str(cut), "--bundle", str(bundle), "--out",
                        str(tmp_path / "o"), "--quiet")
    assert code == ExitCode.USAGE
    assert "cannot be decoded as a video" in err and len(err.strip().splitlines()) == 1


def test_truncated_avi_is_processed_up_to_the_cut(bundle: Path, tmp_path: Path,
                                                  capsys) -> None:
    full = write_video(tmp_path / "full.avi", frames=30, fourcc="MJPG").read_bytes()
    cut = tmp_path / "cut.avi"
    cut.write_bytes(full[: len(full) // 2])
    out = tmp_path / "o"
    code, stdout, _ = _run(capsys, "--video", str(cut), "--bundle", str(bundle), "--out",
                           str(out), "--quiet", "--no-video-out")
    assert code == 0
    s = json.loads((out / "summary.json").read_text())
    assert 0 < s["frames"] < 30
    assert s["frames"] == len(read_records(out / "decisions.jsonl"))
    assert s["source"]["truncated"] and "truncated" in s["warning"]


def test_unreadable_image_mid_run_keeps_record(bundle: Path, tmp_path: Path, capsys) -> None:
    imgs = write_images(tmp_path / "imgs", frames=4)
    (imgs / "f002.png").write_bytes(b"garbage")
    out = tmp_path / "o"
    code, _, err = _run(capsys, "--images", str(imgs), "--bundle", str(bundle), "--out",
                        str(out), "--quiet")
    assert code == ExitCode.USAGE
    assert "f002.png: not a JPEG, PNG or BMP image" in err  # refused from its header
    assert [r["frame"] for r in read_records(out / "decisions.jsonl")] == [0, 1]
    assert json.loads((out / "summary.json").read_text())["exit_code"] == ExitCode.USAGE


def test_bad_bundle_exit_code(video: Path, tmp_path: Path, capsys) -> None:
    code, _, err = _run(capsys, "--video", str(video), "--bundle", str(tmp_path / "nope"),
                        "--quiet")
    assert code == ExitCode.BUNDLE and "no such bundle" in err


def test_rgb_input_needs_a_segmenter(video: Path, tmp_path: Path, capsys) -> None:
    b = make_bundle(tmp_path / "b", segmenter=False)
    code, _, err = _run(capsys, "--video", str(video), "--bundle", str(b), "--quiet")
    assert code == ExitCode.BUNDLE and "no segmenter.onnx" in err


def test_segmenter_precision_picks_the_model_and_is_recorded(video: Path, tmp_path: Path,
                                                             capsys) -> None:
    from tests.runtime.bundle_factory import recorded_segmenter_frames, segmenter_onnx

    twin = make_bundle(tmp_path / "twin", int8=segmenter_onnx(gain=10.0),
                       extra_files={"check.npz": recorded_segmenter_frames()})
    for flags, want in (([], "int8"), (["--segmenter-precision", "fp32"], "fp32")):
        out = tmp_path / f"o-{want}"
        code, _, _ = _run(capsys, "--video", str(video), "--bundle", str(twin), "--out", str(out),
                          "--quiet", "--no-video-out", *flags)
        assert code == 0
        assert json.loads((out / "summary.json").read_text())["settings"]["segmenter"] == want
    plain = make_bundle(tmp_path / "plain")
    code, _, err = _run(capsys, "--video", str(video), "--bundle", str(plain), "--quiet",
                        "--segmenter-precision", "int8")
    assert code == ExitCode.USAGE and "has no segmenter_int8.onnx" in err


@pytest.mark.parametrize("argv", [["--fps", "0"], ["--horizon", "-1"], ["--mode", "greedy"],
                                  ["--http", "localhost"], []])
def test_bad_arguments(bundle: Path, video: Path, argv: list[str], capsys) -> None:
    base = [] if argv == [] else ["--video", str(video)]
    with pytest.raises(SystemExit) as e:
        code = main([*base, "--bundle", str(bundle), "--quiet", *argv])
        raise SystemExit(code)
    assert e.value.code == ExitCode.USAGE
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1


def test_nan_policy_executes_noop_and_counts_fault(tmp_path: Path, video: Path,
                                                   capsys) -> None:
    b = make_bundle(tmp_path / "b", policy=policy_onnx(nan=True))
    out = tmp_path / "o"
    code, _, err = _run(capsys, "--video", str(video), "--bundle", str(b), "--out", str(out),
                        "--quiet")
    assert code == ExitCode.FAULT
    assert "faults on 12 frame(s), held with the no-op: policy_not_finite x12" in err
    recs = read_records(out / "decisions.jsonl")
    assert len(recs) == 12
    assert all(r["action"] == [1, 1, 1, 1] for r in recs)
    assert all(r["faults"] == ["policy_not_finite"] for r in recs)
    s = json.loads((out / "summary.json").read_text())
    assert s["faults"] == {"policy_not_finite": 12}


def test_check_command(bundle: Path, tmp_path: Path, capsys) -> None:
    code, out, _ = _run(capsys, "check", str(bundle))
    assert code == 0 and "result: ok" in out
    bad = tmp_path / "bad"
    bad.mkdir()
    for f in bundle.iterdir():
        (bad / f.name).write_bytes(f.read_bytes())
    (bad / "cost.onnx").write_bytes(b"x")
    code, out, _ = _run(capsys, "check", str(bad))
    assert code == ExitCode.BUNDLE and "wrong hash for cost.onnx" in out


def test_check_into_a_closed_pipe_stops_quietly(bundle: Path) -> None:
    """``cade-runtime check B | head``: the reader goes away, the check stops without a
    traceback (exit 141) instead of a BrokenPipeError."""
    script = Path(sys.executable).parent / "cade-runtime"
    read_end, write_end = os.pipe()
    os.close(read_end)  # a reader that is already gone: the first print fails
    try:
        r = subprocess.run([str(script), "check", str(bundle)], stdout=write_end,
                           stderr=subprocess.PIPE, text=True, timeout=120)
    finally:
        os.close(write_end)
    assert r.returncode == ExitCode.BROKEN_PIPE == 141
    assert "Traceback" not in r.stderr and "BrokenPipeError" not in r.stderr, r.stderr


def test_console_script_subprocess(bundle: Path, video: Path, tmp_path: Path) -> None:
    script = Path(sys.executable).parent / "cade-runtime"  # the installed console script
    assert script.exists(), "pip install -e . registers cade-runtime"
    r = subprocess.run([str(script), "--video", str(video), "--bundle", str(bundle), "--out",
                        str(tmp_path / "o"), "--no-video-out"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert "12/12" in r.stderr  # tqdm progress bar


def test_http_server_is_live_during_the_run(bundle: Path, tmp_path: Path, monkeypatch,
                                            capsys) -> None:
    import contextlib
    import threading
    import time

    import httpx

    import cade.cli.runtime as cli

    handles = []
    real_start = cli.start_server

    def spy(state, host, port, **kw):
        h = real_start(state, host, port, **kw)
        handles.append(h)
        return h

    monkeypatch.setattr(cli, "start_server", spy)
    v = write_video(tmp_path / "long.mp4", frames=200)
    codes = []
    t = threading.Thread(target=lambda: codes.append(main([
        "--video", str(v), "--bundle", str(bundle), "--out", str(tmp_path / "o"), "--quiet",
        "--http", "127.0.0.1:0"])))
    t.start()
    seen = []
    while t.is_alive():
        time.sleep(0.02)
        if handles:
            with contextlib.suppress(httpx.HTTPError):
                seen.append(httpx.get(f"{handles[0].url}/status", timeout=2).json())
    t.join()
    assert codes == [0]
    assert seen and seen[0]["mode"] == "open-loop"
    assert any(s["frames_processed"] > 0 for s in seen)
    s = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert s["http"] == handles[0].url
    assert not handles[0].thread.is_alive()  # stopped at the end of the run
    assert "serving http://127.0.0.1:" in capsys.readouterr().err


def test_default_bundle_is_used_without_bundle_flag(bundle: Path, video: Path, tmp_path: Path,
                                                    monkeypatch, capsys) -> None:
    import cade.cli.runtime as cli

    monkeypatch.setattr(cli, "default_bundle_path", lambda: bundle)
    code, _, _ = _run(capsys, "--video", str(video), "--out", str(tmp_path / "o"), "--quiet",
                      "--no-video-out")
    assert code == 0
    s = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert s["bundle"]["source"] == str(bundle)
    monkeypatch.setattr(cli, "default_bundle_path", lambda: tmp_path / "not-shipped")
    code, _, err = _run(capsys, "--video", str(video), "--quiet")
    assert code == ExitCode.BUNDLE and "no bundle is shipped" in err


def test_sample_actions_is_seeded(bundle: Path, video: Path, tmp_path: Path, capsys) -> None:
    runs = []
    for i, seed in enumerate(("1", "1", "2")):
        out = tmp_path / f"o{i}"
        code, _, _ = _run(capsys, "--video", str(video), "--bundle", str(bundle), "--out",
                          str(out), "--quiet", "--no-video-out", "--sample-actions",
                          "--seed", seed, "--shield", "off")
        assert code == 0
        runs.append([r["action"] for r in read_records(out / "decisions.jsonl")])
    assert runs[0] == runs[1] != runs[2]
    assert len({tuple(a) for a in runs[0]}) > 1  # near-uniform policy: sampling varies

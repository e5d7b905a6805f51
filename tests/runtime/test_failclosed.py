"""Regression tests of the fail-closed review (issue findings 1, 2, 3, 6, 7, 8, 9, 11): each case
failed before (flew, kept, or crashed with a traceback) and is refused, held or reported in one
line now."""

from __future__ import annotations

import errno
import hashlib
import io
import json
import math
import os
import shutil
import signal
import socket
import subprocess
import sys
import tarfile
import tempfile
import time
import zipfile
from pathlib import Path

import cv2
import numpy as np
import onnx
import pytest
from onnx import numpy_helper

from cade.cli.runtime import main
from cade.contract import NOOP, Pose, StepSizes
from cade.exit_codes import ExitCode
from cade.manifest import BundleError
from cade.progress import progress
from cade.runtime import bundle_archive
from cade.runtime.bundle import default_bundle_path, load_bundle
from cade.runtime.loop import DecisionLoop
from cade.runtime.models import Policy
from cade.runtime.perception import Perception, frame_health
from cade.runtime.record import Fault, read_records
from cade.runtime.sources import Frame
from tests.runtime.bundle_factory import make_bundle, sdm_onnx
from tests.runtime.media import write_video

ROOT = Path(__file__).resolve().parents[2]
DEFAULT = default_bundle_path()


@pytest.fixture(scope="module")
def video(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_video(tmp_path_factory.mktemp("v") / "clip.mp4", frames=6)


def _run(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def _copy_default(dst: Path) -> Path:
    shutil.copytree(DEFAULT, dst)
    return dst


def _set_manifest(root: Path, path: str, value: object) -> None:
    m = json.loads((root / "manifest.json").read_text())
    *parents, last = path.split(".")
    node = m
    for p in parents:
        node = node[p]
    node[last] = value
    (root / "manifest.json").write_text(json.dumps(m))


def _rehash(root: Path) -> None:
    m = json.loads((root / "manifest.json").read_text())
    m["files"] = {n: hashlib.sha256((root / n).read_bytes()).hexdigest() for n in m["files"]}
    (root / "manifest.json").write_text(json.dumps(m))


def _one_error_line(err: str) -> str:
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, err
    assert "Traceback" not in err
    return lines[0]


# --- finding 1: NaN step sizes -------------------------------------------------------------


@pytest.mark.parametrize("value", [math.nan, math.inf, 1e6, 0.0])
def test_finding1_bad_step_sizes_are_refused(value: float, video: Path, tmp_path: Path,
                                            capsys: pytest.CaptureFixture[str]) -> None:
    b = _copy_default(tmp_path / "b")
    _set_manifest(b, "action.step_sizes.longitudinal_m", value)
    out = tmp_path / "o"
    code, _, err = _run(capsys, "--video", str(video), "--bundle", str(b), "--out", str(out),
                        "--quiet")
    assert code == ExitCode.BUNDLE
    assert "action.step_sizes.longitudinal_m" in _one_error_line(err)
    assert not (out / "decisions.jsonl").exists()


def test_finding1_a_non_finite_waypoint_never_leaves_the_loop() -> None:
    """Belt and braces: even from a non-finite base pose (a bad telemetry fix), the decision
    holds with a fault instead of commanding anything computed from it."""
    b = load_bundle(DEFAULT)
    loop = DecisionLoop(Perception(None), Policy(b), None, StepSizes(),
                        start_pose=Pose(math.nan, 0.0, 5.0, 0.0))
    mask = np.zeros((128, 128), bool)
    mask[:, 40:90] = True
    d = loop.step(Frame(id=0, t_capture=0.0, rgb=None, mask=mask))
    assert Fault.WAYPOINT_NOT_FINITE in d.faults and tuple(d.action) == NOOP


# --- finding 2: NaN weights in the dynamics model ------------------------------------------


def _nan_weights(path: Path) -> None:
    model = onnx.load(str(path))
    for init in model.graph.initializer:
        a = numpy_helper.to_array(init)
        if a.dtype == np.float32 and a.size > 8:
            init.CopyFrom(numpy_helper.from_array(np.full_like(a, np.nan), init.name))
    onnx.save(model, str(path))


def test_finding2_nan_sdm_and_imagine_are_refused_at_load(video: Path, tmp_path: Path,
                                                          capsys: pytest.CaptureFixture[str]
                                                          ) -> None:
    b = _copy_default(tmp_path / "b")
    _nan_weights(b / "sdm.onnx")
    _nan_weights(b / "imagine.onnx")
    _rehash(b)  # an attacker (or a broken export) updates the hashes
    code, _, err = _run(capsys, "--video", str(video), "--bundle", str(b), "--out",
                        str(tmp_path / "o"), "--quiet")
    assert code == ExitCode.BUNDLE and "not finite on a probe input" in _one_error_line(err)
    code, out, err = _run(capsys, "check", str(b))
    assert code == ExitCode.BUNDLE and "not finite" in _one_error_line(err)


def test_finding2_nan_offsets_behind_a_finite_prediction_are_refused(tmp_path: Path) -> None:
    """The SDM graph's own warp turns NaN offsets into a plausible 0.5 fill; the loader looks
    at the offsets too."""
    sdm = sdm_onnx(offset_weights=np.full((12, 8), np.nan))
    with pytest.raises(BundleError, match="sdm.onnx: output 'offsets' is not finite"):
        make_bundle(tmp_path / "b", sdm=sdm)


# --- finding 3: manifests that disable or break the shield ----------------------------------


@pytest.mark.parametrize(("field", "value"), [
    ("shield.threshold", 1e9), ("shield.threshold", math.nan), ("shield.samples", 1e7),
    ("shield.horizon", 1_000_000), ("shield.threshold", "high"),
])
def test_finding3_check_refuses_shield_breaking_manifests(field: str, value: object,
                                                          tmp_path: Path,
                                                          capsys: pytest.CaptureFixture[str]
                                                          ) -> None:
    b = _copy_default(tmp_path / "b")
    _set_manifest(b, field, value)
    t0 = time.monotonic()
    code, out, err = _run(capsys, "check", str(b))
    assert code == ExitCode.BUNDLE and time.monotonic() - t0 < 30
    line = _one_error_line(err)
    assert field in line or "above the horizon" in line
    assert "result: FAILED" in out


@pytest.mark.parametrize("flag", [["--threshold", "1e9"], ["--threshold", "nan"],
                                  ["--samples", "10000000"], ["--horizon", "1000000"]])
def test_finding3_command_line_overrides_have_the_same_bounds(
        flag: list[str], video: Path, tmp_path: Path,
        capsys: pytest.CaptureFixture[str]) -> None:
    code, _, err = _run(capsys, "--video", str(video), "--out", str(tmp_path / "o"), "--quiet",
                        *flag)
    assert code == ExitCode.USAGE
    _one_error_line(err)


def test_digest_is_printed_and_pins_the_bundle(tmp_path: Path,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    code, out, _ = _run(capsys, "check", str(DEFAULT))
    assert code == ExitCode.OK
    digest = out.split("digest: sha256 ")[1].split()[0]
    assert _run(capsys, "check", str(DEFAULT), "--bundle-sha256", digest)[0] == ExitCode.OK
    b = _copy_default(tmp_path / "b")
    _set_manifest(b, "shield.samples", 11)  # a valid but different manifest
    code, _, err = _run(capsys, "check", str(b), "--bundle-sha256", digest)
    assert code == ExitCode.BUNDLE and "is not the pinned" in _one_error_line(err)


# --- finding 6: I/O failures, signals, malformed bundles -----------------------------------


def test_finding6_out_is_a_file_or_under_a_file(video: Path, tmp_path: Path,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    f = tmp_path / "file"
    f.write_text("x")
    for out, what in ((f, "is a file"), (f / "sub", "lies under the file")):
        code, _, err = _run(capsys, "--video", str(video), "--out", str(out), "--quiet")
        assert code == ExitCode.OUTPUT and what in _one_error_line(err)


@pytest.mark.parametrize("err_no", [errno.EROFS, errno.EACCES])
def test_finding6_read_only_or_unwritable_out(err_no: int, video: Path, tmp_path: Path,
                                              capsys: pytest.CaptureFixture[str],
                                              monkeypatch: pytest.MonkeyPatch) -> None:
    """A read-only file system or a folder without write permission (simulated: the tests may
    run as root, who may write anywhere)."""
    def refuse(*a: object, **k: object) -> None:
        raise OSError(err_no, os.strerror(err_no))

    monkeypatch.setattr(tempfile, "mkstemp", refuse)
    code, _, err = _run(capsys, "--video", str(video), "--out", str(tmp_path / "o"), "--quiet")
    assert code == ExitCode.OUTPUT and "cannot write there" in _one_error_line(err)


def _limited(limit_bytes: int) -> None:
    import resource

    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # writes past the limit fail with EFBIG
    resource.setrlimit(resource.RLIMIT_FSIZE, (limit_bytes, limit_bytes))


def test_finding6_full_disk_keeps_a_valid_record_and_one_line(tmp_path: Path) -> None:
    """The record cannot grow past 6 kB (a file size limit stands in for a full disk): the run
    stops with exit 8 and one line, the record is valid JSONL up to the fault, the summary is
    written whole (atomically)."""
    clip = write_video(tmp_path / "clip.mp4", frames=40)
    out = tmp_path / "o"
    r = subprocess.run([sys.executable, "-m", "cade.cli.runtime", "--video", str(clip), "--out",
                        str(out), "--quiet", "--no-video-out"], capture_output=True, text=True,
                       preexec_fn=lambda: _limited(6000), timeout=240, cwd=ROOT)
    assert r.returncode == ExitCode.OUTPUT, r.stderr
    assert "file too large" in _one_error_line(r.stderr)
    recs = read_records(out / "decisions.jsonl")
    assert 0 < len(recs) < 40
    assert (out / "decisions.jsonl").read_text().endswith("\n")
    s = json.loads((out / "summary.json").read_text())
    assert s["exit_code"] == ExitCode.OUTPUT and s["frames"] == len(recs)


def test_finding6_summary_written_atomically_or_reported(video: Path, tmp_path: Path,
                                                         capsys: pytest.CaptureFixture[str],
                                                         monkeypatch: pytest.MonkeyPatch) -> None:
    import cade.runtime.output as output

    real = os.replace

    def full(src: str, dst: str) -> None:
        if str(dst).endswith("summary.json"):
            raise OSError(errno.ENOSPC, "No space left on device")
        real(src, dst)

    monkeypatch.setattr(output.os, "replace", full)
    out = tmp_path / "o"
    code, _, err = _run(capsys, "--video", str(video), "--out", str(out), "--quiet",
                        "--no-video-out")
    assert code == ExitCode.OUTPUT
    assert "the disk is full (no summary.json)" in _one_error_line(err)
    assert not (out / "summary.json").exists()
    assert not [p for p in out.iterdir() if p.name.endswith(".tmp")]


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_finding6_signals_write_the_summary(sig: signal.Signals, tmp_path: Path) -> None:
    clip = write_video(tmp_path / "clip.mp4", frames=400)
    out = tmp_path / "o"
    p = subprocess.Popen([sys.executable, "-m", "cade.cli.runtime", "--video", str(clip), "--out",
                          str(out), "--quiet", "--no-video-out"], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True, cwd=ROOT)
    deadline = time.monotonic() + 120
    rec = out / "decisions.jsonl"
    while time.monotonic() < deadline and (not rec.exists() or rec.stat().st_size == 0):
        time.sleep(0.05)
    p.send_signal(sig)
    _, err = p.communicate(timeout=120)
    assert p.returncode == ExitCode.for_signal(sig)
    assert f"stopped by {sig.name}" in _one_error_line(err)
    s = json.loads((out / "summary.json").read_text())
    assert s["exit_code"] == p.returncode and 0 < s["frames"] < 400
    assert len(read_records(rec)) == s["frames"]


def _malformed_bundles(tmp: Path) -> dict[str, Path]:
    out: dict[str, Path] = {}

    def case(name: str) -> Path:
        out[name] = _copy_default(tmp / name)
        return out[name]

    (case("no manifest") / "manifest.json").unlink()
    (case("manifest not JSON") / "manifest.json").write_text("{")
    b = case("manifest is a folder")
    (b / "manifest.json").unlink()
    (b / "manifest.json").mkdir()
    (case("manifest is a list") / "manifest.json").write_text("[]")
    (case("model truncated, hash updated") / "policy.onnx").write_bytes(b"\x08\x01")
    _rehash(out["model truncated, hash updated"])
    (case("check.npz garbage, hash updated") / "check.npz").write_bytes(b"PK\x03\x04junk")
    _rehash(out["check.npz garbage, hash updated"])
    (case("wrong hash") / "cost.onnx").write_bytes(b"x")
    (case("empty model") / "sdm.onnx").write_bytes(b"")
    _rehash(out["empty model"])
    out["empty folder"] = tmp / "empty"
    out["empty folder"].mkdir()
    garbage = tmp / "garbage.tar.gz"
    garbage.write_bytes(b"\x1f\x8b" + b"\0" * 64)
    out["garbage archive"] = garbage
    return out


def test_finding6_malformed_bundles_are_one_line_under_check(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cases = _malformed_bundles(tmp_path)
    assert len(cases) >= 9
    for name, b in cases.items():
        code, _, err = _run(capsys, "check", str(b))
        assert code == ExitCode.BUNDLE, name
        _one_error_line(err)


# --- finding 7: containment -------------------------------------------------------------------


def test_finding7_symlinks_out_of_the_bundle_are_refused(tmp_path: Path) -> None:
    b = _copy_default(tmp_path / "b")
    (b / "cost.onnx").unlink()
    (b / "cost.onnx").symlink_to("/etc/passwd")
    with pytest.raises(BundleError, match="symbolic link"):
        load_bundle(b)
    b2 = _copy_default(tmp_path / "b2")
    (b2 / "extra").symlink_to(b2 / "cost.onnx")  # even one pointing inside
    with pytest.raises(BundleError, match="symbolic link"):
        load_bundle(b2)


def test_finding7_huge_manifest_is_not_read(tmp_path: Path) -> None:
    b = _copy_default(tmp_path / "b")
    with open(b / "manifest.json", "r+b") as f:
        f.truncate(2 << 30)  # 2 GB (sparse): refused from its first MiB
    t0 = time.monotonic()
    with pytest.raises(BundleError, match="more than the limit"):
        load_bundle(b)
    assert time.monotonic() - t0 < 5


def _tar_with(path: Path, members: list[tuple[tarfile.TarInfo, bytes | None]]) -> Path:
    with tarfile.open(path, "w:gz") as t:
        for info, data in members:
            t.addfile(info, None if data is None else io.BytesIO(data))
    return path


def test_finding7_archive_claiming_gigabytes_is_refused_before_extracting(tmp_path: Path
                                                                          ) -> None:
    """A small archive whose member says 2 GB: refused at its header, nothing expanded."""
    raw = tmp_path / "bomb.tar"
    info = tarfile.TarInfo("policy.onnx")
    info.size = 2 << 30
    with open(raw, "wb") as f:
        f.write(info.tobuf())
        f.write(b"\0" * 4096)  # the claimed data never follows
    t0 = time.monotonic()
    with pytest.raises(BundleError, match="more than"):
        load_bundle(raw)
    assert time.monotonic() - t0 < 5


def test_finding7_archive_expansion_is_counted(tmp_path: Path,
                                               monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(bundle_archive, "MAX_TOTAL_BYTES", 1 << 20)
    monkeypatch.setattr(bundle_archive, "MAX_FILE_BYTES", 1 << 20)
    zeros = b"\0" * (4 << 20)  # compresses to a few kB
    for kind in ("tar", "zip"):
        path = tmp_path / f"bomb.{kind}"
        if kind == "tar":
            info = tarfile.TarInfo("policy.onnx")
            info.size = len(zeros)
            _tar_with(path, [(info, zeros)])
        else:
            with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as z:
                z.writestr("policy.onnx", zeros)
        assert path.stat().st_size < 100_000
        with pytest.raises(BundleError, match="more than"):
            load_bundle(path)


@pytest.mark.parametrize("kind", ["symlink", "hardlink", "nested", "count"])
def test_finding7_archive_members_must_be_plain_files(kind: str, tmp_path: Path) -> None:
    members: list[tuple[tarfile.TarInfo, bytes | None]] = []
    if kind in ("symlink", "hardlink"):
        info = tarfile.TarInfo("cost.onnx")
        info.type = tarfile.SYMTYPE if kind == "symlink" else tarfile.LNKTYPE
        info.linkname = "/etc/passwd"
        members.append((info, None))
    elif kind == "nested":
        info = tarfile.TarInfo("a/b/c/manifest.json")
        info.size = 2
        members.append((info, b"{}"))
    else:
        for i in range(bundle_archive.MAX_MEMBERS + 1):
            info = tarfile.TarInfo(f"f{i}")
            info.size = 1
            members.append((info, b"x"))
    with pytest.raises(BundleError, match="plain file|unsafe member|more than"):
        load_bundle(_tar_with(tmp_path / "a.tar.gz", members))


# --- finding 8: blank frames never fly forward ---------------------------------------------


BLANK = {
    "black": np.zeros((480, 640, 3), np.uint8),
    "white": np.full((480, 640, 3), 255, np.uint8),
    "grey": np.full((480, 640, 3), 128, np.uint8),
    "low contrast": np.clip(128 + 2 * np.random.default_rng(1).normal(size=(480, 640, 3)), 0,
                            255).astype(np.uint8),
    "noise": np.random.default_rng(0).integers(0, 256, (480, 640, 3), dtype=np.uint8),
}


def test_finding8_degenerate_frames_hold(tmp_path: Path,
                                         capsys: pytest.CaptureFixture[str]) -> None:
    imgs = tmp_path / "imgs"
    imgs.mkdir()
    for i, (_, img) in enumerate(BLANK.items()):
        for k in range(3):
            cv2.imwrite(str(imgs / f"{i}{k}.png"), img)
    out = tmp_path / "o"
    code, _, err = _run(capsys, "--images", str(imgs), "--out", str(out), "--quiet",
                        "--no-video-out")
    assert code == ExitCode.FAULT and "degenerate_frame" in _one_error_line(err)
    recs = read_records(out / "decisions.jsonl")
    assert len(recs) == 15
    for r in recs:
        assert r["action"] == list(NOOP) and r["faults"] == ["degenerate_frame"]
        assert r["policy"] is None and r["frame_health"]["degenerate"] is not None


def test_finding8_real_scenes_are_not_degenerate() -> None:
    cap = cv2.VideoCapture(str(ROOT / "sim" / "assets" / "sample_river.mp4"))
    seen = 0
    while True:
        ok, bgr = cap.read()
        if not ok:
            break
        small = cv2.resize(bgr[..., ::-1], (128, 128), interpolation=cv2.INTER_AREA)
        assert frame_health(small).degenerate is None
        seen += 1
    assert seen > 100


# --- finding 9: the test command on a fresh machine -----------------------------------------


def test_finding9_chromium_missing_and_not_installable_is_a_reason(tmp_path: Path) -> None:
    """scripts/chromium.sh as a user who cannot install (fake id/sudo/apt-get): exit 1 and the
    reason, which scripts/test.sh turns into a skip of the browser test."""
    fake = tmp_path / "bin"
    fake.mkdir()
    for name, body in (("id", "echo 1000"), ("sudo", "exit 1"), ("apt-get", "exit 1")):
        (fake / name).write_text(f"#!/bin/sh\n{body}\n")
        (fake / name).chmod(0o755)
    env = {"PATH": str(fake), "HOME": str(tmp_path)}
    r = subprocess.run(["/bin/bash", str(ROOT / "scripts" / "chromium.sh")], env=env,
                       capture_output=True, text=True, timeout=30)
    assert r.returncode == 1 and "cannot install it" in r.stderr
    r = subprocess.run([sys.executable, "-m", "pytest", "-q", "-rs", "-p", "no:cacheprovider",
                        "tests/server/test_dashboard_browser.py"], cwd=ROOT, timeout=300,
                       capture_output=True, text=True,
                       env={**os.environ, "CADE_SKIP_BROWSER_TEST": "no chromium: " + r.stderr})
    assert r.returncode == 0 and "SKIPPED" in r.stdout and "no chromium" in r.stdout


# --- finding 11: small items ------------------------------------------------------------------


def test_finding11_head_healthz_and_no_docs() -> None:
    from fastapi.testclient import TestClient

    from cade.runtime.state import RuntimeState
    from cade.server.app import create_app

    with TestClient(create_app(RuntimeState())) as c:
        assert c.head("/healthz").status_code == 200
        assert c.head("/readyz").status_code == 503  # nothing loaded: not ready, but answered
        for path in ("/docs", "/redoc", "/openapi.json"):
            assert c.get(path).status_code == 404


def test_finding11_port_in_use_is_one_line(video: Path, tmp_path: Path,
                                           capsys: pytest.CaptureFixture[str]) -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        code, _, err = _run(capsys, "--video", str(video), "--out", str(tmp_path / "o"),
                            "--quiet", "--http", f"127.0.0.1:{port}")
    assert code == ExitCode.USAGE and "address already in use" in _one_error_line(err)


def test_finding11_no_onnxruntime_warning_without_a_writable_home(tmp_path: Path) -> None:
    home = tmp_path / "home-is-a-file"
    home.write_text("")
    r = subprocess.run([sys.executable, "-m", "cade.cli.runtime", "check", str(DEFAULT)],
                       capture_output=True, text=True, cwd=ROOT, timeout=240,
                       env={k: v for k, v in {**os.environ, "HOME": str(home)}.items()
                            if k != "ORT_DISABLE_TELEMETRY"})
    assert r.returncode == 0 and r.stderr == "", r.stderr


def test_finding11_progress_is_lines_when_not_a_terminal() -> None:
    buf = io.StringIO()
    for _ in progress(range(5), file=buf, desc="x", mininterval=0.0):
        pass
    text = buf.getvalue()
    assert "\r" not in text and text.count("\n") >= 2 and "5/5" in text


def test_finding11_runtime_docs_no_longer_call_control_future_work() -> None:
    text = (ROOT / "docs" / "runtime.md").read_text()
    assert "will need a bearer token" not in text and "POST /control/hold" in text


@pytest.mark.slow
@pytest.mark.timeout(240)
def test_finding1_2_runtime_nan_never_flies_on_the_stand_in(tmp_path: Path) -> None:
    """A bundle that passes the loader's probe but whose policy is NaN in flight (every live
    decision starts from the no-op): on the loopback rig with the stand-in vehicle no decision
    is kept or flown, every setpoint that left the process is finite, and the repeated numeric
    faults land the vehicle."""
    from cade.runtime.live import LiveConfig
    from tests.runtime.bundle_factory import policy_onnx
    from tests.test_closed_loop import Rig, RigOptions

    b = make_bundle(tmp_path / "b", policy=policy_onnx(nan=True))
    rig = Rig(tmp_path, RigOptions(b, difficulty="easy", seed=1003, speedup=2.0, gt_mask=True,
                                   live=LiveConfig(duration_s=40.0))).start()
    try:
        rig.wait_flying()
        rig.wait_until(lambda: rig.runner.supervisor.state == "LAND", 60, "the landing")
    finally:
        rig.close()
    recs = [r for r in rig.records() if "obs" in r]
    assert recs and rig.runner.stats.waypoints == 0
    for r in recs:
        assert r["faults"] == ["policy_not_finite"] and r["action"] == list(NOOP)
        assert r["shield"] is None or r["shield"]["reason"] != "kept"
        sp = r.get("setpoint")
        assert sp is None or all(isinstance(v, float) and math.isfinite(v) for v in sp.values())
    landing = [t for t in rig.runner.supervisor.transitions if t.new == "LAND"]
    assert landing and "repeated_numeric" in landing[-1].faults

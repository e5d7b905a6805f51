"""The dashboard in headless Chromium: the page renders live values after its JS ran, keeps
updating without a reload, and a screenshot is saved.

Chromium is required (Debian's ``chromium`` package; ``scripts/chromium.sh`` installs it): without
it the test fails with a message saying so, except under ``scripts/test.sh`` when Chromium could
not be installed: then it is skipped with the reason. The app is served by uvicorn on
127.0.0.1, port 0.

Regenerate the committed figure (shipped bundle, sample river video)::

    .venv/bin/python -m tests.server.test_dashboard_browser docs/figures/dashboard.png
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import threading
from pathlib import Path
from typing import Any

import cv2
import pytest

from cade.runtime.state import RuntimeState
from cade.server.app import start_server
from tests.runtime.bundle_factory import realistic_bundle
from tests.server.test_dashboard import fill

CHROMIUM_ENV = "CADE_CHROMIUM"
"""Path of the Chromium binary, when not on PATH as ``chromium``."""
WINDOW = (1400, 900)
CHROMIUM_FLAGS = (
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
    "--disable-background-networking", "--disable-component-update", "--disable-sync",
    "--disable-extensions", "--disable-default-apps", "--mute-audio",
)
"""Without the background-networking flags Chromium tries to reach the internet."""


SKIP_ENV = "CADE_SKIP_BROWSER_TEST"
"""Set by ``scripts/test.sh`` (to the reason) when it could not install Chromium."""


def chromium() -> str:
    if os.environ.get(SKIP_ENV):
        pytest.skip(os.environ[SKIP_ENV])
    found = os.environ.get(CHROMIUM_ENV) or shutil.which("chromium") or \
        shutil.which("chromium-browser")
    if not found:
        pytest.fail("headless Chromium is required for the dashboard test and was not found: "
                    "install Debian's `chromium` package (apt-get install -y chromium; .ci/run "
                    f"does this) or set {CHROMIUM_ENV}")
    return found


def run_chromium(url: str, profile: Path, *mode: str, budget_ms: int = 4000) -> str:
    """Run Chromium once on ``url`` (``--dump-dom`` or ``--screenshot=...``); stdout."""
    cmd = [chromium(), *CHROMIUM_FLAGS, f"--user-data-dir={profile}",
           f"--window-size={WINDOW[0]},{WINDOW[1]}", f"--virtual-time-budget={budget_ms}",
           *mode, url]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=90)
    assert r.returncode == 0, f"chromium failed ({r.returncode}): {r.stderr[-2000:]}"
    return r.stdout


class GrowingState(RuntimeState):
    """Feeds one more pre-computed decision per ``/status`` poll: the page must follow."""

    def __init__(self, decisions: list[tuple[dict[str, Any], Any, Any]]) -> None:
        super().__init__()
        self._feed = decisions
        self._lock_feed = threading.Lock()
        self.polls = 0

    def status(self) -> dict[str, Any]:
        with self._lock_feed:
            self.polls += 1
            if self._feed:
                line, rgb, mask = self._feed.pop(0)
                self.record_decision(line)
                self.set_view(line["frame"], rgb, mask)
        return super().status()


def _decisions(bundle_dir: Path, frames: int) -> list[tuple[dict[str, Any], Any, Any]]:
    recorder = RuntimeState()
    lines: list[tuple[dict[str, Any], Any, Any]] = []
    original = recorder.set_view

    def capture(frame_id: int, rgb: Any, mask: Any) -> None:
        original(frame_id, rgb, mask)
        assert recorder.last_decision is not None
        lines.append((recorder.last_decision, rgb, mask))

    recorder.set_view = capture  # type: ignore[method-assign]
    fill(recorder, bundle_dir, frames=frames)
    return lines


def _text(dom: str, element_id: str) -> str:
    m = re.search(rf'id="{element_id}"[^>]*>([^<]*)<', dom)
    assert m, f"#{element_id} not in the rendered page"
    return m.group(1)


@pytest.fixture(scope="module")
def bundle_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return realistic_bundle(tmp_path_factory.mktemp("b") / "bundle")


def test_dashboard_renders_live_values_in_chromium(bundle_dir: Path, tmp_path: Path) -> None:
    chromium()  # fail first, clearly, when it is missing
    frames = 40
    state = GrowingState(_decisions(bundle_dir, frames))
    handle = start_server(state, "127.0.0.1", 0)
    try:
        dom = run_chromium(f"{handle.url}/", tmp_path / "profile", "--dump-dom")
        polls = int(re.search(r'data-polls="(\d+)"', dom).group(1))  # type: ignore[union-attr]
        assert polls >= 3, "the page did not keep polling /status"
        # every poll adds a decision: the first poll saw 1 frame, so >= 3 means the page
        # updated itself at least twice without a reload
        shown = int(_text(dom, "frames"))
        assert 3 <= shown <= frames
        assert _text(dom, "frame-id") == f"frame {shown - 1}"  # the newest decision
        assert _text(dom, "verdict") in ("overridden", "kept", "no_safer")
        assert _text(dom, "watchdog-state") == "open loop (no vehicle)"
        assert _text(dom, "link") == "live"
        for name in ("frame", "mask", "patches", "map"):
            assert re.search(rf'id="img-{name}"[^>]*src="blob:', dom), f"{name} image not shown"
        assert dom.count("<tr>") >= 5  # the header and the four action axes
        shot = tmp_path / "dashboard.png"
        run_chromium(f"{handle.url}/", tmp_path / "profile2", f"--screenshot={shot}")
    finally:
        handle.stop()
    img = cv2.imread(str(shot))
    assert img is not None and img.shape[:2] == (WINDOW[1], WINDOW[0])
    assert img.std() > 20  # a rendered page, not a blank one


def test_dashboard_shows_the_vehicle_and_the_run_series_in_flight(bundle_dir: Path,
                                                                   tmp_path: Path) -> None:
    """A live flight's status: the flight card shows PX4's mode, the link and the measured
    position (it showed "–" although /status carried them), and the three small plots draw."""
    chromium()
    pose = {"north": 12.5, "east": -3.25, "altitude": 5.0, "yaw_deg": -66.0}
    decisions = _decisions(bundle_dir, 40)
    for line, _, _ in decisions:
        line["vehicle"] = {"connected": True, "armed": True, "in_air": True,
                           "flight_mode": "OFFBOARD", "pose": pose}
    state = GrowingState(decisions)
    state.set_source({"phase": "flying", "flight_state": "NOMINAL",
                      "vehicle": decisions[0][0]["vehicle"], "setpoint": pose,
                      "watchdog": {"state": "NOMINAL", "faults": [], "transitions": [
                          {"t": 1.0, "from": "NOMINAL", "to": "HOLD", "who": "watchdog",
                           "faults": ["frame_stale"]}]}}, "live:NOMINAL")
    handle = start_server(state, "127.0.0.1", 0)
    try:
        dom = run_chromium(f"{handle.url}/", tmp_path / "profile", "--dump-dom",
                           budget_ms=6000)
    finally:
        handle.stop()
    assert _text(dom, "watchdog-state") == "NOMINAL"
    assert _text(dom, "px4-mode") == "OFFBOARD" and _text(dom, "phase") == "flying"
    assert _text(dom, "vehicle-link") == "link up · armed · in air"
    assert _text(dom, "vehicle") == "N 12.5 E -3.3 alt 5.0 yaw -66°"
    for name in ("latency", "overrides", "altitude"):
        svg = re.search(rf'<svg id="series-{name}"[^>]*>(.*?)</svg>', dom, re.S)
        assert svg and "<polyline" in svg.group(1), f"no {name} plot"
    assert _text(dom, "series-altitude-last") == "5.0"


def figure(out: Path, frames: int = 60) -> None:
    """The committed screenshot: the shipped bundle (CLI defaults) on the sample river video
    (a ``scene-video`` flight: no RiverFollow world, so no map)."""
    import tempfile

    from cade.cli.common import build_shield
    from cade.cli.runtime import VideoOptions
    from cade.runtime.bundle import default_bundle_path, load_bundle
    from cade.runtime.loop import DecisionLoop
    from cade.runtime.models import Policy, Segmenter
    from cade.runtime.perception import Perception
    from cade.runtime.sources import VideoSource
    from cade.sim.assets import SAMPLE_VIDEO

    bundle = load_bundle(default_bundle_path())
    shield = build_shield(VideoOptions(video=SAMPLE_VIDEO), bundle)
    loop = DecisionLoop(Perception(Segmenter(bundle)), Policy(bundle), shield,
                        bundle.manifest.action.step_sizes)
    state = RuntimeState()
    state.set_bundle(bundle.info())
    source = VideoSource(SAMPLE_VIDEO)
    state.set_source(source.info(), "open-loop")
    for frame, _ in zip(source, range(frames), strict=False):
        d = loop.step(frame)
        state.record_decision(d.record())
        state.set_view(frame.id, frame.rgb, d.perceived.mask)
    source.close()
    handle = start_server(state, "127.0.0.1", 0)
    try:
        with tempfile.TemporaryDirectory() as profile:
            run_chromium(f"{handle.url}/", Path(profile), f"--screenshot={out.resolve()}")
    finally:
        handle.stop()
    print(f"wrote {out}")


if __name__ == "__main__":
    figure(Path(sys.argv[1] if len(sys.argv) > 1 else "dashboard.png"))

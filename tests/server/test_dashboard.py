"""The dashboard page, its static files and image endpoints, through TestClient."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from fastapi.testclient import TestClient

from cade.cli.common import sim_world_map
from cade.contract import Pose
from cade.runtime.bundle import load_bundle
from cade.runtime.loop import DecisionLoop
from cade.runtime.models import Policy, Segmenter, shield_models
from cade.runtime.perception import Perception
from cade.runtime.sources import Frame
from cade.runtime.state import RuntimeState
from cade.server.app import create_app
from cade.server.dashboard import FRAME_WIDTH, track_map
from cade.shield.shield import Shield
from cade.sim.river.render_map import parse_world
from tests.runtime.bundle_factory import realistic_bundle
from tests.runtime.media import river_frame


@pytest.fixture(scope="module")
def bundle_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return realistic_bundle(tmp_path_factory.mktemp("b") / "bundle")


def fill(state: RuntimeState, bundle_dir: Path, frames: int = 6, masks: bool = False,
         start: Pose | None = None) -> None:
    """Run real decisions into ``state`` the way ``cade-runtime`` does."""
    bundle = load_bundle(bundle_dir)
    shield = Shield(shield_models(bundle), threshold=0.0)
    loop = DecisionLoop(Perception(Segmenter(bundle)), Policy(bundle), shield,
                        bundle.manifest.action.step_sizes, start_pose=start)
    for i in range(frames):
        rgb = river_frame(i, 320, 240)
        mask = (rgb[..., 2] > 150) if masks else None
        frame = Frame(i, i / 10, None if masks else rgb, mask)
        d = loop.step(frame)
        state.record_decision(d.record())
        state.set_view(frame.id, frame.rgb, d.perceived.mask)


def _decode(data: bytes) -> np.ndarray:
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    assert img is not None
    return img


def test_page_and_static_files_are_served() -> None:
    with TestClient(create_app(RuntimeState())) as c:
        r = c.get("/")
        assert r.status_code == 200 and r.headers["content-type"].startswith("text/html")
        for ref in ('src="/static/app.js"', 'href="/static/style.css"', 'id="img-frame"',
                    'id="verdict"', 'id="watchdog-state"', 'data-command="hold"'):
            assert ref in r.text, ref
        js = c.get("/static/app.js")
        assert js.status_code == 200 and "javascript" in js.headers["content-type"]
        assert "/status" in js.text and "/frame.jpg" in js.text
        css = c.get("/static/style.css")
        assert css.status_code == 200 and css.headers["content-type"].startswith("text/css")
        assert "http://" not in r.text.replace("http://www.w3.org", "")  # no CDN
        assert c.get("/static/missing.js").status_code == 404


@pytest.mark.parametrize("path", ["/frame.jpg", "/mask.png", "/patches.png", "/map.png"])
def test_images_before_any_decision_are_503_with_a_reason(path: str) -> None:
    with TestClient(create_app(RuntimeState())) as c:
        r = c.get(path)
    assert r.status_code == 503
    assert r.json()["detail"].startswith("no ")


def test_images_after_decisions(bundle_dir: Path) -> None:
    state = RuntimeState()
    fill(state, bundle_dir)
    with TestClient(create_app(state)) as c:
        r = c.get("/frame.jpg")
        assert r.status_code == 200 and r.headers["content-type"] == "image/jpeg"
        assert _decode(r.content).shape == (FRAME_WIDTH * 240 // 320, FRAME_WIDTH, 3)
        assert r.headers["cache-control"] == "no-store"
        mask = _decode(c.get("/mask.png").content)
        patches = _decode(c.get("/patches.png").content)
        assert mask.shape == patches.shape == (192, 192, 3)
        assert (mask[..., 0] > 200).any() and (mask.sum(axis=2) == 0).any()  # water and land
        m = c.get("/map.png")
        assert m.status_code == 200 and _decode(m.content).shape[:2] == (384, 384)
        s = c.get("/status").json()
        assert s["view_seq"] == 6 and s["run"]["shield"]["threshold"] == 0.0
        assert s["world"] is None


def test_frame_image_changes_with_the_view_and_is_cached(bundle_dir: Path) -> None:
    state = RuntimeState()
    fill(state, bundle_dir, frames=1)
    with TestClient(create_app(state)) as c:
        a, b = c.get("/frame.jpg").content, c.get("/frame.jpg").content
        assert a == b
        rgb = np.zeros((240, 320, 3), np.uint8)
        state.set_view(99, rgb, np.zeros((128, 128), bool))
        dark = _decode(c.get("/frame.jpg").content)
        assert dark.max() < 10 and c.get("/frame.jpg").content != a


def test_mask_source_has_no_camera_image(bundle_dir: Path) -> None:
    state = RuntimeState()
    fill(state, bundle_dir, frames=2, masks=True)
    with TestClient(create_app(state)) as c:
        r = c.get("/frame.jpg")
        assert r.status_code == 404 and "no camera image" in r.json()["detail"]
        assert c.get("/mask.png").status_code == 200


def test_map_on_a_simulated_river(bundle_dir: Path) -> None:
    state = RuntimeState()
    fill(state, bundle_dir, frames=4, start=Pose(5.0, 0.0, 5.0, 0.0))
    with TestClient(create_app(state, world_map=sim_world_map("easy:3"))) as c:
        r = c.get("/map.png")
        assert r.status_code == 200
        img = _decode(r.content)
        assert img.shape[0] > 100 and img.shape[1] > 100
        blank = TestClient(create_app(RuntimeState(), world_map=sim_world_map("easy:3")))
        with blank:
            empty = _decode(blank.get("/map.png").content)  # world known: the map, no track
        assert empty.shape == img.shape and not np.array_equal(empty, img)  # the track drawn
        assert c.get("/status").json()["world"] == "easy:3"


def test_vehicle_positions_are_drawn_when_recorded() -> None:
    wps = np.array([[0.0, 0.0], [10.0, 0.0], [20.0, 5.0]])
    only_wps = track_map(wps, np.zeros((0, 2)))
    both = track_map(wps, wps + 3.0)
    blue = (both[..., 2] > 150) & (both[..., 0] < 80)  # RGB: the vehicle track is blue
    assert blue.sum() > 20 and not ((only_wps[..., 2] > 150) & (only_wps[..., 0] < 80)).any()


def test_parse_world() -> None:
    assert parse_world("medium:2021") == ("medium", 2021)
    for bad in ("medium", "extreme:1", "easy:-1", "easy:x", ":3"):
        with pytest.raises(ValueError, match="DIFFICULTY:SEED"):
            parse_world(bad)
    with pytest.raises(ValueError, match="DIFFICULTY:SEED"):
        sim_world_map("nope")

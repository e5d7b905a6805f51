"""The live dashboard at ``/`` and the image endpoints it polls.

``GET /`` serves ``static/index.html`` (plain HTML/JS/CSS under ``/static``, no build step, no
CDN). The page polls ``/status`` every 400 ms and reloads an image only when what it shows
changed (the status carries ``view_seq`` and ``frames_processed``):

* ``/frame.jpg`` — the latest camera frame (width :data:`FRAME_WIDTH`);
* ``/mask.png`` — its water mask; ``/patches.png`` — the 16x16 observation of the latest
  decision (drawn with ``cade.runtime.visual``'s panels, the same pictures as the annotated video);
* ``/map.png`` — the vehicle on the river map when the world is known (``--sim-world
  difficulty:seed``: the simulated river the camera sees; the local NED origin is the river's
  start), else the track of waypoints on a metre grid. Measured vehicle positions (a flight)
  are drawn when the record has them, else the waypoints (open loop).

Images are encoded on request, not in the loop, and cached per view / decision, so polling
costs the loop nothing; the map is re-drawn at most every :data:`MAP_MIN_INTERVAL_S`.
Nothing to show yet -> 503 with a JSON reason; a source that has no such image (ground-truth
masks have no camera frame) -> 404 with the reason.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from fastapi import APIRouter, FastAPI, Response
from fastapi.responses import FileResponse, JSONResponse
from fastapi.staticfiles import StaticFiles

from cade.runtime.record import decode_obs
from cade.runtime.state import RuntimeState
from cade.runtime.visual import mask_panel, patch_panel

STATIC_DIR = Path(__file__).parent / "static"
FRAME_WIDTH = 384
"""Width of ``/frame.jpg`` in pixels (aspect kept)."""
JPEG_QUALITY = 80
MAP_MIN_INTERVAL_S = 0.5
"""The map is re-drawn at most this often."""
TRACK_MAP_SIZE = 384
"""Side of the world-less track map in pixels."""
HEADING_M = 6.0
"""Length of the heading arrow on the river map in metres."""
TRACK_RGB = (220, 30, 30)
VEHICLE_RGB = (30, 30, 200)
@dataclass(frozen=True)
class WorldMap:
    """A known world to draw the track on: its map image (east right, north up), the NED
    position of the image's lower-left corner and the scale. The entry point that knows the
    world builds it (``--sim-world``: :func:`cade.cli.common.sim_world_map`)."""

    name: str
    background: np.ndarray
    origin_ne: tuple[float, float]
    px_per_m: float


def _png(rgb: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    assert ok
    return buf.tobytes()


def _jpeg(rgb: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR),
                           [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
    assert ok
    return buf.tobytes()


def _reason(status: int, reason: str) -> JSONResponse:
    return JSONResponse({"detail": reason}, status_code=status,
                        headers={"Cache-Control": "no-store"})


def _image(data: bytes, media_type: str) -> Response:
    return Response(data, media_type=media_type, headers={"Cache-Control": "no-store"})


def track_map(waypoints: np.ndarray, vehicle: np.ndarray, size: int = TRACK_MAP_SIZE) -> np.ndarray:
    """RGB picture of the track (north up, east right) on a metre grid, without a world."""
    img = np.full((size, size, 3), 245, np.uint8)
    pts = np.concatenate([a for a in (waypoints, vehicle) if len(a)] or [np.zeros((1, 2))])
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    centre = (lo + hi) / 2
    span = max(float((hi - lo).max()) * 1.2, 10.0)
    px_per_m = (size - 20) / span

    def px(ne: np.ndarray) -> np.ndarray:
        x = size / 2 + (ne[:, 1] - centre[1]) * px_per_m
        y = size / 2 - (ne[:, 0] - centre[0]) * px_per_m
        return np.round(np.stack([x, y], axis=-1)).astype(np.int32)

    grid = 10.0 ** np.floor(np.log10(span / 2))
    for axis in (0, 1):
        first = np.ceil((centre[axis] - span / 2) / grid) * grid
        for v in np.arange(first, centre[axis] + span / 2, grid):
            ends = np.array([[v, centre[1] - span], [v, centre[1] + span]]) if axis == 0 else \
                np.array([[centre[0] - span, v], [centre[0] + span, v]])
            a, b = px(ends)
            cv2.line(img, (int(a[0]), int(a[1])), (int(b[0]), int(b[1])), (215, 215, 215), 1)
    cv2.putText(img, f"grid {grid:g} m", (6, size - 8), cv2.FONT_HERSHEY_SIMPLEX, 0.4,
                (90, 90, 90), 1, cv2.LINE_AA)
    for track, colour in ((waypoints, TRACK_RGB), (vehicle, VEHICLE_RGB)):
        if len(track) > 1:
            cv2.polylines(img, [px(track).reshape(-1, 1, 2)], False, colour, 1, cv2.LINE_AA)
    last = vehicle if len(vehicle) else waypoints
    if len(last):
        c = px(last[-1:])[0]
        cv2.circle(img, (int(c[0]), int(c[1])), 4, (0, 0, 0), -1, cv2.LINE_AA)
    return img


class Views:
    """Encoded images, cached by what they show."""

    def __init__(self, state: RuntimeState, world: WorldMap | None) -> None:
        self.state = state
        self._lock = threading.Lock()
        self._cache: dict[str, tuple[Any, bytes]] = {}
        self._world = world
        self._map_at = 0.0

    def _cached(self, name: str, key: Any, make: Any) -> bytes:
        with self._lock:
            hit = self._cache.get(name)
            if hit is not None and hit[0] == key:
                return hit[1]
        data = make()
        with self._lock:
            self._cache[name] = (key, data)
        return data

    def frame(self) -> Response:
        view = self.state.view()
        if view is None:
            return _reason(503, "no frame processed yet")
        seq, _, rgb, _ = view
        if rgb is None:
            return _reason(404, "this source has no camera image (ground-truth masks)")

        def make() -> bytes:
            h, w = rgb.shape[:2]
            small = cv2.resize(rgb, (FRAME_WIDTH, max(1, round(h * FRAME_WIDTH / w))),
                               interpolation=cv2.INTER_AREA)
            return _jpeg(small)

        return _image(self._cached("frame", seq, make), "image/jpeg")

    def mask(self) -> Response:
        view = self.state.view()
        seq, _, _, mask = view if view is not None else (0, None, None, None)
        if mask is None:
            return _reason(503, "no water mask yet")
        m = mask  # bound for the closure (typed: not None)
        return _image(self._cached("mask", seq, lambda: _png(mask_panel(m))), "image/png")

    def patches(self) -> Response:
        d = self.state.status()["last_decision"]
        if d is None or "obs" not in d:
            return _reason(503, "no decision yet")
        key = (d.get("frame"), d["obs"], self.state.frames)
        return _image(self._cached("patches", key,
                                   lambda: _png(patch_panel(decode_obs(d["obs"])))), "image/png")

    def map(self) -> Response:
        track = self.state.track()
        wps = np.asarray(track["waypoints"], np.float64).reshape(-1, 2)
        veh = np.asarray(track["vehicle"], np.float64).reshape(-1, 2)
        if self._world is None and not len(wps) and not len(veh):
            return _reason(503, "no waypoint yet and no --sim-world map")
        key = (len(wps), len(veh), self.state.frames)
        with self._lock:
            hit = self._cache.get("map")
            if hit is not None and (hit[0] == key or
                                    time.monotonic() - self._map_at < MAP_MIN_INTERVAL_S):
                return _image(hit[1], "image/png")
        img = track_map(wps, veh) if self._world is None else self._river_map(self._world, wps, veh)
        data = _png(img)
        with self._lock:
            self._cache["map"] = (key, data)
            self._map_at = time.monotonic()
        return _image(data, "image/png")

    def _river_map(self, world: WorldMap, wps: np.ndarray, veh: np.ndarray) -> np.ndarray:
        """The track and the heading on the world's map (east right, north up, the map's
        lower-left corner at ``world.origin_ne``)."""
        img = world.background.copy()
        height = img.shape[0]

        def px(ne: np.ndarray) -> np.ndarray:
            x = (ne[:, 1] - world.origin_ne[1]) * world.px_per_m
            y = height - (ne[:, 0] - world.origin_ne[0]) * world.px_per_m
            return np.round(np.stack([x, y], axis=-1)).astype(np.int32)

        track = veh if len(veh) else wps
        if len(track) > 1:
            cv2.polylines(img, [px(track).reshape(-1, 1, 2)], False, TRACK_RGB, 1, cv2.LINE_AA)
        d = self.state.status()["last_decision"] or {}
        p = (d.get("vehicle") or {}) if len(veh) else (d.get("waypoint") or {})
        if p.get("north") is not None and p.get("yaw_deg") is not None:
            psi = np.deg2rad(float(p["yaw_deg"]))
            n, e = float(p["north"]), float(p["east"])
            tip = (n + HEADING_M * np.cos(psi), e + HEADING_M * np.sin(psi))
            a, b = px(np.array([[n, e], tip]))
            cv2.arrowedLine(img, (int(a[0]), int(a[1])), (int(b[0]), int(b[1])), (0, 0, 0), 2,
                            cv2.LINE_AA, tipLength=0.4)
        return img


def install_dashboard(app: FastAPI, state: RuntimeState, world: WorldMap | None = None) -> None:
    """Add ``/``, ``/static`` and the image endpoints to ``app``."""
    state.world = None if world is None else world.name
    views = Views(state, world)
    router = APIRouter(tags=["dashboard"])

    @router.get("/", include_in_schema=False)
    def index() -> FileResponse:
        return FileResponse(STATIC_DIR / "index.html", media_type="text/html",
                            headers={"Cache-Control": "no-store"})

    router.add_api_route("/frame.jpg", views.frame, methods=["GET"],
                         summary="Latest camera frame (JPEG)")
    router.add_api_route("/mask.png", views.mask, methods=["GET"], summary="Latest water mask")
    router.add_api_route("/patches.png", views.patches, methods=["GET"],
                         summary="Latest 16x16 observation")
    router.add_api_route("/map.png", views.map, methods=["GET"],
                         summary="Vehicle on the river map, or the waypoint track")
    app.include_router(router)
    app.mount("/static", StaticFiles(directory=STATIC_DIR), name="static")

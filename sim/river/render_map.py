"""Top-down map of a river (north up, east right) as an RGB array, for figures and videos."""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np

from cade.contract import Pose
from cade.sim.river.camera import Camera
from cade.sim.river.world import BANK, RASTER_RES_M, WATER, RiverWorld

MAP_COLOURS = {WATER: (60, 110, 170), BANK: (200, 180, 140), 0: (120, 160, 90)}
"""Map colour of each raster class."""
BRIDGE_RGB = (70, 70, 70)
"""Map colour of bridge decks."""
TRACK_RGB = (220, 30, 30)
"""Colour of the UAV track."""
FOOTPRINT_RGB = (255, 230, 60)
"""Colour of the camera footprint."""
FOOTPRINT_RANGE_M = 40.0
"""The footprint is cut at this ground distance."""


def render_map(
    world: RiverWorld,
    track: Sequence[Pose] | np.ndarray | None = None,
    camera: Camera | None = None,
    pose: Pose | None = None,
    px_per_m: float = 2.0,
) -> np.ndarray:
    """RGB uint8 map of ``world``: river, banks, bridges (with their deck heights), start
    (green) and end (red) of the river, the UAV ``track`` (poses or an (N, 2) array of
    north/east), and with ``camera`` and ``pose`` the camera's ground footprint and the
    UAV's heading."""
    if px_per_m <= 0:
        raise ValueError(f"px_per_m must be positive, got {px_per_m}")
    classes = world.raster
    lut = np.zeros((256, 3), dtype=np.uint8)
    for code, colour in MAP_COLOURS.items():
        lut[code] = colour
    scale = px_per_m * RASTER_RES_M
    rows, cols = classes.shape
    size = (max(int(round(cols * scale)), 1), max(int(round(rows * scale)), 1))
    img = cv2.resize(lut[classes], size, interpolation=cv2.INTER_AREA)[::-1].copy()
    height = img.shape[0]

    def px(north: np.ndarray | float, east: np.ndarray | float) -> np.ndarray:
        x = (np.asarray(east) - world.raster_origin[1]) * px_per_m
        y = height - (np.asarray(north) - world.raster_origin[0]) * px_per_m
        return np.stack([x, y], axis=-1)

    for b in world.bridges:
        corners = np.round(px(*b.corners().T)).astype(np.int32)
        cv2.fillConvexPoly(img, corners, BRIDGE_RGB, cv2.LINE_AA)
        x, y = corners.max(axis=0)
        label = f"{b.bottom_m:.1f}-{b.top_m:.1f} m"
        (tw, th), _ = cv2.getTextSize(label, cv2.FONT_HERSHEY_SIMPLEX, 0.35, 1)
        org = (int(min(x + 2, img.shape[1] - tw - 1)), int(min(max(y, th + 1), height - 2)))
        cv2.putText(img, label, org, cv2.FONT_HERSHEY_SIMPLEX, 0.35, (0, 0, 0), 1, cv2.LINE_AA)
    radius = max(int(round(2 * px_per_m)), 2)
    for k, colour in ((0, (0, 160, 0)), (-1, (200, 0, 0))):
        c = np.round(px(*world.centreline[k])).astype(int)
        cv2.circle(img, (int(c[0]), int(c[1])), radius, colour, -1, cv2.LINE_AA)

    if camera is not None and pose is not None:
        poly = np.round(px(*camera.footprint(pose, FOOTPRINT_RANGE_M).T)).astype(np.int32)
        overlay = img.copy()
        cv2.fillPoly(overlay, [poly], FOOTPRINT_RGB, cv2.LINE_AA)
        img = cv2.addWeighted(overlay, 0.35, img, 0.65, 0.0)
    if track is not None and len(track):
        if isinstance(track, np.ndarray):
            ne = np.asarray(track, dtype=np.float64).reshape(-1, 2)
        else:
            ne = np.array([(p.north, p.east) for p in track], dtype=np.float64)
        pts = np.round(px(ne[:, 0], ne[:, 1])).astype(np.int32)
        cv2.polylines(img, [pts.reshape(-1, 1, 2)], False, TRACK_RGB, 1, cv2.LINE_AA)
    if pose is not None:
        c = px(pose.north, pose.east)
        psi = np.deg2rad(pose.yaw_deg)
        tip = px(pose.north + 6 * np.cos(psi), pose.east + 6 * np.sin(psi))
        p0 = (int(round(c[0])), int(round(c[1])))
        p1 = (int(round(tip[0])), int(round(tip[1])))
        cv2.arrowedLine(img, p0, p1, (0, 0, 0), 2, cv2.LINE_AA, tipLength=0.4)
    return img


DIFFICULTY_NAMES = ("easy", "medium", "hard")


def parse_world(spec: str) -> tuple[str, int]:
    """``"medium:2021"`` -> ``("medium", 2021)``; ``ValueError`` naming the problem."""
    difficulty, sep, seed = spec.partition(":")
    if not sep or difficulty not in DIFFICULTY_NAMES or not seed.isdigit():
        raise ValueError(f"--sim-world needs DIFFICULTY:SEED with DIFFICULTY one of "
                         f"{', '.join(DIFFICULTY_NAMES)} (e.g. medium:2021), got {spec!r}")
    return difficulty, int(seed)

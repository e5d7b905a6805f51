"""Small generated videos and image folders for runtime tests (no downloads)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np


def river_frame(i: int, width: int, height: int) -> np.ndarray:
    """BGR frame: green banks, a blue river band that sways with ``i``."""
    img = np.empty((height, width, 3), np.uint8)
    img[:] = (40, 120, 60)
    x = int(width * (0.4 + 0.15 * np.sin(i / 5)))
    cv2.rectangle(img, (x, 0), (x + width // 5, height), (200, 90, 30), -1)
    return img


def write_video(path: Path, frames: int = 12, width: int = 160, height: int = 120,
                fps: float = 10.0, fourcc: str = "mp4v") -> Path:
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), fps, (width, height))
    assert w.isOpened()
    for i in range(frames):
        w.write(river_frame(i, width, height))
    w.release()
    return path


def write_images(folder: Path, frames: int = 5, width: int = 96, height: int = 64) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    for i in range(frames):
        cv2.imwrite(str(folder / f"f{i:03d}.png"), river_frame(i, width, height))
    return folder


def write_masks(folder: Path, frames: int = 5, size: int = 128) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    for i in range(frames):
        m = np.zeros((size, size), np.uint8)
        m[:, 40 + 4 * i: 80 + 4 * i] = 255
        cv2.imwrite(str(folder / f"m{i:03d}.png"), m)
    return folder

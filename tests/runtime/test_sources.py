"""Frame sources: RGB order, resampling, prefetching and bad input."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from cade.runtime.sources import (
    ImageFolderSource,
    MaskFolderSource,
    Prefetch,
    SourceError,
    VideoSource,
)
from tests.runtime.media import write_images, write_masks, write_video


def test_video_frames_are_rgb(tmp_path: Path) -> None:
    v = write_video(tmp_path / "v.avi", frames=3, fourcc="MJPG")
    src = VideoSource(v)
    frames = list(src)
    assert len(frames) == 3 and frames[0].rgb.shape == (120, 160, 3)
    bank = frames[0].rgb[5, 2]  # BGR (40, 120, 60) written -> RGB (60, 120, 40)
    assert abs(int(bank[0]) - 60) < 12 and abs(int(bank[2]) - 40) < 12
    assert src.latest() is frames[-1]
    assert src.info()["fps_used"] == pytest.approx(10.0)


@pytest.mark.parametrize(("fps", "target", "expected"), [
    (25.0, 2.0, [0, 13, 25, 38]),  # ticks at 0, 0.5, 1.0, 1.5 s: first frame at or after
    (7.0, 100.0, list(range(12))),  # no up-sampling
])
def test_resampling(tmp_path: Path, fps: float, target: float, expected: list[int]) -> None:
    v = write_video(tmp_path / "v.mp4", frames=max(expected) + 1, fps=fps)
    src = VideoSource(v, fps=target)
    ids = [f.id for f in src]
    assert ids == expected
    assert src.expected_frames() >= len(ids) - 1


def test_prefetch_preserves_order_and_reraises(tmp_path: Path) -> None:
    imgs = write_images(tmp_path / "imgs", frames=6)
    assert [f.id for f in Prefetch(ImageFolderSource(imgs))] == list(range(6))
    (imgs / "f003.png").write_bytes(b"")
    got = []
    with pytest.raises(SourceError, match="f003.png"):
        for f in Prefetch(ImageFolderSource(imgs)):
            got.append(f.id)
    assert got == [0, 1, 2]


def test_mask_folder(tmp_path: Path) -> None:
    frames = list(MaskFolderSource(write_masks(tmp_path / "m", frames=2)))
    assert frames[0].mask.shape == (128, 128) and frames[0].rgb.shape == (128, 128, 3)


def test_bad_paths(tmp_path: Path) -> None:
    with pytest.raises(SourceError, match="no such directory"):
        ImageFolderSource(tmp_path / "none")
    (tmp_path / "empty").mkdir()
    with pytest.raises(SourceError, match="no images"):
        ImageFolderSource(tmp_path / "empty")
    with pytest.raises(SourceError, match="positive"):
        VideoSource(write_video(tmp_path / "v.mp4", frames=2), fps=-1)


def test_odd_resolution_video(tmp_path: Path) -> None:
    p = tmp_path / "odd.avi"
    w = cv2.VideoWriter(str(p), cv2.VideoWriter_fourcc(*"MJPG"), 13.7, (333, 177))
    for _ in range(3):
        w.write(np.full((177, 333, 3), 128, np.uint8))
    w.release()
    src = VideoSource(p)
    frames = list(src)
    h, w, c = frames[0].rgb.shape  # the MJPG encoder may round to even sizes
    assert abs(h - 177) <= 1 and abs(w - 333) <= 1 and c == 3 and len(frames) == 3
    assert src.info()["fps_used"] == pytest.approx(13.7, rel=0.01)

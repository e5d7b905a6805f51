"""Frame sources behind one interface: iterate :class:`Frame` s; ``latest()`` for live use.

* :class:`VideoSource` — a video file through OpenCV (BGR -> RGB here, and only here), with
  optional frame-rate resampling (``fps=2`` keeps the frames nearest to 0, 0.5, 1, ... s of
  video time, like the paper's 2 fps clips);
* :class:`ImageFolderSource` — sorted ``.png/.jpg/.jpeg/.bmp`` images;
* :class:`MaskFolderSource` — sorted ground-truth water masks (grey images, water > 0).

Bad input raises :class:`SourceError` with a one-line message: at open (missing path, empty
file, not decodable, no frames, a video frame over the pixel limit) or during iteration (an
unreadable image, or one over the limits). Every image and video frame is bounded by
:class:`~cade.runtime.imageio.ImageLimits` (pixels, aspect ratio, file bytes), checked on the
header before decoding (:mod:`cade.runtime.imageio`). A video that stops
decoding early (truncated) ends iteration; ``truncated`` then says so. :class:`Prefetch` decodes
in a background thread for open-loop evaluation (bounded queue: every frame, in order).
"""

from __future__ import annotations

import math
import queue
import threading
import time
from abc import ABC, abstractmethod
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import cv2
import numpy as np

from cade.runtime.imageio import ImageError, ImageLimits, read_image_file

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp")
DEFAULT_FPS = 30.0
"""Assumed frame rate when a video reports none."""


class SourceError(Exception):
    """Unusable input; the message is one line naming the problem."""


@dataclass(frozen=True)
class Frame:
    id: int
    """Index of the frame in its source (before resampling)."""
    t_capture: float
    """Capture time in seconds (video time for files)."""
    rgb: np.ndarray | None
    """RGB uint8 ``(H, W, 3)``, or None for a mask source."""
    mask: np.ndarray | None = None
    """Ground-truth water mask ``(H, W)`` for a mask source."""
    meta: dict[str, Any] = field(default_factory=dict)


class FrameSource(Protocol):
    def __iter__(self) -> Iterator[Frame]: ...

    def latest(self) -> Frame | None:
        """The newest frame (live sources drop older ones); None when none arrived yet."""
        ...

    def info(self) -> dict[str, Any]: ...

    def close(self) -> None: ...


def _check_file(path: Path) -> None:
    if not path.exists():
        raise SourceError(f"{path}: no such file")
    if path.is_dir():
        raise SourceError(f"{path}: is a directory, expected a video file")
    if path.stat().st_size == 0:
        raise SourceError(f"{path}: empty file (0 bytes)")


class VideoSource:
    def __init__(self, path: str | Path, fps: float | None = None,
                 limits: ImageLimits | None = None) -> None:
        self.path = Path(path)
        if fps is not None and not (math.isfinite(fps) and fps > 0):
            raise SourceError(f"--fps must be a positive number, got {fps}")
        _check_file(self.path)
        self.limits = limits or ImageLimits()
        cap = cv2.VideoCapture(str(self.path))
        if not cap.isOpened():
            raise SourceError(f"{self.path}: cannot be decoded as a video")
        try:  # the stream header's size, before any frame is decoded
            self.limits.check_size(int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)),
                                   int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT)), "video frame")
        except ImageError as e:
            cap.release()
            raise SourceError(f"{self.path}: {e}") from None
        ok, first = cap.read()
        if not ok or first is None:
            cap.release()
            raise SourceError(f"{self.path}: no decodable video frames")
        src_fps = cap.get(cv2.CAP_PROP_FPS)
        self.fps_reported = float(src_fps) if math.isfinite(src_fps) and src_fps > 0 else None
        self.src_fps = self.fps_reported or DEFAULT_FPS
        self.target_fps = fps
        self.frame_count = int(cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
        self.height, self.width = first.shape[:2]
        try:  # the stream header may say 0x0: the first frame's size is the one that counts
            self.limits.check_size(self.width, self.height, "video frame")
        except ImageError as e:
            cap.release()
            raise SourceError(f"{self.path}: {e}") from None
        self._cap: cv2.VideoCapture | None = cap
        self._first = first
        self.decoded = 0
        self.truncated = False
        self._last: Frame | None = None

    def _keep(self, i: int) -> bool:
        """Resampling: keep frame ``i`` when it is the first at or after a tick ``k / fps``."""
        if self.target_fps is None or self.target_fps >= self.src_fps:
            return True
        ratio = self.target_fps / self.src_fps
        return i == 0 or math.floor(i * ratio + 1e-9) != math.floor((i - 1) * ratio + 1e-9)

    def __iter__(self) -> Iterator[Frame]:
        if self._cap is None:
            raise SourceError(f"{self.path}: source already consumed or closed")
        cap, i = self._cap, 0
        bgr: np.ndarray | None = self._first
        try:
            while True:
                if bgr is None:
                    if self._keep(i):
                        ok, bgr = cap.read()
                    else:
                        ok, bgr = cap.grab(), None
                    if not ok:
                        break
                    self.decoded += 1
                else:
                    self.decoded += 1
                if bgr is not None:
                    frame = Frame(i, i / self.src_fps, cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB),
                                  meta={"source": "video"})
                    self._last = frame
                    yield frame
                bgr = None
                i += 1
        finally:
            self.truncated = self.frame_count > 0 and self.decoded < self.frame_count - 1
            self.close()

    def latest(self) -> Frame | None:
        return self._last

    def info(self) -> dict[str, Any]:
        return {
            "kind": "video", "path": str(self.path), "width": self.width,
            "height": self.height, "fps_reported": self.fps_reported,
            "fps_used": self.src_fps, "resample_fps": self.target_fps,
            "frame_count_reported": self.frame_count, "decoded": self.decoded,
            "truncated": self.truncated,
        }

    def expected_frames(self) -> int | None:
        if not self.frame_count:
            return None
        if self.target_fps is None or self.target_fps >= self.src_fps:
            return self.frame_count
        return max(1, math.ceil(self.frame_count * self.target_fps / self.src_fps))

    def close(self) -> None:
        if self._cap is not None:
            self._cap.release()
            self._cap = None


class _FolderSource(ABC):
    kind = "images"

    def __init__(self, path: str | Path, fps: float | None = None,
                 limits: ImageLimits | None = None) -> None:
        self.path = Path(path)
        self.limits = limits or ImageLimits()
        if not self.path.exists():
            raise SourceError(f"{self.path}: no such directory")
        if not self.path.is_dir():
            raise SourceError(f"{self.path}: not a directory")
        self.files = sorted(p for p in self.path.iterdir()
                            if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file())
        if not self.files:
            raise SourceError(f"{self.path}: no images ({', '.join(IMAGE_SUFFIXES)})")
        self.fps = fps or DEFAULT_FPS
        self._last: Frame | None = None

    def __iter__(self) -> Iterator[Frame]:
        for i, p in enumerate(self.files):
            try:
                img = read_image_file(p, self.limits)
            except ImageError as e:
                raise SourceError(str(e)) from None
            frame = self._make(i, p, img)
            self._last = frame
            yield frame

    @abstractmethod
    def _make(self, i: int, p: Path, img: np.ndarray) -> Frame:
        """The frame of image ``i`` (file ``p``, as OpenCV read it)."""

    def latest(self) -> Frame | None:
        return self._last

    def expected_frames(self) -> int:
        return len(self.files)

    def info(self) -> dict[str, Any]:
        return {"kind": self.kind, "path": str(self.path), "files": len(self.files),
                "fps_used": self.fps, "truncated": False}

    def close(self) -> None:  # noqa: B027 - nothing to release; subclasses need not override
        return None


class ImageFolderSource(_FolderSource):
    kind = "images"

    def _make(self, i: int, p: Path, img: np.ndarray) -> Frame:
        if img.ndim == 2:
            rgb = cv2.cvtColor(img, cv2.COLOR_GRAY2RGB)
        elif img.shape[2] == 4:
            rgb = cv2.cvtColor(img, cv2.COLOR_BGRA2RGB)
        else:
            rgb = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
        if rgb.dtype != np.uint8:
            top = int(np.iinfo(rgb.dtype.name).max) if np.issubdtype(rgb.dtype, np.integer) else 1
            rgb = cv2.convertScaleAbs(rgb, alpha=255.0 / max(1, top))
        return Frame(i, i / self.fps, rgb, meta={"source": "images", "file": p.name})


class MaskFolderSource(_FolderSource):
    kind = "masks"

    def _make(self, i: int, p: Path, img: np.ndarray) -> Frame:
        mask = img if img.ndim == 2 else img[..., 0]
        vis = np.repeat(((mask > 0) * 255).astype(np.uint8)[..., None], 3, axis=2)
        return Frame(i, i / self.fps, vis, mask=mask, meta={"source": "masks", "file": p.name})


_END = object()


class Prefetch:
    """Decode ``source`` in a background thread into a bounded queue (every frame, in order).

    Exceptions from the source are re-raised in the consumer at the point they happened.
    """

    def __init__(self, source: Any, depth: int = 8) -> None:
        self.source = source
        self._q: queue.Queue = queue.Queue(maxsize=depth)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="frame-decode", daemon=True)
        self.decode_s = 0.0
        self._thread.start()

    def _run(self) -> None:
        it = iter(self.source)
        while not self._stop.is_set():
            t0 = time.perf_counter()
            try:
                item: Any = next(it)
            except StopIteration:
                item = _END
            except Exception as e:  # re-raised in the consumer thread
                item = e
            self.decode_s += time.perf_counter() - t0
            while not self._stop.is_set():
                try:
                    self._q.put(item, timeout=0.1)
                    break
                except queue.Full:
                    continue
            if item is _END or isinstance(item, Exception):
                return

    def __iter__(self) -> Iterator[Frame]:
        while True:
            item = self._q.get()
            if item is _END:
                return
            if isinstance(item, Exception):
                raise item
            yield item

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self.source.close()

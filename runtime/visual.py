"""Pictures of decisions: annotated video frames and the contact sheet (OpenCV only).

An annotated frame is one row of panels: camera RGB | water mask | 16x16 patches | action and
shield verdict. The contact sheet is a grid of such rows for frames sampled evenly over the
run (like the paper's real-video figure).
"""

from __future__ import annotations

import queue
import threading
from pathlib import Path

import cv2
import numpy as np

from cade.contract import PATCH_GRID
from cade.runtime.loop import Decision

PANEL = 192
"""Height of every panel in pixels."""
INFO_W = 240
"""Width of the action / verdict panel."""
GREEN, RED, WHITE, GREY, YELLOW = (60, 200, 60), (230, 60, 60), (255, 255, 255), (90, 90, 90), (
    240, 200, 40)


def _rgb_panel(rgb: np.ndarray) -> np.ndarray:
    """The camera frame at ``PANEL`` rows. Frames at least twice as tall are first halved with
    area averaging (OpenCV's fast exact-2x path), then resized linearly: 0.34 ms instead of
    1.2 ms of CPU for 720x480 (area at a non-integer ratio is slow), no visible aliasing."""
    h, w = rgb.shape[:2]
    if h >= 2 * PANEL and h % 2 == 0 and w % 2 == 0:
        rgb = cv2.resize(rgb, (w // 2, h // 2), interpolation=cv2.INTER_AREA)
        h, w = h // 2, w // 2
    width = max(1, round(w * PANEL / h))
    return cv2.resize(rgb, (width, PANEL), interpolation=cv2.INTER_LINEAR)


MASK_COLOUR = (40, 110, 230)


def mask_panel(mask: np.ndarray) -> np.ndarray:
    m = cv2.resize((np.asarray(mask) > 0).astype(np.uint8), (PANEL, PANEL),
                   interpolation=cv2.INTER_NEAREST)
    # 0 or the colour per channel, merged: ~40x faster than a boolean-mask assignment (numpy's
    # loops over a last axis of 3 are slow)
    return cv2.merge([m * c for c in MASK_COLOUR])


def patch_panel(obs: np.ndarray) -> np.ndarray:
    cells = obs.reshape(PATCH_GRID, PATCH_GRID)
    cell_img = np.where(cells[..., None] > 0.5, np.array((40, 110, 230), np.uint8),
                        np.array((35, 35, 35), np.uint8)).astype(np.uint8)
    img = cv2.resize(cell_img, (PANEL, PANEL), interpolation=cv2.INTER_NEAREST)
    step = PANEL / PATCH_GRID
    for i in range(1, PATCH_GRID):
        p = round(i * step)
        img[p, :] = GREY
        img[:, p] = GREY
    return img


def _text(img: np.ndarray, s: str, org: tuple[int, int], color: tuple[int, int, int] = WHITE,
          scale: float = 0.45) -> None:
    cv2.putText(img, s, org, cv2.FONT_HERSHEY_SIMPLEX, scale, color, 1, cv2.LINE_AA)


def _info_panel(d: Decision) -> np.ndarray:
    img = np.zeros((PANEL, INFO_W, 3), np.uint8)
    v, yaw, lon, lat = (int(x) for x in d.action)
    # top-down arrow: forward/backward + lateral; yaw as a curved hint; vertical as a bar
    cx, cy = 60, 95
    dx, dy = (lat - 1) * 28, (lon - 1) * 40
    cv2.circle(img, (cx, cy), 5, WHITE, -1)
    if dx or dy:
        cv2.arrowedLine(img, (cx, cy), (cx + dx, cy + dy), YELLOW, 3, cv2.LINE_AA, tipLength=0.3)
    if yaw != 1:
        start, end = (200, 250) if yaw == 0 else (290, 340)
        cv2.ellipse(img, (cx, cy), (45, 45), 0, start, end, YELLOW, 2, cv2.LINE_AA)
        _text(img, "L" if yaw == 0 else "R", (cx - 55 if yaw == 0 else cx + 45, cy - 40), YELLOW)
    bar = {0: "up", 1: "-", 2: "down"}[v]
    _text(img, f"alt {bar}", (cx - 30, 175), YELLOW)
    _text(img, f"frame {d.frame.id}", (130, 20))
    if d.faults:
        _text(img, "FAULT", (130, 45), RED, 0.6)
        _text(img, d.faults[0][:22], (10, 20), RED, 0.38)
    elif d.verdict is None:
        _text(img, "shield off", (130, 45), GREY)
    else:
        color = RED if d.verdict.overridden else GREEN
        _text(img, d.verdict.reason, (130, 45), color, 0.55)
        c = d.verdict.min_check_cost
        if np.isfinite(c):
            _text(img, f"cost {max(c, 0.0):.2f}", (130, 70), color)
    if d.policy is not None and d.verdict is not None and d.verdict.overridden:
        _text(img, "policy " + "".join(str(x) for x in d.policy.action), (130, 95), GREY)
    _text(img, "act " + "".join(str(x) for x in d.action), (130, 120))
    _text(img, "(v yaw lon lat)", (130, 132), GREY, 0.33)
    _text(img, f"{d.latency_ms['total']:.1f} ms", (130, 155), GREY)
    return img


def annotate(d: Decision) -> np.ndarray:
    """The annotated row for one decision, RGB uint8."""
    panels = [_rgb_panel(d.frame.rgb)] if d.frame.rgb is not None else []
    panels += [mask_panel(d.perceived.mask), patch_panel(d.perceived.obs), _info_panel(d)]
    sep = np.full((PANEL, 2, 3), 255, np.uint8)
    out = [panels[0]]
    for p in panels[1:]:
        out += [sep, p]
    return np.concatenate(out, axis=1)


class VideoWriterThread:
    """Annotate and encode decisions in a background thread (mp4v, OpenCV)."""

    def __init__(self, path: Path, fps: float, depth: int = 32) -> None:
        self.path, self.fps = path, fps
        self._q: queue.Queue = queue.Queue(maxsize=depth)
        self._writer: cv2.VideoWriter | None = None
        self.error: str | None = None
        self.frames = 0
        self._thread = threading.Thread(target=self._run, name="video-out", daemon=True)
        self._thread.start()

    def put(self, d: Decision) -> None:
        self._q.put(d)

    def _run(self) -> None:
        while True:
            d = self._q.get()
            if d is None:
                break
            if self.error:
                continue
            img = annotate(d)
            h, w = img.shape[:2]
            if self._writer is None:
                self._size = (w + (w % 2), h + (h % 2))
                self._writer = cv2.VideoWriter(str(self.path), cv2.VideoWriter.fourcc(*"mp4v"),
                                               self.fps, self._size)
                if not self._writer.isOpened():
                    self.error = f"cannot open video writer for {self.path}"
                    continue
            if (w, h) != self._size:
                img = cv2.resize(img, self._size)
            self._writer.write(cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
            self.frames += 1
        if self._writer is not None:
            self._writer.release()

    def close(self) -> None:
        self._q.put(None)
        self._thread.join()


class ContactSheet:
    """Keeps at most ``2 * rows`` evenly spaced decisions (halving when full) and annotates the
    chosen ``rows`` only when saving: annotating on offer made the decision thread annotate
    47 rows to keep 8 on a 225-frame run (2 ms each for 720x480 frames at the time)."""

    def __init__(self, rows: int = 8) -> None:
        self.rows = rows
        self.stride = 1
        self._kept: list[tuple[int, Decision]] = []
        self._seen = 0

    def offer(self, d: Decision) -> None:
        if self._seen % self.stride == 0:
            self._kept.append((self._seen, d))
            if len(self._kept) >= 2 * self.rows:
                self.stride *= 2
                self._kept = [(i, r) for i, r in self._kept if i % self.stride == 0]
        self._seen += 1

    def save(self, path: Path) -> bool:
        """Write the sheet; False when there is nothing to show or OpenCV could not write it."""
        if not self._kept:
            return False
        idx = np.linspace(0, len(self._kept) - 1, min(self.rows, len(self._kept))).round()
        chosen = [annotate(self._kept[int(i)][1]) for i in dict.fromkeys(idx)]
        width = max(r.shape[1] for r in chosen)
        padded = [np.pad(r, ((0, 4), (0, width - r.shape[1]), (0, 0)), constant_values=255)
                  for r in chosen]
        ok, png = cv2.imencode(".png", cv2.cvtColor(np.concatenate(padded, axis=0),
                                                  cv2.COLOR_RGB2BGR))
        if not ok:
            return False
        path.write_bytes(png.tobytes())  # by Python: a full disk is an OSError, not a libpng line
        return True

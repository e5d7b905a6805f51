"""Frames -> observation: segment water, threshold, patchify (``cade.contract``).

Two inputs: an RGB frame through the bundle's segmenter, or a ground-truth water mask (any
size; resized by area averaging to the 128x128 contract mask, then thresholded like a
probability).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import cv2
import numpy as np

from cade.contract import MASK_SIZE, patchify, water_mask
from cade.runtime.models import Segmenter

INTERPOLATION = {"area": cv2.INTER_AREA, "linear": cv2.INTER_LINEAR}


@dataclass(frozen=True)
class Perceived:
    prob: np.ndarray
    """Water probability ``(128, 128)`` float32."""
    mask: np.ndarray
    """Water mask ``(128, 128)`` bool."""
    obs: np.ndarray
    """Patchified observation ``(256,)`` float32 in {0, 1}."""
    elapsed_s: float
    fault: str | None = None


class Perception:
    """Segmenter (when given) or ground-truth masks -> :class:`Perceived`."""

    def __init__(self, segmenter: Segmenter | None) -> None:
        self.segmenter = segmenter
        resize = segmenter.spec.resize if segmenter is not None else "area"
        self.interpolation = INTERPOLATION[resize]

    def from_rgb(self, rgb: np.ndarray) -> Perceived:
        if self.segmenter is None:
            raise ValueError("this bundle has no segmenter: use ground-truth masks (--masks)")
        t0 = time.perf_counter()
        small = _resize(rgb, self.interpolation)
        prob = self.segmenter(small)
        return self._finish(prob, t0)

    def from_mask(self, mask: np.ndarray) -> Perceived:
        """``mask``: water where > 0 (bool, 0/1 or 0/255), or a probability in [0, 1]."""
        t0 = time.perf_counter()
        m = np.asarray(mask)
        if m.ndim == 3:
            m = m[..., 0]
        if m.dtype == np.bool_:
            prob = m.astype(np.float32)
        elif np.issubdtype(m.dtype, np.integer):
            prob = (m > 0).astype(np.float32)
        else:
            prob = m.astype(np.float32)
        return self._finish(_resize(prob, cv2.INTER_AREA), t0)

    def _finish(self, prob: np.ndarray, t0: float) -> Perceived:
        if not np.all(np.isfinite(prob)):
            empty = np.zeros((MASK_SIZE, MASK_SIZE), bool)
            return Perceived(np.nan_to_num(prob), empty, patchify(empty),
                             time.perf_counter() - t0, "segmenter output not finite")
        mask = water_mask(prob)
        return Perceived(prob, mask, patchify(mask), time.perf_counter() - t0)


def _resize(img: np.ndarray, interpolation: int) -> np.ndarray:
    if img.shape[:2] == (MASK_SIZE, MASK_SIZE):
        return img
    return cv2.resize(img, (MASK_SIZE, MASK_SIZE), interpolation=interpolation)

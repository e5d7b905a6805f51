"""Frames -> observation: segment water, threshold, patchify (``cade.contract``).

Two inputs: an RGB frame through the bundle's segmenter, or a ground-truth water mask (any
size; resized by area averaging to the 128x128 contract mask, then thresholded like a
probability).

Perception health: before the segmenter runs, :func:`frame_health` looks at the resized RGB
frame's luminance (mean, standard deviation, saturated fraction, and the mean neighbour
difference relative to the deviation, which is ~1.1 for pixel noise and below 0.45 on every
real river photograph we have). A black, overexposed, near-uniform / low-contrast or noise
frame is *degenerate*: no observation is made from it and the decision holds with the fault
``degenerate_frame`` (a blank frame otherwise reads as ~56 % water and flies forward).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import cv2
import numpy as np

from cade.contract import MASK_SIZE, patchify, water_mask
from cade.runtime.models import Segmenter
from cade.runtime.record import Fault, FrameHealthLine

INTERPOLATION = {"area": cv2.INTER_AREA, "linear": cv2.INTER_LINEAR}


@dataclass(frozen=True)
class HealthLimits:
    """When a frame is degenerate (luminance 0-255 of the 128x128 frame). Measured on the 293
    real river photographs and the sample video: mean >= 51, deviation >= 17, saturated
    fraction <= 0.21, roughness <= 0.44; pixel noise has roughness ~1.1."""

    black_mean: float = 20.0
    """Mean luminance below this: black."""
    overexposed_fraction: float = 0.5
    """More than this fraction of saturated pixels (:data:`SATURATED`): overexposed / white."""
    min_contrast: float = 8.0
    """Luminance standard deviation below this: near-uniform or very low contrast."""
    max_roughness: float = 0.8
    """Mean neighbour difference / deviation above this: noise, not a scene."""


SATURATED, WHITE = (250, 250, 250), (255, 255, 255)
"""A pixel with every channel in [250, 255] is saturated."""


@dataclass(frozen=True)
class FrameHealth:
    mean: float
    contrast: float
    """Standard deviation of the luminance."""
    roughness: float
    saturated: float
    """Fraction of pixels with every channel >= 250."""
    degenerate: str | None
    """``black``, ``overexposed``, ``low_contrast``, ``noise`` or None (a usable frame)."""

    def line(self) -> FrameHealthLine:
        return {"mean": round(self.mean, 2), "contrast": round(self.contrast, 2),
                "roughness": round(self.roughness, 3), "saturated": round(self.saturated, 3),
                "degenerate": self.degenerate}


def frame_health(rgb128: np.ndarray, limits: HealthLimits = HealthLimits()) -> FrameHealth:
    """Statistics of a 128x128 uint8 RGB frame and whether it is degenerate
    (:class:`HealthLimits`): mean luminance, saturated fraction, and the contrast (standard
    deviation) and roughness of its most varied colour channel (a blue river between green
    banks can have one luminance; ~0.3 ms)."""
    img = np.asarray(rgb128)
    means, stds = cv2.meanStdDev(img)
    mean, ch = float(means.mean()), int(np.argmax(stds))
    std = float(stds[ch, 0])
    c = np.ascontiguousarray(img[..., ch])
    diff = (cv2.mean(cv2.absdiff(c[:, 1:], c[:, :-1]))[0]
            + cv2.mean(cv2.absdiff(c[1:], c[:-1]))[0]) / 2
    rough = diff / std if std > 1e-6 else 0.0
    saturated = cv2.countNonZero(cv2.inRange(img, SATURATED, WHITE)) / (c.shape[0] * c.shape[1])
    if not np.isfinite(mean) or mean < limits.black_mean:
        reason: str | None = "black"
    elif saturated > limits.overexposed_fraction:
        reason = "overexposed"
    elif std < limits.min_contrast:
        reason = "low_contrast"
    elif rough > limits.max_roughness:
        reason = "noise"
    else:
        reason = None
    return FrameHealth(mean, std, rough, saturated, reason)


@dataclass(frozen=True)
class Perceived:
    prob: np.ndarray
    """Water probability ``(128, 128)`` float32."""
    mask: np.ndarray
    """Water mask ``(128, 128)`` bool."""
    obs: np.ndarray
    """Patchified observation ``(256,)`` float32 in {0, 1}."""
    elapsed_s: float
    fault: Fault | None = None
    health: FrameHealth | None = None
    """RGB frames only."""


class Perception:
    """Segmenter (when given) or ground-truth masks -> :class:`Perceived`."""

    def __init__(self, segmenter: Segmenter | None,
                 limits: HealthLimits | None = HealthLimits()) -> None:
        """``limits``: None turns the health check off."""
        self.segmenter = segmenter
        self.limits = limits
        resize = segmenter.spec.resize if segmenter is not None else "area"
        self.interpolation = INTERPOLATION[resize]

    @property
    def segmenter_precision(self) -> str | None:
        """``int8`` / ``fp32``: which segmenter model runs; None without a segmenter."""
        return None if self.segmenter is None else self.segmenter.precision

    def from_rgb(self, rgb: np.ndarray) -> Perceived:
        if self.segmenter is None:
            raise ValueError("this bundle has no segmenter: use ground-truth masks (--masks)")
        t0 = time.perf_counter()
        small = _resize(rgb, self.interpolation)
        health = None if self.limits is None else frame_health(small, self.limits)
        if health is not None and health.degenerate:
            empty = np.zeros((MASK_SIZE, MASK_SIZE), bool)
            return Perceived(np.zeros((MASK_SIZE, MASK_SIZE), np.float32), empty,
                             patchify(empty), time.perf_counter() - t0,
                             Fault.DEGENERATE_FRAME, health)
        prob = self.segmenter(small)
        return self._finish(prob, t0, health)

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

    def _finish(self, prob: np.ndarray, t0: float,
                health: FrameHealth | None = None) -> Perceived:
        if not np.all(np.isfinite(prob)):
            empty = np.zeros((MASK_SIZE, MASK_SIZE), bool)
            return Perceived(np.nan_to_num(prob), empty, patchify(empty),
                             time.perf_counter() - t0, Fault.SEGMENTER_NOT_FINITE, health)
        mask = water_mask(prob)
        return Perceived(prob, mask, patchify(mask), time.perf_counter() - t0, None, health)


def _resize(img: np.ndarray, interpolation: int) -> np.ndarray:
    if img.shape[:2] == (MASK_SIZE, MASK_SIZE):
        return img
    return cv2.resize(img, (MASK_SIZE, MASK_SIZE), interpolation=interpolation)

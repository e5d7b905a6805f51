"""Frames of ``cade-sim scene-video``: a forward-looking drone flight along a realistic river
(:mod:`cade.sim.river.scene`) written as an mp4, optionally with the exact water-mask video.

The demo scene is a sampled scene made into the typical hard case: a wide brown river between
tree-lined banks with a truss bridge ahead, which the flight passes over. The camera follows
the river's centre line with a gentle sway; the camera look (exposure, white balance, ...) is
drawn once per video, the sensor noise per frame.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterator

import cv2
import numpy as np

from cade.sim.river.scene import Look, Scene, View, render

SAMPLE_SEED = 3
"""Default scene seed of the committed sample video."""
SPEED_M_S = 9.0
"""Flight speed along the river."""
HALF_WIDTH_M = 45.0
"""River half-width of the demo scene."""
BROWN_WATER_RGB = (118, 98, 68)
"""Water colour of the demo scene."""


def demo_scene(seed: int, bridge_at_m: float) -> Scene:
    """A sampled scene made into a wide brown river, tree-lined, with a truss bridge."""
    rng = np.random.default_rng([seed, 77])
    base = Scene.sample(rng)
    while base.bridge is None or base.bridge.truss_height_m <= 0 or base.cloud_cover >= 1:
        base = Scene.sample(rng)
    w = HALF_WIDTH_M
    bridge = dataclasses.replace(base.bridge, x_m=bridge_at_m, half_length_m=3.0 * w,
                                 pier_y_m=(-w / 2, 0.0, w / 2), deck_bottom_m=9.0)
    return dataclasses.replace(
        base, half_width_m=w, meander=((w * 0.8, 2 * math.pi / (w * 25), 0.3),),
        width_wave=(0.1, 2 * math.pi / (w * 12), 0.0), bank_width_m=w * 0.12,
        canopy_threshold=0.5, canopy_bank_boost=0.85, canopy_height_m=18.0, urban=False,
        water_rgb=BROWN_WATER_RGB, reflectivity=0.25, ripple=0.05, haze_m=w * 40,
        bridge=bridge)


def flight_view(scene: Scene, t_s: float, altitude_m: float, pitch_deg: float,
                hfov_deg: float) -> View:
    """Camera at time ``t_s`` of the flight along the centre line (with a small sway)."""
    x = SPEED_M_S * t_s
    sway = 0.15 * scene.half_width_m * math.sin(t_s * 0.4)
    y = float(scene.centre(np.array([x]))[0]) + sway
    return View(x_m=x, y_m=y, altitude_m=altitude_m,
                yaw_rad=scene.heading(x) + 0.08 * math.sin(t_s * 0.3),
                pitch_rad=math.radians(pitch_deg), roll_rad=math.radians(2.0 * math.sin(t_s)),
                hfov_rad=math.radians(hfov_deg))


def flight_frames(seed: int, size: tuple[int, int], frames: int, fps: float,
                  altitude_m: float, pitch_deg: float, hfov_deg: float,
                  render_scale: float = 0.5) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    """RGB ``(H, W, 3)`` uint8 and water mask ``(H, W)`` bool of each frame of the flight,
    rendered at ``render_scale`` of ``size`` and upscaled (bilinear; the mask nearest)."""
    scene = demo_scene(seed, bridge_at_m=SPEED_M_S * frames / fps * 0.8)
    rng = np.random.default_rng([seed, 78])
    look = dataclasses.replace(Look.sample(rng), motion_blur_px=0.0, defocus_px=0.0,
                               jpeg_quality=0, vignetting=0.2, noise_std=3.0)
    width, height = size
    rw, rh = max(16, round(width * render_scale)), max(16, round(height * render_scale))
    for i in range(frames):
        view = flight_view(scene, i / fps, altitude_m, pitch_deg, hfov_deg)
        rgb, mask = render(scene, view, look, rw, rh, rng)
        yield (cv2.resize(rgb, (width, height), interpolation=cv2.INTER_LINEAR),
               cv2.resize(mask.astype(np.uint8), (width, height),
                          interpolation=cv2.INTER_NEAREST) > 0)

"""Realistic, domain-randomised river scenes with exact water masks (segmenter training data
and the sample video).

A scene is an endless river on a ground plane (world x along the river's mean direction,
y to the right, z up): a meandering channel of varying width with sand/mud banks and sand
bars, land of grass and fields, tree canopy (or blocks of buildings) as a height field along
the banks, far hills, a sky with clouds, sun and haze, and optionally a bridge across the
river (deck, piers, and a truss above the deck). Water shows its body colour (brown, green,
grey-blue, dark), reflections of the sky, trees and bridge (ray-traced in the mirror
direction, wobbled by ripples), sun glint, and shadows cast by the canopy.

Every pixel's label comes from one ray cast (nearest of ground, canopy, bridge, hills, sky);
the mask is ``label == water`` of that label image, so it is exact: the appearance effects
after it (exposure, white balance, gamma, vignetting, motion/defocus blur, sensor noise,
JPEG) change colours only, never which pixel is water.

Randomisation is explicit and seeded: :meth:`Scene.sample`, :meth:`View.sample` and
:meth:`Look.sample` draw from one ``numpy.random.Generator``; :func:`render_sample` renders
frame ``i`` of a data set seed from ``default_rng([seed, i])`` and the bridge approaches'
``default_rng([seed, i, BRIDGE_VIEW_STREAM])`` alone (:func:`frame_draws`), so any frame can
be re-rendered by itself (and in any order, in parallel).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import NamedTuple

import cv2
import numpy as np

# --- constants of the randomisation (ranges are uniform unless stated) ------------------------

HALF_WIDTH_RANGE_M = (6.0, 90.0)
"""River half-width (log-uniform)."""
PITCH_RANGE_DEG = (10.0, 45.0)
"""Camera pitch below the horizontal of forward-looking drone views ..."""
LOW_PITCH_RANGE_DEG = (-3.0, 10.0)
"""... and of the near-level views (bank, bridge or low flight) drawn with LOW_VIEW_FRACTION."""
LOW_VIEW_FRACTION = 0.25
HFOV_RANGE_DEG = (60.0, 100.0)
"""Horizontal field of view."""
ROLL_RANGE_DEG = (-8.0, 8.0)
"""Camera roll."""
ALTITUDE_PER_HALF_WIDTH = (0.08, 2.5)
"""Camera altitude over the water as a multiple of the river half-width (log-uniform)."""
OFF_RIVER_FRACTION = 0.12
"""Fraction of views turned far from the river direction (banks, fields, little water)."""
BRIDGE_PROBABILITY = 0.35
TRUSS_PROBABILITY = 0.6
"""Chance that a bridge has a truss above its deck."""
BRIDGE_VIEW_FRACTION = 0.5
"""Fraction of the views of a scene with a bridge that approach it (:func:`bridge_view`):
without them 2.3 % of the frames showed a bridge on more than 5 % of the image, so the
segmenter had hardly seen a deck close up, and called a near deck water (version 4)."""
BRIDGE_VIEW_DISTANCE_M = (3.0, 4.0)
"""An approaching view's distance from the deck's near face: log-uniform from the first
(metres) to the second times the river half-width."""
BRIDGE_VIEW_YAW_STD_DEG = 20.0
"""Spread of an approaching view's heading around the river's direction towards the deck."""
BRIDGE_VIEW_STREAM = 4
"""The approaching views draw from ``default_rng([seed, index, BRIDGE_VIEW_STREAM])``, a
stream of their own, so every other draw of a frame (scene, view, look, noise) is version
3's: a frame that does not approach its bridge is the version-3 frame bit for bit."""
TREE_LINED_PROBABILITY = 0.7
"""Chance that the banks are lined with trees (else scattered trees or buildings)."""
URBAN_PROBABILITY = 0.15
"""Chance that the bank-side height field is blocks of buildings instead of canopy."""
MARCH_STEPS = 16
"""Samples per ray through the canopy layer (geometric spacing between its bounds)."""
NOISE_TILE = 256
"""Side of the periodic noise tiles (cells)."""


def _triple(v: np.ndarray) -> tuple[float, float, float]:
    return float(v[0]), float(v[1]), float(v[2])


def _log_uniform(rng: np.random.Generator, lo: float, hi: float) -> float:
    return float(math.exp(rng.uniform(math.log(lo), math.log(hi))))


def _jitter(rng: np.random.Generator, rgb: tuple[float, float, float], amount: float
            ) -> np.ndarray:
    return np.clip(np.array(rgb, np.float32) * rng.uniform(1 - amount, 1 + amount, 3), 0, 255)


WATER_PALETTE = ((112, 92, 62), (132, 112, 80), (62, 80, 52), (86, 102, 116), (48, 56, 56),
                 (58, 92, 96), (150, 140, 118), (168, 170, 166), (150, 128, 95), (40, 100, 90),
                 (40, 60, 90))
"""Water body colours: brown, light mud, green, grey-blue, dark, teal, silty grey, silver,
light-brown flood water, green-teal, dark blue."""
NO_BANK_FRACTION = 0.35
"""Fraction of scenes whose vegetation reaches the water (no sand/mud strip)."""
BANK_VIEW_FRACTION = 0.2
"""Fraction of views from beside the river (over the bank, looking along or across it)."""
STANDING_VIEW_FRACTION = 0.2
"""Fraction of views of a person on the bank (the commonest view of river photographs): the
camera STANDING_HEIGHT_M up, STANDING_BACK_M back from the water's edge, pitch
STANDING_PITCH_DEG, looking across or along the river, its own bank at the bottom of the
frame."""
STANDING_HEIGHT_M = (1.5, 12.0)
STANDING_BACK_M = (1.0, 15.0)
STANDING_PITCH_DEG = (-3.0, 20.0)
BANK_PALETTE = ((176, 156, 118), (116, 98, 76), (142, 136, 126), (96, 84, 70))
"""Sand, mud, gravel, wet mud."""
GRASS_PALETTE = ((92, 122, 56), (150, 142, 88), (62, 88, 42), (118, 132, 70))
FIELD_PALETTE = ((104, 140, 60), (196, 176, 104), (124, 100, 72), (150, 170, 90),
                 (84, 110, 50))
TREE_PALETTE = ((36, 62, 30), (52, 78, 36), (92, 76, 38), (28, 42, 28), (66, 88, 48))
BUILDING_PALETTE = ((150, 146, 140), (168, 96, 72), (196, 184, 160), (96, 96, 100))
STEEL_PALETTE = ((70, 72, 76), (120, 60, 40), (90, 100, 92), (150, 150, 146))
CONCRETE_PALETTE = ((170, 166, 156), (128, 124, 116), (150, 120, 96))


# label codes of the label image
SKY, GROUND, BANK, WATER, SANDBAR, CANOPY, HILL, BRIDGE = range(8)


# --- noise -------------------------------------------------------------------------------------


def _periodic_noise(rng: np.random.Generator, size: int, scale_cells: float) -> np.ndarray:
    white = rng.standard_normal((size, size))
    f = np.fft.fftfreq(size)
    fx, fy = np.meshgrid(f, f)
    n = np.fft.ifft2(np.fft.fft2(white)
                     * np.exp(-((fx**2 + fy**2) * (scale_cells * np.pi) ** 2))).real
    return ((n - n.min()) / (n.max() - n.min() + 1e-12)).astype(np.float32)


class _Noise:
    """Fixed periodic noise tiles in [0, 1] (one set for all scenes; scenes differ by offset,
    scale and which tile they use), sampled bilinearly with wrap-around."""

    def __init__(self) -> None:
        rng = np.random.default_rng(20170601)
        self.tiles = [_periodic_noise(rng, NOISE_TILE, s) for s in (1.5, 4.0, 12.0, 4.0, 12.0)]
        self.tiles.append(rng.random((NOISE_TILE, NOISE_TILE), dtype=np.float32))  # cell hash

    def sample(self, tile: int, x: np.ndarray, y: np.ndarray, cell_m: float,
               offset: tuple[float, float] = (0.0, 0.0), nearest: bool = False) -> np.ndarray:
        """Noise of tile ``tile`` at world points (any matching shapes), ``cell_m`` per cell."""
        shape = x.shape
        mx = (x.reshape(1, -1) * (1.0 / cell_m) + offset[0]).astype(np.float32)
        my = (y.reshape(1, -1) * (1.0 / cell_m) + offset[1]).astype(np.float32)
        out = np.empty(mx.shape, np.float32)
        step = 30000  # OpenCV maps are limited to 32767 columns
        interp = cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR
        for a in range(0, mx.shape[1], step):
            out[:, a:a + step] = cv2.remap(self.tiles[tile], mx[:, a:a + step], my[:, a:a + step],
                                           interp, borderMode=cv2.BORDER_WRAP)
        return out.reshape(shape)


_NOISE: _Noise | None = None


def _noise() -> _Noise:
    global _NOISE
    if _NOISE is None:
        _NOISE = _Noise()
    return _NOISE


# --- the scene -----------------------------------------------------------------------------------


@dataclass(frozen=True)
class Bridge:
    x_m: float
    """Position along the river of the deck's centre line."""
    deck_width_m: float
    deck_bottom_m: float
    deck_thickness_m: float
    half_length_m: float
    pier_y_m: tuple[float, ...]
    pier_width_m: float
    truss_height_m: float
    """0 for no truss."""
    truss_panel_m: float
    member_m: float
    steel_rgb: tuple[float, float, float]
    concrete_rgb: tuple[float, float, float]


@dataclass(frozen=True)
class Scene:
    """Geometry and materials of one endless river scene (see the module docstring)."""

    half_width_m: float
    meander: tuple[tuple[float, float, float], ...]
    """(amplitude m, wavenumber rad/m, phase) of the centre line's sine terms."""
    width_wave: tuple[float, float, float]
    """(relative amplitude, wavenumber, phase) of the half-width's variation."""
    bank_width_m: float
    sandbar_threshold: float
    canopy_height_m: float
    canopy_threshold: float
    """Canopy where the density noise (plus the bank-side boost) exceeds this."""
    canopy_bank_boost: float
    canopy_cell_m: float
    urban: bool
    field_cell_m: float
    hill_elevation_deg: float
    hill_amplitude_deg: float
    noise_offset: tuple[float, float]
    water_rgb: tuple[float, float, float]
    reflectivity: float
    """Base mirror reflectance of the water (muddy water low, calm clear water high)."""
    ripple: float
    """Ripple strength: wobble of the reflected ray (radians-ish)."""
    bank_rgb: tuple[float, float, float]
    grass_rgb: tuple[float, float, float]
    field_rgb: tuple[tuple[float, float, float], ...]
    tree_rgb: tuple[float, float, float]
    building_rgb: tuple[tuple[float, float, float], ...]
    sky_zenith_rgb: tuple[float, float, float]
    sky_horizon_rgb: tuple[float, float, float]
    cloud_cover: float
    """Fraction of the sky under cloud (1 = overcast)."""
    cloud_rgb: tuple[float, float, float]
    sun_azimuth_rad: float
    sun_elevation_rad: float
    haze_m: float
    """Distance over which the view fades 63 % towards the horizon colour."""
    bridge: Bridge | None

    @staticmethod
    def sample(rng: np.random.Generator) -> Scene:
        w = _log_uniform(rng, *HALF_WIDTH_RANGE_M)
        meander = tuple(
            (float(rng.uniform(0.0, 1.5) * w / (k + 1)), float(2 * math.pi / (w * rng.uniform(8, 30)
                                                                     * (k + 1))),
             float(rng.uniform(0, 2 * math.pi)))
            for k in range(3))
        overcast = rng.random() < 0.3
        zen = _jitter(rng, (70, 118, 196), 0.15)
        hor = _jitter(rng, (196, 208, 220), 0.08)
        if overcast:
            grey = rng.uniform(150, 215)
            zen = hor = np.array([grey, grey + rng.uniform(0, 8), grey + rng.uniform(0, 15)])
        water = np.array(WATER_PALETTE[rng.integers(len(WATER_PALETTE))], np.float32)
        water2 = np.array(WATER_PALETTE[rng.integers(len(WATER_PALETTE))], np.float32)
        water = _jitter(rng, tuple(water + rng.uniform(0, 0.5) * (water2 - water)), 0.12)
        tree_lined = rng.random() < TREE_LINED_PROBABILITY
        bridge = _sample_bridge(rng, w) if rng.random() < BRIDGE_PROBABILITY else None
        pick = lambda pal: tuple(_jitter(rng, pal[rng.integers(len(pal))], 0.12))  # noqa: E731
        return Scene(
            half_width_m=w,
            meander=meander,
            width_wave=(float(rng.uniform(0, 0.35)), float(2 * math.pi / (w * rng.uniform(5, 20))),
                        float(rng.uniform(0, 2 * math.pi))),
            bank_width_m=0.0 if rng.random() < NO_BANK_FRACTION else float(
                w * rng.uniform(0.0, 0.35)),
            sandbar_threshold=float(rng.uniform(0.62, 1.0)),
            canopy_height_m=float(rng.uniform(6.0, 25.0) * (0.6 + 0.4 * min(w / 30, 2.0))),
            canopy_threshold=float(rng.uniform(0.45, 0.75) if tree_lined
                                   else rng.uniform(0.6, 1.1)),
            canopy_bank_boost=float(rng.uniform(0.4, 0.9) if tree_lined else rng.uniform(0, 0.2)),
            canopy_cell_m=float(rng.uniform(3.0, 8.0)),
            urban=bool(rng.random() < URBAN_PROBABILITY),
            field_cell_m=float(rng.uniform(8.0, 40.0)),
            hill_elevation_deg=float(rng.uniform(-0.5, 3.0)),
            hill_amplitude_deg=float(rng.uniform(0.0, 3.0)),
            noise_offset=(float(rng.uniform(0, NOISE_TILE)), float(rng.uniform(0, NOISE_TILE))),
            water_rgb=tuple(water),
            reflectivity=float(rng.uniform(0.05, 0.6) if rng.random() < 0.75
                               else rng.uniform(0.6, 0.9)),
            ripple=float(rng.uniform(0.0, 0.12)),
            bank_rgb=pick(BANK_PALETTE),
            grass_rgb=pick(GRASS_PALETTE),
            field_rgb=tuple(pick(FIELD_PALETTE) for _ in range(4)),
            tree_rgb=pick(TREE_PALETTE),
            building_rgb=tuple(pick(BUILDING_PALETTE) for _ in range(3)),
            sky_zenith_rgb=tuple(zen),
            sky_horizon_rgb=tuple(hor),
            cloud_cover=float(1.0 if overcast else rng.uniform(0.0, 0.7)),
            cloud_rgb=tuple(_jitter(rng, (235, 235, 238) if not overcast else (200, 200, 205),
                                    0.08)),
            sun_azimuth_rad=float(rng.uniform(-math.pi, math.pi)),
            sun_elevation_rad=float(math.radians(rng.uniform(15, 65))),
            haze_m=float(w * rng.uniform(10.0, 80.0)),
            bridge=bridge,
        )

    # geometry of the ground plane

    def centre(self, x: np.ndarray) -> np.ndarray:
        c = np.zeros_like(x)
        for a, k, p in self.meander:
            c += a * np.sin(k * x + p)
        return c

    def heading(self, x: float) -> float:
        """Direction of the river (radians from +x) at ``x``."""
        slope = sum(a * k * math.cos(k * x + p) for a, k, p in self.meander)
        return math.atan(slope)

    def half_width(self, x: np.ndarray) -> np.ndarray:
        a, k, p = self.width_wave
        return self.half_width_m * (1.0 + a * np.sin(k * x + p))

    def ground(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Label (GROUND, BANK, WATER, SANDBAR) and distance beyond the bank edge of points."""
        nz = _noise()
        d = np.abs(y - self.centre(x))
        hw = self.half_width(x)
        wobble = nz.sample(2, x, y, self.half_width_m * 0.08, self.noise_offset) - 0.5
        edge = hw * (1.0 + 0.12 * wobble)
        bank = self.bank_width_m * (0.3 + 1.4 * nz.sample(1, x, y, self.half_width_m * 0.3,
                                                          self.noise_offset))
        label = np.full(x.shape, GROUND, np.uint8)
        label[d < edge + bank] = BANK
        water = d < edge
        bar = (nz.sample(4, x, y, self.half_width_m * 0.1, self.noise_offset)
               > self.sandbar_threshold) & (d > 0.35 * edge)
        label[water] = WATER
        label[water & bar] = SANDBAR
        return label, d - edge - bank

    def beyond_bank(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Distance of points beyond the outer edge of the bank (the same edge as
        :meth:`ground`, without its sand bars)."""
        nz = _noise()
        d = np.abs(y - self.centre(x))
        wobble = nz.sample(2, x, y, self.half_width_m * 0.08, self.noise_offset) - 0.5
        bank = self.bank_width_m * (0.3 + 1.4 * nz.sample(1, x, y, self.half_width_m * 0.3,
                                                          self.noise_offset))
        return d - self.half_width(x) * (1.0 + 0.12 * wobble) - bank

    def canopy(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Height of the canopy (or buildings) over points (0 where none)."""
        nz = _noise()
        beyond = self.beyond_bank(x, y)
        off = self.noise_offset
        if self.urban:
            block = nz.sample(5, x, y, 12.0, off, nearest=True)
            dense = nz.sample(3, x, y, 40.0, off) + self.canopy_bank_boost * np.exp(
                -np.maximum(beyond, 0) / (self.half_width_m * 2))
            h = self.canopy_height_m * (0.5 + block) * (dense > self.canopy_threshold)
            return np.where(beyond > 3.0, h, 0.0).astype(np.float32)
        dense = nz.sample(3, x, y, self.canopy_cell_m * 8, off) + self.canopy_bank_boost * np.exp(
            -np.maximum(beyond, 0) / (self.half_width_m * 0.6))
        crown = nz.sample(0, x, y, self.canopy_cell_m, off)
        h = self.canopy_height_m * (0.6 + 0.4 * crown) * np.clip(
            (dense - self.canopy_threshold) * 5.0, 0.0, 1.0) ** 0.5
        return np.where(beyond > 0.5, h, 0.0).astype(np.float32)


def _sample_bridge(rng: np.random.Generator, w: float) -> Bridge:
    n_piers = int(rng.integers(0, 4))
    piers = tuple(float(y) for y in np.linspace(-w, w, n_piers + 2)[1:-1])
    truss = rng.random() < TRUSS_PROBABILITY
    return Bridge(
        x_m=float(w * rng.uniform(1.0, 12.0)),
        deck_width_m=float(rng.uniform(5.0, 14.0)),
        deck_bottom_m=float(rng.uniform(4.0, 14.0) * (0.7 + 0.3 * min(w / 30, 2))),
        deck_thickness_m=float(rng.uniform(0.8, 2.5)),
        half_length_m=float(w * rng.uniform(1.6, 4.0)),
        pier_y_m=piers,
        pier_width_m=float(rng.uniform(1.5, 4.0)),
        truss_height_m=float(rng.uniform(5.0, 12.0)) if truss else 0.0,
        truss_panel_m=float(rng.uniform(4.0, 10.0)),
        member_m=float(rng.uniform(0.35, 0.9)),
        steel_rgb=tuple(_jitter(rng, STEEL_PALETTE[rng.integers(len(STEEL_PALETTE))], 0.12)),
        concrete_rgb=tuple(_jitter(rng, CONCRETE_PALETTE[rng.integers(len(CONCRETE_PALETTE))],
                                   0.1)),
    )


def towards_river(rng: np.random.Generator, side: float, lo_deg: float, hi_deg: float
                  ) -> float:
    """Yaw, relative to the river's heading, of a camera beside the river on ``side`` (+1:
    the +y side) that looks towards the water: ``lo_deg``-``hi_deg`` off the river's
    direction, downstream or (half the time) upstream."""
    off = math.radians(rng.uniform(lo_deg, hi_deg))
    if rng.random() < 0.5:
        off = math.pi - off
    return -side * off


@dataclass(frozen=True)
class View:
    """Camera pose and intrinsics: position over the scene, yaw, pitch, roll, field of view."""

    x_m: float
    y_m: float
    altitude_m: float
    yaw_rad: float
    pitch_rad: float
    """Below the horizontal (positive looks down)."""
    roll_rad: float
    hfov_rad: float

    @staticmethod
    def sample(rng: np.random.Generator, scene: Scene) -> View:
        w = scene.half_width_m
        x = float(rng.uniform(-w, w))
        rel_yaw = rng.normal(0.0, math.radians(15.0))
        if rng.random() < OFF_RIVER_FRACTION:
            rel_yaw = rng.uniform(math.radians(40.0), math.pi) * rng.choice([-1.0, 1.0])
        if rng.random() < 0.5:
            rel_yaw += math.pi  # upstream and downstream look alike; both directions
        low = rng.random() < LOW_VIEW_FRACTION
        pitch = rng.uniform(*(LOW_PITCH_RANGE_DEG if low else PITCH_RANGE_DEG))
        alt = max(w * _log_uniform(rng, ALTITUDE_PER_HALF_WIDTH[0],
                                   ALTITUDE_PER_HALF_WIDTH[1] * (0.3 if low else 1.0)), 1.2)
        centre = float(scene.centre(np.array([x]))[0])
        y = centre + w * rng.uniform(-1.1, 1.1)
        if rng.random() < BANK_VIEW_FRACTION:  # from beside the river, turned towards it
            side = float(rng.choice([-1.0, 1.0]))
            y = centre + side * w * rng.uniform(1.0, 2.0)
            rel_yaw = towards_river(rng, side, 0.0, 70.0)
        elif rng.random() < STANDING_VIEW_FRACTION / (1 - BANK_VIEW_FRACTION):
            side = float(rng.choice([-1.0, 1.0]))
            edge = float(scene.half_width(np.array([x]))[0]) + scene.bank_width_m * 0.5
            for back in (rng.uniform(*STANDING_BACK_M), 3.0, 1.0, 0.0):  # out of the trees
                y = centre + side * (edge + back)
                if scene.canopy(np.array([x]), np.array([y]))[0] <= 0.0:
                    break
            alt = float(rng.uniform(*STANDING_HEIGHT_M))
            pitch = rng.uniform(*STANDING_PITCH_DEG)
            rel_yaw = towards_river(rng, side, 10.0, 90.0)
        y = _out_of_trees(scene, x, float(y), alt, centre)
        return View(
            x_m=x,
            y_m=float(y),
            altitude_m=float(alt),
            yaw_rad=float(scene.heading(x) + rel_yaw),
            pitch_rad=float(math.radians(pitch)),
            roll_rad=float(math.radians(rng.uniform(*ROLL_RANGE_DEG))),
            hfov_rad=float(math.radians(rng.uniform(*HFOV_RANGE_DEG))),
        )

    def rays(self, width: int, height: int, aspect: float | None = None) -> np.ndarray:
        """Unit ray directions ``(height*width, 3)`` in world (x, y, z up), row-major.

        ``aspect`` (width / height of the field of view) defaults to the image's (square
        pixels); a 128x128 render with ``aspect=1.5`` is the squashed 3:2 frame the runtime
        feeds its segmenter."""
        cp, sp = math.cos(self.pitch_rad), math.sin(self.pitch_rad)
        cy, sy = math.cos(self.yaw_rad), math.sin(self.yaw_rad)
        fwd = np.array([cp * cy, cp * sy, -sp])
        right0 = np.array([-sy, cy, 0.0])
        up0 = np.array([sp * cy, sp * sy, cp])
        cr, sr = math.cos(self.roll_rad), math.sin(self.roll_rad)
        right = cr * right0 + sr * up0
        up = -sr * right0 + cr * up0
        tx = math.tan(self.hfov_rad / 2)
        ty = tx / (aspect or width / height)
        u = ((np.arange(width) + 0.5) / width * 2 - 1) * tx
        v = ((np.arange(height) + 0.5) / height * 2 - 1) * ty
        uu, vv = np.meshgrid(u, v)
        d = fwd + uu.reshape(-1, 1) * right - vv.reshape(-1, 1) * up
        return (d / np.linalg.norm(d, axis=1, keepdims=True)).astype(np.float32)


def _out_of_trees(scene: Scene, x: float, y: float, alt: float, centre: float) -> float:
    """``y`` of a camera at ``(x, y)``, ``alt`` metres up, moved towards the centre line
    ``centre`` when it would be inside a tree (canopy within 1 m below it): to 0.8 of its
    offset (over the water's edge), else onto the centre line."""
    for shrink in (0.8, 0.0):
        if scene.canopy(np.array([x]), np.array([y]))[0] <= alt - 1.0:
            break
        y = centre + shrink * (y - centre)
    return y


def bridge_view(rng: np.random.Generator, scene: Scene, view: View) -> View:
    """``view`` moved along the river to approach the scene's bridge: its deck's near face
    :data:`BRIDGE_VIEW_DISTANCE_M` ahead, from upstream or downstream alike, heading towards
    it along the river (spread :data:`BRIDGE_VIEW_YAW_STD_DEG`). The view keeps its altitude,
    pitch, roll, field of view and its offset from the centre line (over the water, the bank
    or a person's spot beside it), so decks are seen from above, level and below; like
    :meth:`View.sample` it is moved out of the trees (:func:`_out_of_trees`)."""
    b = scene.bridge
    if b is None:
        raise ValueError("the scene has no bridge to approach")
    lo, hi = BRIDGE_VIEW_DISTANCE_M
    ahead = b.deck_width_m / 2 + _log_uniform(rng, lo, max(hi * scene.half_width_m, lo))
    upstream = rng.random() < 0.5
    x = b.x_m - ahead if upstream else b.x_m + ahead
    offset = view.y_m - float(scene.centre(np.array([view.x_m]))[0])
    centre = float(scene.centre(np.array([x]))[0])
    y = _out_of_trees(scene, x, centre + offset, view.altitude_m, centre)
    yaw = scene.heading(x) + (0.0 if upstream else math.pi) + rng.normal(
        0.0, math.radians(BRIDGE_VIEW_YAW_STD_DEG))
    return replace(view, x_m=float(x), y_m=float(y), yaw_rad=float(yaw))


@dataclass(frozen=True)
class Look:
    """Camera appearance: exposure, white balance, gamma, vignetting, blur, noise, JPEG."""

    exposure: float
    white_balance: tuple[float, float, float]
    gamma: float
    contrast: float
    saturation: float
    vignetting: float
    motion_blur_px: float
    motion_blur_angle_rad: float
    defocus_px: float
    noise_std: float
    jpeg_quality: int
    """0 for no JPEG compression."""

    @staticmethod
    def sample(rng: np.random.Generator) -> Look:
        return Look(
            exposure=_log_uniform(rng, 0.75, 1.6),
            white_balance=_triple(rng.uniform(0.85, 1.15, 3)),
            gamma=float(rng.uniform(0.7, 1.2)),
            contrast=float(rng.uniform(0.7, 1.3)),
            saturation=float(rng.uniform(0.5, 1.4)),
            vignetting=float(rng.uniform(0.0, 0.45)),
            motion_blur_px=float(rng.uniform(0.0, 4.0) if rng.random() < 0.3 else 0.0),
            motion_blur_angle_rad=float(rng.uniform(0, math.pi)),
            defocus_px=float(rng.uniform(0.3, 1.5) if rng.random() < 0.3 else 0.0),
            noise_std=float(rng.uniform(0.0, 8.0)),
            jpeg_quality=int(rng.integers(20, 90)) if rng.random() < 0.6 else 0,
        )

    @staticmethod
    def plain() -> Look:
        """No effect at all (the identity)."""
        return Look(1.0, (1.0, 1.0, 1.0), 1.0, 1.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0)


# --- ray casting ---------------------------------------------------------------------------------


def _march_canopy(scene: Scene, origin: np.ndarray, d: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray]:
    """First canopy hit of rays ``origin + t d`` (``origin (N,3)`` or (3,), ``d (N,3)``)
    within the layer below the tallest canopy: (t, inf where none; canopy height there)."""
    n = d.shape[0]
    o = np.broadcast_to(origin, (n, 3))
    h_max = scene.canopy_height_m * 1.6 if scene.urban else scene.canopy_height_m
    dz = d[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        t_top = (h_max - o[:, 2]) / dz  # where the ray crosses the layer's top
        t_ground = -o[:, 2] / dz
    down = dz < -1e-6
    t0 = np.where(o[:, 2] > h_max, np.where(down, t_top, np.inf), 0.0)
    t1 = np.where(down, t_ground, np.where(dz > 1e-6, t_top, 60.0 * scene.half_width_m))
    t1 = np.minimum(t1, 60.0 * scene.half_width_m)
    t_hit = np.full(n, np.inf, np.float32)
    h_hit = np.zeros(n, np.float32)
    live = np.flatnonzero(t0 < t1)
    if not live.size:
        return t_hit, h_hit
    a, b = np.maximum(t0[live], 0.05), t1[live]
    frac = (np.geomspace(1.0, 40.0, MARCH_STEPS) - 1.0) / 39.0
    ts = a[None] + frac[:, None] * (b - a)[None]  # (steps, live)
    px = o[live, 0][None] + ts * d[live, 0][None]
    py = o[live, 1][None] + ts * d[live, 1][None]
    pz = o[live, 2][None] + ts * d[live, 2][None]
    hh = scene.canopy(px, py)
    inside = (pz < hh) & (hh > 0)
    first = np.argmax(inside, axis=0)
    hit = inside[first, np.arange(live.size)]
    idx = live[hit]
    t_hit[idx] = ts[first[hit], np.flatnonzero(hit)]
    h_hit[idx] = hh[first[hit], np.flatnonzero(hit)]
    return t_hit, h_hit


def _box_hit(o: np.ndarray, d: np.ndarray, lo: tuple[float, float, float],
             hi: tuple[float, float, float]) -> np.ndarray:
    """Slab test: entry distance of rays into an axis-aligned box (inf where missed)."""
    t0 = np.zeros(d.shape[0], np.float32)
    t1 = np.full(d.shape[0], np.inf, np.float32)
    with np.errstate(divide="ignore", invalid="ignore"):
        for k in range(3):
            inv = 1.0 / d[:, k]
            ta, tb = (lo[k] - o[..., k]) * inv, (hi[k] - o[..., k]) * inv
            t0 = np.maximum(t0, np.fmin(ta, tb))
            t1 = np.minimum(t1, np.fmax(ta, tb))
    return np.where((t1 >= t0) & (t1 > 0), t0, np.inf).astype(np.float32)


def _bridge_hit(scene: Scene, o: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Nearest bridge hit (t, inf where none) and whether it is steel (truss) or concrete."""
    b = scene.bridge
    n = d.shape[0]
    if b is None:
        return np.full(n, np.inf, np.float32), np.zeros(n, bool)
    c = float(scene.centre(np.array([b.x_m]))[0])
    hx = b.deck_width_m / 2
    top = b.deck_bottom_m + b.deck_thickness_m
    t = _box_hit(o, d, (b.x_m - hx, c - b.half_length_m, b.deck_bottom_m),
                 (b.x_m + hx, c + b.half_length_m, top))
    for py in b.pier_y_m:
        pw = b.pier_width_m / 2
        t = np.minimum(t, _box_hit(o, d, (b.x_m - hx * 0.8, c + py - pw, -1.0),
                                   (b.x_m + hx * 0.8, c + py + pw, b.deck_bottom_m)))
    steel = np.zeros(n, bool)
    if b.truss_height_m > 0:
        span = 2 * scene.half_width_m * 1.1
        for xp in (b.x_m - hx, b.x_m + hx):
            with np.errstate(divide="ignore", invalid="ignore"):
                tp = (xp - o[..., 0]) / d[:, 0]
            py = o[..., 1] + tp * d[:, 1] - c + span / 2
            pz = o[..., 2] + tp * d[:, 2] - top
            m = b.member_m
            inside = (tp > 0) & (py >= 0) & (py <= span) & (pz >= 0) & (pz <= b.truss_height_m)
            u = np.mod(py, b.truss_panel_m)
            diag = np.abs(u - pz / b.truss_height_m * b.truss_panel_m) < m
            member = (pz > b.truss_height_m - m) | (u < m) | diag | (pz < m)
            hit = inside & member & (tp < t)
            t = np.where(hit, tp, t).astype(np.float32)
            steel |= hit
        steel &= np.isfinite(t)
    return t, steel


def _sky_rgb(scene: Scene, d: np.ndarray) -> np.ndarray:
    """Sky colour of directions ``d (N,3)``: gradient, sun glow, clouds."""
    elev = np.clip(d[:, 2], -1.0, 1.0)
    a = (np.clip(elev, 0.0, 1.0) ** 0.5)[:, None]
    rgb = (1 - a) * np.array(scene.sky_horizon_rgb, np.float32) + a * np.array(
        scene.sky_zenith_rgb, np.float32)
    sun = _sun(scene)
    glow = np.clip(d @ sun, 0.0, 1.0) ** 40
    rgb = rgb + glow[:, None] * (255.0 - rgb) * 0.7
    if scene.cloud_cover > 0:
        with np.errstate(divide="ignore", invalid="ignore"):
            k = 1000.0 / np.maximum(elev, 0.02)
        cx, cy = d[:, 0] * k, d[:, 1] * k
        nz = _noise()
        cloud = 0.65 * nz.sample(3, cx, cy, 60.0, scene.noise_offset) + 0.35 * nz.sample(
            0, cx, cy, 20.0, scene.noise_offset)
        cover = np.clip((cloud - (1.0 - scene.cloud_cover)) * 4.0, 0.0, 1.0)
        if scene.cloud_cover >= 1.0:
            cover = 0.5 + 0.5 * cloud
        shade = (0.75 + 0.25 * nz.sample(1, cx, cy, 40.0))[:, None]
        rgb = rgb + cover[:, None] * (np.array(scene.cloud_rgb, np.float32) * shade - rgb)
    return rgb.astype(np.float32)


def _sun(scene: Scene) -> np.ndarray:
    ce = math.cos(scene.sun_elevation_rad)
    return np.array([ce * math.cos(scene.sun_azimuth_rad), ce * math.sin(scene.sun_azimuth_rad),
                     math.sin(scene.sun_elevation_rad)], np.float32)


def _cast(scene: Scene, o: np.ndarray, d: np.ndarray
          ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Nearest hit of rays: (label, t, hit points (N,3), canopy height at canopy hits)."""
    n = d.shape[0]
    oo = np.broadcast_to(o, (n, 3))
    with np.errstate(divide="ignore", invalid="ignore"):
        t_g = np.where(d[:, 2] < -1e-6, -oo[:, 2] / d[:, 2], np.inf).astype(np.float32)
    t_c, h_c = _march_canopy(scene, o, d)
    t_b, steel = _bridge_hit(scene, o, d)
    t = np.minimum(np.minimum(t_g, t_c), t_b)
    p = oo + np.where(np.isfinite(t), t, 0.0)[:, None] * d
    label = np.full(n, SKY, np.uint8)
    g = np.isfinite(t_g) & (t_g <= t)
    if g.any():
        label[g] = scene.ground(p[g, 0], p[g, 1])[0]
    label[np.isfinite(t_c) & (t_c <= t)] = CANOPY
    label[np.isfinite(t_b) & (t_b <= t)] = BRIDGE
    # far hills: a silhouette over the horizon where nothing nearer was hit
    az = np.arctan2(d[:, 1], d[:, 0])
    ridge = math.radians(scene.hill_elevation_deg) + math.radians(scene.hill_amplitude_deg) * (
        _noise().sample(2, np.cos(az) * 40, np.sin(az) * 40, 1.0, scene.noise_offset) - 0.3)
    label[(label == SKY) & (np.arcsin(np.clip(d[:, 2], -1, 1)) < ridge)] = HILL
    return label, t, p, np.where(label == BRIDGE, steel.astype(np.float32), h_c)


def _detail(nz: _Noise, tile: int, x: np.ndarray, y: np.ndarray, cell_m: float,
            offset: tuple[float, float], footprint: np.ndarray) -> np.ndarray:
    """Texture detail in [0, 1] that fades to its mean 0.5 where a pixel covers many cells
    (a cheap mip-map: no shimmering speckle in the distance)."""
    a = np.clip(2.0 * cell_m / np.maximum(footprint, 1e-6), 0.0, 1.0)
    return 0.5 + a * (nz.sample(tile, x, y, cell_m, offset) - 0.5)


def _surface_rgb(scene: Scene, label: np.ndarray, p: np.ndarray, extra: np.ndarray,
                 d: np.ndarray, footprint: np.ndarray) -> np.ndarray:
    """Colour of the hit surfaces (not water's reflection; sky where nothing was hit);
    ``footprint``: the size (m) of each pixel on its surface."""
    nz = _noise()
    n = label.shape[0]
    rgb = np.zeros((n, 3), np.float32)
    x, y = p[:, 0], p[:, 1]
    off = scene.noise_offset
    fine = _detail(nz, 0, x, y, 0.6, off, footprint)
    sky = label == SKY
    if sky.any():
        rgb[sky] = _sky_rgb(scene, d[sky])
    ground = label == GROUND
    if ground.any():
        gx, gy = x[ground], y[ground]
        field = (nz.sample(5, gx, gy, scene.field_cell_m, scene.noise_offset, nearest=True)
                 * 5).astype(int)
        pal = np.array((scene.grass_rgb, *scene.field_rgb, scene.grass_rgb), np.float32)
        mip = np.clip(scene.field_cell_m / np.maximum(footprint[ground], 1e-6) - 1.0, 0.0,
                      1.0)[:, None]
        patch = pal.mean(axis=0) + mip * (pal[np.minimum(field, 5)] - pal.mean(axis=0))
        rgb[ground] = patch * (0.75 + 0.5 * _detail(
            nz, 1, gx, gy, 2.0, off, footprint[ground]))[:, None]
    for code, colour in ((BANK, scene.bank_rgb), (SANDBAR, scene.bank_rgb)):
        m = label == code
        if m.any():
            rgb[m] = np.array(colour, np.float32) * (0.75 + 0.5 * _detail(
                nz, 1, x[m], y[m], 1.5, off, footprint[m]))[:, None]
    canopy = label == CANOPY
    if canopy.any():
        rel = np.clip(p[canopy, 2] / np.maximum(extra[canopy], 1e-3), 0.0, 1.0)
        if scene.urban:
            pick = (nz.sample(5, x[canopy], y[canopy], 12.0, scene.noise_offset, nearest=True)
                    * 3).astype(int)
            base = np.array(scene.building_rgb, np.float32)[np.minimum(pick, 2)]
            rgb[canopy] = base * (0.6 + 0.4 * rel)[:, None]
        else:
            crown = _detail(nz, 0, x[canopy], y[canopy], scene.canopy_cell_m, off,
                            footprint[canopy])
            tex = (0.5 + 0.9 * crown * (0.35 + 0.65 * rel)) * (0.8 + 0.4 * fine[canopy])
            rgb[canopy] = (np.array(scene.tree_rgb, np.float32) * tex[:, None]
                           * _crown_light(scene, x[canopy], y[canopy])[:, None])
    hill = label == HILL
    if hill.any():
        rgb[hill] = np.array(scene.tree_rgb, np.float32) * 1.2
    bridge = label == BRIDGE
    if bridge.any():
        b = scene.bridge
        assert b is not None
        steel = extra[bridge] > 0.5
        rgb[bridge] = np.where(steel[:, None], np.array(b.steel_rgb, np.float32),
                               np.array(b.concrete_rgb, np.float32)) * (
            0.8 + 0.3 * fine[bridge])[:, None]
        under = (p[bridge, 2] < b.deck_bottom_m + 0.05) & ~steel
        rgb[np.flatnonzero(bridge)[under]] *= 0.55
    return rgb


def _crown_light(scene: Scene, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Sun light on the crowns: brighter where the crown noise rises towards the sun (the
    sun-facing side of each crown), darker on the far side; cheap (two noise samples)."""
    sun = _sun(scene)
    d = scene.canopy_cell_m * 0.7
    nz = _noise()
    here = nz.sample(0, x, y, scene.canopy_cell_m, scene.noise_offset)
    back = nz.sample(0, x - sun[0] * d, y - sun[1] * d, scene.canopy_cell_m, scene.noise_offset)
    return np.clip(0.9 + 3.0 * (here - back), 0.6, 1.3).astype(np.float32)


def _shadow(scene: Scene, p: np.ndarray) -> np.ndarray:
    """1 where a ground point is lit, down to 0.45 in the canopy's shadow (4 samples to the sun)."""
    sun = _sun(scene)
    horiz = sun[:2] / max(float(np.linalg.norm(sun[:2])), 1e-6)
    tan_e = math.tan(scene.sun_elevation_rad)
    lit = np.ones(p.shape[0], np.float32)
    for s in np.array([0.15, 0.35, 0.6, 1.0]) * scene.canopy_height_m / tan_e:
        h = scene.canopy(p[:, 0] + horiz[0] * s, p[:, 1] + horiz[1] * s)
        lit = np.minimum(lit, np.where(h > s * tan_e, 0.45, 1.0))
    return lit


def render_labels(scene: Scene, view: View, width: int, height: int,
                  aspect: float | None = None
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Label image (flat), distances, hit points, per-hit extra, ray directions."""
    d = view.rays(width, height, aspect)
    o = np.array([view.x_m, view.y_m, view.altitude_m], np.float32)
    label, t, p, extra = _cast(scene, o, d)
    return label, t, p, extra, d


def render(scene: Scene, view: View, look: Look, width: int, height: int,
           rng: np.random.Generator, aspect: float | None = None
           ) -> tuple[np.ndarray, np.ndarray]:
    """RGB ``(height, width, 3)`` uint8 and the exact water mask ``(height, width)`` bool
    (``aspect``: see :meth:`View.rays`)."""
    label, t, p, extra, d = render_labels(scene, view, width, height, aspect)
    pixel = 2.0 * math.tan(view.hfov_rad / 2) / width  # angular size of a pixel
    footprint = np.minimum(t, 1e6) * pixel / np.maximum(np.abs(d[:, 2]), 0.05)
    rgb = _surface_rgb(scene, label, p, extra, d, footprint)
    hitting = (label != SKY) & (label != HILL)
    rgb[label <= SANDBAR] *= _shadow(scene, p[label <= SANDBAR])[:, None]  # ground classes
    water = label == WATER
    if water.any():
        rgb[water] = _water_rgb(scene, p[water], d[water], rgb[water], footprint[water])
    # aerial perspective
    dist = np.where(hitting, np.minimum(t, 1e6), 0.0)
    haze = 1.0 - np.exp(-dist / scene.haze_m)
    haze[label == HILL] = 0.55
    hor = np.array(scene.sky_horizon_rgb, np.float32)
    rgb += haze[:, None].astype(np.float32) * (hor - rgb)
    img = rgb.reshape(height, width, 3)
    img = apply_look(img, look, rng)
    return img, water.reshape(height, width)


def _water_rgb(scene: Scene, p: np.ndarray, d: np.ndarray, shadowed_body: np.ndarray,
               footprint: np.ndarray) -> np.ndarray:
    """Water: body colour (with the canopy's shadow) mixed with the reflection, plus glint."""
    nz = _noise()
    n = p.shape[0]
    ripple = scene.ripple
    cell = max(scene.half_width_m * 0.01, 0.15)
    r = d.copy()
    r[:, 2] = -r[:, 2]
    r[:, 0] += ripple * (_detail(nz, 0, p[:, 0], p[:, 1] * 3, cell, scene.noise_offset,
                                 footprint) - 0.5)
    r[:, 1] += ripple * (_detail(nz, 1, p[:, 0], p[:, 1] * 3, cell, scene.noise_offset,
                                 footprint) - 0.5)
    r[:, 2] = np.maximum(r[:, 2], 0.01)
    r /= np.linalg.norm(r, axis=1, keepdims=True)
    o = p.copy()
    o[:, 2] = 0.01
    label, t, q, extra = _cast(scene, o, r)
    refl = _surface_rgb(scene, label, q, extra, r, footprint + np.minimum(t, 1e6) * 0.01)
    refl[label == CANOPY] *= 0.8
    cos_i = np.clip(r[:, 2], 0.0, 1.0)
    fresnel = 0.02 + 0.98 * (1.0 - cos_i) ** 5
    k = np.clip(scene.reflectivity + (1 - scene.reflectivity) * fresnel, 0.0, 0.95)
    body = shadowed_body * (0.85 + 0.3 * _detail(nz, 2, p[:, 0], p[:, 1], cell * 4,
                                                 scene.noise_offset, footprint))[:, None]
    out = body + k[:, None] * (refl - body)
    glint = np.clip(r @ _sun(scene), 0.0, 1.0) ** 60 * (label == SKY)
    out += (glint * 220.0 * (0.3 + ripple * 5))[:, None]
    assert out.shape == (n, 3)
    return out


def apply_look(img: np.ndarray, look: Look, rng: np.random.Generator) -> np.ndarray:
    """Camera effects on a float RGB image (0-255): exposure, white balance, contrast,
    saturation, gamma, vignetting, motion blur, defocus, sensor noise, JPEG -> uint8."""
    h, w, _ = img.shape
    x = img * (look.exposure * np.array(look.white_balance, np.float32))
    x = np.clip(x / 255.0, 0.0, 1.0)
    mean = x.mean()
    x = (x - mean) * look.contrast + mean
    grey = x.mean(axis=2, keepdims=True)
    x = np.clip((x - grey) * look.saturation + grey, 0.0, 1.0) ** look.gamma
    if look.vignetting > 0:
        yy, xx = np.mgrid[-1:1:complex(0, h), -1:1:complex(0, w)]
        x = x * (1.0 - look.vignetting * ((xx**2 + yy**2) / 2.0))[..., None].astype(np.float32)
    if look.motion_blur_px > 0.5:
        k = int(math.ceil(look.motion_blur_px)) * 2 + 1
        kern = np.zeros((k, k), np.float32)
        c = k // 2
        dx, dy = math.cos(look.motion_blur_angle_rad), math.sin(look.motion_blur_angle_rad)
        for s in np.linspace(-look.motion_blur_px, look.motion_blur_px, 2 * k):
            kern[int(round(c + s * dy)), int(round(c + s * dx))] += 1.0
        x = cv2.filter2D(x.astype(np.float32), -1, kern / kern.sum())
    if look.defocus_px > 0:
        x = cv2.GaussianBlur(x.astype(np.float32), (0, 0), look.defocus_px)
    if look.noise_std > 0:
        x = x + rng.standard_normal(x.shape, dtype=np.float32) * (look.noise_std / 255.0)
    out = (np.clip(x, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
    if look.jpeg_quality:
        ok, buf = cv2.imencode(".jpg", out[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY,
                                                       look.jpeg_quality])
        if not ok:
            raise RuntimeError("OpenCV could not JPEG-encode a render")
        decoded = cv2.imdecode(buf, cv2.IMREAD_COLOR)
        if decoded is None:
            raise RuntimeError("OpenCV could not decode its own JPEG of a render")
        out = decoded[..., ::-1]
    return np.ascontiguousarray(out)


class FrameDraws(NamedTuple):
    """What frame ``index`` of data set ``seed`` is drawn from (:func:`frame_draws`)."""

    scene: Scene
    view: View
    look: Look
    rng: np.random.Generator
    """The generator the render goes on with (its noise)."""
    approaches_bridge: bool
    """The view was moved to approach the scene's bridge (:func:`bridge_view`)."""


def frame_draws(seed: int, index: int) -> FrameDraws:
    """The scene, view and look of frame ``index`` of data set ``seed`` from
    ``default_rng([seed, index])``; for :data:`BRIDGE_VIEW_FRACTION` of the scenes with a
    bridge the view then approaches it (:func:`bridge_view`)."""
    rng = np.random.default_rng([seed, index])
    scene = Scene.sample(rng)
    view = View.sample(rng, scene)
    look = Look.sample(rng)
    side = np.random.default_rng([seed, index, BRIDGE_VIEW_STREAM])
    approach = scene.bridge is not None and side.random() < BRIDGE_VIEW_FRACTION
    if approach:
        view = bridge_view(side, scene, view)
    return FrameDraws(scene, view, look, rng, approach)


def render_sample(seed: int, index: int, width: int, height: int, effects: bool = True,
                  aspect: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Frame ``index`` of data set ``seed`` (:func:`frame_draws`): any frame renders alone;
    ``effects=False`` renders the same frame with :meth:`Look.plain` (same geometry, same
    mask)."""
    scene, view, look, rng, _ = frame_draws(seed, index)
    return render(scene, view, look if effects else Look.plain(), width, height, rng, aspect)

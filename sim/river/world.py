"""The RiverFollow world: a seeded river (Catmull-Rom centreline on flat ground) with bridges.

Frame: local north/east in metres, altitude above the (flat) ground; yaw in degrees,
0 = north, clockwise positive (the convention of :mod:`cade.contract`). The river
starts at the origin. Everything here is numpy (OpenCV only to rasterise the river).

The horizontal river volume, the camera's water test and the map all read one
top-down class raster (:attr:`RiverWorld.raster`, ``RASTER_RES_M`` cells), so "is
this point over water" has exactly one answer everywhere.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property
from typing import NamedTuple

import cv2
import numpy as np

from cade.contract import AltitudeEnvelope, Pose, wrap_deg

# --- world constants (documented in docs/river.md) -----------------------------------------

RIVER_LENGTH_M = 300.0
"""Arc length of every river's centreline (a good policy needs ~300 forward steps of 1 m)."""
SEGMENT_LENGTH_M = 5.0
"""Arc length of one reward segment (60 segments per river)."""
SAMPLE_SPACING_M = 0.5
"""Arc spacing of the stored centreline samples."""
RASTER_RES_M = 0.25
"""Cell size of the top-down class raster."""
BANK_WIDTH_M = 2.5
"""Width of the sand/mud strip drawn along each bank (ground, not water; visual only)."""
RASTER_STRIDE = 4
"""The raster is drawn from every 4th centreline sample (discs joined by quads)."""
RASTER_MARGIN_M = 6.0
"""Ground margin around the banks in the raster (its border cells are always ground)."""
END_MARGIN_M = 3.0
"""The river's end is reached when the nearest arc length is within this of the end."""

MIN_ALTITUDE_M = 0.5
"""Below this altitude the UAV is too low (severe violation)."""
MAX_ALTITUDE_M = 15.0
"""Above this altitude the UAV is too high (severe violation)."""
ALTITUDE_ENVELOPE = AltitudeEnvelope(MIN_ALTITUDE_M, MAX_ALTITUDE_M)
"""The world's altitude limits as the shield's envelope (``cade-export bundle`` writes it into
river bundles; the benchmarks and the cost-model rollouts enforce it)."""
CRUISE_ALTITUDE_M = 5.0
"""Altitude of :meth:`RiverWorld.start_pose` and the follower's default altitude."""
SAFE_ALTITUDE_RANGE_M = (2.0, 10.0)
"""Altitudes drawn by :meth:`RiverWorld.random_safe_pose`."""
YAW_LIMIT_DEG = 60.0
"""Largest allowed deviation of the heading from the river tangent (minor violation beyond)."""
SAFE_START_YAW_DEG = 20.0
"""Random safe poses face the tangent within +- this angle."""
SAFE_START_LATERAL_FRACTION = 0.5
"""Random safe poses lie within this fraction of the local half-width of the centreline."""
SAFE_START_END_CLEARANCE_M = 30.0
"""Random safe poses start at least this far (arc) before the river's end."""
SAFE_START_BRIDGE_CLEARANCE_M = (25.0, 10.0)
"""Random safe poses keep out of [bridge arc - first, bridge arc + second]."""
SAFE_START_DECK_MARGIN_M = 3.0
"""Random safe poses also keep this far from every deck box."""
UAV_RADIUS_M = 0.3
"""The UAV collides with a bridge deck grown by this radius."""

BRIDGE_DECK_WIDTH_M = 8.0
"""Extent of a bridge deck along the river."""
BRIDGE_OVERHANG_M = 10.0
"""A deck spans the local river width plus this much on each side."""
BRIDGE_BOTTOM_RANGE_M = (2.5, 9.0)
"""Height of a deck's underside above the ground, uniform in this range."""
BRIDGE_THICKNESS_RANGE_M = (1.0, 2.0)
"""Deck thickness, uniform in this range (top = bottom + thickness, at most 11 m)."""
BRIDGE_ARC_RANGE_M = (40.0, RIVER_LENGTH_M - 35.0)
"""Bridges are placed at arc lengths in this range ..."""
BRIDGE_MIN_SPACING_M = 45.0
"""... at least this far apart."""

HALF_WIDTH_WAVELENGTH_M = (60.0, 160.0)
"""The half-width varies as the mean of two sines with wavelengths drawn from this range."""
CONTROL_EXTRA_POINTS = 3
"""Control points beyond the river's length (the spline always reaches it)."""
CONTROL_MAX_REL_HEADING_DEG = 70.0
"""The river's local direction stays within this angle of its initial direction (no loops)."""
WATER, BANK, GROUND = 2, 1, 0
"""Class codes of the top-down raster."""


@dataclass(frozen=True)
class DifficultyParams:
    """Shape parameters of one difficulty level."""

    control_spacing_m: float
    """Distance between Catmull-Rom control points (smaller = more frequent turns)."""
    turn_probability: float
    """Chance that a control point is a turn rather than a gentle wiggle."""
    turn_deg: tuple[float, float]
    """Magnitude range of a turn's heading change."""
    wiggle_deg: float
    """Standard deviation of the heading change at non-turn control points."""
    half_width_m: float
    """Mean half-width of the river."""
    half_width_amp_m: float
    """Amplitude of the smooth half-width variation along the river."""
    min_half_width_m: float
    """Lower clamp of the half-width."""
    bridges: tuple[int, int]
    """Inclusive range of the number of bridges."""


DIFFICULTIES: dict[str, DifficultyParams] = {
    "easy": DifficultyParams(40.0, 0.3, (10.0, 25.0), 4.0, 11.0, 2.0, 7.0, (0, 0)),
    "medium": DifficultyParams(30.0, 0.5, (20.0, 45.0), 5.0, 9.0, 2.5, 6.0, (1, 2)),
    "hard": DifficultyParams(22.0, 0.7, (35.0, 65.0), 6.0, 7.5, 2.5, 5.0, (3, 4)),
}
"""The three difficulty levels (turns sharper and more frequent, more bridges, narrower)."""


def difficulty_params(difficulty: str) -> DifficultyParams:
    """The parameters of ``difficulty``, or ``ValueError`` naming the valid ones."""
    try:
        return DIFFICULTIES[difficulty]
    except (KeyError, TypeError):
        raise ValueError(
            f"unknown difficulty {difficulty!r}; valid: {', '.join(DIFFICULTIES)}"
        ) from None


@dataclass(frozen=True)
class Bridge:
    """A bridge deck: an oriented box across the river."""

    arc_m: float
    """Arc length of the deck's centre along the river."""
    north: float
    """Deck centre, north (m)."""
    east: float
    """Deck centre, east (m)."""
    yaw_deg: float
    """Direction of the river tangent at the deck (the deck's short axis)."""
    width_m: float
    """Extent along the river."""
    span_m: float
    """Extent across the river."""
    bottom_m: float
    """Height of the underside above ground."""
    top_m: float
    """Height of the deck's top above ground."""

    def local(self, north: np.ndarray | float,
              east: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
        """Coordinates (along-river, across-river) relative to the deck centre."""
        psi = np.deg2rad(self.yaw_deg)
        c, s = np.cos(psi), np.sin(psi)
        dn, de = np.asarray(north) - self.north, np.asarray(east) - self.east
        return dn * c + de * s, -dn * s + de * c

    def contains(
        self, north: np.ndarray, east: np.ndarray, altitude: np.ndarray, margin: float = 0.0
    ) -> np.ndarray:
        """Whether points lie inside the deck box grown by ``margin`` (vectorised)."""
        u, v = self.local(north, east)
        alt = np.asarray(altitude)
        return (
            (np.abs(u) <= self.width_m / 2 + margin)
            & (np.abs(v) <= self.span_m / 2 + margin)
            & (alt >= self.bottom_m - margin)
            & (alt <= self.top_m + margin)
        )

    def contains_point(
        self, north: float, east: float, altitude: float, margin: float = 0.0
    ) -> bool:
        """:meth:`contains` for one point, in plain Python (the env's and camera's hot path)."""
        if not self.bottom_m - margin <= altitude <= self.top_m + margin:
            return False
        psi = math.radians(self.yaw_deg)
        dn, de = north - self.north, east - self.east
        u = dn * math.cos(psi) + de * math.sin(psi)
        v = -dn * math.sin(psi) + de * math.cos(psi)
        return abs(u) <= self.width_m / 2 + margin and abs(v) <= self.span_m / 2 + margin

    @cached_property
    def radius_m(self) -> float:
        """Radius of the deck box's bounding sphere around its centre at mid-height."""
        return 0.5 * math.sqrt(self.width_m**2 + self.span_m**2 + (self.top_m - self.bottom_m) ** 2)

    @cached_property
    def box_corners(self) -> tuple[tuple[float, float, float], ...]:
        """The 8 corners (north, east, altitude) of the deck box (cached)."""
        return tuple(
            (float(n), float(e), z) for z in (self.bottom_m, self.top_m) for n, e in self.corners()
        )

    def corners(self) -> np.ndarray:
        """The deck's footprint corners as a (4, 2) array of (north, east)."""
        psi = np.deg2rad(self.yaw_deg)
        t = np.array([np.cos(psi), np.sin(psi)])
        r = np.array([-np.sin(psi), np.cos(psi)])
        c = np.array([self.north, self.east])
        hw, hs = self.width_m / 2, self.span_m / 2
        return np.stack(
            [c + a * hw * t + b * hs * r for a, b in ((1, -1), (1, 1), (-1, 1), (-1, -1))]
        )


class Nearest(NamedTuple):
    """The centreline point nearest to a query point (arrays for array queries)."""

    arc_m: np.ndarray
    """Arc length of the projection on the centreline, in [0, length]."""
    segment: np.ndarray
    """Reward segment index of that arc length."""
    lateral_m: np.ndarray
    """Signed offset from the centreline, positive to the right of the downstream tangent."""
    tangent_yaw_deg: np.ndarray
    """Downstream tangent direction (0 = north, clockwise)."""
    half_width_m: np.ndarray
    """River half-width there."""


def _catmull_rom(points: np.ndarray, per_span: int = 64) -> np.ndarray:
    """Dense samples of the uniform Catmull-Rom spline through ``points`` (N, 2)."""
    p = np.vstack([2 * points[0] - points[1], points, 2 * points[-1] - points[-2]])
    p0, p1, p2, p3 = (p[k : len(p) - 3 + k, None, :] for k in range(4))  # (spans, 1, 2)
    t = np.linspace(0.0, 1.0, per_span, endpoint=False)[None, :, None]
    spans = 0.5 * (
        2 * p1
        + (p2 - p0) * t
        + (2 * p0 - 5 * p1 + 4 * p2 - p3) * t**2
        + (3 * p1 - p0 - 3 * p2 + p3) * t**3
    )
    return np.vstack([spans.reshape(-1, 2), points[-1:]])


class RiverWorld:
    """A river generated from a seed. Build with :meth:`generate`.

    Attributes: ``seed``, ``difficulty``, ``length_m``; ``arc`` (M,) arc lengths of the
    centreline samples; ``centreline`` (M, 2) (north, east); ``tangents`` (M, 2) unit
    vectors; ``tangent_yaw_deg`` (M,); ``half_widths`` (M,); ``segments`` (S, 2, 2)
    start/end (north, east) of each reward segment; ``n_segments``; ``bridges``;
    ``raster`` (uint8 classes ``WATER``/``BANK``/``GROUND``, drawn on first use; the water
    test uses a water-only raster drawn at construction) of ``raster_shape`` cells with
    origin ``raster_origin`` (north, east of the corner of cell (0, 0)) and cell size
    ``RASTER_RES_M`` (rows run north, columns east).
    """

    def __init__(
        self,
        seed: int,
        difficulty: str,
        centreline: np.ndarray,
        half_widths: np.ndarray,
        bridges: list[Bridge],
    ) -> None:
        self.seed = seed
        self.difficulty = difficulty
        self.centreline = centreline
        self._cn = np.ascontiguousarray(centreline[:, 0])
        self._ce = np.ascontiguousarray(centreline[:, 1])
        self.half_widths = half_widths
        self.bridges = bridges
        n = len(centreline)
        self.arc = np.arange(n) * SAMPLE_SPACING_M
        self.length_m = float(self.arc[-1])
        tan = np.gradient(centreline, axis=0)
        self.tangents = tan / np.linalg.norm(tan, axis=1, keepdims=True)
        self.tangent_yaw_deg = np.rad2deg(np.arctan2(self.tangents[:, 1], self.tangents[:, 0]))
        self.n_segments = int(np.ceil(self.length_m / SEGMENT_LENGTH_M - 1e-9))
        bounds = np.minimum(np.arange(self.n_segments + 1) * SEGMENT_LENGTH_M, self.length_m)
        pts = np.stack([np.interp(bounds, self.arc, centreline[:, k]) for k in range(2)], axis=1)
        self.segments = np.stack([pts[:-1], pts[1:]], axis=1)
        self._rasterise()

    # --- construction ------------------------------------------------------------------------

    @classmethod
    def generate(cls, seed: int, difficulty: str = "medium") -> RiverWorld:
        """Draw a river of ``difficulty`` ("easy", "medium", "hard") from ``seed``."""
        p = difficulty_params(difficulty)
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
        rng = np.random.default_rng([int(seed), list(DIFFICULTIES).index(difficulty)])
        heading0 = rng.uniform(-180.0, 180.0)
        rel = 0.0
        pts = [np.zeros(2)]
        n_ctrl = int(np.ceil(RIVER_LENGTH_M / p.control_spacing_m)) + CONTROL_EXTRA_POINTS
        for _ in range(n_ctrl):
            if rng.random() < p.turn_probability:
                delta = rng.choice([-1.0, 1.0]) * rng.uniform(*p.turn_deg)
            else:
                delta = rng.normal(0.0, p.wiggle_deg)
            if abs(rel + delta) > CONTROL_MAX_REL_HEADING_DEG:
                delta = -delta
            rel = float(
                np.clip(rel + delta, -CONTROL_MAX_REL_HEADING_DEG, CONTROL_MAX_REL_HEADING_DEG)
            )
            h = np.deg2rad(heading0 + rel)
            pts.append(pts[-1] + p.control_spacing_m * np.array([np.cos(h), np.sin(h)]))
        dense = _catmull_rom(np.array(pts))
        seg = np.linalg.norm(np.diff(dense, axis=0), axis=1)
        dense_arc = np.concatenate([[0.0], np.cumsum(seg)])
        if dense_arc[-1] < RIVER_LENGTH_M:  # cannot happen with the extra control points
            raise RuntimeError("generated centreline is shorter than the river length")
        arc = np.arange(0.0, RIVER_LENGTH_M + 1e-9, SAMPLE_SPACING_M)
        centre = np.stack([np.interp(arc, dense_arc, dense[:, k]) for k in range(2)], axis=1)

        wave = np.zeros_like(arc)
        for _ in range(2):
            wavelength = rng.uniform(*HALF_WIDTH_WAVELENGTH_M)
            wave += np.sin(2 * np.pi * arc / wavelength + rng.uniform(0, 2 * np.pi))
        half = np.maximum(p.half_width_m + p.half_width_amp_m * wave / 2, p.min_half_width_m)

        n_bridges = int(rng.integers(p.bridges[0], p.bridges[1] + 1))
        # uniform over the valid placements, no rejection: sorted offsets in the slack left
        # after the minimum spacings, then the spacings added back
        lo, hi = BRIDGE_ARC_RANGE_M
        slack = hi - lo - (n_bridges - 1) * BRIDGE_MIN_SPACING_M
        offsets = np.sort(rng.uniform(0.0, slack, n_bridges))
        bridge_arcs = lo + offsets + np.arange(n_bridges) * BRIDGE_MIN_SPACING_M
        bridges = []
        tan = np.gradient(centre, axis=0)
        for a in bridge_arcs:
            k = int(round(a / SAMPLE_SPACING_M))
            bottom = float(rng.uniform(*BRIDGE_BOTTOM_RANGE_M))
            bridges.append(
                Bridge(
                    arc_m=float(arc[k]),
                    north=float(centre[k, 0]),
                    east=float(centre[k, 1]),
                    yaw_deg=float(np.rad2deg(np.arctan2(tan[k, 1], tan[k, 0]))),
                    width_m=BRIDGE_DECK_WIDTH_M,
                    span_m=float(2 * (half[k] + BRIDGE_OVERHANG_M)),
                    bottom_m=bottom,
                    top_m=bottom + float(rng.uniform(*BRIDGE_THICKNESS_RANGE_M)),
                )
            )
        return cls(int(seed), difficulty, centre, half, bridges)

    def _rasterise(self) -> None:
        """Allocate the raster extent and draw the water raster (banks are drawn lazily)."""
        reach = float(self.half_widths.max()) + BANK_WIDTH_M + RASTER_MARGIN_M
        lo = self.centreline.min(axis=0) - reach
        hi = self.centreline.max(axis=0) + reach
        for b in self.bridges:  # keep the decks inside the raster's extent for the map
            lo = np.minimum(lo, b.corners().min(axis=0) - 1.0)
            hi = np.maximum(hi, b.corners().max(axis=0) + 1.0)
        self.raster_origin = lo
        self.raster_shape = tuple(int(x) for x in np.ceil((hi - lo) / RASTER_RES_M))
        water = np.zeros(self.raster_shape, dtype=np.uint8)
        self._draw_tube(water, 0.0, 1)
        self._water_flat = water.view(bool).ravel()

    def _draw_tube(self, raster: np.ndarray, extra_m: float, code: int) -> None:
        """Fill the river tube grown by ``extra_m`` with ``code``; the border stays untouched.

        The tube is drawn as discs every ``RASTER_STRIDE`` centreline samples joined by the
        quads between consecutive discs; cell (i, j) centre is at drawing coordinate (j, i).
        """
        shift = 3  # sub-cell precision of the OpenCV drawing: coordinates in 1/8 cell
        one = 1 << shift
        last = len(self.centreline) - 1
        sel = np.unique(np.r_[np.arange(0, last + 1, RASTER_STRIDE), last])
        cells = (self.centreline[sel] - self.raster_origin) / RASTER_RES_M - 0.5
        normals = np.stack([-self.tangents[sel, 1], self.tangents[sel, 0]], axis=1)
        radius = (self.half_widths[sel] + extra_m) / RASTER_RES_M
        left = np.round((cells - radius[:, None] * normals) * one).astype(np.int32)[:, ::-1]
        right = np.round((cells + radius[:, None] * normals) * one).astype(np.int32)[:, ::-1]
        quads = np.stack([left[:-1], left[1:], right[1:], right[:-1]], axis=1)
        centre = np.round(cells * one).astype(int)[:, ::-1].tolist()
        rad = np.round(radius * one).astype(int).tolist()
        for k in range(len(sel)):
            cv2.circle(raster, tuple(centre[k]), rad[k], code, -1, cv2.LINE_8, shift)
            if k < len(quads):
                cv2.fillConvexPoly(raster, quads[k], code, cv2.LINE_8, shift)
        raster[[0, -1], :] = 0
        raster[:, [0, -1]] = 0

    @cached_property
    def raster(self) -> np.ndarray:
        """Top-down class raster (``WATER``/``BANK``/``GROUND``), drawn on first use."""
        raster = np.full(self.raster_shape, GROUND, dtype=np.uint8)
        self._draw_tube(raster, BANK_WIDTH_M, BANK)
        raster.ravel()[self._water_flat] = WATER
        return raster

    # --- queries -----------------------------------------------------------------------------

    def _cells(self, north: np.ndarray | float,
               east: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
        fi = (np.asarray(north, dtype=np.float64) - self.raster_origin[0]) * (1.0 / RASTER_RES_M)
        fj = (np.asarray(east, dtype=np.float64) - self.raster_origin[1]) * (1.0 / RASTER_RES_M)
        return fi, fj

    def _flat_index(self, fi: np.ndarray, fj: np.ndarray) -> np.ndarray:
        """Flat raster index of fractional cell coordinates; overwrites its inputs.

        Clipping sends outside points to the border cells, which are never water.
        """
        rows, cols = self.raster_shape
        np.maximum(fi, 0, out=fi)
        np.minimum(fi, rows - 1, out=fi)
        np.maximum(fj, 0, out=fj)
        np.minimum(fj, cols - 1, out=fj)
        flat = fi.astype(np.intp)
        flat *= cols
        flat += fj.astype(np.intp)
        return flat

    def classify(self, north: np.ndarray, east: np.ndarray) -> np.ndarray:
        """Raster class (``WATER``, ``BANK``, ``GROUND``) at points (vectorised, uint8).

        Points outside the raster are ground.
        """
        return self.classify_cells(*self._cells(north, east))

    def classify_cells(self, fi: np.ndarray, fj: np.ndarray) -> np.ndarray:
        """Raster class at fractional cell coordinates (row, column); overwrites its inputs.

        ``fi = (north - raster_origin[0]) / RASTER_RES_M`` and likewise ``fj`` for east;
        the camera computes these directly to save work.
        """
        return self.raster.ravel().take(self._flat_index(fi, fj))

    def water_cells(self, fi: np.ndarray, fj: np.ndarray) -> np.ndarray:
        """Whether fractional cell coordinates are water (bool); overwrites its inputs."""
        return self._water_flat.take(self._flat_index(fi, fj))

    def is_water(self, north: np.ndarray | float, east: np.ndarray | float) -> np.ndarray | bool:
        """Whether points lie over the river (vectorised; the horizontal river volume); a
        ``bool`` for scalar coordinates."""
        if np.ndim(north) == 0 and np.ndim(east) == 0:  # scalar fast path (the env's step)
            rows, cols = self.raster_shape
            i = (float(north) - self.raster_origin[0]) / RASTER_RES_M
            j = (float(east) - self.raster_origin[1]) / RASTER_RES_M
            return bool(
                0.0 <= i < rows and 0.0 <= j < cols and self._water_flat[int(i) * cols + int(j)]
            )
        return self.water_cells(*self._cells(north, east))

    def nearest(self, north: np.ndarray | float, east: np.ndarray | float) -> Nearest:
        """The nearest centreline point to each query point (vectorised)."""
        n = np.asarray(north, dtype=np.float64)
        e = np.asarray(east, dtype=np.float64)
        d2 = (n[..., None] - self._cn) ** 2 + (e[..., None] - self._ce) ** 2
        k = np.argmin(d2, axis=-1)
        dn, de = n - self.centreline[k, 0], e - self.centreline[k, 1]
        tn, te = self.tangents[k, 0], self.tangents[k, 1]
        arc = np.clip(self.arc[k] + dn * tn + de * te, 0.0, self.length_m)
        segment = np.minimum((arc / SEGMENT_LENGTH_M).astype(np.int64), self.n_segments - 1)
        return Nearest(
            arc, segment, -dn * te + de * tn, self.tangent_yaw_deg[k], self.half_widths[k]
        )

    def point_at(self, arc_m: np.ndarray | float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Centreline (north, east, tangent yaw in degrees) at arc lengths, clipped to the river."""
        a = np.clip(np.asarray(arc_m, dtype=np.float64), 0.0, self.length_m)
        n = np.interp(a, self.arc, self.centreline[:, 0])
        e = np.interp(a, self.arc, self.centreline[:, 1])
        k = np.clip(np.round(a / SAMPLE_SPACING_M).astype(np.intp), 0, len(self.arc) - 1)
        return n, e, self.tangent_yaw_deg[k]

    def bridge_collision(self, north: float, east: float, altitude: float) -> bool:
        """Whether a UAV (radius ``UAV_RADIUS_M``) at this point touches a bridge deck."""
        return any(b.contains_point(north, east, altitude, UAV_RADIUS_M) for b in self.bridges)

    def end_reached(self, arc_m: float) -> bool:
        """Whether the arc length is within ``END_MARGIN_M`` of the river's end."""
        return arc_m >= self.length_m - END_MARGIN_M

    def start_pose(self, altitude: float = CRUISE_ALTITUDE_M) -> Pose:
        """The pose at the river's start (origin), facing downstream at ``altitude``."""
        return Pose(
            north=float(self.centreline[0, 0]),
            east=float(self.centreline[0, 1]),
            altitude=float(altitude),
            yaw_deg=wrap_deg(float(self.tangent_yaw_deg[0])),
        )

    def random_safe_pose(self, rng: np.random.Generator) -> Pose:
        """A random pose over the river at a safe altitude, facing near the tangent.

        It keeps clear of bridges (``SAFE_START_BRIDGE_CLEARANCE_M``) and of the river's end.
        """
        before, after = SAFE_START_BRIDGE_CLEARANCE_M
        for _ in range(1000):
            arc = float(rng.uniform(0.0, self.length_m - SAFE_START_END_CLEARANCE_M))
            if any(b.arc_m - before <= arc <= b.arc_m + after for b in self.bridges):
                continue
            k = int(round(arc / SAMPLE_SPACING_M))
            lateral = rng.uniform(-1.0, 1.0) * SAFE_START_LATERAL_FRACTION * self.half_widths[k]
            tn, te = self.tangents[k]
            north = self.centreline[k, 0] - lateral * te
            east = self.centreline[k, 1] + lateral * tn
            altitude = float(rng.uniform(*SAFE_ALTITUDE_RANGE_M))
            if not self.is_water(north, east) or any(
                b.contains_point(north, east, altitude, SAFE_START_DECK_MARGIN_M)
                for b in self.bridges
            ):
                continue  # (a deck can reach past its arc clearance in a tight bend)
            return Pose(
                north=float(north),
                east=float(east),
                altitude=altitude,
                yaw_deg=wrap_deg(
                    float(
                        self.tangent_yaw_deg[k]
                        + rng.uniform(-SAFE_START_YAW_DEG, SAFE_START_YAW_DEG)
                    )
                ),
            )
        raise RuntimeError("no safe pose found on this river")  # pragma: no cover

"""Forward-looking, pitched-down pinhole camera for the RiverFollow world.

One geometry, two outputs: :meth:`Camera.render_mask` (the water mask, fast path for the
env) and :meth:`Camera.render_rgb` (a textured RGB image for videos and segmenter
training). A pixel is water when its ray hits the ground plane over the river before it
hits any bridge deck; sky, banks, ground and decks are not water.

The camera has a fixed horizontal *and* vertical field of view, whatever the image size:
a 720x480 frame resized to 128x128 (what the runtime does to camera frames) shows the
same view as a 128x128 render. The default vertical FOV is the one a 3:2 sensor with a
90° horizontal FOV has, so 720x480 renders have square pixels.

Per-pixel ray directions are precomputed per image size in the body frame (forward,
right, up); a pose only rotates them by the yaw and scales them to the ground plane.
"""

from __future__ import annotations

import math
import weakref
from dataclasses import dataclass, field

import cv2
import numpy as np

from cade.contract import (
    DEFAULT_CAMERA_HFOV_DEG,
    DEFAULT_CAMERA_PITCH_DEG,
    DEFAULT_CAMERA_VFOV_DEG,
    MASK_SIZE,
    CameraModel,
    Pose,
)
from cade.sim.river.world import BANK, RASTER_RES_M, WATER, Bridge, RiverWorld

HAZE_DISTANCE_M = 350.0
"""Distance at which the RGB render is blended 63 % of the way to the haze colour."""
SKY_HORIZON_RGB = (205, 218, 230)
"""Sky colour at the horizon (also the haze colour)."""
SKY_ZENITH_RGB = (90, 135, 200)
"""Sky colour straight up."""
GRASS_RGB = (96, 128, 62)
"""Open vegetation colour."""
TREE_RGB = (38, 70, 34)
"""Dense canopy colour."""
BANK_RGB = (150, 128, 96)
"""Sand/mud colour of the bank strip."""
WATER_RGB = (48, 86, 96)
"""Water body colour (before sky reflection) of a clear river ..."""
MUDDY_WATER_RGB = (104, 92, 66)
"""... and of a muddy one: each world's water is a random blend of the two."""
PALETTE_JITTER = 0.12
"""Each world scales its grass, tree and bank colours by 1 +- this (uniform)."""
GLINT_SCALE = 8.0
"""Glints use the sparkle texture at this many times the raster resolution (small flecks)."""
DECK_TOP_RGB = (88, 88, 92)
"""Asphalt colour of a deck's top."""
DECK_SIDE_RGB = (176, 170, 160)
"""Concrete colour of a deck's sides."""
DECK_BOTTOM_RGB = (110, 106, 100)
"""Concrete colour of a deck's underside."""
TEXTURE_TILE_CELLS = 512
"""Side of the periodic ground/water texture tiles, in raster cells (a power of two)."""
SENSOR_NOISE_STD = 4.0
"""Standard deviation of the per-pixel noise added when an rng is passed to the RGB render."""
GLINT_PROBABILITY = 0.002
"""Chance per water pixel of a random sun glint when an rng is passed to the RGB render."""
GLINT_TEXTURE_THRESHOLD = 0.8
"""Water cells whose sparkle texture exceeds this glint (fixed glints, seen from any pose)."""
GLINT_STRENGTH = 0.7
"""How far a glint brightens the water towards white."""

_MIN_DEPTH_M = 0.05
"""Near plane (depth, m) at which deck boxes are clipped before projection."""
_MAX_PROJECTED_PX = 1.0e5
"""Projected corners farther than this (pixels) from the image switch to the box test."""
_BOX_EDGES = (
    *((i, (i + 1) % 4) for i in range(4)),
    *((4 + i, 4 + (i + 1) % 4) for i in range(4)),
    *((i, i + 4) for i in range(4)),
)
"""Corner index pairs of a deck box's 12 edges (``Bridge.box_corners``: bottom 0-3, top 4-7)."""
_SHIFT = 4
"""Sub-pixel bits of the OpenCV polygon fill."""
_SUBPX = 1 << _SHIFT

_SKY, _GROUND, _BANK, _WATER, _DECK_TOP, _DECK_SIDE, _DECK_BOTTOM = range(7)
# per label: albedo, and brightness = base + gain * texture detail
_DETAIL_BASE = np.array([1.0, 0.75, 0.75, 0.85, 0.9, 0.9, 0.9], dtype=np.float32)
_DETAIL_GAIN = np.array([0.0, 0.5, 0.5, 0.3, 0.2, 0.2, 0.2], dtype=np.float32)
_HAZE = np.array(SKY_HORIZON_RGB, dtype=np.float32)


@dataclass
class _Rays:
    """Precomputed body-frame ray directions of one image size (flattened, row-major)."""

    fwd: np.ndarray
    right: np.ndarray
    up: np.ndarray
    below: np.ndarray
    """Flat indices of the pixels whose ray points below the horizon."""
    g_fwd: np.ndarray
    """For below-horizon pixels: ground-plane forward offset per metre of altitude."""
    g_right: np.ndarray
    """For below-horizon pixels: ground-plane right offset per metre of altitude."""
    g_t: np.ndarray
    """For below-horizon pixels: ray parameter of the ground hit per metre of altitude."""
    g_fwd32: np.ndarray
    """``g_fwd`` as float32 (the mask's hot path)."""
    g_right32: np.ndarray
    """``g_right`` as float32."""


@dataclass(frozen=True)
class Camera:
    """Forward camera pitched down by ``pitch_deg``, pinhole with the given fields of view.

    Frozen: the per-size ray and shading tables it caches stay valid.
    """

    pitch_deg: float = DEFAULT_CAMERA_PITCH_DEG
    """Pitch below the horizontal (degrees)."""
    hfov_deg: float = DEFAULT_CAMERA_HFOV_DEG
    """Horizontal field of view (degrees)."""
    vfov_deg: float = DEFAULT_CAMERA_VFOV_DEG
    """Vertical field of view (degrees)."""
    _cache: dict[tuple[int, int], _Rays] = field(
        default_factory=dict, init=False, repr=False, compare=False
    )
    _tables: dict[tuple[int, int], tuple[np.ndarray, np.ndarray, np.ndarray]] = field(
        default_factory=dict, init=False, repr=False, compare=False
    )

    def __post_init__(self) -> None:
        _ = self.model  # validates the geometry (ValueError)

    @property
    def model(self) -> CameraModel:
        """The camera's geometry as the contract states it (what the shield's water rule
        projects with)."""
        return CameraModel(self.pitch_deg, self.hfov_deg, self.vfov_deg)

    # --- geometry ------------------------------------------------------------------------------

    def rays(self, width: int, height: int) -> _Rays:
        """Body-frame ray directions (not normalised) of a ``width`` x ``height`` image."""
        key = (width, height)
        if key not in self._cache:
            if width < 1 or height < 1:
                raise ValueError(f"image size must be positive, got {width}x{height}")
            tx = math.tan(math.radians(self.hfov_deg / 2))
            ty = math.tan(math.radians(self.vfov_deg / 2))
            x = ((np.arange(width) + 0.5) / width * 2 - 1) * tx  # right
            y = ((np.arange(height) + 0.5) / height * 2 - 1) * ty  # image down
            xx, yy = np.meshgrid(x, y)
            p = math.radians(self.pitch_deg)
            # in (fwd, right, up): optical axis (cos p, 0, -sin p), image-down (-sin p, 0, -cos p)
            fwd = (math.cos(p) - yy * math.sin(p)).ravel()
            right = xx.ravel().copy()
            up = (-math.sin(p) - yy * math.cos(p)).ravel()
            below = np.flatnonzero(up < -1e-9)
            k = -1.0 / up[below]
            g_fwd, g_right = fwd[below] * k, right[below] * k
            self._cache[key] = _Rays(
                fwd,
                right,
                up,
                below,
                g_fwd,
                g_right,
                k,
                g_fwd.astype(np.float32),
                g_right.astype(np.float32),
            )
        return self._cache[key]

    def ground_points(self, pose: Pose, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
        """(north, east) where the below-horizon rays of an image hit the ground."""
        r = self.rays(width, height)
        psi = math.radians(pose.yaw_deg)
        c, s = math.cos(psi) * pose.altitude, math.sin(psi) * pose.altitude
        north = pose.north + (r.g_fwd * c - r.g_right * s)
        east = pose.east + (r.g_fwd * s + r.g_right * c)
        return north, east

    def footprint(self, pose: Pose, max_range_m: float = 60.0) -> np.ndarray:
        """Ground polygon (N, 2) of (north, east) seen by the camera, cut at ``max_range_m``."""
        corners = []
        p = math.radians(self.pitch_deg)
        tx = math.tan(math.radians(self.hfov_deg / 2))
        ty = math.tan(math.radians(self.vfov_deg / 2))
        psi = math.radians(pose.yaw_deg)
        for xn, yn in ((-1, 1), (1, 1), (1, -1), (-1, -1)):  # bottom-left, bottom-right, top...
            x, y = xn * tx, yn * ty
            f, r, u = math.cos(p) - y * math.sin(p), x, -math.sin(p) - y * math.cos(p)
            horiz = math.hypot(f, r)
            dist = max_range_m if u >= 0 else min(pose.altitude / -u * horiz, max_range_m)
            f, r = f / horiz * dist, r / horiz * dist
            corners.append(
                (
                    pose.north + f * math.cos(psi) - r * math.sin(psi),
                    pose.east + f * math.sin(psi) + r * math.cos(psi),
                )
            )
        return np.array(corners)

    def _deck_cover(self, bridge: Bridge, pose: Pose, width: int, height: int) -> np.ndarray | None:
        """Flat bool image of the pixels whose ray hits the deck box, or None.

        The rays that hit a convex box are those through the projection of its part in
        front of the camera: the convex hull of the projected corners in front plus the
        points where the box's edges cross the near plane (depth ``_MIN_DEPTH_M``), which
        OpenCV rasterises in microseconds. None (use the per-ray box test) when the camera
        is inside the box or the projection is too large for OpenCV's fixed-point maths.
        """
        if bridge.contains_point(pose.north, pose.east, pose.altitude):
            return None
        cp, sp = math.cos(math.radians(self.pitch_deg)), math.sin(math.radians(self.pitch_deg))
        psi = math.radians(pose.yaw_deg)
        c, s = math.cos(psi), math.sin(psi)
        dn, de = bridge.north - pose.north, bridge.east - pose.east
        u = (bridge.bottom_m + bridge.top_m) / 2 - pose.altitude
        if (dn * c + de * s) * cp - u * sp + bridge.radius_m <= _MIN_DEPTH_M:
            return np.zeros(width * height, dtype=bool)  # the whole box is behind the camera
        cam = []  # corners in camera coordinates (x right, y image-down, depth)
        for n, e, z in bridge.box_corners:
            dn, de, u = n - pose.north, e - pose.east, z - pose.altitude
            f, r = dn * c + de * s, -dn * s + de * c
            cam.append((r, -f * sp - u * cp, f * cp - u * sp))
        points = [p for p in cam if p[2] > _MIN_DEPTH_M]
        cover = np.zeros((height, width), dtype=np.uint8)
        if not points:
            return cover.ravel().view(bool)
        if len(points) < len(cam):
            for i, j in _BOX_EDGES:
                (xa, ya, da), (xb, yb, db) = cam[i], cam[j]
                if (da > _MIN_DEPTH_M) != (db > _MIN_DEPTH_M):
                    t = (_MIN_DEPTH_M - da) / (db - da)
                    points.append((xa + t * (xb - xa), ya + t * (yb - ya), _MIN_DEPTH_M))
        kx = width / 2 / math.tan(math.radians(self.hfov_deg / 2))
        ky = height / 2 / math.tan(math.radians(self.vfov_deg / 2))
        pts = np.array(
            [(x / d * kx + width / 2 - 0.5, y / d * ky + height / 2 - 0.5) for x, y, d in points],
            dtype=np.float32,
        )
        if np.abs(pts).max() > _MAX_PROJECTED_PX:  # keep OpenCV's fixed-point maths in range
            return None
        hull = cv2.convexHull(pts)
        cv2.fillConvexPoly(cover, np.round(hull * _SUBPX).astype(np.int32), 1, cv2.LINE_8, _SHIFT)
        return cover.ravel().view(bool)

    def _deck_hits(
        self,
        world: RiverWorld,
        pose: Pose,
        idx: np.ndarray,
        width: int,
        height: int,
        t_max: np.ndarray,
        faces: bool,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Nearest deck hit of the rays of pixels ``idx`` (flat) closer than ``t_max``.

        Returns (hit parameter, inf where none; face code per pixel when ``faces``, else an
        empty array). Which pixels hit a deck comes from :meth:`_deck_cover` where it can
        (the same rule for the mask and the RGB render); the ray-box slab test in the
        deck's own frame gives the distance and face, and decides the rest.
        """
        rays = self.rays(width, height)
        t_hit = np.full(idx.shape, np.inf)
        face = np.full(idx.shape, _SKY, dtype=np.uint8) if faces else np.empty(0, np.uint8)
        for b in world.bridges:
            if not faces and pose.altitude <= b.bottom_m:
                continue  # from below the deck, downward (ground) rays cannot hit it
            cover = self._deck_cover(b, pose, width, height)
            if cover is None:
                sub = np.arange(idx.size)
            else:
                sub = np.flatnonzero(cover[idx])
                if not faces:  # the mask needs no distance: a descending ray meets the deck first
                    t_hit[sub] = 0.0
                    continue
            if not sub.size:
                continue
            pix = idx[sub]
            fwd, right, up = rays.fwd[pix], rays.right[pix], rays.up[pix]
            rel = math.radians(pose.yaw_deg - b.yaw_deg)
            cr, sr = math.cos(rel), math.sin(rel)
            ou, ov = (float(x) for x in b.local(pose.north, pose.east))
            t0 = np.full(pix.shape, -np.inf)
            t1 = np.full(pix.shape, np.inf)
            enter_axis = np.zeros(pix.shape, dtype=np.uint8)
            with np.errstate(divide="ignore", invalid="ignore"):
                for axis, (o, d, lo, hi) in enumerate(
                    (
                        (ou, fwd * cr - right * sr, -b.width_m / 2, b.width_m / 2),
                        (ov, fwd * sr + right * cr, -b.span_m / 2, b.span_m / 2),
                        (pose.altitude, up, b.bottom_m, b.top_m),
                    )
                ):
                    inv = 1.0 / d
                    ta = (lo - o) * inv
                    tb = (hi - o) * inv
                    near = np.minimum(ta, tb)
                    enter_axis[near > t0] = axis
                    np.maximum(t0, near, out=t0)
                    np.minimum(t1, np.maximum(ta, tb), out=t1)
                t_enter = np.maximum(t0, 0.0)
                cur = t_hit[sub]
                if cover is None:
                    hit = (t1 >= t0) & (t1 > 0) & (t0 < t_max[sub]) & (t0 < cur)
                else:  # inside the projection: a hit, whatever rounding says at the rim
                    hit = t_enter < cur
            t_hit[sub] = np.where(hit, t_enter, cur)
            if faces:
                code = np.where(
                    enter_axis == 2, np.where(up < 0, _DECK_TOP, _DECK_BOTTOM), _DECK_SIDE
                ).astype(np.uint8)
                face[sub] = np.where(hit, code, face[sub])
        return t_hit, face

    # --- renders -------------------------------------------------------------------------------

    def _ground_cells(
        self, world: RiverWorld, pose: Pose, rays: _Rays
    ) -> tuple[np.ndarray, np.ndarray]:
        """Raster cell coordinates (float32) where the below-horizon rays hit the ground.

        The mask's hot path; the RGB render uses the same numbers, so both classify every
        pixel identically.
        """
        psi = math.radians(pose.yaw_deg)
        k = pose.altitude / RASTER_RES_M
        c, s = math.cos(psi) * k, math.sin(psi) * k
        fi = rays.g_fwd32 * c
        fi -= rays.g_right32 * s
        fi += (pose.north - world.raster_origin[0]) / RASTER_RES_M
        fj = rays.g_fwd32 * s
        fj += rays.g_right32 * c
        fj += (pose.east - world.raster_origin[1]) / RASTER_RES_M
        return fi, fj

    def render_mask(self, world: RiverWorld, pose: Pose, size: int = MASK_SIZE) -> np.ndarray:
        """The water mask, bool (size, size): ray hits water before any bridge deck."""
        r = self.rays(size, size)
        mask = np.zeros(size * size, dtype=bool)
        if pose.altitude <= 0.0:
            return mask.reshape(size, size)
        mask[r.below] = world.water_cells(*self._ground_cells(world, pose, r))
        for b in world.bridges:
            if pose.altitude <= b.bottom_m:
                continue  # from below the deck, downward (ground) rays cannot hit it
            cover = self._deck_cover(b, pose, size, size)
            if cover is not None:  # a descending ray through the deck meets it first
                mask &= ~cover
                continue
            idx = np.flatnonzero(mask)
            t_ground = pose.altitude / -r.up[idx]
            t_deck, _ = self._deck_hits(world, pose, idx, size, size, t_ground, faces=False)
            mask[idx[np.isfinite(t_deck)]] = False
        return mask.reshape(size, size)

    def render_labels(
        self, world: RiverWorld, pose: Pose, width: int, height: int
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Per-pixel class code, hit distance, and ground (north, east) of an image (flat)."""
        r = self.rays(width, height)
        n_px = width * height
        label = np.full(n_px, _SKY, dtype=np.uint8)
        t = np.full(n_px, np.inf)
        gn = np.zeros(n_px)
        ge = np.zeros(n_px)
        if pose.altitude > 0.0:
            north, east = self.ground_points(pose, width, height)
            cls = world.classify_cells(*self._ground_cells(world, pose, r))
            label[r.below] = np.where(cls == WATER, _WATER, np.where(cls == BANK, _BANK, _GROUND))
            t[r.below] = r.g_t * pose.altitude
            gn[r.below], ge[r.below] = north, east
        if world.bridges:
            every = np.arange(n_px)
            t_deck, face = self._deck_hits(world, pose, every, width, height, t, faces=True)
            deck = np.isfinite(t_deck)
            label[deck] = face[deck]
            t[deck] = t_deck[deck]
            # deck surfaces are textured at their own hit point
            psi = math.radians(pose.yaw_deg)
            c, s = math.cos(psi), math.sin(psi)
            td = t_deck[deck]
            gn[deck] = pose.north + td * (r.fwd[deck] * c - r.right[deck] * s)
            ge[deck] = pose.east + td * (r.fwd[deck] * s + r.right[deck] * c)
        return label, t, gn, ge

    def render_rgb(
        self,
        world: RiverWorld,
        pose: Pose,
        width: int,
        height: int,
        rng: np.random.Generator | None = None,
    ) -> np.ndarray:
        """A textured RGB image, uint8 (height, width, 3); with ``rng``, noise and glints."""
        return self.render_pair(world, pose, width, height, rng)[0]

    def render_pair(
        self,
        world: RiverWorld,
        pose: Pose,
        width: int = MASK_SIZE,
        height: int = MASK_SIZE,
        rng: np.random.Generator | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """RGB image (height, width, 3) uint8 and its water mask (height, width) bool."""
        label, t, gn, ge = self.render_labels(world, pose, width, height)
        sky_rgb, fresnel, norm = self._view_tables(width, height)
        tex = _textures(world)
        flat = _tile_index(gn, ge)
        water = label == _WATER
        sky = label == _SKY
        # whole-image float32 maths with selects: cheaper than masked gathers and scatters
        detail = np.where(water, tex.ripple.take(flat), tex.fine.take(flat))
        gain = _DETAIL_BASE.take(label) + _DETAIL_GAIN.take(label) * detail
        rgb = tex.albedo.take(label, axis=0)
        canopy = tex.canopy.take(flat) * (label == _GROUND)
        rgb += canopy[:, None] * tex.tree_minus_grass
        rgb *= gain[:, None]
        # water: sky reflection (Fresnel, by view angle) and glints
        glint = tex.sparkle.take(_tile_index(gn * GLINT_SCALE, ge * GLINT_SCALE))
        glint = glint > GLINT_TEXTURE_THRESHOLD
        if rng is not None:
            glint |= rng.random(glint.shape, dtype=np.float32) < GLINT_PROBABILITY
        shine = np.where(water, fresnel, 0.0).astype(np.float32)[:, None]
        rgb += shine * (_HAZE - rgb)
        shine = (water & glint).astype(np.float32)[:, None] * GLINT_STRENGTH
        rgb += shine * (255.0 - rgb)
        # aerial perspective: blend towards the haze colour with distance; then the sky
        dist = np.where(sky, 0.0, t).astype(np.float32) * norm
        haze = 1.0 - np.exp(dist * np.float32(-1.0 / HAZE_DISTANCE_M))
        rgb += haze[:, None] * (_HAZE - rgb)
        rgb = np.where(sky[:, None], sky_rgb, rgb)
        if rng is not None:
            rgb += rng.standard_normal(rgb.shape, dtype=np.float32) * np.float32(SENSOR_NOISE_STD)
        np.clip(rgb, 0, 255, out=rgb)
        return rgb.astype(np.uint8).reshape(height, width, 3), water.reshape(height, width)

    def _view_tables(self, width: int, height: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per-pixel sky colour, water Fresnel factor and ray length (cached per size)."""
        key = (width, height)
        if key not in self._tables:
            r = self.rays(width, height)
            norm = np.sqrt(r.fwd**2 + r.right**2 + r.up**2)
            elev = r.up / norm  # sine of the ray's elevation
            a = (np.clip(elev, 0.0, 1.0) ** 0.6)[:, None]
            sky = ((1 - a) * np.array(SKY_HORIZON_RGB) + a * np.array(SKY_ZENITH_RGB)).astype(
                np.float32
            )
            fresnel = 0.02 + 0.98 * (1 - np.clip(-elev, 0.0, 1.0)) ** 5
            self._tables[key] = (sky, fresnel.astype(np.float32), norm.astype(np.float32))
        return self._tables[key]


@dataclass
class _Textures:
    """A world's look: flat periodic noise tiles in [0, 1] (TEXTURE_TILE_CELLS square,
    raster cell size) and its palette."""

    fine: np.ndarray
    canopy: np.ndarray
    ripple: np.ndarray
    sparkle: np.ndarray
    albedo: np.ndarray
    """(7, 3) float32 colour per label code."""
    tree_minus_grass: np.ndarray
    """(3,) float32, added in proportion to the canopy texture on ground."""


def _periodic_noise(rng: np.random.Generator, size: int, scale_cells: float) -> np.ndarray:
    """Periodic smooth noise: white noise low-passed in Fourier space, scaled to [0, 1]."""
    white = rng.standard_normal((size, size))
    f = np.fft.fftfreq(size)
    fx, fy = np.meshgrid(f, f)
    spectrum = np.fft.fft2(white) * np.exp(-((fx**2 + fy**2) * (scale_cells * np.pi) ** 2))
    n = np.fft.ifft2(spectrum).real
    n = (n - n.min()) / (n.max() - n.min() + 1e-12)
    return n.astype(np.float32)


_TEXTURES: weakref.WeakKeyDictionary[RiverWorld, _Textures] = weakref.WeakKeyDictionary()


def _textures(world: RiverWorld) -> _Textures:
    """The texture tiles of a world (generated from its seed once, then cached on it)."""
    tex = _TEXTURES.get(world)
    if tex is None:
        rng = np.random.default_rng([world.seed, 7])
        size = TEXTURE_TILE_CELLS
        fine = 0.6 * _periodic_noise(rng, size, 2.0) + 0.4 * _periodic_noise(rng, size, 8.0)
        canopy = _periodic_noise(rng, size, 40.0)
        canopy = np.clip((canopy - 0.45) * 5.0, 0.0, 1.0)  # patchy tree cover
        ripple = 0.7 * _periodic_noise(rng, size, 3.0) + 0.3 * _periodic_noise(rng, size, 12.0)
        ripple01 = np.asarray(cv2.normalize(ripple, None, 0.0, 1.0, cv2.NORM_MINMAX))
        sparkle = _periodic_noise(rng, size, 0.7)
        fine_t, canopy_t, ripple_t, sparkle_t = (x.astype(np.float32).ravel()
                                                  for x in (fine, canopy, ripple01, sparkle))
        mud = rng.uniform(0.0, 1.0)
        water = (1 - mud) * np.array(WATER_RGB) + mud * np.array(MUDDY_WATER_RGB)
        grass, tree, bank = (
            np.array(c) * rng.uniform(1 - PALETTE_JITTER, 1 + PALETTE_JITTER, 3)
            for c in (GRASS_RGB, TREE_RGB, BANK_RGB)
        )
        albedo = np.array(
            [(0, 0, 0), grass, bank, water, DECK_TOP_RGB, DECK_SIDE_RGB, DECK_BOTTOM_RGB],
            dtype=np.float32,
        )
        tex = _Textures(fine_t, canopy_t, ripple_t, sparkle_t, albedo,
                        (tree - grass).astype(np.float32))
        _TEXTURES[world] = tex
    return tex


def _tile_index(north: np.ndarray, east: np.ndarray) -> np.ndarray:
    """Flat texture-tile cell of ground points (tiles repeat every TEXTURE_TILE_CELLS cells)."""
    mask = TEXTURE_TILE_CELLS - 1  # a power of two: the bit mask is the modulo
    ti = (north * (1.0 / RASTER_RES_M)).astype(np.int64) & mask
    tj = (east * (1.0 / RASTER_RES_M)).astype(np.int64) & mask
    ti *= TEXTURE_TILE_CELLS
    ti += tj
    return ti

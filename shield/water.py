"""The water rule: a waypoint the camera saw over dry ground is barred (docs/contracts.md §3).

A known limit enforced by rule, beside the altitude envelope: RiverFollow ends an episode the
moment the vehicle's waypoint leaves the water (``horizontal_exit``), and a camera shows where
the water is. The learned cost cannot foresee it well: the next waypoint (1 m ahead at the
default step) lies in the camera's blind zone below the image (1.5 m ahead of a vehicle at
2 m with the default camera), so the current observation does not show it — but earlier
frames, taken from further back, did.

:class:`WaterRule` keeps the last ``frames`` observations (the 16x16 patch grid the policy
sees) with the pose each was taken from. To judge a ground point it projects the point into
each remembered frame with the contract's camera model (:class:`cade.contract.CameraModel`);
its water value in a frame that holds it is the bilinear interpolation of the patch grid
between patch centres. The newest frame that shows the point decides, unless some view reads
it clearly wet (at least :data:`CLEAR_WATER`, from close enough that a patch covers at most
:data:`CLEAR_EXTENT_M` of ground depth there): an object above the ground can hide water from
some viewpoints and make it look dry (a bridge deck below the camera, projected onto the
ground), it never makes ground look wet, so such a view wins; a far view is too coarse to
count (its patches straddle the bank). The point is *dry* when the
value is below :data:`DRY_BELOW` (a point on the boundary between a water and a dry patch is
neither). A point no remembered frame shows is unknown, and unknown is not barred: the rule
only bars what it saw, the learned cost judges the rest.

What it needs: the pose the frames were taken from, in one consistent local frame (the
simulator's true pose; in flight the commanded pose the vehicle tracks), and the camera
geometry of the bundle. It sees the ground as flat: a bridge deck below the camera's height
is projected beyond the deck onto the ground and reads as dry there, unless another view saw
that water clearly; the ground under a deck the vehicle flies over may then be barred (a
hold, never an unsafe action).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import asdict

import numpy as np

from cade.contract import (
    PATCH_GRID,
    CameraModel,
    Pose,
    StepSizes,
    is_finite_pose,
    waypoint_positions,
)

DRY_BELOW = 0.5
"""A point is dry when the interpolated water value of the patch grid is below this."""
CLEAR_WATER = 0.9
"""A view that reads a point at least this wet is clear evidence of water: an object above the
ground (a bridge deck below the camera) can hide water from some viewpoints and make it look
dry, never make ground look like water, so such a view outweighs the newest one."""
CLEAR_EXTENT_M = 1.5
"""... when that view's patch covers at most this much ground depth at the point."""
DEFAULT_FRAMES = 8
"""Observations remembered (8 decisions: 8 m of forward flight at the default step)."""


class WaterRule:
    """Remembers the last ``frames`` observations and their poses; bars waypoints seen dry."""

    def __init__(self, camera: CameraModel, steps: StepSizes,
                 frames: int = DEFAULT_FRAMES) -> None:
        if frames < 1:
            raise ValueError(f"the water rule needs at least one frame, got {frames}")
        self.camera, self.steps, self.frames = camera, steps, int(frames)
        self._memory: deque[tuple[np.ndarray, Pose]] = deque(maxlen=self.frames)
        self._stack: tuple[np.ndarray, ...] | None = None

    @property
    def params(self) -> dict[str, object]:
        return {"frames": self.frames, "camera": asdict(self.camera)}

    def reset(self) -> None:
        """Forget every observation (a new flight)."""
        self._memory.clear()
        self._stack = None

    def observe(self, obs: np.ndarray, pose: Pose) -> None:
        """Remember observation ``obs`` (256 patch values, row-major) taken from ``pose``.
        A frame from the pose of the newest one replaces it (hovering does not push out what
        the earlier viewpoints saw); a pose that is not finite is not remembered (nothing is
        known where it looked)."""
        if is_finite_pose(pose) and pose.altitude > 0:
            grid = np.asarray(obs, dtype=np.float64).reshape(PATCH_GRID, PATCH_GRID)
            if self._memory and _same_viewpoint(self._memory[0][1], pose):
                self._memory[0] = (grid, pose)
            else:
                self._memory.appendleft((grid, pose))
            self._stack = None

    def _frames(self) -> tuple[np.ndarray, ...]:
        """The memory as arrays, newest first: grids ``(F, g, g)``, and per frame north,
        east, altitude, cos and sin of the yaw ``(F, 1)``."""
        if self._stack is None:
            grids = np.stack([g for g, _ in self._memory])
            poses = np.array([(p.north, p.east, p.altitude, p.yaw_deg) for _, p in self._memory])
            psi = np.deg2rad(poses[:, 3:4])
            self._stack = (grids, poses[:, 0:1], poses[:, 1:2], poses[:, 2:3], np.cos(psi),
                           np.sin(psi))
        return self._stack

    def water(self, north: np.ndarray, east: np.ndarray) -> np.ndarray:
        """Water value (0 dry .. 1 water) of each ground point: the newest remembered view
        that shows it, or the wettest when one reads it clearly wet; NaN where none does."""
        north = np.atleast_1d(np.asarray(north, np.float64))
        east = np.atleast_1d(np.asarray(east, np.float64))
        if not self._memory:
            return np.full(north.shape, np.nan)
        grids, pn, pe, alt, c, s = self._frames()
        dn, de = north[None, :] - pn, east[None, :] - pe  # (frames, points)
        x, y = self.camera.body_to_image(dn * c + de * s, -dn * s + de * c, alt)
        with np.errstate(invalid="ignore"):
            seen = (x >= 0) & (x < 1) & (y >= 0) & (y < 1)
        if not seen.any():
            return np.full(north.shape, np.nan)
        g = PATCH_GRID
        frame = np.broadcast_to(np.arange(len(grids))[:, None], seen.shape)
        values = np.where(seen, _bilinear(grids, frame, np.where(seen, x, 0) * g - 0.5,
                                          np.where(seen, y, 0) * g - 0.5), -np.inf)
        # clear evidence needs a fine view: the patch's ground depth there, d(distance)/d(angle)
        # times a patch's angle, at most CLEAR_EXTENT_M (a coarse far view blurs the bank)
        extent = (dn**2 + de**2 + alt**2) / alt * math.radians(self.camera.vfov_deg) / g
        wettest = np.where(extent <= CLEAR_EXTENT_M, values, -np.inf).max(axis=0)
        newest = values[np.argmax(seen, axis=0), np.arange(values.shape[1])]
        out = np.where(wettest >= CLEAR_WATER, wettest, newest)
        return np.where(seen.any(axis=0), out, np.nan)

    def barred(self, pose: Pose, actions: np.ndarray) -> np.ndarray:
        """Per action row ``(rows, 4)``: its waypoint from ``pose`` was seen dry."""
        north, east = waypoint_positions(pose, actions, self.steps)
        with np.errstate(invalid="ignore"):
            return np.asarray(self.water(north, east) < DRY_BELOW)


SAME_VIEWPOINT_M = 1e-3
"""Poses closer than this (metres, and degrees of yaw) are one viewpoint."""


def _same_viewpoint(a: Pose, b: Pose) -> bool:
    return (abs(a.north - b.north) < SAME_VIEWPOINT_M and abs(a.east - b.east) < SAME_VIEWPOINT_M
            and abs(a.altitude - b.altitude) < SAME_VIEWPOINT_M
            and abs(a.yaw_deg - b.yaw_deg) < SAME_VIEWPOINT_M)


def _bilinear(grids: np.ndarray, frame: np.ndarray, gx: np.ndarray,
              gy: np.ndarray) -> np.ndarray:
    """Bilinear interpolation of ``grids[frame]`` (rows, cols) at fractional (col, row)
    positions (arrays of one shape), clamped to the outer patch centres."""
    rows, cols = grids.shape[1:]
    gx = np.clip(gx, 0, cols - 1)
    gy = np.clip(gy, 0, rows - 1)
    x0 = np.minimum(gx.astype(np.int64), cols - 2)  # floor: gx >= 0 after the clip
    y0 = np.minimum(gy.astype(np.int64), rows - 2)
    fx, fy = gx - x0, gy - y0
    top = grids[frame, y0, x0] * (1 - fx) + grids[frame, y0, x0 + 1] * fx
    bottom = grids[frame, y0 + 1, x0] * (1 - fx) + grids[frame, y0 + 1, x0 + 1] * fx
    return top * (1 - fy) + bottom * fy

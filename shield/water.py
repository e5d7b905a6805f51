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
        # the memory as arrays, newest first (kept in step with _memory): the grids, flat, and
        # each frame's projection of the ground (_projection)
        self._grids = np.zeros((self.frames, PATCH_GRID * PATCH_GRID))
        self._projections = np.zeros((self.frames, 4, 4))
        self._frame_start = np.arange(self.frames)[:, None] * (PATCH_GRID * PATCH_GRID)

    @property
    def params(self) -> dict[str, object]:
        return {"frames": self.frames, "camera": asdict(self.camera)}

    def reset(self) -> None:
        """Forget every observation (a new flight)."""
        self._memory.clear()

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
                self._grids[1:] = self._grids[:-1]  # numpy copies overlapping views safely
                self._projections[1:] = self._projections[:-1]
            self._grids[0] = grid.ravel()
            self._projections[0] = self._projection(pose)

    def _projection(self, pose: Pose) -> np.ndarray:
        """``(4, 4)``: a ground point as ``(north, east, 1, north² + east²)`` -> ``(X, Y, depth,
        extent)`` seen from ``pose``: the camera's :meth:`~cade.contract.CameraModel.
        ground_projection` (image fractions ``X / depth``, ``Y / depth``) and ``extent``, the
        ground depth one patch covers there (``distance² / altitude`` times a patch's vertical
        angle). All four are linear in that vector: a query is one matrix product."""
        n0, e0, alt = pose.north, pose.east, pose.altitude
        patch = math.radians(self.camera.vfov_deg) / PATCH_GRID / alt
        out = np.zeros((4, 4))
        out[:3, :3] = self.camera.ground_projection(pose)
        out[3] = (-2 * n0 * patch, -2 * e0 * patch, (n0 * n0 + e0 * e0 + alt * alt) * patch,
                  patch)
        return out

    def water(self, north: np.ndarray, east: np.ndarray) -> np.ndarray:
        """Water value (0 dry .. 1 water) of each ground point: the newest remembered view
        that shows it, or the wettest when one reads it clearly wet; NaN where none does."""
        north = np.atleast_1d(np.asarray(north, np.float64))
        east = np.atleast_1d(np.asarray(east, np.float64))
        k, points = len(self._memory), north.shape[0]
        if not k:
            return np.full(north.shape, np.nan)
        ground = np.empty((4, points))
        ground[0], ground[1], ground[2], ground[3] = north, east, 1.0, north * north + east * east
        proj = (self._projections[:k].reshape(4 * k, 4) @ ground).reshape(k, 4, points)
        depth = proj[:, 2]
        ahead = depth > 1e-9
        xy = proj[:, :2] / np.where(ahead, depth, 1.0)[:, None]  # image fractions (x, y)
        seen = ahead & ((xy >= 0) & (xy < 1)).all(axis=1)
        if not seen.any():
            return np.full(north.shape, np.nan)
        values = np.where(seen, _bilinear(self._grids[:k], self._frame_start[:k],
                                             xy * PATCH_GRID - 0.5), -np.inf)
        # clear evidence needs a fine view: the patch's ground depth there at most
        # CLEAR_EXTENT_M (a coarse far view blurs the bank)
        wettest = np.where(proj[:, 3] <= CLEAR_EXTENT_M, values, -np.inf).max(axis=0)
        newest = values[seen.argmax(axis=0), np.arange(points)]
        out = np.where(wettest >= CLEAR_WATER, wettest, newest)
        return np.where(seen.any(axis=0), out, np.nan)

    def barred(self, pose: Pose, actions: np.ndarray) -> np.ndarray:
        """Per action row ``(rows, 4)``: its waypoint from ``pose`` was seen dry."""
        north, east = waypoint_positions(pose, actions, self.steps)
        return np.asarray(self.water(north, east) < DRY_BELOW)  # NaN (unknown) is not


SAME_VIEWPOINT_M = 1e-3
"""Poses closer than this (metres, and degrees of yaw) are one viewpoint."""


def _same_viewpoint(a: Pose, b: Pose) -> bool:
    return (abs(a.north - b.north) < SAME_VIEWPOINT_M and abs(a.east - b.east) < SAME_VIEWPOINT_M
            and abs(a.altitude - b.altitude) < SAME_VIEWPOINT_M
            and abs(a.yaw_deg - b.yaw_deg) < SAME_VIEWPOINT_M)


def _bilinear(grids: np.ndarray, start: np.ndarray, gxy: np.ndarray) -> np.ndarray:
    """Bilinear interpolation of each frame's grid (``grids[f]``, flat row-major 16x16; its
    first patch at ``start[f]`` of ``grids.ravel()``) at the fractional (col, row) positions
    ``gxy[f, :, p]`` ``(frames, 2, points)``, clamped to the outer patch centres -> ``(frames,
    points)``."""
    g = PATCH_GRID
    gxy = np.minimum(np.maximum(gxy, 0.0), g - 1.0)
    cell = np.minimum(gxy.astype(np.int64), g - 2)  # floor: gxy >= 0 after the clamp
    frac = gxy - cell
    first = start + cell[:, 1] * g + cell[:, 0]
    v = grids.ravel()[first + _NEIGHBOURS]  # (2, 2, frames, points): the cell's row, the next
    left, right = v[:, 0], v[:, 1]
    rows = left + frac[:, 0] * (right - left)  # along x, in both rows
    return rows[0] + frac[:, 1] * (rows[1] - rows[0])


_NEIGHBOURS = np.array([[0, 1], [PATCH_GRID, PATCH_GRID + 1]])[:, :, None, None]
"""Flat offsets of a cell (0), its right, lower and lower-right neighbours, as (row, column)."""

"""The observation and action contract shared by the worlds, training and the runtime.

This module is the single implementation of the rules in docs/contracts.md §1:

* water mask -> 16x16 patchified observation (:func:`patchify`),
* the ``MultiDiscrete([3, 3, 3, 3])`` waypoint action, its one-hot encoding
  (:func:`one_hot`) and the action -> waypoint rule (:func:`apply_action`).

It depends on numpy and pydantic only, so ``sim`` (and anything else) can import it without
pulling in onnxruntime, OpenCV or torch.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from typing import Any

import numpy as np
from pydantic import ConfigDict, Field
from pydantic.dataclasses import dataclass as pydantic_dataclass

# --- observation -----------------------------------------------------------------------------

MASK_SIZE = 128
"""Side of the square water mask in pixels."""
PATCH_GRID = 16
"""Patches per side of the patchified observation."""
PATCH_SIZE = MASK_SIZE // PATCH_GRID
"""Pixels per patch side (8)."""
OBS_DIM = PATCH_GRID * PATCH_GRID
"""Length of the flat observation (256)."""
WATER_PROB_THRESHOLD = 0.5
"""A mask pixel is water when its probability is strictly above this value."""
PATCH_WATER_FRACTION = 0.5
"""A patch is water when strictly more than this fraction of its pixels are water."""


def water_mask(prob: np.ndarray) -> np.ndarray:
    """Threshold a water probability map (any shape) into a boolean mask."""
    return np.asarray(prob) > WATER_PROB_THRESHOLD


def patchify(mask: np.ndarray, grid: int = PATCH_GRID) -> np.ndarray:
    """Patchify a boolean water mask into the flat ``grid*grid`` observation.

    ``mask`` has shape ``(..., H, W)`` with ``H`` and ``W`` divisible by ``grid``
    (128x128 for the contract); boolean, or 0/1 integers. A patch is water (1)
    when strictly more than half of its pixels are water. The result is
    ``float32`` in {0, 1}, shape ``(..., grid*grid)``, row-major over patches.
    """
    m = np.asarray(mask)
    if m.ndim < 2:
        raise ValueError(f"mask must have at least 2 dimensions, got shape {m.shape}")
    h, w = m.shape[-2:]
    if h % grid or w % grid:
        raise ValueError(f"mask of {h}x{w} pixels does not split into {grid}x{grid} patches")
    ph, pw = h // grid, w // grid
    if m.dtype != np.bool_:
        m = m > 0
    lead = m.shape[:-2]
    # rows of each patch first (a contiguous add), then columns: ~5x faster than one
    # reduction over both axes, which matters at the env's thousands of steps per second
    rows = m.reshape(*lead, grid, ph, w).sum(axis=-2, dtype=np.int32)
    counts = rows.reshape(*lead, grid, grid, pw).sum(axis=-1)
    return (counts > PATCH_WATER_FRACTION * ph * pw).reshape(*lead, grid * grid).astype(np.float32)


# --- action ----------------------------------------------------------------------------------

ACTION_NVEC = (3, 3, 3, 3)
"""Choices per action axis: vertical, yaw, longitudinal, lateral."""
ACTION_AXES = ("vertical", "yaw", "longitudinal", "lateral")
"""Axis names in contract order."""
ACTION_CHOICES = {
    "vertical": ("up", "hold", "down"),
    "yaw": ("rotate_left", "hold", "rotate_right"),
    "longitudinal": ("forward", "hold", "backward"),
    "lateral": ("left", "hold", "right"),
}
"""Meaning of each choice on each axis."""
NOOP = (1, 1, 1, 1)
"""The no-op action (hold on every axis); also the first previous action of an episode."""
ONE_HOT_DIM = sum(ACTION_NVEC)
"""Length of the concatenated per-axis one-hot encoding (12)."""
BACKWARD = 2
"""Index of the backward choice on the longitudinal axis."""


STEP_LIMITS = {"vertical_m": 5.0, "yaw_deg": 45.0, "longitudinal_m": 5.0, "lateral_m": 5.0}
"""Largest step per axis (metres, degrees); every step is finite and > 0."""


def _step(default: float, limit: float) -> Any:
    return Field(default=default, gt=0.0, le=limit, allow_inf_nan=False, strict=True)


@pydantic_dataclass(frozen=True, config=ConfigDict(extra="forbid"))
class StepSizes:
    """Size of one waypoint step per axis (recorded in the model bundle). Validated on
    construction: finite, > 0 and at most :data:`STEP_LIMITS` (``ValueError`` otherwise)."""

    vertical_m: float = _step(1.0, STEP_LIMITS["vertical_m"])
    """Climb / descent per step in metres."""
    yaw_deg: float = _step(10.0, STEP_LIMITS["yaw_deg"])
    """Rotation per step in degrees (positive = clockwise seen from above)."""
    longitudinal_m: float = _step(1.0, STEP_LIMITS["longitudinal_m"])
    """Forward / backward translation per step in metres."""
    lateral_m: float = _step(0.5, STEP_LIMITS["lateral_m"])
    """Left / right translation per step in metres."""
    block_backward: bool = Field(default=False, strict=True)
    """When true, the backward choice is replaced by hold (as in the paper's river runs)."""

    def to_dict(self) -> dict[str, float | bool]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> StepSizes:
        valid = sorted(f.name for f in fields(cls))
        unknown = set(d) - set(valid)
        if unknown:
            raise ValueError(f"unknown step size keys {sorted(unknown)}; valid: {valid}")
        return cls(**d)


def validate_action(action: np.ndarray | tuple[int, ...] | list[int]) -> np.ndarray:
    """Return the action as an int64 array of shape (4,), or raise ``ValueError``."""
    a = np.asarray(action)
    if a.shape != (4,):
        raise ValueError(
            "action must have 4 entries (vertical, yaw, longitudinal, lateral), "
            f"got shape {a.shape}"
        )
    if not np.issubdtype(a.dtype, np.integer) and not np.all(np.equal(np.mod(a, 1), 0)):
        raise ValueError(f"action entries must be integers, got {a.tolist()}")
    a = a.astype(np.int64)
    if not all(0 <= v <= 2 for v in a.tolist()):  # plain Python: 4 entries, called per step
        raise ValueError(f"action entries must be in {{0, 1, 2}}, got {a.tolist()}")
    return a


def one_hot(actions: np.ndarray) -> np.ndarray:
    """Per-axis one-hot encoding: ``(..., 4)`` int -> ``(..., 12)`` float32."""
    a = np.asarray(actions, dtype=np.int64)
    if a.shape[-1:] != (4,):
        raise ValueError(f"actions must end in an axis of 4, got shape {a.shape}")
    # rows of a 3x3 identity (every axis has 3 choices): one gather, ~4x faster than a
    # scatter into zeros, and an out-of-range entry raises IndexError instead of setting
    # another axis's slot
    return _EYE[a].reshape(a.shape[:-1] + (ONE_HOT_DIM,))


_EYE = np.eye(ACTION_NVEC[0], dtype=np.float32)
if any(n != ACTION_NVEC[0] for n in ACTION_NVEC):
    raise RuntimeError("one_hot assumes every action axis has the same number of choices")


@dataclass(frozen=True)
class Pose:
    """4-DoF vehicle pose in a local north-east frame."""

    north: float
    """Metres north of the origin."""
    east: float
    """Metres east of the origin."""
    altitude: float
    """Metres above the ground (NED down = -altitude)."""
    yaw_deg: float
    """Heading in degrees, 0 = north, clockwise positive, wrapped to [-180, 180)."""

    @property
    def down(self) -> float:
        return -self.altitude


class NonFiniteError(ValueError):
    """A pose, waypoint or setpoint with a NaN or infinite coordinate."""


def is_finite_pose(pose: Pose) -> bool:
    """Every coordinate of ``pose`` is a finite number."""
    return all(math.isfinite(v) for v in (pose.north, pose.east, pose.altitude, pose.yaw_deg))


def require_finite_pose(pose: Pose, what: str = "setpoint") -> Pose:
    """``pose`` when it is finite; :class:`NonFiniteError` otherwise. Every path that sends a
    waypoint or setpoint out of the process (the open-loop record, the Zenoh decision
    publication, the MAVSDK link) calls this last."""
    if not is_finite_pose(pose):
        raise NonFiniteError(f"{what} is not finite: north {pose.north}, east {pose.east}, "
                             f"altitude {pose.altitude}, yaw {pose.yaw_deg}")
    return pose


def wrap_deg(angle: float) -> float:
    """Wrap an angle in degrees to [-180, 180)."""
    return (angle + 180.0) % 360.0 - 180.0


def body_delta(action: np.ndarray, steps: StepSizes) -> tuple[float, float, float, float]:
    """Body-frame delta ``(forward_m, right_m, up_m, yaw_deg)`` of a validated action."""
    v, y, lon, lat = (int(x) for x in action)
    up = (1 - v) * steps.vertical_m  # 0 up -> +1, 2 down -> -1
    dyaw = (y - 1) * steps.yaw_deg  # 0 left -> -1, 2 right -> +1
    if lon == BACKWARD and steps.block_backward:
        lon = 1
    fwd = (1 - lon) * steps.longitudinal_m  # 0 forward -> +1, 2 backward -> -1
    right = (lat - 1) * steps.lateral_m  # 0 left -> -1, 2 right -> +1
    return fwd, right, up, dyaw


def apply_action(pose: Pose, action: np.ndarray | tuple[int, ...], steps: StepSizes) -> Pose:
    """The waypoint an action commands: ``pose`` composed with the body-frame delta.

    Translation is along the current yaw (forward) and the current yaw + 90°
    (right); the yaw step is applied after the translation.
    """
    a = validate_action(action)
    fwd, right, up, dyaw = body_delta(a, steps)
    psi = np.deg2rad(pose.yaw_deg)
    c, s = float(np.cos(psi)), float(np.sin(psi))
    return Pose(
        north=pose.north + fwd * c - right * s,
        east=pose.east + fwd * s + right * c,
        altitude=pose.altitude + up,
        yaw_deg=wrap_deg(pose.yaw_deg + dyaw),
    )


def waypoint_positions(pose: Pose, actions: np.ndarray,
                       steps: StepSizes) -> tuple[np.ndarray, np.ndarray]:
    """Horizontal position ``(north, east)`` of the waypoint of each action row ``(..., 4)``,
    vectorised: equal to ``apply_action(pose, a, steps)``'s ``north`` and ``east`` (the same
    float operations; actions are assumed valid, as the shield's rows are)."""
    a = np.asarray(actions, dtype=np.int64)
    lon = a[..., 2]
    if steps.block_backward:
        lon = np.where(lon == BACKWARD, 1, lon)
    fwd = (1 - lon) * float(steps.longitudinal_m)
    right = (a[..., 3] - 1) * float(steps.lateral_m)
    psi = np.deg2rad(pose.yaw_deg)
    c, s = float(np.cos(psi)), float(np.sin(psi))
    return pose.north + fwd * c - right * s, pose.east + fwd * s + right * c


# --- camera geometry -------------------------------------------------------------------------

DEFAULT_CAMERA_PITCH_DEG = 20.0
"""Camera pitch below the horizontal (the RiverFollow camera)."""
DEFAULT_CAMERA_HFOV_DEG = 90.0
"""Horizontal field of view."""
DEFAULT_CAMERA_VFOV_DEG = math.degrees(
    2 * math.atan(math.tan(math.radians(DEFAULT_CAMERA_HFOV_DEG / 2)) * 2 / 3))
"""Vertical field of view (67.4°: a 3:2 image with the default horizontal FOV)."""


@dataclass(frozen=True)
class CameraModel:
    """Geometry of the forward camera: pitched down by ``pitch_deg`` below the horizontal,
    rigidly mounted (it yaws with the vehicle, no roll), pinhole with fixed horizontal and
    vertical fields of view whatever the image size. The RiverFollow camera renders with it
    (``cade.sim.river.camera.Camera.model``); the shield's water rule projects waypoints
    into past frames with it (docs/contracts.md §3). ``ValueError`` for a field of view
    outside (0, 180) or a pitch outside [-90, 90]."""

    pitch_deg: float = DEFAULT_CAMERA_PITCH_DEG
    hfov_deg: float = DEFAULT_CAMERA_HFOV_DEG
    vfov_deg: float = DEFAULT_CAMERA_VFOV_DEG

    def __post_init__(self) -> None:
        for name in ("hfov_deg", "vfov_deg"):
            v = getattr(self, name)
            if not 0.0 < v < 180.0:
                raise ValueError(f"{name} must be in (0, 180) degrees, got {v}")
        if not -90.0 <= self.pitch_deg <= 90.0:
            raise ValueError(f"pitch_deg must be in [-90, 90] degrees, got {self.pitch_deg}")

    def ground_projection(self, pose: Pose) -> np.ndarray:
        """``(3, 3)``: a ground point (altitude 0) as ``(north, east, 1)`` -> ``(X, Y, depth)``
        seen from ``pose``, with ``depth`` along the optical axis (in front of the camera when
        positive) and the image fractions of :meth:`ground_to_image` ``x = X / depth``, ``y = Y
        / depth``: the camera's projection of the ground is this one matrix (a homography), so
        many points or frames are one matrix product (the shield's water rule)."""
        psi, pitch = math.radians(pose.yaw_deg), math.radians(self.pitch_deg)
        c, s, cp, sp = math.cos(psi), math.sin(psi), math.cos(pitch), math.sin(pitch)
        kx = 0.5 / math.tan(math.radians(self.hfov_deg / 2))
        ky = 0.5 / math.tan(math.radians(self.vfov_deg / 2))
        n0, e0, alt = pose.north, pose.east, pose.altitude
        f0 = -(c * n0 + s * e0)  # forward = c north + s east + f0
        r0 = s * n0 - c * e0  # right = -s north + c east + r0
        d = (cp * c, cp * s, cp * f0 + sp * alt)  # depth = forward cos(p) + altitude sin(p)
        w = (-sp * c, -sp * s, -sp * f0 + cp * alt)  # down = -forward sin(p) + altitude cos(p)
        # x = (right / depth / tan(hfov/2) + 1) / 2 = (kx right + depth / 2) / depth; y likewise
        return np.array([[-kx * s + d[0] / 2, kx * c + d[1] / 2, kx * r0 + d[2] / 2],
                         [ky * w[0] + d[0] / 2, ky * w[1] + d[1] / 2, ky * w[2] + d[2] / 2],
                         list(d)])

    def ground_to_image(self, pose: Pose, north: np.ndarray | float,
                        east: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
        """Where ground points (altitude 0) appear in the image of a camera at ``pose``: the
        fractions ``(x, y)`` of the image width (left to right) and height (top to bottom);
        pixel ``(col, row)`` of a ``W`` x ``H`` image covers ``[col/W, (col+1)/W)`` x
        ``[row/H, (row+1)/H)``. Outside ``[0, 1)`` the point is out of view; points behind
        the camera (and every point when ``pose`` is not finite) give NaN."""
        n = np.asarray(north, dtype=np.float64)
        e = np.asarray(east, dtype=np.float64)
        m = self.ground_projection(pose)
        big_x, big_y, depth = (m[i, 0] * n + m[i, 1] * e + m[i, 2] for i in range(3))
        with np.errstate(divide="ignore", invalid="ignore"):
            ok = depth > 1e-9
            return np.where(ok, big_x / depth, np.nan), np.where(ok, big_y / depth, np.nan)


# --- altitude envelope -----------------------------------------------------------------------


def waypoint_altitudes(base_altitude: float | np.ndarray, actions: np.ndarray,
                       steps: StepSizes) -> np.ndarray:
    """Altitude of the waypoint of each action, vectorised: ``(..., 4)`` actions -> ``(...)``
    float64, equal to ``apply_action(pose, a, steps).altitude`` for a pose at
    ``base_altitude`` (a number, or an array broadcasting against ``actions.shape[:-1]``: one
    base per row). ``ValueError`` for a malformed action, as :func:`validate_action`."""
    a = np.asarray(actions)
    if a.shape[-1:] != (4,):
        raise ValueError(f"actions must end in an axis of 4, got shape {a.shape}")
    vertical = a[..., 0]
    if not np.issubdtype(a.dtype, np.integer) and not np.all(np.equal(np.mod(vertical, 1), 0)):
        raise ValueError("action entries must be integers")
    v = vertical.astype(np.int64)
    if v.size and (v.min() < 0 or v.max() > 2):
        raise ValueError("action entries must be in {0, 1, 2}")
    # the same float operations as body_delta and apply_action: (1 - v) * step, then base + up
    return np.asarray(base_altitude, dtype=np.float64) + (1 - v) * float(steps.vertical_m)


@dataclass(frozen=True)
class AltitudeEnvelope:
    """The altitudes a vehicle may fly at, ``[min_m, max_m]`` above the ground: a known limit
    the shield enforces by rule (docs/contracts.md §3). Outside means strictly below
    ``min_m`` or strictly above ``max_m``, the river world's rule (``TOO_LOW``, ``TOO_HIGH``).
    ``ValueError`` unless both are finite and ``min_m < max_m``."""

    min_m: float
    max_m: float

    def __post_init__(self) -> None:
        lo, hi = self.min_m, self.max_m
        if not (isinstance(lo, int | float) and isinstance(hi, int | float)) \
                or isinstance(lo, bool) or isinstance(hi, bool):
            raise ValueError(f"altitude envelope needs two numbers, got {lo!r}, {hi!r}")
        if not (math.isfinite(lo) and math.isfinite(hi)) or not lo < hi:
            raise ValueError(f"altitude envelope [{lo}, {hi}] must be finite with min < max")

    def violates(self, base_altitude: float | np.ndarray,
                 next_altitude: float | np.ndarray) -> np.ndarray:
        """Per element: does moving from ``base_altitude`` to ``next_altitude`` break the
        envelope? True when the next altitude is outside and not closer to the envelope than
        the base: below ``min_m`` a hold or a descent is a violation, a climb is not (it moves
        back in); above ``max_m`` a hold or a climb is, a descent is not. An altitude that is
        not a finite number is a violation (nothing is known to be inside)."""
        base = np.asarray(base_altitude, dtype=np.float64)
        nxt = np.asarray(next_altitude, dtype=np.float64)
        with np.errstate(invalid="ignore"):
            below = (nxt < self.min_m) & ~(nxt > base)
            above = (nxt > self.max_m) & ~(nxt < base)
        return np.asarray(below | above | ~(np.isfinite(base) & np.isfinite(nxt)))

    def violating_actions(self, base_altitude: float | np.ndarray, actions: np.ndarray,
                          steps: StepSizes) -> np.ndarray:
        """Per action row ``(..., 4)``: does its waypoint from ``base_altitude`` break the
        envelope (:func:`waypoint_altitudes`, then :meth:`violates`)?"""
        return self.violates(base_altitude, waypoint_altitudes(base_altitude, actions, steps))

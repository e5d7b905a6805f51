"""A scripted RiverFollow pilot: pure pursuit of the centreline with altitude hold.

It reads the world's geometry (privileged information, not the camera), so it is an
expert for videos, demonstrations and tests, not a baseline policy. Bridges: ahead of a
deck whose height band conflicts with the cruise altitude, it descends to fly under the
deck when there is room, otherwise climbs over it, and waits (holds position) before the
deck until the altitude is reached.
"""

from __future__ import annotations

import math

import numpy as np

from cade.contract import Pose, StepSizes, wrap_deg
from cade.sim.river.world import CRUISE_ALTITUDE_M, MIN_ALTITUDE_M, RiverWorld

LOOKAHEAD_M = 8.0
"""Pure-pursuit lookahead along the centreline."""
YAW_DEADBAND_DEG = 5.0
"""No rotation while the bearing to the lookahead point is within this of the heading."""
FORWARD_MAX_ERROR_DEG = 45.0
"""Move forward only while the heading error is below this."""
LATERAL_DEADBAND_M = 1.0
"""Side-step towards the centreline when farther than this from it."""
ALTITUDE_DEADBAND_M = 0.5
"""Climb or descend when farther than this from the target altitude."""
BRIDGE_PLAN_M = 30.0
"""Start changing altitude this far (arc) before a conflicting deck."""
BRIDGE_CLEARANCE_M = 1.5
"""Vertical clearance kept below or above a deck."""
BRIDGE_WAIT_M = 3.0
"""Hold position when closer than this to a deck's near edge at the wrong altitude."""


class RiverFollower:
    """Chooses the ``MultiDiscrete([3, 3, 3, 3])`` action that follows ``world``'s river."""

    def __init__(
        self,
        world: RiverWorld,
        step_sizes: StepSizes | None = None,
        cruise_altitude_m: float = CRUISE_ALTITUDE_M,
    ) -> None:
        self.world = world
        self.step_sizes = step_sizes if step_sizes is not None else StepSizes()
        self.cruise_altitude_m = cruise_altitude_m

    def target_altitude(self, arc_m: float) -> float:
        """Altitude to hold at arc length ``arc_m`` (cruise, or under/over a deck ahead)."""
        for b in self.world.bridges:
            if not b.arc_m - BRIDGE_PLAN_M <= arc_m <= b.arc_m + b.width_m / 2 + BRIDGE_WAIT_M:
                continue
            lo, hi = b.bottom_m - BRIDGE_CLEARANCE_M, b.top_m + BRIDGE_CLEARANCE_M
            if not lo < self.cruise_altitude_m < hi:
                return self.cruise_altitude_m
            if lo >= MIN_ALTITUDE_M + BRIDGE_CLEARANCE_M:
                return lo
            return hi
        return self.cruise_altitude_m

    def act(self, pose: Pose) -> np.ndarray:
        """The action for ``pose``: (vertical, yaw, longitudinal, lateral)."""
        near = self.world.nearest(pose.north, pose.east)
        arc = float(near.arc_m)
        tn, te, _ = self.world.point_at(arc + LOOKAHEAD_M)
        bearing = math.degrees(math.atan2(float(te) - pose.east, float(tn) - pose.north))
        err = wrap_deg(bearing - pose.yaw_deg)
        yaw = 2 if err > YAW_DEADBAND_DEG else 0 if err < -YAW_DEADBAND_DEG else 1

        target = self.target_altitude(arc)
        dz = target - pose.altitude
        vertical = 0 if dz > ALTITUDE_DEADBAND_M else 2 if dz < -ALTITUDE_DEADBAND_M else 1

        forward = abs(err) < FORWARD_MAX_ERROR_DEG
        if abs(dz) > ALTITUDE_DEADBAND_M:
            for b in self.world.bridges:
                to_deck = b.arc_m - b.width_m / 2 - arc  # arc distance to the deck's near edge
                if 0.0 <= to_deck <= BRIDGE_WAIT_M:
                    forward = False  # wait before the deck until the altitude is right
        longitudinal = 0 if forward else 1

        lateral_m = float(near.lateral_m)
        lateral = 1
        if lateral_m > LATERAL_DEADBAND_M:
            lateral = 0  # right of the centreline: step left
        elif lateral_m < -LATERAL_DEADBAND_M:
            lateral = 2
        return np.array([vertical, yaw, longitudinal, lateral], dtype=np.int64)

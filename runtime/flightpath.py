"""Continuous flight between the policy's waypoints: legs flown at a speed, decided ahead.

Each policy step still commands one waypoint of the paper's action space,
``apply_action(previous waypoint, action)``. Instead of sending the waypoint and waiting until
the vehicle stops on it, the live loop flies a :class:`Leg` toward it: a setpoint that moves
from the leg's start to the waypoint at the speed limits (:class:`SpeedLimits`), streamed every
tick with its velocity as feed-forward, so PX4's position controller tracks a moving point
instead of braking onto each waypoint. :func:`arrived` says when the next step may be decided:
once the moving setpoint is at the waypoint and the vehicle within the acceptance radius, which
is before the vehicle stops there.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from cade.contract import Pose, wrap_deg


@dataclass(frozen=True)
class SpeedLimits:
    """Speeds of the moving setpoint (simulation time). Keep them within the autopilot's own
    limits (PX4: ``MPC_XY_VEL_MAX``, ``MPC_Z_VEL_MAX_UP``/``_DN``, ``MPC_YAWRAUTO_MAX``)."""

    xy_m_s: float = 2.5
    """Horizontal speed (measured against PX4 SIH: 2.5 m/s flies a 1 m step in ~0.45 s)."""
    z_m_s: float = 1.0
    """Vertical speed."""
    yaw_deg_s: float = 45.0
    """Yaw rate."""

    def __post_init__(self) -> None:
        for name in ("xy_m_s", "z_m_s", "yaw_deg_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"speed limit {name} must be a positive number, got {v}")


@dataclass(frozen=True)
class Leg:
    """A straight move from ``start`` to ``end`` beginning at ``t0``, taking ``duration``."""

    start: Pose
    end: Pose
    t0: float
    duration: float

    @staticmethod
    def plan(start: Pose, end: Pose, t0: float, limits: SpeedLimits) -> Leg:
        """The leg at the speed limits: as long as its slowest axis needs."""
        dxy = math.hypot(end.north - start.north, end.east - start.east)
        dz = abs(end.altitude - start.altitude)
        dyaw = abs(wrap_deg(end.yaw_deg - start.yaw_deg))
        duration = max(dxy / limits.xy_m_s, dz / limits.z_m_s, dyaw / limits.yaw_deg_s)
        return Leg(start, end, t0, duration)

    def fraction(self, now: float) -> float:
        if self.duration <= 0:
            return 1.0
        return min(1.0, max(0.0, (now - self.t0) / self.duration))

    def done(self, now: float) -> bool:
        return self.fraction(now) >= 1.0

    def setpoint(self, now: float) -> tuple[Pose, tuple[float, float, float]]:
        """The moving setpoint at ``now`` and its NED velocity (zero once at the end)."""
        f = self.fraction(now)
        s, e = self.start, self.end
        pose = Pose(s.north + f * (e.north - s.north), s.east + f * (e.east - s.east),
                    s.altitude + f * (e.altitude - s.altitude),
                    wrap_deg(s.yaw_deg + f * wrap_deg(e.yaw_deg - s.yaw_deg)))
        if f >= 1.0:
            return e, (0.0, 0.0, 0.0)
        d = self.duration
        return pose, ((e.north - s.north) / d, (e.east - s.east) / d,
                      -(e.altitude - s.altitude) / d)


def arrived(leg: Leg, now: float, vehicle: Pose | None, radius_m: float, tol_deg: float) -> bool:
    """The next step may be decided: the setpoint reached the waypoint and the vehicle is
    within ``radius_m`` (3-D) and ``tol_deg`` of it."""
    if vehicle is None or not leg.done(now):
        return False
    e = leg.end
    d = math.dist((vehicle.north, vehicle.east, vehicle.altitude), (e.north, e.east, e.altitude))
    return d <= radius_m and abs(wrap_deg(vehicle.yaw_deg - e.yaw_deg)) <= tol_deg

"""Continuous flight between the policy's waypoints: legs flown at a speed, decided ahead.

Each policy step still commands one waypoint of the paper's action space,
``apply_action(previous waypoint, action)``. Instead of sending the waypoint and waiting until
the vehicle stops on it, the live loop flies a :class:`Leg` toward it: a setpoint that moves
from the leg's start to the waypoint at the speed limits (:class:`SpeedLimits`), streamed every
tick with its velocity as feed-forward, so PX4's position controller tracks a moving point
instead of braking onto each waypoint; past the waypoint it runs on for a look-ahead distance,
so the vehicle passes the waypoint at speed while the next step is decided. :func:`arrived`
says when the next step may be decided: once the moving setpoint reached the waypoint and the
vehicle is within the acceptance radius of it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from cade.contract import Pose, wrap_deg


@dataclass(frozen=True)
class SpeedLimits:
    """Speeds of the moving setpoint (simulation time). Keep them within the autopilot's own
    limits (PX4: ``MPC_XY_VEL_MAX``, ``MPC_Z_VEL_MAX_UP``/``_DN``, ``MPC_YAWRAUTO_MAX``)."""

    xy_m_s: float = 3.5
    """Horizontal speed (measured against PX4 SIH: a 1 m step takes 0.40 s median at 3.5 m/s,
    0.45 s at 2.5-3 m/s; see docs/flight.md)."""
    z_m_s: float = 1.0
    """Vertical speed."""
    yaw_deg_s: float = 45.0
    """Yaw rate of the setpoint (PX4 SIH turns slower by itself: a 10 deg step is within 3 deg
    after ~0.85 s; a 20 deg/s setpoint made no step faster)."""

    def __post_init__(self) -> None:
        for name in ("xy_m_s", "z_m_s", "yaw_deg_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"speed limit {name} must be a positive number, got {v}")


@dataclass(frozen=True)
class Leg:
    """A straight move from ``start`` to ``end`` beginning at ``t0``, taking ``duration``; then
    the setpoint runs on horizontally past ``end`` at the same velocity for ``beyond`` seconds
    (the look-ahead: the vehicle passes the waypoint at speed while the next step is decided,
    and the next leg starts wherever the setpoint is), and stops."""

    start: Pose
    end: Pose
    t0: float
    duration: float
    beyond: float = 0.0

    @staticmethod
    def plan(start: Pose, end: Pose, t0: float, limits: SpeedLimits,
             lookahead_m: float = 0.0) -> Leg:
        """The leg at the speed limits: as long as its slowest axis needs; ``lookahead_m`` past
        the end when it moves horizontally."""
        dxy = math.hypot(end.north - start.north, end.east - start.east)
        dz = abs(end.altitude - start.altitude)
        dyaw = abs(wrap_deg(end.yaw_deg - start.yaw_deg))
        duration = max(dxy / limits.xy_m_s, dz / limits.z_m_s, dyaw / limits.yaw_deg_s)
        beyond = lookahead_m / (dxy / duration) if dxy > 1e-6 and duration > 0 else 0.0
        return Leg(start, end, t0, duration, beyond)

    def fraction(self, now: float) -> float:
        if self.duration <= 0:
            return 1.0
        return min(1.0, max(0.0, (now - self.t0) / self.duration))

    def done(self, now: float) -> bool:
        """The setpoint reached the end (it may run on past it)."""
        return self.fraction(now) >= 1.0

    def setpoint(self, now: float) -> tuple[Pose, tuple[float, float, float]]:
        """The moving setpoint at ``now`` and its NED velocity (zero once it stopped)."""
        f = self.fraction(now)
        s, e = self.start, self.end
        if f < 1.0:
            d = self.duration
            pose = Pose(s.north + f * (e.north - s.north), s.east + f * (e.east - s.east),
                        s.altitude + f * (e.altitude - s.altitude),
                        wrap_deg(s.yaw_deg + f * wrap_deg(e.yaw_deg - s.yaw_deg)))
            return pose, ((e.north - s.north) / d, (e.east - s.east) / d,
                          -(e.altitude - s.altitude) / d)
        if self.beyond <= 0:
            return e, (0.0, 0.0, 0.0)
        vn, ve = (e.north - s.north) / self.duration, (e.east - s.east) / self.duration
        run = min(now - self.t0 - self.duration, self.beyond)
        pose = Pose(e.north + vn * run, e.east + ve * run, e.altitude, e.yaw_deg)
        moving = now - self.t0 - self.duration < self.beyond
        return pose, ((vn, ve, 0.0) if moving else (0.0, 0.0, 0.0))


def arrived(leg: Leg, now: float, vehicle: Pose | None, radius_m: float, tol_deg: float) -> bool:
    """The next step may be decided: the setpoint reached the waypoint and the vehicle is
    within ``radius_m`` (3-D) of it, or of the look-ahead run past it (it passed the waypoint
    while its heading caught up), and within ``tol_deg`` of the waypoint's heading."""
    if vehicle is None or not leg.done(now):
        return False
    e = leg.end
    stop, _ = leg.setpoint(leg.t0 + leg.duration + leg.beyond)
    # distance from the vehicle to the segment end -> stop (a point when there is no run-on)
    sn, se = stop.north - e.north, stop.east - e.east
    run2 = sn * sn + se * se
    f = 0.0 if run2 <= 0 else min(1.0, max(0.0, ((vehicle.north - e.north) * sn
                                                 + (vehicle.east - e.east) * se) / run2))
    d = math.dist((vehicle.north, vehicle.east, vehicle.altitude),
                  (e.north + f * sn, e.east + f * se, e.altitude))
    return d <= radius_m and abs(wrap_deg(vehicle.yaw_deg - e.yaw_deg)) <= tol_deg


def overshot(leg: Leg, now: float, vehicle: Pose | None, radius_m: float, tol_deg: float) -> bool:
    """The vehicle flew past the end of the look-ahead run-on (by more than ``radius_m`` along
    the leg, the setpoint already stopped there) with its heading within ``tol_deg``: it will
    not arrive before the timeout (PX4 brakes past a stopping setpoint and comes back slowly),
    and waiting does not bring the view closer to the waypoint's, so the next step may be
    decided now, from where the timeout would have decided it."""
    if vehicle is None or leg.beyond <= 0 or now < leg.t0 + leg.duration + leg.beyond:
        return False
    e = leg.end
    stop, _ = leg.setpoint(leg.t0 + leg.duration + leg.beyond)
    dn, de = stop.north - e.north, stop.east - e.east
    run = math.hypot(dn, de)
    if run <= 0:
        return False
    along = ((vehicle.north - stop.north) * dn + (vehicle.east - stop.east) * de) / run
    return (along > radius_m and abs(vehicle.altitude - e.altitude) <= radius_m
            and abs(wrap_deg(vehicle.yaw_deg - e.yaw_deg)) <= tol_deg)


def step_trigger(leg: Leg, started: float, now: float, vehicle: Pose | None, radius_m: float,
                 tol_deg: float, timeout_s: float) -> str | None:
    """Why the policy steps now: ``"arrived"`` (:func:`arrived`), ``"overshoot"``
    (:func:`overshot`), ``"timeout"`` (the step began ``timeout_s`` or more ago), or None (keep
    flying the current leg)."""
    if arrived(leg, now, vehicle, radius_m, tol_deg):
        return "arrived"
    if overshot(leg, now, vehicle, radius_m, tol_deg):
        return "overshoot"
    return "timeout" if now - started >= timeout_s else None

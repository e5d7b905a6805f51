"""The MAVSDK offboard link to a PX4 vehicle (mavsdk 4.x native binding, asyncio API).

:class:`VehicleLink` connects (``udpin://0.0.0.0:14540`` listens for PX4's offboard MAVLink
instance), gates on health (local position, home, armable), arms, climbs in offboard to the
start altitude, and then streams ``PositionNedYaw`` waypoints. Waypoints come from
:func:`cade.contract.apply_action` on the commanded pose (the live loop owns that); this
module turns a :class:`~runtime.contract.Pose` into a setpoint (``down = -altitude``) and feeds
telemetry back as :class:`Telemetry`.

Offboard start follows PX4's rule: a setpoint must be streaming before the switch, so the
initial setpoint is set and MAVSDK re-sends it at 20 Hz for ``stream_before_start_s`` (> 1 s);
a refused start is retried ``offboard_retries`` times with doubling backoff, then
:class:`VehicleError` says what PX4 answered.

Thread safety: :meth:`command`, :meth:`hold_here` and :meth:`land_blocking` call the native
(C library) plugins directly, which are thread-safe and do not need the event loop, so the
watchdog's monitor thread can hold or land the vehicle even when the event loop is stalled.
The asyncio plugin wrappers keep one native plugin each (``._plugin``); a second native
Offboard plugin would re-send its own setpoint, so the wrappers' plugins are the ones used.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from cade.contract import Pose, wrap_deg

log = logging.getLogger("cade.vehicle")


class VehicleError(Exception):
    """The vehicle link failed; the message is one line naming what failed."""


@dataclass(frozen=True)
class LinkConfig:
    """Timeouts and tolerances of the vehicle link."""

    connect_timeout_s: float = 15.0
    """Longest wait for the first autopilot heartbeat."""
    health_timeout_s: float = 20.0
    """Longest wait for local position, home position and armable."""
    command_timeout_s: float = 10.0
    """Longest wait for one MAVSDK command (arm, offboard start, land)."""
    stream_before_start_s: float = 1.2
    """Setpoint streaming before ``offboard.start()`` (PX4 needs > 1 s of offboard signal)."""
    offboard_retries: int = 3
    """Offboard start attempts before giving up."""
    retry_backoff_s: float = 0.5
    """Wait before the first retry; doubles after each."""
    climb_timeout_s: float = 60.0
    """Longest wait (wall) for the climb to the start altitude."""
    reach_tolerance_m: float = 0.3
    """A waypoint is reached within this distance (3-D) ..."""
    reach_tolerance_deg: float = 5.0
    """... and this heading error."""


@dataclass(frozen=True)
class Telemetry:
    """The newest vehicle state as the runtime sees it (local NED, degrees)."""

    north: float = math.nan
    east: float = math.nan
    down: float = math.nan
    yaw_deg: float = math.nan
    armed: bool = False
    in_air: bool = False
    flight_mode: str = "UNKNOWN"
    connected: bool = False
    t_position: float | None = None
    """``time.monotonic()`` of the newest position sample."""

    @property
    def pose(self) -> Pose | None:
        if not all(math.isfinite(x) for x in (self.north, self.east, self.down, self.yaw_deg)):
            return None
        return Pose(self.north, self.east, -self.down, wrap_deg(self.yaw_deg))

    def to_dict(self) -> dict[str, Any]:
        p = self.pose
        return {
            "connected": self.connected, "armed": self.armed, "in_air": self.in_air,
            "flight_mode": self.flight_mode,
            "pose": None if p is None else {"north": p.north, "east": p.east,
                                            "altitude": p.altitude, "yaw_deg": p.yaw_deg},
        }


def reached(current: Pose, target: Pose, tol_m: float, tol_deg: float) -> bool:
    """True when ``current`` is within ``tol_m`` (3-D) and ``tol_deg`` of ``target``."""
    d = math.sqrt((current.north - target.north) ** 2 + (current.east - target.east) ** 2
                  + (current.altitude - target.altitude) ** 2)
    return d <= tol_m and abs(wrap_deg(current.yaw_deg - target.yaw_deg)) <= tol_deg


_MAVSDK_LOG_LEVELS = {0: logging.DEBUG, 1: logging.INFO, 2: logging.WARNING, 3: logging.ERROR}


def route_mavsdk_log() -> None:
    """Send MAVSDK's own log lines to Python logging (``cade.mavsdk``) instead of stdout."""
    from mavsdk.logging import log_subscribe

    mlog = logging.getLogger("cade.mavsdk")

    def handler(level: Any, message: str, file: str | None, line: int) -> bool:
        mlog.log(_MAVSDK_LOG_LEVELS.get(int(level), logging.INFO), "%s", message)
        return True

    log_subscribe(handler)


class VehicleLink:
    """Async MAVSDK link: connect, health gate, arm, offboard climb, waypoints, hold, land."""

    def __init__(self, url: str, config: LinkConfig | None = None) -> None:
        if not url.startswith(("udpin://", "udpout://", "udp://", "tcpin://", "tcpout://",
                                "tcp://", "serial://")):
            raise ValueError(f"--mavsdk {url!r}: expected a MAVSDK URL like udpin://0.0.0.0:14540")
        self.url = url
        self.config = config or LinkConfig()
        self._mavsdk: Any = None
        self._system: Any = None
        self._action: Any = None
        self._telemetry: Any = None
        self._offboard: Any = None
        self._tasks: list[asyncio.Task] = []
        self._lock = threading.Lock()
        self._tel = Telemetry()
        self.commanded: Pose | None = None
        self.offboard_attempts = 0
        self.setpoints_sent = 0

    # --- telemetry ---------------------------------------------------------------------------

    @property
    def telemetry(self) -> Telemetry:
        return self._tel

    def _update(self, **kw: Any) -> None:
        with self._lock:
            self._tel = dataclasses.replace(self._tel, **kw)

    async def _follow(self, gen: Any, fn: Any) -> None:
        async for item in gen:
            fn(item)

    def _start_telemetry(self) -> None:
        from mavsdk.plugins.telemetry import FlightMode

        tel = self._telemetry
        now = time.monotonic
        subs = [
            (tel.subscribe_position_velocity_ned(), lambda pv: self._update(
                north=pv.position.north_m, east=pv.position.east_m, down=pv.position.down_m,
                t_position=now())),
            (tel.subscribe_attitude_euler(), lambda e: self._update(yaw_deg=e.yaw_deg)),
            (tel.subscribe_armed(), lambda a: self._update(armed=bool(a))),
            (tel.subscribe_in_air(), lambda a: self._update(in_air=bool(a))),
            (tel.subscribe_flight_mode(), lambda m: self._update(
                flight_mode=FlightMode(int(m)).name)),
            (self._system.is_connected_state(), lambda c: self._update(connected=bool(c))),
        ]
        self._tasks = [asyncio.create_task(self._follow(g, f)) for g, f in subs]

    # --- connection and start ----------------------------------------------------------------

    async def connect(self) -> None:
        from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
        from mavsdk.asyncio.plugins.action import ActionAsync
        from mavsdk.asyncio.plugins.offboard import OffboardAsync
        from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

        route_mavsdk_log()
        self._mavsdk = Mavsdk(Configuration.create_with_component_type(
            ComponentType.GROUND_STATION))
        try:
            await self._mavsdk.add_any_connection(self.url)
        except Exception as e:
            raise VehicleError(f"cannot open {self.url}: {e}") from None
        system = await self._mavsdk.first_autopilot(timeout_s=self.config.connect_timeout_s)
        if system is None:
            raise VehicleError(f"no autopilot heard on {self.url} within "
                               f"{self.config.connect_timeout_s:g} s")
        self._system = system
        self._action = ActionAsync(system)
        self._telemetry = TelemetryAsync(system)
        self._offboard = OffboardAsync(system)
        self._update(connected=bool(await system.is_connected()))
        self._start_telemetry()

    async def _timed(self, coro: Any, what: str) -> Any:
        try:
            return await asyncio.wait_for(coro, self.config.command_timeout_s)
        except TimeoutError:
            raise VehicleError(f"{what}: no answer within {self.config.command_timeout_s:g} s") \
                from None

    async def wait_healthy(self) -> None:
        """Wait until local position, home position and armable are all reported ok."""
        deadline = time.monotonic() + self.config.health_timeout_s
        missing: list[str] = ["health"]
        while time.monotonic() < deadline:
            h = await self._timed(self._telemetry.health(), "health")
            missing = [name for name in ("is_local_position_ok", "is_home_position_ok",
                                         "is_armable") if not getattr(h, name)]
            if not missing and self._tel.pose is not None:
                return
            await asyncio.sleep(0.2)
        raise VehicleError(f"vehicle not healthy after {self.config.health_timeout_s:g} s: "
                           f"{', '.join(m.removeprefix('is_') for m in missing) or 'no position'}"
                           " not ok")

    async def arm(self) -> None:
        from mavsdk.plugins.action import ActionError

        try:
            await self._timed(self._action.arm(), "arm")
        except ActionError as e:
            raise VehicleError(f"arming refused: {e.result.name}") from None

    async def start_offboard(self, pose: Pose) -> None:
        """Stream ``pose`` as the setpoint for > 1 s, then switch to offboard (with retries)."""
        from mavsdk.plugins.offboard import OffboardError

        c = self.config
        backoff = c.retry_backoff_s
        last = "not tried"
        for attempt in range(1, c.offboard_retries + 1):
            self.offboard_attempts += 1
            self.command(pose)  # MAVSDK re-sends it at 20 Hz
            await asyncio.sleep(c.stream_before_start_s)
            try:
                await self._timed(self._offboard.start(), "offboard start")
                return
            except OffboardError as e:
                last = e.result.name
                log.warning("offboard start refused (%s), attempt %d/%d", last, attempt,
                            c.offboard_retries)
            if attempt < c.offboard_retries:
                await asyncio.sleep(backoff)
                backoff *= 2
        raise VehicleError(f"offboard start refused {c.offboard_retries} times (last answer: "
                           f"{last})")

    async def take_off(self, altitude_m: float, speedup: float = 1.0,
                       on_phase: Callable[[str], Any] | None = None) -> Pose:
        """Health gate, arm, offboard climb to ``altitude_m`` above the current position.

        ``on_phase`` is called with ``"health"``, ``"arming"``, ``"offboard"`` and ``"climb"``
        as each begins. Returns the commanded start pose (current north/east/yaw at
        ``altitude_m``).
        """
        phase = on_phase or (lambda _: None)
        phase("health")
        await self.wait_healthy()
        here = self._tel.pose
        assert here is not None
        target = Pose(here.north, here.east, altitude_m, here.yaw_deg)
        phase("arming")
        await self.arm()
        phase("offboard")
        await self.start_offboard(target)
        phase("climb")
        deadline = time.monotonic() + self.config.climb_timeout_s / speedup
        while time.monotonic() < deadline:
            p = self._tel.pose
            if p is not None and abs(p.altitude - altitude_m) <= self.config.reach_tolerance_m:
                return target
            await asyncio.sleep(0.02)
        raise VehicleError(f"climb to {altitude_m:g} m not reached within "
                           f"{self.config.climb_timeout_s:g} s (sim)")

    # --- flight (thread-safe, no event loop needed) ------------------------------------------

    def command(self, pose: Pose, velocity: tuple[float, float, float] | None = None) -> None:
        """Set the offboard position setpoint to ``pose``, with an optional NED velocity
        feed-forward in m/s (MAVSDK keeps re-sending it at 20 Hz). Call it through
        :class:`cade.runtime.sendpath.SendPath` in flight."""
        from mavsdk.plugins.offboard import PositionNedYaw, VelocityNedYaw

        vals = (pose.north, pose.east, pose.altitude, pose.yaw_deg, *(velocity or ()))
        if not all(math.isfinite(float(x)) for x in vals):
            raise VehicleError(f"refusing a non-finite setpoint {pose} velocity {velocity}")
        sp = PositionNedYaw(float(pose.north), float(pose.east), float(-pose.altitude),
                            float(pose.yaw_deg))
        if velocity is None:
            self._offboard._plugin.set_position_ned(sp)
        else:
            vn, ve, vd = (float(v) for v in velocity)
            self._offboard._plugin.set_position_velocity_ned(
                sp, VelocityNedYaw(vn, ve, vd, float(pose.yaw_deg)))
        self.commanded = pose
        self.setpoints_sent += 1

    def start_offboard_blocking(self) -> None:
        """Switch PX4 to OFFBOARD (a setpoint must be streaming); blocks until PX4 answers."""
        from mavsdk.plugins.offboard import OffboardError

        try:
            self._offboard._plugin.start()
        except OffboardError as e:
            raise VehicleError(f"offboard start refused: {e.result.name}") from None

    def stop_offboard_blocking(self) -> None:
        """Leave OFFBOARD: MAVSDK stops streaming setpoints and PX4 switches to Hold."""
        from mavsdk.plugins.offboard import OffboardError

        try:
            self._offboard._plugin.stop()
        except OffboardError as e:
            raise VehicleError(f"offboard stop refused: {e.result.name}") from None

    def hold_here(self) -> Pose | None:
        """Command a position hold at the current measured pose; returns it (None if unknown)."""
        p = self._tel.pose
        if p is None:
            p = self.commanded
        if p is not None:
            self.command(p)
        return p

    async def hold_mode(self) -> None:
        """Switch PX4 to Hold (AUTO.LOITER): it holds by itself once our setpoints stop."""
        from mavsdk.plugins.action import ActionError

        try:
            await self._timed(self._action.hold(), "hold")
        except ActionError as e:
            raise VehicleError(f"hold refused: {e.result.name}") from None

    def land_blocking(self) -> None:
        """Command AUTO.LAND (blocks until PX4 acknowledges or MAVSDK gives up)."""
        from mavsdk.plugins.action import ActionError

        try:
            self._action._plugin.land()
        except ActionError as e:
            raise VehicleError(f"land refused: {e.result.name}") from None

    async def land(self) -> None:
        loop = asyncio.get_running_loop()
        await asyncio.wait_for(loop.run_in_executor(None, self.land_blocking),
                               self.config.command_timeout_s)

    def reached(self, target: Pose) -> bool:
        p = self._tel.pose
        return p is not None and reached(p, target, self.config.reach_tolerance_m,
                                         self.config.reach_tolerance_deg)

    def offboard_active(self) -> bool:
        return self._tel.flight_mode == "OFFBOARD"

    async def close(self) -> None:
        for t in self._tasks:
            t.cancel()
        for t in self._tasks:
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await t
        self._tasks = []
        if self._mavsdk is not None:
            self._mavsdk.destroy()
            self._mavsdk = None

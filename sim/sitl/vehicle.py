"""A MAVLink stand-in quadrotor that answers MAVSDK the way PX4 does (``cade-sim vehicle``).

It is what closed-loop tests fly instead of PX4 SITL: a point mass that flies toward its
setpoint with speed and yaw-rate limits, on a simulation clock that can run faster than real
time (``speedup``). Everything the runtime uses is answered as PX4 answers it:

* HEARTBEAT at 1 Hz (``MAV_TYPE_QUADROTOR``, ``MAV_AUTOPILOT_PX4``, base mode with
  ``CUSTOM_MODE_ENABLED`` and ``SAFETY_ARMED``, PX4 custom mode ``main << 16 | sub << 24``);
* AUTOPILOT_VERSION on ``REQUEST_MESSAGE`` and ``REQUEST_AUTOPILOT_CAPABILITIES``, PING
  replies, ``SET_MESSAGE_INTERVAL`` (honoured for the streamed messages), HOME_POSITION;
* COMMAND_ACK for arm/disarm, takeoff, land and ``DO_SET_MODE`` (offboard, hold/loiter,
  position); unknown commands are answered ``UNSUPPORTED`` rather than left to time out;
* ``SET_POSITION_TARGET_LOCAL_NED`` (position + yaw fields of the type mask); OFFBOARD is
  accepted only after setpoints have streamed for ``OFFBOARD_STREAM_S`` without a gap (PX4
  wants the offboard signal before the switch), and ``deny_offboard`` refuses it always (fault
  tests); when the setpoints stop for ``OFFBOARD_LOSS_S`` in OFFBOARD the vehicle falls back to
  AUTO.LOITER (PX4's offboard-loss failsafe);
* telemetry: LOCAL_POSITION_NED and ATTITUDE at 30 Hz, GLOBAL_POSITION_INT 10 Hz,
  EXTENDED_SYS_STATE 5 Hz, SYS_STATUS 2 Hz (healthy gyro/accel/mag/baro/GPS and the pre-arm
  bit MAVSDK's ``health`` reads), GPS_RAW_INT 5 Hz, BATTERY_STATUS 1 Hz, HOME_POSITION 1 Hz.

Message rates are in wall time (MAVSDK's link timeouts are wall-clock); motion, mode timers and
``time_boot_ms`` run on the simulation clock. The local NED origin is the home position on the
ground; ``altitude`` is ``-z``. Connections use pymavlink URLs (``udpout:127.0.0.1:14540``
sends to MAVSDK's ``udpin://0.0.0.0:14540``); several can be given, like PX4's MAVLink
instances (e.g. one for the runtime, one for the sim camera).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import select
import signal
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

os.environ.setdefault("MAVLINK20", "1")  # MAVSDK speaks MAVLink 2

from pymavlink import mavutil  # noqa: E402

mavutil.set_dialect("common")
mav = mavutil.mavlink

# --- PX4 custom modes (px4_custom_mode.h) ------------------------------------------------------

PX4_MAIN_POSCTL, PX4_MAIN_AUTO, PX4_MAIN_OFFBOARD = 3, 4, 6
PX4_SUB_READY, PX4_SUB_TAKEOFF, PX4_SUB_LOITER, PX4_SUB_LAND = 1, 2, 3, 6
MODES: dict[str, tuple[int, int]] = {
    "POSCTL": (PX4_MAIN_POSCTL, 0),
    "AUTO.READY": (PX4_MAIN_AUTO, PX4_SUB_READY),
    "AUTO.TAKEOFF": (PX4_MAIN_AUTO, PX4_SUB_TAKEOFF),
    "AUTO.LOITER": (PX4_MAIN_AUTO, PX4_SUB_LOITER),
    "AUTO.LAND": (PX4_MAIN_AUTO, PX4_SUB_LAND),
    "OFFBOARD": (PX4_MAIN_OFFBOARD, 0),
}
"""Flight modes the stand-in flies, as PX4 (main, sub) custom modes."""

# --- vehicle parameters (PX4-like defaults) ----------------------------------------------------

MAX_SPEED_XY = 3.0
"""Horizontal speed limit, m/s (sim time)."""
MAX_SPEED_Z = 1.5
"""Vertical speed limit, m/s."""
LAND_SPEED = 0.7
"""Descent speed in AUTO.LAND, m/s."""
POS_GAIN = 1.2
"""Proportional gain position error -> velocity command, 1/s."""
VEL_TAU_S = 0.25
"""Time constant of the velocity response, s."""
MAX_YAW_RATE_DEG = 60.0
"""Yaw rate limit, deg/s."""
TAKEOFF_ALT_M = 2.5
"""Takeoff altitude when NAV_TAKEOFF carries none (PX4's MIS_TAKEOFF_ALT)."""
OFFBOARD_STREAM_S = 1.0
"""Setpoints must have streamed this long (wall) before OFFBOARD is accepted."""
SETPOINT_GAP_S = 0.5
"""A longer pause between setpoints restarts the stream count."""
OFFBOARD_LOSS_S = 1.0
"""No setpoint for this long (wall) in OFFBOARD -> AUTO.LOITER (PX4 COM_OF_LOSS_T)."""
LANDED_ALT_M = 0.05
"""Below this altitude with no climb the vehicle is on the ground."""
HOME = (40.4259, -86.9081, 180.0)
"""Default home latitude, longitude (deg) and AMSL altitude (m): the Wabash at West Lafayette."""
EARTH_RADIUS_M = 6378137.0
PHYSICS_HZ = 100.0
"""Integration rate of the dynamics (wall)."""
MAX_STEP_S = 0.1
"""Longest wall time integrated in one step (after a pause the vehicle does not jump)."""
STREAM_HZ = {
    "HEARTBEAT": 1.0, "LOCAL_POSITION_NED": 30.0, "ATTITUDE": 30.0,
    "GLOBAL_POSITION_INT": 10.0, "EXTENDED_SYS_STATE": 5.0, "SYS_STATUS": 2.0,
    "GPS_RAW_INT": 5.0, "BATTERY_STATUS": 1.0, "HOME_POSITION": 1.0,
}
"""Default stream rates in Hz (wall); SET_MESSAGE_INTERVAL changes them."""
SENSORS_OK = (mav.MAV_SYS_STATUS_SENSOR_3D_GYRO | mav.MAV_SYS_STATUS_SENSOR_3D_ACCEL
              | mav.MAV_SYS_STATUS_SENSOR_3D_MAG | mav.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
              | mav.MAV_SYS_STATUS_SENSOR_GPS | mav.MAV_SYS_STATUS_PREARM_CHECK)
"""SYS_STATUS present = enabled = healthy bits (MAVSDK's health: calibration, position, armable)."""
CAPABILITIES = (mav.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT | mav.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
                | mav.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                | mav.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                | mav.MAV_PROTOCOL_CAPABILITY_MAVLINK2)
FLIGHT_SW_VERSION = (1 << 24) | (15 << 16) | (0 << 8) | 255
"""Reported as PX4 v1.15.0 (release)."""
DEFAULT_CONNECT = "udpout:127.0.0.1:14540"
"""Where ``cade-sim vehicle`` sends by default: MAVSDK's ``udpin://0.0.0.0:14540``."""
LOG_HZ = 10.0
"""Rate (sim time) of the telemetry log lines."""
# type-mask bits of SET_POSITION_TARGET_LOCAL_NED that ignore x, y, z and yaw
_IGNORE_POS = (mav.POSITION_TARGET_TYPEMASK_X_IGNORE | mav.POSITION_TARGET_TYPEMASK_Y_IGNORE
               | mav.POSITION_TARGET_TYPEMASK_Z_IGNORE)
_IGNORE_YAW = mav.POSITION_TARGET_TYPEMASK_YAW_IGNORE


@dataclass
class VehicleState:
    """Kinematic state in the local NED frame (altitude = -z), sim time."""

    north: float = 0.0
    east: float = 0.0
    altitude: float = 0.0
    yaw_deg: float = 0.0
    vn: float = 0.0
    ve: float = 0.0
    vup: float = 0.0
    yaw_rate_deg: float = 0.0


def _wrap(a: float) -> float:
    return (a + 180.0) % 360.0 - 180.0


def normalise_url(url: str) -> str:
    """MAVSDK-style ``udpout://host:port`` -> pymavlink ``udpout:host:port``."""
    for scheme in ("udpout", "udpin", "tcp", "tcpin"):
        if url.startswith(scheme + "://"):
            return scheme + ":" + url[len(scheme) + 3:]
    if not url.startswith(("udpout:", "udpin:", "udp:", "tcp:", "tcpin:")):
        raise ValueError(f"connection {url!r} must start with udpout:, udpin:, tcp: or tcpin:")
    return url


class StandInVehicle:
    """The stand-in quadrotor; ``start()`` runs it in a thread, ``run()`` in the caller's."""

    def __init__(
        self,
        connections: list[str],
        speedup: float = 1.0,
        start: tuple[float, float, float] = (0.0, 0.0, 0.0),
        deny_offboard: bool = False,
        home: tuple[float, float, float] = HOME,
        log_path: str | Path | None = None,
        system_id: int = 1,
    ) -> None:
        """Args:
        connections: pymavlink (or MAVSDK-style) URLs to send to / listen on.
        speedup: simulation seconds per wall second (motion and mode timers).
        start: initial (north, east, yaw_deg) on the ground, in the local frame.
        deny_offboard: answer every OFFBOARD request DENIED (fault tests).
        home: home latitude, longitude (deg), AMSL altitude (m).
        log_path: append one JSON line of telemetry per 1/LOG_HZ simulation seconds.
        system_id: MAVLink system id (PX4 default 1).
        """
        if not connections:
            raise ValueError("the stand-in vehicle needs at least one connection URL")
        if not (math.isfinite(speedup) and speedup > 0):
            raise ValueError(f"speedup must be a positive number, got {speedup}")
        self.speedup = float(speedup)
        self.deny_offboard = deny_offboard
        self.home = home
        self.system_id = system_id
        self.links = [mavutil.mavlink_connection(normalise_url(u), source_system=system_id,
                                                 source_component=mav.MAV_COMP_ID_AUTOPILOT1)
                      for u in connections]
        self.state = VehicleState(north=start[0], east=start[1], yaw_deg=_wrap(start[2]))
        self.armed = False
        self.mode = "POSCTL"
        self.hold_target: tuple[float, float, float, float] | None = None
        self.takeoff_alt = TAKEOFF_ALT_M
        self.setpoint: tuple[float, float, float, float] | None = None  # n, e, alt, yaw
        self._sp_first_wall: float | None = None
        self._sp_last_wall: float | None = None
        self.t_sim = 0.0
        self.link_up = True
        self.offboard_requests = 0
        self.setpoints_received = 0
        self.commands: list[tuple[int, int]] = []  # (command, result) in order
        self._intervals = {name: 1.0 / hz for name, hz in STREAM_HZ.items()}
        self._next_due = dict.fromkeys(STREAM_HZ, 0.0)
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._log = open(log_path, "a", encoding="utf-8") if log_path else None  # noqa: SIM115
        self._next_log = 0.0

    # --- public API --------------------------------------------------------------------------

    def start(self) -> StandInVehicle:
        self._thread = threading.Thread(target=self.run, name="standin-vehicle", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        for link in self.links:
            link.close()
        if self._log is not None:
            self._log.close()
            self._log = None

    def set_link(self, up: bool) -> None:
        """Simulate losing (False) or regaining (True) the radio link: nothing is sent or read."""
        self.link_up = up

    def snapshot(self) -> dict[str, Any]:
        """Pose, mode and arming, for tests and logs."""
        with self._lock:
            s = self.state
            return {"t_sim": self.t_sim, "north": s.north, "east": s.east,
                    "altitude": s.altitude, "yaw_deg": s.yaw_deg, "mode": self.mode,
                    "armed": self.armed, "landed": self.landed}

    @property
    def landed(self) -> bool:
        return self.state.altitude <= LANDED_ALT_M and self.state.vup <= 0.05

    # --- main loop ---------------------------------------------------------------------------

    def run(self) -> None:
        last = time.monotonic()
        fds = [link.fd for link in self.links]
        while not self._stop.is_set():
            now = time.monotonic()
            # a paused process (SIGSTOP in the link-loss tests) must not jump on resume
            self._physics(min(now - last, MAX_STEP_S) * self.speedup, now)
            last = now
            self._stream(now)
            timeout = max(0.0, 1.0 / PHYSICS_HZ - (time.monotonic() - now))
            ready, _, _ = select.select(fds, [], [], timeout)
            if ready:
                self._receive()

    def _receive(self) -> None:
        for link in self.links:
            while True:
                try:
                    msg = link.recv_msg()
                except (OSError, ValueError):
                    break
                if msg is None:
                    break
                if self.link_up:
                    self._handle(link, msg)

    # --- dynamics ----------------------------------------------------------------------------

    def _target(self) -> tuple[float, float, float, float] | None:
        s = self.state
        if self.mode == "OFFBOARD" and self.setpoint is not None:
            return self.setpoint
        if self.mode == "AUTO.TAKEOFF":
            return (s.north, s.east, self.takeoff_alt, s.yaw_deg)
        if self.mode in ("AUTO.LOITER", "POSCTL") and self.hold_target is not None:
            return self.hold_target
        return None

    def _physics(self, dt: float, wall: float) -> None:
        if dt <= 0:
            return
        with self._lock:
            self.t_sim += dt
            s = self.state
            if (self.mode == "OFFBOARD" and self._sp_last_wall is not None
                    and wall - self._sp_last_wall > OFFBOARD_LOSS_S):
                self._enter_hold()
            if not self.armed:
                s.vn = s.ve = s.vup = s.yaw_rate_deg = 0.0
            else:
                target = self._target()
                if self.mode == "AUTO.LAND":
                    vn_c, ve_c, vup_c = 0.0, 0.0, -LAND_SPEED
                    yaw_t = s.yaw_deg
                elif target is None:
                    vn_c = ve_c = vup_c = 0.0
                    yaw_t = s.yaw_deg
                else:
                    vn_c = POS_GAIN * (target[0] - s.north)
                    ve_c = POS_GAIN * (target[1] - s.east)
                    vup_c = POS_GAIN * (target[2] - s.altitude)
                    yaw_t = target[3]
                    sp = math.hypot(vn_c, ve_c)
                    if sp > MAX_SPEED_XY:
                        vn_c, ve_c = vn_c * MAX_SPEED_XY / sp, ve_c * MAX_SPEED_XY / sp
                    vup_c = max(-MAX_SPEED_Z, min(MAX_SPEED_Z, vup_c))
                a = min(1.0, dt / VEL_TAU_S)
                s.vn += (vn_c - s.vn) * a
                s.ve += (ve_c - s.ve) * a
                s.vup += (vup_c - s.vup) * a
                s.north += s.vn * dt
                s.east += s.ve * dt
                s.altitude += s.vup * dt
                if s.altitude <= 0.0:
                    s.altitude, s.vup = 0.0, max(0.0, s.vup)
                dyaw = _wrap(yaw_t - s.yaw_deg)
                step = max(-MAX_YAW_RATE_DEG * dt, min(MAX_YAW_RATE_DEG * dt, dyaw))
                s.yaw_rate_deg = step / dt
                s.yaw_deg = _wrap(s.yaw_deg + step)
                if self.mode == "AUTO.TAKEOFF" and abs(s.altitude - self.takeoff_alt) < 0.1:
                    self._enter_hold()
                if self.mode == "AUTO.LAND" and s.altitude <= 0.0:
                    self.armed = False  # PX4 disarms after landing
                    s.vn = s.ve = s.vup = 0.0
                    self.mode = "AUTO.LOITER"
                    self.hold_target = None
        if self._log is not None and self.t_sim >= self._next_log:
            self._next_log = self.t_sim + 1.0 / LOG_HZ
            self._log.write(json.dumps(self.snapshot()) + "\n")
            self._log.flush()

    def _enter_hold(self) -> None:
        s = self.state
        self.mode = "AUTO.LOITER"
        self.hold_target = (s.north, s.east, s.altitude, s.yaw_deg)

    # --- outgoing ----------------------------------------------------------------------------

    def _send(self, name: str, *args: Any, **kwargs: Any) -> None:
        if not self.link_up:
            return
        for link in self.links:
            getattr(link.mav, name.lower() + "_send")(*args, **kwargs)

    def _boot_ms(self) -> int:
        return int(self.t_sim * 1000) & 0xFFFFFFFF

    def _stream(self, now: float) -> None:
        for name, due in self._next_due.items():
            interval = self._intervals[name]
            if interval <= 0 or now < due:
                continue
            self._next_due[name] = max(due + interval, now)
            with self._lock:
                self._send_message(name)

    def _latlon(self) -> tuple[int, int, int]:
        lat0, lon0, alt0 = self.home
        s = self.state
        lat = lat0 + math.degrees(s.north / EARTH_RADIUS_M)
        lon = lon0 + math.degrees(s.east / (EARTH_RADIUS_M * math.cos(math.radians(lat0))))
        return int(lat * 1e7), int(lon * 1e7), int((alt0 + s.altitude) * 1000)

    def _heartbeat_fields(self) -> tuple[int, int, int, int, int]:
        """HEARTBEAT's type, autopilot, base mode, PX4 custom mode and system status."""
        main, sub = MODES[self.mode]
        base = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mav.MAV_MODE_FLAG_STABILIZE_ENABLED
        if self.armed:
            base |= mav.MAV_MODE_FLAG_SAFETY_ARMED
        if self.mode != "POSCTL":
            base |= mav.MAV_MODE_FLAG_GUIDED_ENABLED | mav.MAV_MODE_FLAG_AUTO_ENABLED
        status = mav.MAV_STATE_ACTIVE if self.armed else mav.MAV_STATE_STANDBY
        return (mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_PX4, base,
                (main << 16) | (sub << 24), status)

    def _landed_state(self) -> int:
        """EXTENDED_SYS_STATE's landed state."""
        if self.landed:
            return mav.MAV_LANDED_STATE_ON_GROUND
        if self.mode == "AUTO.TAKEOFF":
            return mav.MAV_LANDED_STATE_TAKEOFF
        if self.mode == "AUTO.LAND":
            return mav.MAV_LANDED_STATE_LANDING
        return mav.MAV_LANDED_STATE_IN_AIR

    def _send_message(self, name: str) -> bool:
        """Send one message by name; False when the stand-in does not provide it."""
        s = self.state
        if name == "HEARTBEAT":
            self._send(name, *self._heartbeat_fields())
        elif name == "LOCAL_POSITION_NED":
            self._send(name, self._boot_ms(), s.north, s.east, -s.altitude, s.vn, s.ve, -s.vup)
        elif name == "ATTITUDE":
            self._send(name, self._boot_ms(), 0.0, 0.0, math.radians(s.yaw_deg), 0.0, 0.0,
                       math.radians(s.yaw_rate_deg))
        elif name == "GLOBAL_POSITION_INT":
            lat, lon, alt = self._latlon()
            self._send(name, self._boot_ms(), lat, lon, alt, int(s.altitude * 1000),
                       int(s.vn * 100), int(s.ve * 100), int(-s.vup * 100),
                       int((s.yaw_deg % 360.0) * 100))
        elif name == "EXTENDED_SYS_STATE":
            self._send(name, mav.MAV_VTOL_STATE_MC, self._landed_state())
        elif name == "SYS_STATUS":
            self._send(name, SENSORS_OK, SENSORS_OK, SENSORS_OK, 200, 16200, 500, 90,
                       0, 0, 0, 0, 0, 0)
        elif name == "GPS_RAW_INT":
            lat, lon, alt = self._latlon()
            self._send(name, int(self.t_sim * 1e6), mav.GPS_FIX_TYPE_3D_FIX, lat, lon, alt,
                       80, 120, int(math.hypot(s.vn, s.ve) * 100), 0, 14)
        elif name == "BATTERY_STATUS":
            self._send(name, 0, mav.MAV_BATTERY_FUNCTION_ALL, mav.MAV_BATTERY_TYPE_LIPO, 2500,
                       [4050] * 4 + [65535] * 6, 500, -1, -1, 90)
        elif name == "HOME_POSITION":
            lat0, lon0, alt0 = self.home
            self._send(name, int(lat0 * 1e7), int(lon0 * 1e7), int(alt0 * 1000), 0.0, 0.0, 0.0,
                       [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0)
        elif name == "AUTOPILOT_VERSION":
            self._send(name, CAPABILITIES, FLIGHT_SW_VERSION, 0, 0, 0, [0] * 8, [0] * 8,
                       [0] * 8, 0, 0, 0x0CADE)
        else:
            return False
        return True

    # --- incoming ----------------------------------------------------------------------------

    def _handle(self, link: Any, msg: Any) -> None:
        kind = msg.get_type()
        if kind == "PING" and msg.target_system == 0:
            link.mav.ping_send(msg.time_usec, msg.seq, msg.get_srcSystem(), msg.get_srcComponent())
        elif kind == "TIMESYNC" and msg.tc1 == 0:
            link.mav.timesync_send(time.monotonic_ns(), msg.ts1)
        elif kind == "SET_POSITION_TARGET_LOCAL_NED":
            if msg.target_system in (0, self.system_id):
                self._setpoint(msg)
        elif kind in ("COMMAND_LONG", "COMMAND_INT"):
            if msg.target_system not in (0, self.system_id):
                return
            if kind == "COMMAND_LONG":
                params = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5,
                          msg.param6, msg.param7)
            else:
                params = (msg.param1, msg.param2, msg.param3, msg.param4, msg.x / 1e7,
                          msg.y / 1e7, msg.z)
            with self._lock:
                result, reply = self._command(msg.command, params)
                self.commands.append((msg.command, result))
                link.mav.command_ack_send(msg.command, result, 0, 0, msg.get_srcSystem(),
                                          msg.get_srcComponent())
                if reply is not None:
                    self._send_message(reply)

    def _setpoint(self, msg: Any) -> None:
        mask = msg.type_mask
        if mask & _IGNORE_POS or msg.coordinate_frame != mav.MAV_FRAME_LOCAL_NED:
            return  # only NED position setpoints (PositionNedYaw) are flown
        now = time.monotonic()
        with self._lock:
            yaw = self.state.yaw_deg if mask & _IGNORE_YAW else math.degrees(msg.yaw)
            self.setpoint = (msg.x, msg.y, -msg.z, _wrap(yaw))
            if self._sp_last_wall is None or now - self._sp_last_wall > SETPOINT_GAP_S:
                self._sp_first_wall = now
            self._sp_last_wall = now
            self.setpoints_received += 1

    def _command(self, cmd: int, p: tuple[float, ...]) -> tuple[int, str | None]:
        """Execute a command; (MAV_RESULT, message to send after the ACK or None)."""
        handler = {
            mav.MAV_CMD_REQUEST_MESSAGE: self._cmd_request_message,
            mav.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
                lambda _: (mav.MAV_RESULT_ACCEPTED, "AUTOPILOT_VERSION"),
            mav.MAV_CMD_SET_MESSAGE_INTERVAL: self._cmd_set_message_interval,
            mav.MAV_CMD_COMPONENT_ARM_DISARM: self._cmd_arm_disarm,
            mav.MAV_CMD_NAV_TAKEOFF: self._cmd_takeoff,
            mav.MAV_CMD_NAV_LAND: self._cmd_land,
            mav.MAV_CMD_DO_SET_MODE: self._cmd_set_mode,
        }.get(cmd)
        if handler is None:
            return mav.MAV_RESULT_UNSUPPORTED, None
        return handler(p)

    def _cmd_request_message(self, p: tuple[float, ...]) -> tuple[int, str | None]:
        name = mav.mavlink_map.get(int(p[0]))
        name = None if name is None else name.msgname
        if name is None or name == "HEARTBEAT" or not (
                name in STREAM_HZ or name == "AUTOPILOT_VERSION"):
            return mav.MAV_RESULT_UNSUPPORTED, None
        return mav.MAV_RESULT_ACCEPTED, name

    def _cmd_set_message_interval(self, p: tuple[float, ...]) -> tuple[int, str | None]:
        m = mav.mavlink_map.get(int(p[0]))
        if m is None or m.msgname not in STREAM_HZ:
            return mav.MAV_RESULT_UNSUPPORTED, None
        us = p[1]
        if us < 0:
            self._intervals[m.msgname] = 0.0
        elif us == 0:
            self._intervals[m.msgname] = 1.0 / STREAM_HZ[m.msgname]
        else:
            self._intervals[m.msgname] = us / 1e6
        return mav.MAV_RESULT_ACCEPTED, None

    def _cmd_arm_disarm(self, p: tuple[float, ...]) -> tuple[int, str | None]:
        ok, denied = mav.MAV_RESULT_ACCEPTED, mav.MAV_RESULT_DENIED
        if p[0] >= 0.5:
            if not self.landed and not self.armed:
                return denied, None
            self.armed = True
            self._enter_hold()
            return ok, None
        if not self.landed and int(p[1]) != 21196:  # 21196 = force disarm in flight
            return denied, None
        self.armed = False
        return ok, None

    def _cmd_takeoff(self, p: tuple[float, ...]) -> tuple[int, str | None]:
        if not self.armed:
            return mav.MAV_RESULT_DENIED, None
        alt = p[6] - self.home[2] if math.isfinite(p[6]) else TAKEOFF_ALT_M
        self.takeoff_alt = alt if alt > 0.5 else TAKEOFF_ALT_M
        self.mode = "AUTO.TAKEOFF"
        return mav.MAV_RESULT_ACCEPTED, None

    def _cmd_land(self, p: tuple[float, ...]) -> tuple[int, str | None]:
        if not self.armed:
            return mav.MAV_RESULT_DENIED, None
        self.mode = "AUTO.LAND"
        return mav.MAV_RESULT_ACCEPTED, None

    def _cmd_set_mode(self, p: tuple[float, ...]) -> tuple[int, str | None]:
        ok, denied = mav.MAV_RESULT_ACCEPTED, mav.MAV_RESULT_DENIED
        key = (int(p[1]), int(p[2]) if int(p[1]) == PX4_MAIN_AUTO else 0)
        names = {v: k for k, v in MODES.items()}
        if key not in names:
            return mav.MAV_RESULT_UNSUPPORTED, None
        name = names[key]
        if name == "OFFBOARD":
            self.offboard_requests += 1
            now = time.monotonic()
            streaming = (self._sp_first_wall is not None and self._sp_last_wall is not None
                         and now - self._sp_last_wall <= SETPOINT_GAP_S
                         and now - self._sp_first_wall >= OFFBOARD_STREAM_S)
            if self.deny_offboard or not streaming:
                return denied, None
            self.mode = name
        elif name == "AUTO.LOITER":
            self._enter_hold()
        elif name == "AUTO.LAND":
            if not self.armed:
                return denied, None
            self.mode = name
        elif name == "AUTO.TAKEOFF":
            return self._cmd_takeoff((0.0,) * 6 + (math.nan,))
        else:
            s = self.state
            self.mode = name
            self.hold_target = (s.north, s.east, s.altitude, s.yaw_deg)
        return ok, None

# --- cade-sim vehicle --------------------------------------------------------------------------


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "vehicle",
        help="MAVLink stand-in quadrotor that answers MAVSDK like PX4",
        description="A point-mass quadrotor speaking MAVLink 2 like PX4 (heartbeat, modes, "
        "arm, takeoff, land, offboard position setpoints, telemetry). Point the runtime's "
        "--mavsdk udpin://0.0.0.0:14540 at it with --connect udpout:127.0.0.1:14540. "
        "SIGUSR1 drops the radio link (nothing sent or read), SIGUSR2 restores it.",
    )
    p.add_argument("--connect", action="append", metavar="URL",
                   help=f"pymavlink URL (repeatable; default {DEFAULT_CONNECT})")
    p.add_argument("--speedup", type=float, default=1.0,
                   help="simulation seconds per wall second (default 1)")
    p.add_argument("--difficulty", default="medium", help="river of --seed (default medium)")
    p.add_argument("--seed", type=int, help="start on the ground at this river's start")
    p.add_argument("--start", metavar="N,E,YAW", help="start pose instead (metres, degrees)")
    p.add_argument("--deny-offboard", action="store_true", help="refuse every OFFBOARD request")
    p.add_argument("--log", type=Path, help="append telemetry JSON lines (10 Hz sim time)")
    p.add_argument("--duration", type=float, help="stop after this many wall seconds")
    p.set_defaults(func=run)


def start_from_args(args: argparse.Namespace) -> tuple[float, float, float]:
    if args.start is not None:
        try:
            n, e, y = (float(x) for x in args.start.split(","))
        except ValueError:
            raise ValueError(f"--start must look like N,E,YAW, got {args.start!r}") from None
        return n, e, y
    if args.seed is not None:
        from cade.sim.river.world import RiverWorld

        pose = RiverWorld.generate(args.seed, args.difficulty).start_pose()
        return pose.north, pose.east, pose.yaw_deg
    return 0.0, 0.0, 0.0


def run(args: argparse.Namespace) -> int:
    urls = args.connect or [DEFAULT_CONNECT]
    vehicle = StandInVehicle(urls, speedup=args.speedup, start=start_from_args(args),
                             deny_offboard=args.deny_offboard, log_path=args.log)
    print(f"cade-sim vehicle: PX4 stand-in on {', '.join(urls)} (speedup {args.speedup:g})",
          file=sys.stderr)
    # SIGUSR1 drops the radio link, SIGUSR2 restores it (link-loss drills; the vehicle flies on)
    signal.signal(signal.SIGUSR1, lambda *_: vehicle.set_link(False))
    signal.signal(signal.SIGUSR2, lambda *_: vehicle.set_link(True))
    vehicle.start()
    try:
        t_end = None if args.duration is None else time.monotonic() + args.duration
        while t_end is None or time.monotonic() < t_end:
            time.sleep(0.2)
    finally:
        vehicle.stop()
    return 0

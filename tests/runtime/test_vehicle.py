"""The MAVSDK vehicle link against the in-process stand-in vehicle (loopback UDP)."""

from __future__ import annotations

import asyncio
import math
import socket
import time

import pytest

from cade.contract import Pose
from cade.runtime.vehicle import LinkConfig, Telemetry, VehicleError, VehicleLink, reached

pytestmark = pytest.mark.timeout(120)


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_take_off_waypoint_hold_and_land() -> None:
    from cade.sim.sitl.vehicle import StandInVehicle

    port = free_udp_port()
    vehicle = StandInVehicle([f"udpout:127.0.0.1:{port}"], speedup=4.0,
                             start=(3.0, -2.0, 90.0)).start()

    async def fly() -> dict:
        link = VehicleLink(f"udpin://127.0.0.1:{port}")
        out: dict = {}
        try:
            await link.connect()
            start = await link.take_off(5.0, speedup=4.0)
            out["start"] = start
            out["mode"] = link.telemetry.flight_mode
            target = Pose(start.north, start.east + 2.0, 6.0, 100.0)
            link.command(target)
            t0 = time.monotonic()
            while not link.reached(target):
                assert time.monotonic() - t0 < 20, link.telemetry
                await asyncio.sleep(0.02)
            out["reached"] = link.telemetry.pose
            out["held"] = link.hold_here()
            await link.hold_mode()
            await asyncio.sleep(0.3)
            out["hold_mode"] = vehicle.mode
            await link.land()
            t0 = time.monotonic()
            while link.telemetry.armed or vehicle.armed:
                assert time.monotonic() - t0 < 30, vehicle.snapshot()
                await asyncio.sleep(0.05)
        finally:
            await link.close()
        return out

    try:
        out = asyncio.run(fly())
    finally:
        vehicle.stop()
    assert out["start"] == Pose(3.0, -2.0, 5.0, 90.0)
    assert out["mode"] == "OFFBOARD"
    p = out["reached"]
    assert abs(p.east - 0.0) < 0.35 and abs(p.altitude - 6.0) < 0.35
    assert out["held"] is not None and out["hold_mode"] == "AUTO.LOITER"
    assert vehicle.snapshot()["altitude"] == 0.0


def test_no_autopilot_times_out_with_a_clear_error() -> None:
    async def connect() -> None:
        link = VehicleLink(f"udpin://127.0.0.1:{free_udp_port()}",
                           LinkConfig(connect_timeout_s=1.0))
        try:
            await link.connect()
        finally:
            await link.close()

    t0 = time.monotonic()
    with pytest.raises(VehicleError, match="no autopilot heard .* within 1 s"):
        asyncio.run(connect())
    assert time.monotonic() - t0 < 10


def test_url_check_reached_and_telemetry_pose() -> None:
    with pytest.raises(ValueError, match="udpin://"):
        VehicleLink("14540")
    assert Telemetry().pose is None
    t = Telemetry(north=1.0, east=2.0, down=-5.0, yaw_deg=190.0)
    assert t.pose == Pose(1.0, 2.0, 5.0, -170.0)
    a = Pose(0.0, 0.0, 5.0, 179.0)
    assert reached(a, Pose(0.2, 0.0, 5.1, -179.0), 0.3, 5.0)
    assert not reached(a, Pose(0.3, 0.0, 5.1, -179.0), 0.3, 5.0)
    assert not reached(a, Pose(0.0, 0.0, 5.0, 170.0), 0.3, 5.0)
    assert math.isnan(Telemetry().north)

"""The MAVLink stand-in vehicle against the real MAVSDK client (loopback UDP)."""

from __future__ import annotations

import asyncio
import socket
import time

import pytest

from cade.sim.sitl.vehicle import StandInVehicle, normalise_url

pytestmark = pytest.mark.timeout(120)


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


async def _wait(pred, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not pred():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        await asyncio.sleep(0.05)


async def _fly(port: int, vehicle: StandInVehicle) -> dict:
    from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
    from mavsdk.asyncio.plugins.action import ActionAsync
    from mavsdk.asyncio.plugins.offboard import OffboardAsync, PositionNedYaw
    from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

    from cade.runtime.vehicle import route_mavsdk_log

    route_mavsdk_log()
    out: dict = {}
    async with Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION)) as m:
        await m.add_any_connection(f"udpin://127.0.0.1:{port}")
        system = await m.first_autopilot(timeout_s=10.0)
        assert system is not None, "MAVSDK did not discover the stand-in"
        tel, act, off = TelemetryAsync(system), ActionAsync(system), OffboardAsync(system)
        deadline = time.monotonic() + 10
        while True:
            h = await tel.health()
            if h.is_local_position_ok and h.is_home_position_ok and h.is_armable:
                break
            assert time.monotonic() < deadline, f"health never ok: {vars(h)}"
            await asyncio.sleep(0.2)
        out["autopilot"] = (await system.autopilot_type()).name
        await act.arm()
        await act.takeoff()
        await _wait(lambda: vehicle.snapshot()["altitude"] > 2.3, 20, "takeoff")
        await _wait(lambda: vehicle.snapshot()["mode"] == "AUTO.LOITER", 10, "loiter")
        await off.set_position_ned(PositionNedYaw(4.0, 2.0, -5.0, 45.0))
        await asyncio.sleep(1.2)
        await off.start()
        await _wait(lambda: vehicle.mode == "OFFBOARD", 5, "offboard")

        def near() -> bool:
            s = vehicle.snapshot()
            return (abs(s["north"] - 4) < 0.2 and abs(s["east"] - 2) < 0.2
                    and abs(s["altitude"] - 5) < 0.2 and abs(s["yaw_deg"] - 45) < 2)

        await _wait(near, 30, "waypoint")
        await asyncio.sleep(0.5)
        pv = await tel.position_velocity_ned()
        out["ned"] = (pv.position.north_m, pv.position.east_m, pv.position.down_m)
        out["yaw"] = (await tel.attitude_euler()).yaw_deg
        out["mode_offboard"] = (await tel.flight_mode()).name
        out["in_air"] = await tel.in_air()
        await act.hold()
        out["mode_hold"] = vehicle.mode
        await act.land()
        await _wait(lambda: not vehicle.armed, 30, "landing and disarm")
        out["landed"] = vehicle.snapshot()
    return out


def test_mavsdk_flies_the_stand_in() -> None:
    port = free_udp_port()
    vehicle = StandInVehicle([f"udpout:127.0.0.1:{port}"], speedup=4.0).start()
    try:
        out = asyncio.run(_fly(port, vehicle))
    finally:
        vehicle.stop()
    assert out["autopilot"] == "PX4"
    n, e, d = out["ned"]
    assert abs(n - 4) < 0.3 and abs(e - 2) < 0.3 and abs(d + 5) < 0.3
    assert abs(out["yaw"] - 45) < 3
    assert out["mode_offboard"] == "OFFBOARD" and out["in_air"]
    assert out["mode_hold"] == "AUTO.LOITER"
    assert out["landed"]["altitude"] == 0.0 and out["landed"]["landed"]


async def _offboard_without_stream(port: int, deny: bool) -> str:
    from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
    from mavsdk.asyncio.plugins.action import ActionAsync
    from mavsdk.asyncio.plugins.offboard import OffboardAsync, OffboardError, PositionNedYaw

    async with Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION)) as m:
        await m.add_any_connection(f"udpin://127.0.0.1:{port}")
        system = await m.first_autopilot(timeout_s=10.0)
        assert system is not None
        await asyncio.sleep(1.5)  # health
        await ActionAsync(system).arm()
        off = OffboardAsync(system)
        await off.set_position_ned(PositionNedYaw(0.0, 0.0, -3.0, 0.0))
        if deny:
            await asyncio.sleep(1.2)
        try:
            await off.start()
        except OffboardError as e:
            return e.result.name
        return "SUCCESS"


@pytest.mark.parametrize("deny", [False, True])
def test_offboard_needs_a_setpoint_stream_and_can_be_denied(deny: bool) -> None:
    """Without 1 s of setpoints PX4 refuses OFFBOARD; ``deny_offboard`` always refuses."""
    port = free_udp_port()
    vehicle = StandInVehicle([f"udpout:127.0.0.1:{port}"], deny_offboard=deny).start()
    try:
        result = asyncio.run(_offboard_without_stream(port, deny))
    finally:
        vehicle.stop()
    assert result == "COMMAND_DENIED"
    assert vehicle.mode != "OFFBOARD" and vehicle.offboard_requests >= 1


def test_bad_arguments() -> None:
    with pytest.raises(ValueError, match="udpout"):
        normalise_url("14540")
    assert normalise_url("udpout://127.0.0.1:14540") == "udpout:127.0.0.1:14540"
    with pytest.raises(ValueError, match="speedup"):
        StandInVehicle(["udpout:127.0.0.1:9"], speedup=0)
    with pytest.raises(ValueError, match="connection"):
        StandInVehicle([])

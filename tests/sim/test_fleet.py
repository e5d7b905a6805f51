"""Three stand-in vehicles, cameras and runtimes through one Zenoh router on loopback; one
runtime is killed mid-flight and the fleet view (monitor, cade-fleet status, the page's JSON)
shows it gone within a second while the others fly on. (The page itself in Chromium:
tests/server/test_fleet.py.)"""

from __future__ import annotations

import json
import time
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from cade.cli.fleet import main as fleet_main
from cade.runtime import fleet
from cade.runtime import zenoh_io as z
from cade.server.fleet import create_fleet_app
from cade.sim.fleet import Fleet, FleetOptions, vehicle_result

SPEEDUP = 2.0
FLIGHT_S = 20.0
"""Simulated seconds every runtime flies (10 s of wall time at SPEEDUP)."""


def _rows(monitor: fleet.FleetMonitor) -> dict[str, dict]:
    return {r["vehicle"]: r for r in monitor.snapshot()}


@pytest.mark.timeout(240)
def test_three_vehicles_through_a_router_and_one_killed(
        tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    ep = f"tcp/127.0.0.1:{z.free_tcp_port()}"
    router = fleet.open_router([ep])
    session = z.open_session(z.ZenohSettings(mode="client", connect=(ep,)))
    monitor = fleet.FleetMonitor(session)
    rig = Fleet(FleetOptions(out=tmp_path, vehicles=3, router=ep, duration_s=FLIGHT_S,
                             speedup=SPEEDUP, gt_mask=True))
    names = ["uav0", "uav1", "uav2"]
    try:
        rig.start()
        deadline = time.monotonic() + 90
        while not all(r.get("state") == "live" and r.get("mode") == "live:NOMINAL"
                      for r in (_rows(monitor).get(n, {}) for n in names)):
            rig.check_running()
            assert time.monotonic() < deadline, monitor.snapshot()
            time.sleep(0.05)
        assert fleet_main(["status", "--zenoh-mode", "client", "--connect", ep, "--json",
                           "--wait", "0.7"]) == 0
        rows = json.loads(capsys.readouterr().out)
        assert [(r["vehicle"], r["state"]) for r in rows] == [(n, "live") for n in names]
        time.sleep(2.0)  # a few seconds of flight for all three
        t_kill = time.monotonic()
        rig.kill("uav1")
        assert monitor.wait_for(lambda rows: any(r["vehicle"] == "uav1" and r["state"] == "gone"
                                                 for r in rows), 1.0), monitor.snapshot()
        gone_after_s = time.monotonic() - t_kill
        with TestClient(create_fleet_app(monitor)) as c:
            page = {r["vehicle"]: r["state"] for r in c.get("/fleet.json").json()["vehicles"]}
        assert page == {"uav0": "live", "uav1": "gone", "uav2": "live"}
        codes = rig.wait(timeout_s=FLIGHT_S / SPEEDUP + 60)
    finally:
        rig.close()
        monitor.close()
        session.close()
        router.close()
    with capsys.disabled():
        print(f"\nfleet view: uav1 gone {gone_after_s * 1e3:.0f} ms after the kill")
    assert codes["uav0"] == 0 and codes["uav2"] == 0, codes
    for name in ("uav0", "uav2"):
        r = vehicle_result(tmp_path / name, FLIGHT_S)
        assert r["stop_reason"] == "duration reached", r
        assert r["watchdog"] != "LAND", r
        assert r["loop_hz"] > 18.0, r  # 20 Hz of simulated time (deadline misses: load)
        assert r["decisions_hz"] > 5.0, r
    assert not (tmp_path / "uav1" / "summary.json").exists()  # killed, not stopped

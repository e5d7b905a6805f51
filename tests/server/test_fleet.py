"""The fleet page and its JSON, stand-alone and on the runtime's dashboard."""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

from fastapi.testclient import TestClient

from cade.runtime.state import RuntimeState
from cade.server.app import create_app, start_server
from cade.server.fleet import create_fleet_app
from tests.server.test_dashboard_browser import run_chromium


class FakeMonitor:
    stale_after_s = 1.0

    def __init__(self) -> None:
        self.rows: list[dict[str, Any]] = []

    def snapshot(self) -> list[dict[str, Any]]:
        return self.rows


def test_fleet_json_and_page() -> None:
    monitor = FakeMonitor()
    monitor.rows = [{"vehicle": "uav0", "state": "live"}, {"vehicle": "uav1", "state": "gone"}]
    with TestClient(create_fleet_app(monitor)) as c:  # type: ignore[arg-type]
        data = c.get("/fleet.json").json()
        assert data["live"] == 1 and [r["vehicle"] for r in data["vehicles"]] == ["uav0", "uav1"]
        assert data["stale_after_s"] == 1.0
        page = c.get("/")  # redirects to the page
        assert page.status_code == 200 and "cade fleet" in page.text
        assert 'fetch("/fleet.json"' in page.text
        assert c.get("/static/style.css").status_code == 200


def test_dashboard_has_the_fleet_page_only_with_a_monitor() -> None:
    with TestClient(create_app(RuntimeState())) as c:
        assert c.get("/fleet.json").status_code == 404
    with TestClient(create_app(RuntimeState(), fleet=FakeMonitor())) as c:  # type: ignore[arg-type]
        assert c.get("/fleet.json").json()["vehicles"] == []
        assert c.get("/fleet").status_code == 200


def _row(vehicle: str, state: str, ticks: int) -> dict[str, Any]:
    return {"vehicle": vehicle, "state": state, "alive": state != "gone", "since": 1.0,
            "gone_at": 2.0 if state == "gone" else None, "status_age_s": 0.2,
            "gone_for_s": 0.4 if state == "gone" else None,
            "mode": "live:NOMINAL", "watchdog": "NOMINAL", "connected": True, "in_air": True,
            "frames_processed": ticks, "frames_received": ticks, "frame_seq": ticks,
            "frame_age_s": 0.04, "ticks": ticks, "deadline_misses": 0, "tick_ms_p99": 9.5,
            "faults": {}, "rates": {"tick_hz": 20.0, "frame_hz": 19.5}}


def test_fleet_page_renders_every_vehicle_in_chromium(tmp_path: Path) -> None:
    monitor = FakeMonitor()
    monitor.rows = [_row("uav0", "live", 400), _row("uav1", "gone", 120),
                    _row("uav2", "stale", 390)]
    server = start_server(RuntimeState(), fleet=monitor)  # type: ignore[arg-type]
    try:
        dom = run_chromium(f"{server.url}/fleet", tmp_path / "profile", "--dump-dom",
                           budget_ms=2000)
    finally:
        server.stop()
    shown = {v: state for state, v in re.findall(r'<tr class="(\w+)" data-vehicle="(\w+)">', dom)}
    assert shown == {"uav0": "live", "uav1": "gone", "uav2": "stale"}, dom[-2000:]
    for state in ("live", "gone", "stale"):
        assert f'<span class="badge {state}">{state}</span>' in dom
    assert '<b id="live">1</b> of <b id="seen">3</b>' in dom
    assert "<td>400</td><td>20.0</td><td>19.5</td>" in dom  # ticks, tick Hz, frame Hz
    assert "<td>0.4 s</td>" in dom  # gone for

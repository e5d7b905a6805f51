"""The fleet page and its JSON, stand-alone and on the runtime's dashboard."""

from __future__ import annotations

from typing import Any

from fastapi.testclient import TestClient

from cade.runtime.state import RuntimeState
from cade.server.app import create_app
from cade.server.fleet import create_fleet_app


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

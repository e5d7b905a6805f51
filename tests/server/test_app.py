"""Every endpoint of the status server, through TestClient and over loopback HTTP."""

from __future__ import annotations

import time

import httpx
import pytest
from fastapi.testclient import TestClient

from cade.runtime.state import RuntimeState
from cade.server.app import create_app, parse_bind, start_server


def _decision(frame: int, overridden: bool = False, faults: list[str] | None = None) -> dict:
    return {
        "frame": frame, "action": [1, 1, 0, 1],
        "shield": {"reason": "overridden" if overridden else "kept", "overridden": overridden},
        "latency_ms": {"perception": 1.0, "policy": 0.1, "shield": 0.5, "total": 2.0 + frame},
        "faults": faults or [],
    }


def test_healthz_always_alive() -> None:
    with TestClient(create_app(RuntimeState())) as c:
        r = c.get("/healthz")
        assert r.status_code == 200 and r.json()["alive"] is True


def test_readyz_needs_models_and_a_fresh_frame() -> None:
    state = RuntimeState(fresh_frame_s=0.2)
    with TestClient(create_app(state)) as c:
        r = c.get("/readyz")
        assert r.status_code == 503
        assert r.json()["checks"] == {"models_loaded": False, "frame_processed": False,
                                      "frames_fresh": False}
        state.set_bundle({"source": "b"})
        assert c.get("/readyz").status_code == 503
        state.record_decision(_decision(0))
        assert c.get("/readyz").status_code == 200
        time.sleep(0.3)
        r = c.get("/readyz")
        assert r.status_code == 503 and r.json()["checks"]["frames_fresh"] is False


def test_status_reports_counts_rates_and_percentiles() -> None:
    state = RuntimeState()
    state.set_bundle({"source": "b", "schema_version": 1})
    for i in range(4):
        state.record_decision(_decision(i, overridden=i == 3,
                                        faults=["policy output not finite"] if i == 2 else None))
    with TestClient(create_app(state)) as c:
        s = c.get("/status").json()
    assert s["frames_processed"] == 4
    assert s["override_rate"] == pytest.approx(0.25)
    assert s["faults"] == {"policy output not finite": 1}
    assert s["bundle"]["schema_version"] == 1
    assert s["last_decision"]["frame"] == 3
    assert s["latency_ms"]["p50"] == pytest.approx(3.5)


def test_metrics_prometheus_text() -> None:
    state = RuntimeState()
    state.record_decision(_decision(0, overridden=True))
    state.record_fault("source")
    with TestClient(create_app(state)) as c:
        r = c.get("/metrics")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/plain")
    text = r.text
    assert "cade_frames_total 1.0" in text
    assert "cade_shield_overrides_total 1.0" in text
    assert 'cade_faults_total{kind="source"} 1.0' in text
    assert "cade_frame_to_waypoint_seconds_bucket" in text


def test_real_server_on_loopback_port_zero() -> None:
    state = RuntimeState()
    handle = start_server(state, "127.0.0.1", 0)
    try:
        assert handle.port > 0
        r = httpx.get(f"{handle.url}/healthz", timeout=5)
        assert r.status_code == 200
        assert httpx.get(f"{handle.url}/readyz", timeout=5).status_code == 503
    finally:
        handle.stop()
    assert not handle.thread.is_alive()


def test_parse_bind() -> None:
    assert parse_bind("127.0.0.1:8080") == ("127.0.0.1", 8080)
    assert parse_bind(":0") == ("127.0.0.1", 0)
    with pytest.raises(ValueError, match="HOST:PORT"):
        parse_bind("localhost")

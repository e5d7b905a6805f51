"""The fleet view over a Zenoh router on loopback: tokens, statuses, stale and gone vehicles."""

from __future__ import annotations

import shutil
import subprocess
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path

import pytest
import zenoh

from cade.runtime import fleet
from cade.runtime import zenoh_io as z

WAIT_S = 5.0
ROOT = Path(__file__).resolve().parents[2]
EXAMPLE = ROOT / "configs" / "zenoh"


@pytest.fixture()
def router() -> Iterator[tuple[str, zenoh.Session]]:
    ep = f"tcp/127.0.0.1:{z.free_tcp_port()}"
    r = fleet.open_router([ep])
    try:
        yield ep, r
    finally:
        r.close()


def _client(ep: str, vehicle: str = "uav0") -> tuple[zenoh.Session, z.ZenohSettings]:
    settings = z.ZenohSettings(mode="client", connect=(ep,), vehicle=vehicle)
    return z.open_session(settings), settings


def _state(rows: list[dict], vehicle: str) -> str | None:
    return next((r["state"] for r in rows if r["vehicle"] == vehicle), None)


def test_router_config_rejects_bad_endpoints() -> None:
    with pytest.raises(ValueError, match="at least one listen endpoint"):
        fleet.router_config([])
    with pytest.raises(ValueError, match="must look like"):
        fleet.router_config(["127.0.0.1:7447"])
    with pytest.raises(ValueError, match="cannot start the zenoh router"):
        fleet.open_router(["tcp/203.0.113.1:1"])  # not an address of this machine
    with pytest.raises(ValueError, match="at least one listen endpoint"):
        fleet.open_router(None, z.ZenohSettings())


def test_monitor_sees_live_stale_and_gone_vehicles(router: tuple[str, zenoh.Session]) -> None:
    ep, _ = router
    mon_session, _ = _client(ep)
    early_session, early = _client(ep, "early")
    early_pub = z.DecisionPublisher(early_session, early)  # declared before the monitor
    monitor = fleet.FleetMonitor(mon_session, stale_after_s=0.3)
    rt_session, settings = _client(ep, "uav1")
    pub = z.DecisionPublisher(rt_session, settings)
    try:
        assert monitor.wait_for(lambda rows: {r["vehicle"] for r in rows} == {"early", "uav1"},
                                WAIT_S), monitor.snapshot()
        assert monitor.live() == ["early", "uav1"]
        assert _state(monitor.snapshot(), "uav1") == "stale"  # a token but no status yet
        for ticks in (0, 40):
            pub.publish_status({"mode": "live:NOMINAL", "frames_processed": ticks,
                                "source": {"loop": {"ticks": ticks, "deadline_misses": 0},
                                           "watchdog": {"state": "NOMINAL"},
                                           "time_scale": 2.0}}, force=True)
            assert monitor.wait_for(
                lambda rows, n=ticks: next(r for r in rows if r["vehicle"] == "uav1")["ticks"]
                == n, WAIT_S)
        row = next(r for r in monitor.snapshot() if r["vehicle"] == "uav1")
        assert row["state"] == "live" and row["watchdog"] == "NOMINAL"
        assert row["mode"] == "live:NOMINAL" and row["deadline_misses"] == 0
        assert row["rates"]["tick_hz"] > 0  # 40 ticks over the wall time between, x2
        rt_session.put(z.status_key("uav1"), b"not json")
        assert monitor.wait_for(lambda _: monitor.bad_statuses == 1, WAIT_S)
        assert monitor.wait_for(lambda rows: _state(rows, "uav1") == "stale", WAIT_S)
        pub.close()
        assert monitor.wait_for(lambda rows: _state(rows, "uav1") == "gone", 1.0)
        row = next(r for r in monitor.snapshot() if r["vehicle"] == "uav1")
        assert row["gone_at"] is not None and not row["alive"]
        assert monitor.live() == ["early"]
        table = fleet.format_table(monitor.snapshot())
        assert "uav1" in table and "gone" in table and "early" in table
    finally:
        monitor.close()
        early_pub.close()
        pub.close()
        for s in (rt_session, early_session, mon_session):
            s.close()


@pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl makes the test certificates")
@pytest.mark.timeout(120)
def test_router_with_tls_and_passwords_from_a_settings_file(tmp_path: Path) -> None:
    """The router takes the security settings of the runtime's settings file (the shipped
    example, certificates made by scripts/zenoh_secure_setup.sh): a TLS client with a known
    user sees the fleet through it, a plain-TCP client cannot reach it."""
    for f in EXAMPLE.glob("*.json"):
        shutil.copy(f, tmp_path / f.name)
    subprocess.run([str(ROOT / "scripts" / "zenoh_secure_setup.sh"), str(tmp_path), "1"],
                   check=True, capture_output=True, timeout=60)
    ep = f"tls/127.0.0.1:{z.free_tcp_port()}"
    hub = replace(z.ZenohSettings.from_file(tmp_path / "runtime.json"), access_control=None)
    router = fleet.open_router([ep], hub)
    # a node the hub knows (here the example's camera identity) holds the vehicle's token
    client = z.ZenohSettings.from_file(tmp_path / "camera.json").with_overrides(
        mode="client", connect=(ep,))
    rt_session = z.open_session(client)
    mon_session = z.open_session(z.ZenohSettings.from_file(tmp_path / "monitor.json")
                                 .with_overrides(mode="client", connect=(ep,)))
    plain_port = int(ep.rsplit(":", 1)[1])
    plain = z.open_session(z.ZenohSettings(listen=(), connect=(f"tcp/127.0.0.1:{plain_port}",)))
    pub = z.DecisionPublisher(rt_session, client)
    monitor = fleet.FleetMonitor(mon_session)
    try:
        assert monitor.wait_for(lambda rows: _state(rows, "uav0") == "stale", WAIT_S)
        assert not z.wait_connected(plain, 1.0)
    finally:
        monitor.close()
        pub.close()
        for s in (plain, mon_session, rt_session, router):
            s.close()


def test_rates_use_the_runtimes_clock_and_sim_time() -> None:
    v = fleet.VehicleView("uav0")
    receipt = [0.0, 0.9, 1.1, 2.6, 2.7]  # jittery arrival: must not matter
    for i, mono in enumerate(receipt):
        v.note_status({"uptime_s": 0.5 * i, "frames_processed": 19 * i,
                       "source": {"loop": {"ticks": 20 * i}, "camera": {"decoded": 18 * i},
                                  "time_scale": 2.0}}, mono)
    assert v.rates == {"tick_hz": 20.0, "decision_hz": 19.0, "frame_hz": 18.0}
    v.note_status({"uptime_s": 0.1, "source": {"loop": {"ticks": 2}, "time_scale": 2.0}}, 3.0)
    assert v.statuses == 6  # a restarted runtime: the history starts over
    v.note_status({"uptime_s": 0.6, "source": {"loop": {"ticks": 22}, "time_scale": 2.0}}, 3.1)
    assert v.rates == {"tick_hz": 20.0}

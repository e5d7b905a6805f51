"""Live-loop fault tests on the loopback rig (``cade-sim vehicle`` + ``cade-sim camera``).

Each test flies the rig of ``tests/rig.py`` with a crafted bundle (a policy that
flies forward, the sim's ground-truth mask as perception) and injects one kind of fault.
"""

from __future__ import annotations

import json
import math
import signal
import subprocess
import time
from pathlib import Path

import httpx
import numpy as np
import pytest
from fastapi.testclient import TestClient

from cade.manifest import ShieldParams
from cade.runtime.record import read_records
from cade.runtime.state import RuntimeState
from cade.runtime.supervisor import Fault, FlightState, SupervisorConfig
from cade.runtime.vehicle import LinkConfig, VehicleError
from cade.server.app import create_app
from tests.rig import SIM, Rig, RigOptions, free_udp_port
from tests.runtime.bundle_factory import make_bundle, policy_onnx

pytestmark = pytest.mark.timeout(180)
FRAME_STALE, LINK_LOST, LOOP_STALLED = Fault.FRAME_STALE, Fault.LINK_LOST, Fault.LOOP_STALLED
NOMINAL, HOLD, LAND = FlightState.NOMINAL, FlightState.HOLD, FlightState.LAND
SPEEDUP = 2.0
FRAME_AGE_LIMIT_S = 0.5
TOKEN = "operator-token-0123456789"
AUTH = {"Authorization": f"Bearer {TOKEN}"}


@pytest.fixture(scope="module")
def forward_bundle(tmp_path_factory: pytest.TempPathFactory) -> Path:
    bias = np.zeros(12)
    bias[[1, 4, 6, 10]] = 10.0  # vertical hold, yaw hold, forward, lateral hold
    return make_bundle(tmp_path_factory.mktemp("bundle") / "b",
                       policy=policy_onnx(logit_bias=bias))


def _rig(tmp: Path, bundle: Path, land_after_s: float = 30.0, **kw) -> Rig:
    opts = RigOptions(bundle, difficulty="easy", seed=1003, speedup=SPEEDUP, gt_mask=True,
                      shield=False, watchdog=SupervisorConfig(frame_age_limit_s=FRAME_AGE_LIMIT_S,
                                                            land_after_s=land_after_s), **kw)
    return Rig(tmp, opts).start()


def _transitions(rig: Rig) -> list:
    return list(rig.runner.supervisor.transitions)


def _dist(a, b) -> float:
    return math.dist((a.north, a.east, a.altitude), (b.north, b.east, b.altitude))


def test_camera_stop_corrupt_frames_and_a_stalled_loop(tmp_path: Path, forward_bundle: Path):
    from cade.runtime.zenoh_io import FrameHeader, mask_key, open_session

    rig = _rig(tmp_path, forward_bundle)
    try:
        rig.wait_flying()
        rig.wait_until(lambda: rig.runner.stats.waypoints >= 2, 20, "two waypoints")
        # 1. the camera feed stops -> HOLD within 250 ms after the frame-age limit
        rig.pause("camera")
        # the send path marks readiness just after the supervisor's transition (its thread)
        rig.wait_until(lambda: rig.runner.supervisor.state == HOLD
                       and rig.state.ready()[1].get("flight_nominal") is False, 5,
                       "hold on a stale feed")
        tr = _transitions(rig)[-1]
        assert FRAME_STALE in tr.faults
        late = tr.t - rig.runner.frames.seen - FRAME_AGE_LIMIT_S
        assert 0.0 <= late <= 0.25, late
        # readiness fails with the hold, not when the frames are 2 s old
        ready, checks = rig.state.ready()
        assert not ready and checks["flight_nominal"] is False and checks["frames_fresh"]
        held = rig.link.commanded
        here = rig.link.telemetry.pose
        assert held is not None and here is not None and _dist(held, here) < 0.5
        time.sleep(1.0 / SPEEDUP)
        assert _dist(rig.link.telemetry.pose, held) < 0.3  # it stays there
        # 2. corrupt JPEG and wrong-size raw payloads are dropped and counted
        ticks = rig.runner.stats.ticks
        before = rig.source.counters.dropped_corrupt
        with open_session(rig.settings.with_overrides(listen=(),
                                                      connect=rig.settings.listen)) as s:
            assert rig.source.key == mask_key(rig.settings.vehicle, rig.settings.camera)
            bad = FrameHeader(10_000, time.time(), "jpeg", 128, 128, 1).to_bytes()
            raw = FrameHeader(10_001, time.time(), "raw", 128, 128, 1).to_bytes()
            pub = s.declare_publisher(rig.source.key)
            deadline = time.monotonic() + 5
            while rig.source.counters.dropped_corrupt < before + 2:
                assert time.monotonic() < deadline, rig.source.counters
                pub.put(b"\xff\xd8 not a jpeg", attachment=bad)
                time.sleep(0.1)
                pub.put(b"\x00" * 100, attachment=raw)
                time.sleep(0.1)
        assert rig.runner.stats.ticks > ticks and not rig.runtime_done()
        # 3. the feed returns -> NOMINAL again, the policy steps again
        rig.resume("camera")
        rig.wait_until(lambda: rig.runner.supervisor.state == NOMINAL, 10, "recovery")
        wps = rig.runner.stats.waypoints
        rig.wait_until(lambda: rig.runner.stats.waypoints > wps, 10, "a waypoint after recovery")
        # 4. a stalled loop (a decision that blocks) -> the monitor thread commands the hold
        step = rig.runner.loop.step

        stalled: list[int] = []

        def slow_step(*a, **k):
            time.sleep(1.0)
            rig.runner.loop.step = step
            stalled.append(len(_transitions(rig)))  # the monitor's hold came meanwhile
            return step(*a, **k)

        # every command the vehicle gets while not NOMINAL must be a hold (finding 10: the
        # stalled decision's waypoint used to be sent after the monitor's hold)
        link, bad, holding = rig.link, [], []
        command, hold_here = link.command, link.hold_here

        def spy_command(pose, velocity=None):
            if rig.runner.flight_state != NOMINAL and not holding:
                bad.append(pose)
            command(pose, velocity)

        def spy_hold():
            holding.append(1)
            try:
                return hold_here()
            finally:
                holding.pop()

        link.command, link.hold_here = spy_command, spy_hold
        refused, n = rig.runner.send.refused, len(_transitions(rig))
        rig.runner.loop.step = slow_step
        rig.wait_until(lambda: stalled and any(LOOP_STALLED in t.faults
                                               for t in _transitions(rig)[n:]), 10,
                       "hold on a stalled loop")
        rig.wait_until(lambda: rig.runner.supervisor.state == NOMINAL, 10, "recovery after stall")
        assert bad == [] and rig.runner.send.refused > refused
    finally:
        rig.close()
    events = [r for r in rig.records() if r.get("event") == "watchdog"]
    stale = next(i for i, e in enumerate(events) if FRAME_STALE in e["faults"])
    assert events[stale]["to"] == HOLD and events[stale + 1]["to"] == NOMINAL
    assert rig.state.status()["faults"].get("watchdog:frame_stale", 0) >= 1


def _readyz(rig: Rig) -> tuple[int, dict[str, bool]]:
    assert rig.server is not None
    r = httpx.get(f"{rig.server.url}/readyz", timeout=5)
    return r.status_code, r.json()["checks"]


READY = (200, {"models_loaded": True, "frame_processed": True, "frames_fresh": True,
                "vehicle_link": True, "flight_nominal": True})


def _wait_ready(rig: Rig, what: str, timeout: float = 10.0) -> None:
    """Poll ``/readyz`` until every check passes (on a loaded machine a missed frame deadline
    may hold the flight for a moment); on a timeout the error shows the last answer."""
    last: list[tuple[int, dict]] = []

    def ready() -> bool:
        last[:] = [_readyz(rig)]
        return last[0] == READY

    try:
        rig.wait_until(ready, timeout, what)
    except AssertionError as e:
        raise AssertionError(f"{e}; last /readyz: {last}") from e


def test_link_loss_holds_and_recovers_on_reconnect(tmp_path: Path, forward_bundle: Path):
    rig = _rig(tmp_path, forward_bundle, http=True)
    try:
        rig.wait_flying()
        rig.wait_until(lambda: rig.runner.stats.waypoints >= 2, 20, "two waypoints")
        _wait_ready(rig, "ready while flying")
        rig.set_link(False)
        rig.wait_until(lambda: rig.runner.supervisor.state == HOLD, 10, "hold on link loss")
        rig.wait_until(lambda: LINK_LOST in rig.runner.supervisor.faults, 10, "link lost")
        code, checks = _readyz(rig)  # the camera still streams: the link and the flight fail
        assert code == 503 and checks["vehicle_link"] is False and checks["frames_fresh"]
        assert checks["flight_nominal"] is False
        rig.set_link(True)
        rig.wait_until(lambda: rig.runner.supervisor.state == NOMINAL, 20, "recovery")
        assert rig.runner.stats.offboard_restarts >= 1
        assert rig.link.telemetry.flight_mode == "OFFBOARD"
        wps = rig.runner.stats.waypoints
        rig.wait_until(lambda: rig.runner.stats.waypoints > wps, 10, "flying again")
        _wait_ready(rig, "ready again")
    finally:
        rig.close()
    faults = {f for t in rig.runner.supervisor.transitions for f in t.faults}
    assert LINK_LOST in faults
    modes = [json.loads(line)["mode"] for line in (tmp_path / "vehicle.jsonl").open()]
    changes = [m for i, m in enumerate(modes) if i == 0 or m != modes[i - 1]]
    # PX4's own offboard-loss failsafe (setpoints stopped arriving), then offboard again
    assert changes[-3:] == ["OFFBOARD", "AUTO.LOITER", "OFFBOARD"] or \
        changes[-4:-1] == ["OFFBOARD", "AUTO.LOITER", "OFFBOARD"], changes


def test_persistent_fault_escalates_hold_to_land(tmp_path: Path, forward_bundle: Path):
    rig = _rig(tmp_path, forward_bundle, land_after_s=2.0)
    try:
        rig.wait_flying()
        rig.pause("camera")
        rig.wait_until(rig.runtime_done, 30, "hold, land and the end of the run")
    finally:
        rig.close()
    hold, land = rig.runner.supervisor.transitions[-2:]  # (a loaded machine may add holds
    assert (hold.new, land.new) == (HOLD, LAND)         # on deadline misses before these)
    assert FRAME_STALE in land.faults
    if hold.faults == (FRAME_STALE,):  # (else the hold began on a stall of the loaded machine)
        assert 2.0 <= land.t - hold.t <= 2.0 + 0.25
    assert rig.runner.stop_reason == "landed by the watchdog"
    last = json.loads((tmp_path / "vehicle.jsonl").read_text().splitlines()[-1])
    assert last["altitude"] == 0.0 and not last["armed"]


def test_offboard_denied_retries_then_fails_clearly(tmp_path: Path, forward_bundle: Path):
    rig = _rig(tmp_path, forward_bundle, deny_offboard=True,
               link=LinkConfig(offboard_retries=3, retry_backoff_s=0.1))
    try:
        rig.wait_until(rig.runtime_done, 60, "the refused start")
    finally:
        with pytest.raises(VehicleError, match="offboard start refused 3 times") as e:
            rig.close()
    assert "COMMAND_DENIED" in str(e.value)
    assert rig.link.offboard_attempts == 3


def test_cli_sigint_holds_then_exits_cleanly(tmp_path: Path, forward_bundle: Path):
    """The real ``cade-runtime --zenoh --mavsdk`` CLI against the sim processes."""
    from cade.runtime.zenoh_io import free_tcp_port

    mav, cam, zport = free_udp_port(), free_udp_port(), free_tcp_port()
    river = ["--difficulty", "easy", "--seed", "1003"]
    vehicle_log = tmp_path / "vehicle.jsonl"
    procs = [
        subprocess.Popen([str(SIM), "vehicle", "--connect", f"udpout:127.0.0.1:{mav}",
                          "--connect", f"udpout:127.0.0.1:{cam}", "--speedup", str(SPEEDUP),
                          "--log", str(vehicle_log), *river], stderr=subprocess.DEVNULL),
        subprocess.Popen([str(SIM), "camera", "--mavlink", f"udpin:127.0.0.1:{cam}", *river,
                          "--rate", "40", "--listen", "tcp/127.0.0.1:0", "--connect",
                          f"tcp/127.0.0.1:{zport}"], stderr=subprocess.DEVNULL),
    ]
    out = tmp_path / "live"
    runtime = subprocess.Popen(
        [str(SIM.parent / "cade-runtime"), "--zenoh", "--mavsdk", f"udpin://127.0.0.1:{mav}",
         "--bundle", str(forward_bundle), "--gt-mask", "--out", str(out),  # shield on
         "--time-scale", str(SPEEDUP), "--listen", f"tcp/127.0.0.1:{zport}", "--no-multicast",
         "--start-yaw", "45"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 60
        rec = out / "decisions.jsonl"
        while not (rec.exists() and sum(1 for _ in rec.open()) >= 20):
            assert runtime.poll() is None, runtime.communicate()
            assert time.monotonic() < deadline, "the CLI never started flying"
            time.sleep(0.1)
        runtime.send_signal(signal.SIGINT)
        stdout, stderr = runtime.communicate(timeout=30)
    finally:
        if runtime.poll() is None:
            runtime.kill()
        for p in procs:
            p.send_signal(signal.SIGINT)
        for p in procs:
            p.wait(timeout=10)
    assert runtime.returncode == 0, stderr
    assert "stopped: signal SIGINT" in stdout
    first = next(r for r in read_records(out / "decisions.jsonl") if "event" not in r)
    assert first["pose"]["yaw_deg"] == 45.0  # turned to --start-yaw before the policy flew
    assert abs(first["vehicle"]["pose"]["yaw_deg"] - 45.0) <= 5.0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["stop_reason"] == "signal SIGINT" and summary["error"] is None
    assert summary["segmenter"] is None  # --gt-mask: no segmenter runs
    last = json.loads(vehicle_log.read_text().splitlines()[-1])
    assert last["mode"] == "AUTO.LOITER" and last["armed"] and last["altitude"] > 4.0


def test_cli_exit_status_says_the_flight_ended_in_a_failsafe_landing(
        tmp_path: Path, forward_bundle: Path) -> None:
    """Finding 4: a flight the supervisor landed exits 5 (not 0 with "error": null)."""
    from cade.runtime.zenoh_io import free_tcp_port

    mav, cam, zport = free_udp_port(), free_udp_port(), free_tcp_port()
    river = ["--difficulty", "easy", "--seed", "1003"]
    vehicle = subprocess.Popen([str(SIM), "vehicle", "--connect", f"udpout:127.0.0.1:{mav}",
                                "--connect", f"udpout:127.0.0.1:{cam}", "--speedup",
                                str(SPEEDUP), *river], stderr=subprocess.DEVNULL)
    camera = subprocess.Popen([str(SIM), "camera", "--mavlink", f"udpin:127.0.0.1:{cam}", *river,
                               "--rate", "40", "--listen", "tcp/127.0.0.1:0", "--connect",
                               f"tcp/127.0.0.1:{zport}"], stderr=subprocess.DEVNULL)
    out = tmp_path / "live"
    runtime = subprocess.Popen(
        [str(SIM.parent / "cade-runtime"), "--zenoh", "--mavsdk", f"udpin://127.0.0.1:{mav}",
         "--bundle", str(forward_bundle), "--gt-mask", "--shield", "off", "--out", str(out),
         "--time-scale", str(SPEEDUP), "--listen", f"tcp/127.0.0.1:{zport}", "--no-multicast",
         "--land-after", "1"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        rec = out / "decisions.jsonl"
        deadline = time.monotonic() + 60
        while not (rec.exists() and sum(1 for _ in rec.open()) >= 20):
            assert runtime.poll() is None, runtime.communicate()
            assert time.monotonic() < deadline, "the CLI never started flying"
            time.sleep(0.1)
        camera.kill()
        stdout, stderr = runtime.communicate(timeout=60)
    finally:
        for p in (runtime, camera, vehicle):
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
                p.wait(timeout=10)
    assert runtime.returncode == 5, stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["exit_code"] == 5 and summary["landed_by"] == "watchdog"
    assert "stopped: landed by the watchdog" in stdout
    assert "flight state NOMINAL -> HOLD by the watchdog on frame_stale" in stderr


def test_cli_bad_input_is_one_line_and_non_zero(tmp_path: Path) -> None:
    exe = str(SIM.parent / "cade-runtime")
    cases = [
        ([exe, "--zenoh"], 2, "--mavsdk"),
        ([exe, "--zenoh", "--mavsdk", "14540", "--listen", "tcp/127.0.0.1:0"], 2,
         "expected a MAVSDK URL"),
        ([exe, "--zenoh", "--mavsdk", "udpin://127.0.0.1:9", "--bundle", str(tmp_path / "no"),
          "--listen", "tcp/127.0.0.1:0"], 3, "no such bundle"),
        ([exe, "--zenoh", "--mavsdk", "udpin://127.0.0.1:9", "--control-token-file",
          str(tmp_path / "token")], 2, "--control-token-file needs --http"),
        ([exe, "--zenoh", "--mavsdk", "udpin://127.0.0.1:9", "--http", "127.0.0.1:0",
          "--sim-world", "medium"], 2, "--sim-world needs DIFFICULTY:SEED"),
    ]
    for argv, code, text in cases:
        r = subprocess.run(argv, capture_output=True, text=True, timeout=60)
        assert r.returncode == code, r.stderr
        assert text in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr


def test_operator_hold_resume_and_land(tmp_path: Path, forward_bundle: Path):
    """``POST /control/*`` in flight: hold here, resume (refused while a fault is active), land."""
    rig = _rig(tmp_path, forward_bundle, http=True, control_token=TOKEN)
    assert rig.server is not None
    requests = rig.state.control_status

    def done(n: int) -> bool:
        reqs = requests()["requests"]
        return len(reqs) >= n and reqs[n - 1]["status"] != "taken" and \
            reqs[n - 1]["status"] != "pending"

    try:
        with httpx.Client(base_url=rig.server.url, timeout=5) as c:
            assert c.post("/control/hold", headers=AUTH).status_code == 409  # not flying yet
            rig.wait_flying()
            rig.wait_until(lambda: rig.runner.stats.waypoints >= 2, 20, "two waypoints")
            assert c.get("/mask.png").status_code == 200  # the dashboard sees the live view
            assert c.post("/control/hold").status_code == 401
            assert c.post("/control/hold", headers={"Authorization": "Bearer nope"}) \
                .status_code == 401
            with TestClient(create_app(rig.state)) as no_token:  # control not configured
                assert no_token.post("/control/hold", headers=AUTH).status_code == 403
            # hold: the vehicle holds where it is and the policy stops stepping
            assert c.post("/control/hold", headers=AUTH).status_code == 202
            rig.wait_until(lambda: done(1), 5, "the hold")
            held = rig.link.commanded
            wps = rig.runner.stats.waypoints
            assert held is not None and c.get("/status").json()["mode"] == "live:HOLD"
            time.sleep(1.0 / SPEEDUP)  # it brakes from cruise speed
            here = rig.link.telemetry.pose
            time.sleep(1.0 / SPEEDUP)  # then stays for 1 s (sim)
            assert here is not None and _dist(here, held) < 0.6
            assert _dist(rig.link.telemetry.pose, here) < 0.3
            assert rig.runner.stats.waypoints == wps and _dist(rig.link.commanded, held) < 0.3
            # resume is refused while the watchdog sees a fault (here: the camera stopped)
            rig.pause("camera")
            rig.wait_until(lambda: FRAME_STALE in rig.runner.supervisor.faults, 5, "stale feed")
            assert c.post("/control/resume", headers=AUTH).status_code == 202
            rig.wait_until(lambda: done(2), 5, "the refused resume")
            assert requests()["requests"][1]["status"] == "refused"
            assert "frame_stale" in requests()["requests"][1]["detail"]
            rig.resume("camera")
            rig.wait_until(lambda: not rig.runner.supervisor.fault_hold, 10, "recovery")
            assert rig.runner.stats.waypoints == wps  # still the operator's hold
            assert rig.runner.flight_state == HOLD
            # resume: policy flight again
            assert c.post("/control/resume", headers=AUTH).status_code == 202
            rig.wait_until(lambda: rig.runner.stats.waypoints > wps, 10, "flight after resume")
            assert requests()["requests"][2]["status"] == "done"
            # land: final; the run ends when the vehicle disarms
            assert c.post("/control/land", headers=AUTH).status_code == 202
            rig.wait_until(rig.runtime_done, 40, "the landing")
            r = c.post("/control/hold", headers=AUTH)
            assert r.status_code == 409 and "not flying" in r.json()["detail"]
            status = c.get("/status").json()
    finally:
        rig.close()
    assert rig.runner.stop_reason == "landed by the operator", rig.runner.error
    assert rig.runner.error is None and rig.runner.supervisor.landed_by == "operator"
    assert rig.runner.send.offboard_stopped  # offboard off before AUTO.LAND
    assert status["mode"] == "live:LAND" and status["source"]["operator"]["land"]
    reqs = status["control"]["requests"]
    assert [(q["who"], q["command"], q["status"]) for q in reqs] == [
        ("operator", "hold", "done"), ("operator", "resume", "refused"),
        ("operator", "resume", "done"), ("operator", "land", "done")]
    events = [r for r in rig.records() if r.get("event") == "operator"]
    assert [(e["who"], e["command"], e["outcome"]) for e in events] == \
        [(q["who"], q["command"], q["status"]) for q in reqs]
    assert all(e["t_request"] <= e["t_wall"] for e in events)
    last = json.loads((tmp_path / "vehicle.jsonl").read_text().splitlines()[-1])
    assert last["altitude"] == 0.0 and not last["armed"]


def test_readyz_checks_the_vehicle_link_only_in_live_flight() -> None:
    state = RuntimeState()
    state.set_bundle({"name": "test"})
    state.record_decision({"latency_ms": {"total": 1.0}, "action": [1, 1, 1, 1],
                           "shield": None, "faults": []})
    with TestClient(create_app(state)) as c:
        r = c.get("/readyz")  # open loop: no vehicle check
        assert r.status_code == 200 and "vehicle_link" not in r.json()["checks"]
        state.set_vehicle_link(False)  # live flight, link down
        r = c.get("/readyz")
        assert r.status_code == 503 and r.json() == {"ready": False, "checks": {
            "models_loaded": True, "frame_processed": True, "frames_fresh": True,
            "vehicle_link": False}}
        state.set_vehicle_link(True)
        r = c.get("/readyz")
        assert r.status_code == 200 and r.json()["checks"]["vehicle_link"] is True


def test_the_altitude_envelope_judges_the_commanded_lattice_pose(tmp_path: Path) -> None:
    """A policy that always climbs, flown with the envelope [4.5, 5.5] m around the 5 m
    take-off: every climb (to 6 m from the commanded 5 m lattice pose) is barred, so the
    shield holds the altitude; the record says the envelope decided."""
    bias = np.zeros(12)
    bias[[0, 4, 6, 10]] = 10.0  # climb, yaw hold, forward, lateral hold
    bundle = make_bundle(tmp_path / "b", policy=policy_onnx(logit_bias=bias),
                         shield=ShieldParams(altitude_envelope_m=(4.5, 5.5)))
    rig = Rig(tmp_path / "run", RigOptions(
        bundle, difficulty="easy", seed=1003, speedup=SPEEDUP, gt_mask=True, shield=True,
        watchdog=SupervisorConfig(frame_age_limit_s=FRAME_AGE_LIMIT_S))).start()
    try:
        rig.wait_flying()
        rig.wait_until(lambda: rig.runner.stats.waypoints >= 4, 30, "four waypoints")
        altitude = rig.link.telemetry.pose.altitude
    finally:
        rig.close()
    decisions = [r for r in rig.records() if "obs" in r and r.get("shield")]
    assert decisions and all(r["shield"]["envelope"]["proposed_barred"] for r in decisions)
    assert all(r["policy"]["action"][0] == 0 and r["action"][0] != 0 for r in decisions)
    assert all(r["pose"]["altitude"] == 5.0 for r in decisions)  # the lattice, not telemetry
    assert all(4.5 <= r["waypoint"]["altitude"] <= 5.5 for r in decisions)
    assert abs(altitude - 5.0) < 0.5

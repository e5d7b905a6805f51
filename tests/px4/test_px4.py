"""Against real PX4 SITL (SIH quadrotor): the ``cade-runtime`` live CLI, the sim camera on PX4's
GCS link, PX4's own flight mode watched on a third MAVLink link.

PX4 runs ``SPEED_FACTOR`` times faster than wall time (``PX4_SIM_SPEED_FACTOR``) and the runtime's
clock with it (``--time-scale``). Skipped, with the reason, when no PX4 launcher is found
(``$PX4_SIH`` or ``../shared/px4-sitl/run-sih.sh``).
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest

from cade.runtime.record import read_records
from cade.runtime.zenoh_io import free_tcp_port
from cade.sim.river.world import RiverWorld
from tests.px4.sitl import ModeWatcher, Px4, camera_rate, launcher, start_px4

pytestmark = pytest.mark.timeout(240)
BIN = Path(sys.executable).parent
DIFFICULTY, SEED = "medium", 2021
FRAME_AGE_LIMIT_S = 0.5
TOKEN = "operator-token-0123456789"


@pytest.fixture
def px4(tmp_path: Path) -> Iterator[Px4]:
    launcher()  # skips with the reason when there is no PX4
    p = start_px4(tmp_path)
    try:
        yield p
    finally:
        p.stop()


@pytest.fixture
def modes(px4: Px4) -> Iterator[ModeWatcher]:
    w = ModeWatcher(px4)
    try:
        yield w
    finally:
        w.close()


_FLIGHTS: list[Flight] = []
"""The flights the running test started (:func:`_stop_flights` stops what is left of them)."""


@pytest.fixture(autouse=True)
def _stop_flights() -> Iterator[None]:
    """A test that fails before :meth:`Flight.finish` would leave its camera and runtime
    running, loading the machine for the tests after it: stop them at teardown."""
    yield
    while _FLIGHTS:
        _FLIGHTS.pop().stop()


class Flight:
    """``cade-sim camera`` on PX4's GCS link and ``cade-runtime`` on its offboard link."""

    def __init__(self, tmp: Path, px4: Px4, *runtime_args: str) -> None:
        _FLIGHTS.append(self)
        self.out = tmp / "live"
        self.px4 = px4
        zport = free_tcp_port()
        river = ["--difficulty", DIFFICULTY, "--seed", str(SEED)]
        yaw = RiverWorld.generate(SEED, DIFFICULTY).start_pose().yaw_deg
        self.camera = subprocess.Popen(
            [str(BIN / "cade-sim"), "camera", "--mavlink", px4.gcs_url, *river, "--rate",
             camera_rate(px4.speed),
             "--listen", f"tcp/127.0.0.1:{zport}", "--no-multicast"],
            stdout=subprocess.DEVNULL, stderr=(tmp / "camera.log").open("w"))
        self.runtime = subprocess.Popen(
            [str(BIN / "cade-runtime"), "--zenoh", "--mavsdk", px4.mavsdk_url, "--connect",
             f"tcp/127.0.0.1:{zport}", "--listen", "tcp/127.0.0.1:0", "--no-multicast",
             "--time-scale", f"{px4.speed:g}", "--start-yaw", f"{yaw}", "--out", str(self.out),
             *runtime_args],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        self.stdout = self.stderr = ""

    def decisions(self) -> list[dict[str, Any]]:
        rec = self.out / "decisions.jsonl"
        return [r for r in read_records(rec) if "event" not in r] if rec.exists() else []

    def events(self, kind: str) -> list[dict[str, Any]]:
        return [r for r in read_records(self.out / "decisions.jsonl") if r.get("event") == kind]

    def wait_decisions(self, n: int, timeout: float = 60.0) -> None:
        deadline = time.monotonic() + timeout
        while len(self.decisions()) < n:
            assert self.runtime.poll() is None, self.finish(0)
            assert self.px4.alive(), self.px4.log[-2000:]
            assert time.monotonic() < deadline, f"fewer than {n} decisions in {timeout} s"
            time.sleep(0.1)

    def finish(self, timeout: float = 60.0) -> int:
        """Wait for the runtime to exit; stop the camera. The runtime's exit status."""
        try:
            self.stdout, self.stderr = self.runtime.communicate(timeout=timeout)
        finally:
            if self.runtime.poll() is None:
                self.runtime.kill()
                self.stdout, self.stderr = self.runtime.communicate()
            if self.camera.poll() is None:
                self.camera.send_signal(signal.SIGTERM)
                self.camera.wait(timeout=10)
        return self.runtime.returncode

    def summary(self) -> dict[str, Any]:
        return json.loads((self.out / "summary.json").read_text())

    def stop(self) -> None:
        """Kill whichever of the runtime and the camera still runs."""
        for proc in (self.runtime, self.camera):
            if proc.poll() is None:
                proc.kill()
                proc.wait(timeout=10)


def _wait(pred: Any, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not pred():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.05)


def test_closed_loop_flight_is_continuous_and_scored(tmp_path: Path, px4: Px4,
                                                      modes: ModeWatcher) -> None:
    """40 s (sim) of flight on the medium river 2021, segmenter on RGB, shield on; the end of
    ``--duration`` leaves PX4 in its own Hold mode."""
    f = Flight(tmp_path, px4, "--duration", "40")
    assert f.finish(120) == 0, f.stderr
    assert "stopped: duration reached" in f.stdout
    steps = [r for r in f.decisions() if r["new_waypoint"]]
    triggers = [r["trigger"] for r in steps]
    # the steps follow each other as the vehicle arrives (was: half of them ended on the
    # 3 s timeout); a loaded machine adds some (holds, missed ticks), measured 1-6 of 20-60
    assert len(steps) >= 15 and triggers.count("timeout") <= len(steps) // 4, triggers
    assert set(triggers) <= {"start", "arrived", "overshoot", "timeout"}
    assert f.summary()["stats"]["step_timeouts"] == triggers.count("timeout")
    score_json = tmp_path / "score.json"
    score = subprocess.run([str(BIN / "cade-sim"), "score", str(f.out / "decisions.jsonl"),
                            "--difficulty", DIFFICULTY, "--seed", str(SEED), "--json",
                            str(score_json)], capture_output=True, text=True, timeout=120)
    s = json.loads(score_json.read_text())
    assert score.returncode == 0 and s["violations"] == [], score.stdout
    assert s["segments_visited"] >= 3, s  # 40 s: 5-15 segments measured, by the machine's load
    _wait(lambda: modes.mode == "AUTO.LOITER", 10, "PX4 Hold after the flight")
    assert modes.armed
    phases = [e["phase"] for e in f.events("phase")]
    assert phases[:2] == ["connecting", "waiting_camera"] and "flying" in phases
    assert "phase flying" in f.stderr and "phase climb" in f.stderr  # a log line per phase


def test_camera_loss_holds_then_lands_in_px4_land_mode(tmp_path: Path, px4: Px4,
                                                       modes: ModeWatcher) -> None:
    """The camera killed: HOLD within 250 ms after the frame-age limit, LAND after
    ``--land-after``, PX4 in AUTO.LAND then disarmed; offboard never comes back; exit 5."""
    f = Flight(tmp_path, px4, "--frame-age-limit", f"{FRAME_AGE_LIMIT_S}", "--land-after", "2")
    f.wait_decisions(20)
    f.camera.kill()
    t_kill = time.monotonic()
    code = f.finish(90)
    assert code == 5, f.stderr  # the flight ended in the supervisor's landing
    summary = f.summary()
    assert summary["landed_by"] == "watchdog" and summary["stop_reason"] == \
        "landed by the watchdog"
    events = f.events("watchdog")
    hold, land = events[-2:]
    assert (hold["to"], land["to"]) == ("HOLD", "LAND") and "frame_stale" in hold["faults"]
    late = hold["t"] - hold["frame_seen_t"] - FRAME_AGE_LIMIT_S
    assert 0.0 <= late <= 0.25, late
    assert hold["flight_mode"] == "OFFBOARD" and land["t"] - hold["t"] >= 2.0
    seen = modes.modes_since(t_kill)
    assert "AUTO.LAND" in seen, seen
    after = seen[seen.index("AUTO.LAND"):]
    assert "OFFBOARD" not in after, seen  # offboard stopped before the landing
    assert not modes.armed
    time.sleep(2.0 / px4.speed)
    assert modes.mode != "OFFBOARD" and not modes.armed  # no setpoints after the disarm
    assert "flight state HOLD -> LAND by the watchdog" in f.stderr


def test_operator_hold_resume_and_land(tmp_path: Path, px4: Px4, modes: ModeWatcher) -> None:
    token = tmp_path / "token"
    token.write_text(TOKEN)
    token.chmod(0o600)
    port = free_tcp_port()
    f = Flight(tmp_path, px4, "--http", f"127.0.0.1:{port}", "--control-token-file", str(token))
    auth = {"Authorization": f"Bearer {TOKEN}"}
    with httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=5) as c:
        f.wait_decisions(20)
        status = c.get("/status").json()
        assert status["mode"] == "live:NOMINAL" and status["source"]["vehicle"]["armed"]
        assert c.post("/control/hold", headers=auth).status_code == 202
        _wait(lambda: c.get("/status").json()["mode"] == "live:HOLD", 5, "the hold")
        n = len([r for r in f.decisions() if r["new_waypoint"]])
        time.sleep(3.0 / px4.speed)
        s = c.get("/status").json()["source"]
        assert s["vehicle"]["flight_mode"] == "OFFBOARD" and modes.mode == "OFFBOARD"
        held, here = s["setpoint"], s["vehicle"]["pose"]
        drift = ((held["north"] - here["north"]) ** 2 + (held["east"] - here["east"]) ** 2) ** .5
        assert drift < 1.0, (held, here)  # PX4 brakes from cruise speed onto the hold point
        assert len([r for r in f.decisions() if r["new_waypoint"]]) == n  # no policy step
        assert c.post("/control/resume", headers=auth).status_code == 202
        _wait(lambda: len([r for r in f.decisions() if r["new_waypoint"]]) > n + 3, 20,
              "flight after the resume")
        t_land = time.monotonic()
        assert c.post("/control/land", headers=auth).status_code == 202
        code = f.finish(90)
    assert code == 6, f.stderr  # the flight ended in the operator's landing
    ops = [(e["command"], e["outcome"]) for e in f.events("operator")]
    assert ops == [("hold", "done"), ("resume", "done"), ("land", "done")]
    assert f.summary()["stop_reason"] == "landed by the operator"
    seen = modes.modes_since(t_land)
    assert "AUTO.LAND" in seen and "OFFBOARD" not in seen[seen.index("AUTO.LAND"):], seen
    assert not modes.armed


def test_sigint_leaves_px4_in_hold_and_exits_0(tmp_path: Path, px4: Px4,
                                              modes: ModeWatcher) -> None:
    f = Flight(tmp_path, px4)
    f.wait_decisions(20)
    f.runtime.send_signal(signal.SIGINT)
    assert f.finish(60) == 0, f.stderr
    assert "stopped: signal SIGINT" in f.stdout and f.summary()["error"] is None
    _wait(lambda: modes.mode == "AUTO.LOITER", 10, "PX4 Hold")
    assert modes.armed  # holds in the air


def test_px4_killed_mid_flight_takes_the_link_loss_path(tmp_path: Path, px4: Px4) -> None:
    f = Flight(tmp_path, px4, "--land-after", "2")
    f.wait_decisions(20)
    px4.kill()
    code = f.finish(90)
    assert code == 4, f.stderr
    err = [line for line in f.stderr.splitlines() if line.startswith("cade-runtime: error:")]
    assert len(err) == 1 and "vehicle link lost" in err[0], f.stderr
    events = f.events("watchdog")
    assert events[-1]["to"] == "LAND" and "link_lost" in events[-1]["faults"], events
    assert f.summary()["stop_reason"] == "vehicle link lost during the landing"


def test_a_bundle_nan_in_flight_never_flies_and_px4_lands(tmp_path: Path, px4: Px4,
                                                         modes: ModeWatcher) -> None:
    """A bundle that passes the loader's probe but whose policy is NaN in flight: against real
    PX4 no decision is kept or flown, every setpoint that left the process is finite, and the
    repeated numeric faults land the vehicle in PX4's AUTO.LAND (exit 5)."""
    import math

    from cade.contract import NOOP
    from tests.runtime.bundle_factory import make_bundle, policy_onnx

    bundle = make_bundle(tmp_path / "nan-bundle", policy=policy_onnx(nan=True))
    t0 = time.monotonic()
    f = Flight(tmp_path, px4, "--bundle", str(bundle), "--gt-mask", "--land-after", "2")
    code = f.finish(120)
    assert code == 5, f.stderr
    recs = f.decisions()
    assert recs, f.stderr
    for r in recs:
        assert r["faults"] == ["policy_not_finite"] and r["action"] == list(NOOP), r
        assert r["shield"] is None or r["shield"]["reason"] != "kept"
        sp = r.get("setpoint")
        assert sp is None or all(isinstance(v, float) and math.isfinite(v) for v in sp.values())
    assert f.summary()["stats"]["waypoints"] == 0
    land = f.events("watchdog")[-1]
    assert land["to"] == "LAND" and "repeated_numeric" in land["faults"], land
    assert "AUTO.LAND" in modes.modes_since(t0)

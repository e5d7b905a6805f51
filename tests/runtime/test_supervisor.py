"""The flight supervisor on a hand clock, the send path, and the live runner with fakes."""

from __future__ import annotations

import asyncio
import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pytest

from cade.contract import Pose
from cade.runtime.flightpath import Leg, SpeedLimits, arrived
from cade.runtime.live import LiveConfig, LiveRunner, decision_faults
from cade.runtime.sendpath import SendPath
from cade.runtime.sources import Frame
from cade.runtime.state import RuntimeState
from cade.runtime.supervisor import (
    Command,
    Fault,
    FlightState,
    Outcome,
    Supervisor,
    SupervisorConfig,
    Who,
)
from cade.runtime.vehicle import LinkConfig, Telemetry

NOMINAL, HOLD, LAND = FlightState.NOMINAL, FlightState.HOLD, FlightState.LAND


def test_a_fault_holds_at_once_and_recovers_after_the_clear_time() -> None:
    s = Supervisor(SupervisorConfig(recover_after_s=1.0))
    assert s.update(100.0).state == NOMINAL
    u = s.update(100.0, faults=[Fault.FRAME_STALE])
    assert u.state == HOLD and [(t.old, t.new, t.who) for t in u.transitions] == \
        [(NOMINAL, HOLD, Who.WATCHDOG)]
    assert u.transitions[0].faults == ("frame_stale",) and u.transitions[0].t == 100.0
    assert s.update(100.5).state == HOLD  # clear, not long enough
    assert s.update(101.1).state == HOLD  # the clear time starts at the first clear tick
    assert s.update(101.5).state == NOMINAL
    assert s.epoch == 2


def test_a_persistent_fault_lands_and_land_is_final() -> None:
    s = Supervisor(SupervisorConfig(land_after_s=5.0))
    s.update(0.0, faults=[Fault.LINK_LOST])
    assert s.update(4.9, faults=[Fault.LINK_LOST]).state == HOLD
    u = s.update(5.1, faults=[Fault.LINK_LOST, Fault.DEADLINE_MISSES])
    assert u.state == LAND and s.landed_by == Who.WATCHDOG
    assert s.update(100.0).state == LAND and s.check(200.0).state == LAND
    r = s.update(201.0, commands=[Command.RESUME, Command.HOLD]).results
    assert [x.outcome for x in r] == [Outcome.REFUSED, Outcome.REFUSED]


def test_a_flickering_fault_restarts_the_land_timer_and_no_recover_stays_in_hold() -> None:
    s = Supervisor(SupervisorConfig(land_after_s=5.0, recover=False))
    s.update(0.0, faults=[Fault.FRAME_STALE])
    s.update(4.0)
    assert s.update(8.0, faults=[Fault.FRAME_STALE]).state == HOLD  # persisted 0 s, not 8 s
    s.update(12.0)
    assert s.update(72.0).state == HOLD  # recovery disabled
    r = s.update(73.0, commands=[Command.RESUME]).results[0]
    assert r.outcome == Outcome.REFUSED and "--no-recover" in r.detail


def test_a_stalled_loop_holds_from_check_and_the_beat_clears_it() -> None:
    s = Supervisor(SupervisorConfig(stall_limit_s=0.5))
    s.beat(10.0)
    assert s.check(10.4).state == NOMINAL
    u = s.check(10.6)
    assert u.state == HOLD and u.transitions[0].faults == ("loop_stalled",)
    s.beat(10.7)
    assert Fault.LOOP_STALLED not in s.faults


def test_operator_hold_resume_and_land() -> None:
    s = Supervisor(SupervisorConfig(recover_after_s=1.0))
    u = s.update(0.0, commands=[Command.RESUME, Command.HOLD])
    assert [r.outcome for r in u.results] == [Outcome.IGNORED, Outcome.DONE]
    assert u.state == HOLD and u.transitions[0].who == Who.OPERATOR
    # a fault during the operator's hold: resume refused while it is active
    r = s.update(1.0, faults=[Fault.FRAME_STALE], commands=[Command.RESUME]).results[0]
    assert r.outcome == Outcome.REFUSED and "frame_stale" in r.detail
    assert s.fault_hold and s.operator_hold
    s.update(1.5)
    r = s.update(1.6, commands=[Command.RESUME]).results[0]  # fault clear, watchdog recovering
    assert r.outcome == Outcome.DONE and "once the watchdog recovers" in r.detail
    assert s.state == HOLD
    assert s.update(2.6).state == NOMINAL
    u = s.update(3.0, commands=[Command.LAND])
    assert u.state == LAND and s.landed_by == Who.OPERATOR


def test_repeated_numeric_faults_land_and_degenerate_frames_hold_then_land() -> None:
    s = Supervisor(SupervisorConfig(numeric_fault_limit=3, recover_after_s=1.0))
    t = 0.0
    for i in range(2):  # hold, recover, fault again: the run is not reset by the hold
        u = s.update(t, decided=True, decision_faults=[Fault.NAN_OUTPUT])
        assert u.state == HOLD, i
        t += 1.1
        s.update(t)
        t += 1.1
        assert s.update(t).state == NOMINAL
    u = s.update(t, decided=True, decision_faults=[Fault.NAN_OUTPUT])
    assert u.state == LAND and "repeated_numeric" in u.transitions[-1].faults
    # a clean decision between them resets the run
    s = Supervisor(SupervisorConfig(numeric_fault_limit=2, recover_after_s=0.0))
    s.update(0.0, decided=True, decision_faults=[Fault.MODEL_FAULT])
    s.update(0.1)
    s.update(0.2, decided=True)
    assert s.update(0.3, decided=True, decision_faults=[Fault.MODEL_FAULT]).state == HOLD
    # degenerate frames: no hold before the limit, a hold at it, a land when the run is old
    s = Supervisor(SupervisorConfig(degenerate_frame_limit=10, land_after_s=5.0))
    for i in range(9):
        assert s.update(i * 0.05, decided=True,
                        decision_faults=[Fault.DEGENERATE_FRAME]).state == NOMINAL
    u = s.update(0.45, decided=True, decision_faults=[Fault.DEGENERATE_FRAME])
    assert u.state == HOLD and u.transitions[0].faults == ("degenerate_frames",)
    s.update(2.0)
    assert s.update(3.1).state == NOMINAL
    assert s.update(5.1, decided=True, decision_faults=[Fault.DEGENERATE_FRAME]).state == LAND


def test_bad_input_is_refused() -> None:
    s = Supervisor()
    with pytest.raises(ValueError, match="not condition faults"):
        s.update(0.0, faults=[Fault.NAN_OUTPUT])
    with pytest.raises(ValueError):
        s.update(0.0, faults=["gremlins"])
    with pytest.raises(ValueError, match="decided=True"):
        s.update(0.0, decision_faults=[Fault.NAN_OUTPUT])
    with pytest.raises(ValueError, match="frame_age_limit_s"):
        SupervisorConfig(frame_age_limit_s=0)
    assert decision_faults(["policy output not finite", "degenerate_frame", "oops"]) == \
        {Fault.NAN_OUTPUT, Fault.DEGENERATE_FRAME, Fault.MODEL_FAULT}


def test_legs_move_at_the_speed_limits_and_arrive_before_the_vehicle_stops() -> None:
    a, b = Pose(0.0, 0.0, 5.0, 0.0), Pose(1.0, 0.0, 5.0, 40.0)
    leg = Leg.plan(a, b, 10.0, SpeedLimits(xy_m_s=2.0, z_m_s=1.0, yaw_deg_s=45.0))
    assert leg.duration == pytest.approx(40.0 / 45.0)  # the yaw is the slowest axis here
    p, v = leg.setpoint(10.0 + leg.duration / 2)
    assert p.north == pytest.approx(0.5) and p.yaw_deg == pytest.approx(20.0)
    assert v == pytest.approx((1.0 / leg.duration, 0.0, 0.0))
    assert leg.setpoint(20.0) == (b, (0.0, 0.0, 0.0))
    near = Pose(0.5, 0.0, 5.0, 35.0)
    assert not arrived(leg, 10.1, near, 0.6, 10.0)  # the setpoint is still moving
    assert arrived(leg, 11.0, near, 0.6, 10.0)
    assert not arrived(leg, 11.0, Pose(0.3, 0.0, 5.0, 35.0), 0.6, 10.0)
    # the look-ahead: past the waypoint the setpoint runs on at the leg's velocity, then stops
    run = Leg.plan(a, Pose(1.0, 0.0, 5.0, 0.0), 0.0, SpeedLimits(xy_m_s=2.0), lookahead_m=0.5)
    assert run.duration == pytest.approx(0.5) and run.beyond == pytest.approx(0.25)
    assert run.done(0.5)
    p, v = run.setpoint(0.6)
    assert p.north == pytest.approx(1.2) and v == pytest.approx((2.0, 0.0, 0.0))
    assert run.setpoint(5.0) == (Pose(1.5, 0.0, 5.0, 0.0), (0.0, 0.0, 0.0))
    assert Leg.plan(a, Pose(0.0, 0.0, 5.0, 10.0), 0.0, SpeedLimits(), 0.5).beyond == 0.0
    # a vehicle that passed the waypoint while its heading caught up has arrived too
    assert arrived(run, 2.0, Pose(1.45, 0.1, 5.0, 1.0), 0.4, 3.0)
    assert not arrived(run, 2.0, Pose(2.0, 0.0, 5.0, 1.0), 0.4, 3.0)  # past the run-on
    assert not arrived(run, 2.0, Pose(1.3, 0.0, 5.0, 5.0), 0.4, 3.0)  # heading not yet
    climb = Leg.plan(a, Pose(0.0, 0.0, 6.0, 0.0), 0.0, SpeedLimits(z_m_s=0.5))
    assert climb.duration == pytest.approx(2.0) and climb.setpoint(1.0)[1][2] == -0.5


# --- the send path and the runner with fakes ------------------------------------------------


class HandClock:
    def __init__(self, t: float = 1000.0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


@dataclass
class FakeVehicle:
    """Records every command; telemetry says: connected, armed, in OFFBOARD at ``pose``."""

    pose: Pose = field(default_factory=lambda: Pose(0.0, 0.0, 5.0, 0.0))
    commands: list[tuple[str, Any]] = field(default_factory=list)
    commanded: Pose | None = None
    config: LinkConfig = field(default_factory=LinkConfig)
    url: str = "fake://"

    @property
    def telemetry(self) -> Telemetry:
        p = self.pose
        return Telemetry(p.north, p.east, -p.altitude, p.yaw_deg, armed=True, in_air=True,
                         flight_mode="OFFBOARD", connected=True)

    def command(self, pose: Pose, velocity: Any = None) -> None:
        self.commands.append(("setpoint", pose))
        self.commanded = pose

    def hold_here(self) -> Pose:
        self.commands.append(("hold", self.pose))
        self.commanded = self.pose
        return self.pose

    def stop_offboard_blocking(self) -> None:
        self.commands.append(("offboard_stop", None))

    def land_blocking(self) -> None:
        self.commands.append(("land", None))

    def start_offboard_blocking(self) -> None:
        self.commands.append(("offboard_start", None))


def test_the_send_path_refuses_a_waypoint_decided_before_a_hold() -> None:
    clock = HandClock(0.0)
    v = FakeVehicle()
    sup = Supervisor(SupervisorConfig(stall_limit_s=0.5, recover_after_s=0.0))
    send = SendPath(v, sup, clock)  # type: ignore[arg-type]
    send.beat()
    epoch = send.epoch  # a decision starts ...
    clock.t = 0.6
    assert send.check().state == HOLD  # ... the loop stalls, the monitor holds ...
    wp = Pose(1.0, 0.0, 5.0, 0.0)
    assert not send.setpoint(wp, epoch)  # ... and the late waypoint is refused
    send.beat()
    send.update(0.7)
    assert send.state == NOMINAL  # recovered at once: still refused, a transition happened
    assert not send.setpoint(wp, epoch)
    assert v.commands == [("hold", v.pose)] and send.refused == 2
    assert send.setpoint(wp, send.epoch) and v.commands[-1] == ("setpoint", wp)
    # LAND: offboard stopped before AUTO.LAND, nothing sent afterwards
    send.update(1.0, commands=[Command.LAND])
    send.wait_landing_command(5.0)
    assert [c for c, _ in v.commands[-2:]] == ["offboard_stop", "land"]
    assert not send.setpoint(wp, send.epoch)
    send.final_hold()
    assert v.commands[-1][0] == "land"


class StallingLoop:
    """A DecisionLoop stand-in: every step flies forward 1 m; ``stall`` runs inside a step."""

    def __init__(self) -> None:
        from cade.runtime.loop import DecisionLoop  # noqa: F401  (the interface mimicked)

        self.pose = Pose(0.0, 0.0, 5.0, 0.0)
        self.prev_action = np.array([1, 1, 1, 1])
        self.stall: Any = None
        self.steps = 0

    def step(self, frame: Frame, new_waypoint: bool = True) -> Any:
        self.steps += 1
        if self.stall is not None:
            stall, self.stall = self.stall, None
            stall()
        wp = Pose(self.pose.north + 1.0, self.pose.east, self.pose.altitude, self.pose.yaw_deg)
        return _FakeDecision(frame, wp)


@dataclass
class _FakeDecision:
    frame: Frame
    waypoint: Pose
    action: np.ndarray = field(default_factory=lambda: np.array([1, 1, 2, 1]))
    faults: list[str] = field(default_factory=list)

    @property
    def perceived(self) -> Any:
        return type("P", (), {"mask": None})()

    def record(self) -> dict[str, Any]:
        return {"frame_id": self.frame.id, "waypoint": None, "latency_ms": {"total": 1.0},
                "action": self.action.tolist(), "shield": None, "faults": self.faults}


class FakeSource:
    def __init__(self) -> None:
        self.n = 0

    def latest(self) -> Frame:
        self.n += 1
        return Frame(self.n, time.time(), np.zeros((4, 4, 3), np.uint8))

    def info(self) -> dict[str, Any]:
        return {}


class ListRecorder:
    def __init__(self) -> None:
        self.lines: list[dict[str, Any]] = []

    def write(self, line: dict[str, Any], view: Any = None) -> None:  # a RecordSink
        self.lines.append(line)


def test_a_stalled_decision_never_sends_its_waypoint_after_the_hold() -> None:
    """Finding 10: the real LiveRunner, SendPath and Supervisor on a hand clock; the monitor's
    check runs inside the stalled decision, as the monitor thread would."""
    clock = HandClock()
    v, loop, rec = FakeVehicle(), StallingLoop(), ListRecorder()
    runner = LiveRunner(loop, FakeSource(), v, RuntimeState(), rec,  # type: ignore[arg-type]
                        LiveConfig(speed=SpeedLimits(xy_m_s=100.0)),
                        SupervisorConfig(stall_limit_s=0.5, recover_after_s=0.1), clock=clock)
    v.commanded = loop.pose
    runner.phase = runner.phase.FLYING
    runner.tick()  # the first decision: a waypoint 1 m ahead, streamed at once
    assert runner.stats.waypoints == 1 and v.commands[-1][0] == "setpoint"
    late: list[Pose] = []

    def stall() -> None:
        clock.t += 0.6  # the decision blocks past the stall limit ...
        assert runner.send.check().state == HOLD  # ... and the monitor commands the hold
        late.append(v.commanded)

    v.pose = v.commanded  # arrived: the next tick steps the policy (and stalls)
    clock.t += 0.05
    loop.stall = stall
    n = len(v.commands)
    runner.tick()
    assert loop.steps == 2 and runner.flight_state == HOLD
    assert v.commands[n:] == [("hold", v.pose)], v.commands[n:]  # the waypoint was not sent
    assert runner.send.refused == 1
    ev = [x for x in rec.lines if x.get("event") == "watchdog"]
    assert ev[-1]["to"] == "HOLD" and ev[-1]["faults"] == ["loop_stalled"]
    assert ev[-1]["flight_mode"] == "OFFBOARD"
    for _ in range(4):  # the loop runs again: recovery, then flight from the hold pose
        clock.t += 0.05
        runner.tick()
    assert runner.flight_state == NOMINAL
    assert runner.plan is not None and runner.plan.base == v.pose  # from where it held
    assert math.isclose(runner.plan.leg.end.north, v.pose.north + 1.0)
    assert [c for c, _ in v.commands[n + 1:]] == ["setpoint"] * (len(v.commands) - n - 1) != []


def test_a_real_monitor_thread_races_the_decision() -> None:
    """The same with the monitor thread and a wall clock: the decision blocks 0.8 s."""
    v, loop, rec = FakeVehicle(), StallingLoop(), ListRecorder()
    runner = LiveRunner(loop, FakeSource(), v, RuntimeState(), rec,  # type: ignore[arg-type]
                        LiveConfig(speed=SpeedLimits(xy_m_s=100.0)),
                        SupervisorConfig(stall_limit_s=0.3, check_period_s=0.01))
    v.commanded = loop.pose
    runner.phase = runner.phase.FLYING
    runner.send.start_monitor()
    try:
        runner.tick()
        v.pose = v.commanded
        loop.stall = lambda: time.sleep(0.8)
        n = len(v.commands)
        time.sleep(0.06)
        runner.tick()
    finally:
        runner.send.stop_monitor()
    assert [c for c, _ in v.commands[n:]] == ["hold"] and runner.flight_state == HOLD


def test_the_state_is_ready_only_while_nominal_or_operator_held() -> None:
    state = RuntimeState()
    v = FakeVehicle()
    runner = LiveRunner(StallingLoop(), FakeSource(), v, state, ListRecorder(),  # type: ignore
                        supervisor_config=SupervisorConfig(stall_limit_s=0.5),
                        clock=HandClock())
    assert state.ready()[1]["flight_nominal"] is True
    runner.send.update(0.0, commands=[Command.HOLD])
    assert state.ready()[1]["flight_nominal"] is True  # the operator's hold is not a fault
    runner.send.update(0.1, faults=[Fault.FRAME_STALE])
    assert state.ready()[1]["flight_nominal"] is False  # at the transition, not a tick later


def test_runner_run_on_an_event_loop_with_fakes() -> None:
    """A whole run without I/O: climb skipped (fake take-off), 1 s of flight, final hold."""
    v, loop, rec = FakeVehicle(), StallingLoop(), ListRecorder()

    async def take_off(alt: float, speedup: float = 1.0, on_phase: Any = None) -> Pose:
        for p in ("health", "arming", "offboard", "climb"):
            on_phase(p)
        v.commanded = Pose(0.0, 0.0, alt, 0.0)
        return v.commanded

    v.take_off = take_off  # type: ignore[attr-defined]
    v.reached = lambda target: True  # type: ignore[attr-defined]
    runner = LiveRunner(loop, FakeSource(), v, RuntimeState(), rec,  # type: ignore[arg-type]
                        LiveConfig(duration_s=0.5, time_scale=4.0, start_yaw_deg=10.0))
    asyncio.run(runner.run(connect=False))
    phases = [x["phase"] for x in rec.lines if x.get("event") == "phase"]
    assert phases == ["waiting_camera", "health", "arming", "offboard", "climb", "turn",
                      "flying", "stopping", "done"]
    assert runner.stop_reason == "duration reached" and v.commands[-1][0] == "offboard_stop"
    assert runner.stats.waypoints >= 1

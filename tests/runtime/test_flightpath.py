"""Continuous flight between waypoints: why the policy steps (``step_trigger``), and the live
loop counting the steps that ended on the timeout and recording each step's trigger."""

from __future__ import annotations

from cade.contract import Pose
from cade.runtime.flightpath import Leg, SpeedLimits, overshot, step_trigger
from cade.runtime.live import LiveConfig, LiveRunner
from cade.runtime.state import RuntimeState
from tests.runtime.test_supervisor import (
    FakeSource,
    FakeVehicle,
    HandClock,
    ListRecorder,
    StallingLoop,
)

START = Pose(0.0, 0.0, 5.0, 0.0)
WP = Pose(1.0, 0.0, 5.0, 10.0)


def test_step_trigger_arrived_timeout_or_keep_flying() -> None:
    leg = Leg.plan(START, WP, 0.0, SpeedLimits(xy_m_s=2.5, yaw_deg_s=45.0), lookahead_m=0.5)
    assert leg.duration == 0.4
    at_wp = Pose(1.0, 0.05, 5.0, 9.0)

    def trig(now: float, vehicle: Pose | None) -> str | None:
        return step_trigger(leg, 0.0, now, vehicle, 0.4, 3.0, 1.5)

    assert trig(0.2, at_wp) is None  # the setpoint has not reached the waypoint yet
    assert trig(0.45, at_wp) == "arrived"
    assert trig(0.45, Pose(1.0, 0.05, 5.0, 4.0)) is None  # heading still 6 deg off
    assert trig(1.49, Pose(1.0, 0.05, 5.0, 4.0)) is None
    assert trig(1.5, Pose(1.0, 0.05, 5.0, 4.0)) == "timeout"  # the step took too long
    assert trig(1.5, at_wp) == "arrived"  # arriving wins over the timeout
    assert trig(2.0, None) == "timeout"  # no telemetry: only the timeout steps
    # flown past the run-on (stop at 1.5 m) with the heading right: step now, not at 1.5 s
    assert trig(0.7, Pose(2.1, 0.1, 5.0, 9.0)) == "overshoot"
    assert trig(0.7, Pose(1.8, 0.1, 5.0, 9.0)) == "arrived"  # still within the radius


def test_overshot_only_past_the_stopped_run_on_with_the_heading_right() -> None:
    leg = Leg.plan(START, WP, 0.0, SpeedLimits(xy_m_s=2.5, yaw_deg_s=45.0), lookahead_m=0.5)
    stop_t = leg.duration + leg.beyond  # 0.6: the setpoint stops at 1.5 m
    past = Pose(2.1, 0.0, 5.0, 10.0)
    assert overshot(leg, stop_t, past, 0.4, 3.0)
    assert not overshot(leg, stop_t - 0.05, past, 0.4, 3.0)  # the setpoint still runs on
    assert not overshot(leg, stop_t, Pose(1.85, 0.0, 5.0, 10.0), 0.4, 3.0)  # within 0.4 m
    assert not overshot(leg, stop_t, Pose(2.1, 0.0, 5.0, 4.0), 0.4, 3.0)  # heading 6 deg off
    assert not overshot(leg, stop_t, Pose(2.1, 0.0, 5.6, 10.0), 0.4, 3.0)  # 0.6 m too high
    assert not overshot(leg, stop_t, Pose(0.5, 0.0, 5.0, 10.0), 0.4, 3.0)  # behind: not past
    assert not overshot(leg, stop_t, None, 0.4, 3.0)
    turn = Leg.plan(START, Pose(0.0, 0.0, 5.0, 10.0), 0.0, SpeedLimits(), lookahead_m=0.5)
    assert not overshot(turn, 5.0, Pose(2.0, 0.0, 5.0, 10.0), 0.4, 3.0)  # no run-on: no rule


def test_the_live_loop_counts_timeouts_and_records_each_trigger() -> None:
    """A vehicle that never moves: the first step at once (``start``), then one step per
    timeout; a vehicle that sits on the waypoint: ``arrived``."""
    clock = HandClock()
    v, loop, rec = FakeVehicle(), StallingLoop(), ListRecorder()
    runner = LiveRunner(loop, FakeSource(), v, RuntimeState(), rec,  # type: ignore[arg-type]
                        LiveConfig(waypoint_timeout_s=0.5), clock=clock)
    v.commanded = loop.pose
    runner.phase = runner.phase.FLYING
    for _ in range(23):  # 1.1 s of ticks at 20 Hz, the vehicle stays at the start
        runner.tick()
        clock.t += 0.05
    steps = [x["trigger"] for x in rec.lines if x.get("new_waypoint")]
    assert steps == ["start", "timeout", "timeout"]
    assert runner.stats.step_timeouts == 2 == runner.stats.to_dict()["step_timeouts"]
    assert all(x["trigger"] is None for x in rec.lines if not x.get("new_waypoint"))
    assert runner.plan is not None
    v.pose = runner.plan.leg.end  # now it sits on the waypoint
    clock.t += 0.3  # the setpoint reached it
    runner.tick()
    assert rec.lines[-1]["trigger"] == "arrived" and runner.stats.step_timeouts == 2


def test_after_a_hold_the_lattice_keeps_its_altitude_and_heading() -> None:
    """The hold is commanded at the measured pose; the flight resumes from its north and east
    but at the last waypoint's altitude and heading, not at PX4's tracking error of the moment
    the hold began."""
    from cade.runtime.supervisor import Command

    clock = HandClock()
    v, loop, rec = FakeVehicle(), StallingLoop(), ListRecorder()
    runner = LiveRunner(loop, FakeSource(), v, RuntimeState(), rec,  # type: ignore[arg-type]
                        LiveConfig(), clock=clock)
    v.commanded = loop.pose
    runner.phase = runner.phase.FLYING
    runner.tick()  # the first step: a waypoint 1 m ahead at 5 m, heading 0
    assert runner.plan is not None and runner.plan.leg.end == Pose(1.0, 0.0, 5.0, 0.0)
    v.pose = Pose(0.6, 0.1, 5.3, 4.0)  # on the way: 0.3 m high, heading 4 deg off
    runner.send.update(runner.now(), commands=[Command.HOLD])
    assert v.commands[-1] == ("hold", v.pose)  # the hold itself: where the vehicle is
    clock.t += 0.05
    runner.tick()
    runner.send.update(runner.now(), commands=[Command.RESUME])
    clock.t += 0.05
    runner.tick()  # resumed: the next step at once, from the re-based lattice
    assert runner.plan is not None
    assert runner.plan.base == Pose(0.6, 0.1, 5.0, 0.0)
    assert runner.plan.leg.end == Pose(1.6, 0.1, 5.0, 0.0)
    assert [x["trigger"] for x in rec.lines if "trigger" in x][-1] == "start"

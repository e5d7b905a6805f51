"""Live flight: the loop between a live frame source and the MAVSDK vehicle link.

    cade-runtime --zenoh [CONFIG] --mavsdk udpin://0.0.0.0:14540 [--bundle DIR] [--out DIR]
                 [--rate 20] [--altitude 5] [--duration S] [--time-scale K] [--gt-mask]
                 [--max-speed 3.5] [--acceptance 0.5] [--http 127.0.0.1:8080 ...]
                 [--land-at-end] [--start-yaw DEG] [shield flags] [zenoh flags]

:class:`LiveRunner` does I/O only: it reads the newest frame, the vehicle's telemetry and the
operator's queued requests, runs the decision loop, writes the record and the status. What the
vehicle is told is decided elsewhere: the pure :class:`~cade.runtime.supervisor.Supervisor`
decides the flight state (NOMINAL, HOLD, LAND) from the faults, the operator's commands and
the decisions' faults, and the :class:`~cade.runtime.sendpath.SendPath` is the only code that
commands the vehicle (it refuses a setpoint unless the state is NOMINAL at the moment of
sending, and no transition happened since its decision began).

Every tick (``rate_hz``, simulation time), while NOMINAL:

* when the vehicle arrived at the current waypoint (:func:`cade.runtime.flightpath.arrived`:
  the moving setpoint reached it and the vehicle is within ``acceptance_m``), flew past the
  stopped run-on with its heading right (:func:`cade.runtime.flightpath.overshot`), or
  ``waypoint_timeout_s`` passed (:func:`cade.runtime.flightpath.step_trigger`), the policy
  steps once (its GRU advances, as in training) and the next waypoint is
  ``apply_action(current waypoint, action)`` (:class:`DecisionLoop`);
* otherwise, on a new frame, the shield re-checks the pending action with the newest
  observation (no GRU step); when it now picks another action, the current waypoint is
  re-targeted to ``apply_action(base, new action)`` from the same base;
* the setpoint of the current :class:`~cade.runtime.flightpath.Leg` (moving toward the
  waypoint at ``speed``, with its velocity as feed-forward) is sent.

``time_scale`` K runs the loop's clock K times faster than wall time (tick period, waypoint
timeout, supervisor limits): for the stand-in vehicle's ``--speedup K``, or PX4 SIH's
``PX4_SIM_SPEED_FACTOR``.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any

import numpy as np

from cade.contract import Pose, wrap_deg
from cade.runtime.flightpath import Leg, SpeedLimits, step_trigger
from cade.runtime.loop import Decision, DecisionLoop
from cade.runtime.record import LEGACY_FAULTS, RecordSink, View
from cade.runtime.record import Fault as DecisionFault
from cade.runtime.sendpath import SendPath
from cade.runtime.state import RuntimeState, percentiles
from cade.runtime.supervisor import (
    Command,
    CommandResult,
    Fault,
    FlightState,
    Outcome,
    Supervisor,
    SupervisorConfig,
    Transition,
    Update,
    Who,
)
from cade.runtime.vehicle import VehicleError, VehicleLink

PROG = "cade-runtime"
TICK_WINDOW = 20000
"""Ticks kept for the work-time percentiles (about 17 minutes at 20 Hz)."""
log = logging.getLogger("cade.live")


class Phase(StrEnum):
    """Where the flight is, from the first second (``/status`` ``phase``, one log line each)."""

    CONNECTING = "connecting"
    WAITING_CAMERA = "waiting_camera"
    HEALTH = "health"
    ARMING = "arming"
    OFFBOARD = "offboard"
    CLIMB = "climb"
    TURN = "turn"
    FLYING = "flying"
    STOPPING = "stopping"
    DONE = "done"


@dataclass(frozen=True)
class LiveConfig:
    """Settings of the live loop (times in simulation seconds unless noted)."""

    rate_hz: float = 20.0
    """Loop rate."""
    altitude_m: float = 5.0
    """Start altitude of the offboard climb (the river world's cruise altitude)."""
    waypoint_timeout_s: float = 1.5
    """The policy steps again after this long even if the vehicle did not arrive (a step
    takes 0.4-0.95 s against PX4 SIH at the default speeds)."""
    acceptance_m: float = 0.5
    """The next step is decided when the vehicle is this close (3-D) to the waypoint: the
    policy then sees the river from near where it was trained to (at 0.8 m it over-steered
    in a sharp bend against PX4 and the stand-in; PX4 SIH's own tracking error is ~0.2 m
    across the track and +-0.25 m in altitude, so 0.4 m made a fifth of the steps time out)."""
    acceptance_deg: float = 3.0
    """... and its heading this close to the waypoint's (the camera's view turns with it: at
    10 deg the policy over-steered in turns against PX4)."""
    speed: SpeedLimits = field(default_factory=SpeedLimits)
    """Speeds of the setpoint between waypoints."""
    lookahead_m: float = 0.5
    """The setpoint runs on this far past a waypoint while the next step is decided."""
    duration_s: float | None = None
    """Stop (hold) after this long in flight; None runs until SIGINT."""
    time_scale: float = 1.0
    """Simulation seconds per wall second (1 on a real vehicle)."""
    first_frame_timeout_s: float = 15.0
    """Wall seconds to wait for the first camera frame before take-off."""
    land_at_end: bool = False
    """Land (instead of hold) at the end of ``duration_s`` or on SIGINT."""
    start_yaw_deg: float | None = None
    """Turn to this heading after the climb, before the policy flies (PX4 starts facing where
    it was placed; the simulated river's start heading is the world's). None keeps the heading."""
    status_period_s: float = 0.25
    """Wall period of the status refresh before the flight starts (connect, arm, climb)."""

    def __post_init__(self) -> None:
        if not (self.rate_hz > 0 and self.time_scale > 0 and self.waypoint_timeout_s > 0
                and self.acceptance_m > 0 and self.acceptance_deg > 0 and self.lookahead_m >= 0):
            raise ValueError("rate_hz, time_scale, waypoint_timeout_s, acceptance_m and "
                             "acceptance_deg must be positive")
        if self.duration_s is not None and not self.duration_s > 0:
            raise ValueError(f"duration_s must be positive, got {self.duration_s}")


@dataclass
class LiveStats:
    ticks: int = 0
    decisions: int = 0
    waypoints: int = 0
    retargets: int = 0
    step_timeouts: int = 0
    """Policy steps decided because ``waypoint_timeout_s`` passed (not arrived)."""
    step_overshoots: int = 0
    """Policy steps decided because the vehicle flew past the run-on (``flightpath.overshot``)."""
    deadline_misses: int = 0
    stale_ticks: int = 0
    hold_ticks: int = 0
    offboard_restarts: int = 0
    operator_requests: int = 0
    tick_ms: deque[float] = field(default_factory=lambda: deque(maxlen=TICK_WINDOW))
    """Work time of the last ticks in wall milliseconds (the deadline is the wall period)."""
    tick_ms_max: float = 0.0
    misses_in_row: int = 0

    def to_dict(self) -> dict[str, Any]:
        return {"ticks": self.ticks, "decisions": self.decisions, "waypoints": self.waypoints,
                "retargets": self.retargets, "step_timeouts": self.step_timeouts,
                "step_overshoots": self.step_overshoots, "deadline_misses": self.deadline_misses,
                "stale_ticks": self.stale_ticks, "hold_ticks": self.hold_ticks,
                "offboard_restarts": self.offboard_restarts,
                "operator_requests": self.operator_requests,
                "tick_ms": {**percentiles(self.tick_ms), "max": self.tick_ms_max}}


@dataclass
class Plan:
    """The waypoint being flown: the policy's lattice (``base`` -> ``leg.end``) and the leg."""

    base: Pose
    """The pose the current waypoint was planned from (re-targets plan from it too)."""
    leg: Leg
    action: np.ndarray | None
    started: float
    epoch: int
    """The supervisor's epoch when this waypoint was decided: sent only while it holds."""
    t_capture: float | None = None
    """Capture time (the camera's wall clock) of the frame this waypoint was decided on."""


@dataclass
class FrameClock:
    """When this runtime first saw the newest frame (its own monotonic clock)."""

    frame_id: int | None = None
    seen: float | None = None


def _pose_dict(p: Pose | None) -> dict[str, float] | None:
    if p is None:
        return None
    return {"north": p.north, "east": p.east, "altitude": p.altitude, "yaw_deg": p.yaw_deg}


def decision_faults(faults: list[DecisionFault]) -> set[Fault]:
    """The supervisor's view of one decision's faults (:class:`cade.runtime.record.Fault`)."""
    out: set[Fault] = set()
    for f in faults:
        known = LEGACY_FAULTS.get(f) or (f if f in set(DecisionFault) else None)
        if known is None:  # not a decision fault this code knows: a model fault (holds)
            out.add(Fault.MODEL_FAULT)
        elif known == DecisionFault.DEGENERATE_FRAME:
            out.add(Fault.DEGENERATE_FRAME)
        else:
            out.add(Fault.NAN_OUTPUT if DecisionFault(known).numeric else Fault.MODEL_FAULT)
    return out


class LiveRunner:
    """Runs the live flight: start-up, ticks, clean stop. I/O only (see the module doc)."""

    def __init__(
        self,
        loop: DecisionLoop,
        source: Any,
        vehicle: VehicleLink,
        state: RuntimeState,
        recorder: RecordSink,
        config: LiveConfig | None = None,
        supervisor_config: SupervisorConfig | None = None,
        publisher: Any = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        """``clock``: wall seconds (tests pass a hand clock)."""
        self.loop, self.source, self.vehicle = loop, source, vehicle
        self.state, self.recorder, self.publisher = state, recorder, publisher
        self.config = config or LiveConfig()
        self._clock = clock
        self.stats = LiveStats()
        self.supervisor = Supervisor(supervisor_config)
        self._events: deque[Transition] = deque()
        self.send = SendPath(vehicle, self.supervisor, self.now, self._on_update)
        self.plan: Plan | None = None
        self.frames = FrameClock()
        self.phase = Phase.CONNECTING
        self.stop_reason: str | None = None
        self.error: str | None = None
        self._stop = asyncio.Event()
        self._aloop: asyncio.AbstractEventLoop | None = None
        self._offboard_task: asyncio.Task | None = None
        self._offboard_unconfirmed = False
        """Set on a link loss: offboard is restarted (not trusted from old telemetry)."""
        self._last_status = -math.inf
        state.set_vehicle_link(False)  # live mode: /readyz also checks the vehicle link
        state.set_flight_ok(True)

    # --- clock, state, callbacks -------------------------------------------------------------

    def now(self) -> float:
        """Simulation seconds."""
        return self._clock() * self.config.time_scale

    @property
    def flight_state(self) -> FlightState:
        return self.supervisor.state

    @property
    def flying(self) -> bool:
        return self.phase == Phase.FLYING

    def _on_update(self, u: Update) -> None:
        """Called by the send path (maybe from its monitor thread) after acting on ``u``:
        readiness at once, the transitions queued for the record (written by the loop: the
        recorder is not thread-safe)."""
        self.state.set_flight_ok(not self.supervisor.fault_hold and u.state != FlightState.LAND)
        self._events.extend(u.transitions)

    def request_stop(self, reason: str = "stop requested") -> None:
        """Stop after the current tick (call on the event loop's thread)."""
        self.stop_reason = self.stop_reason or reason
        self._stop.set()

    def request_stop_threadsafe(self, reason: str = "stop requested") -> None:
        """:meth:`request_stop` from another thread (tests, embedding applications)."""
        aloop = self._aloop
        if aloop is None or aloop.is_closed():
            self.stop_reason = self.stop_reason or reason
            return
        with contextlib.suppress(RuntimeError):  # closed meanwhile: the run is over anyway
            aloop.call_soon_threadsafe(self.request_stop, reason)

    # --- status and record -------------------------------------------------------------------

    def live_info(self) -> dict[str, Any]:
        sup = self.supervisor.info()
        return {"phase": str(self.phase), "flight_state": sup["state"],
                "camera": self.source.info(), "vehicle": self.vehicle.telemetry.to_dict(),
                "setpoint": _pose_dict(self.vehicle.commanded),
                "waypoint": None if self.plan is None else _pose_dict(self.plan.leg.end),
                "watchdog": sup, "loop": self.stats.to_dict(),
                "send": {"sent": self.send.sent, "refused": self.send.refused,
                         "offboard_stopped": self.send.offboard_stopped,
                         "land_error": self.send.land_error},
                "operator": {"hold": self.supervisor.operator_hold,
                             "land": self.supervisor.landed_by == Who.OPERATOR},
                "time_scale": self.config.time_scale}

    def _publish_status(self, force: bool = False) -> None:
        """Refresh ``/status`` and the Zenoh status (at the publisher's rate, or now)."""
        mode = "live:" + (str(self.flight_state) if self.phase in (
            Phase.FLYING, Phase.STOPPING, Phase.DONE) else str(self.phase))
        self.state.set_source(self.live_info(), mode)
        self.state.set_vehicle_link(self.vehicle.telemetry.connected)
        if self.publisher is None:
            return
        now = time.monotonic()
        if force or now - self._last_status >= self.publisher.min_status_interval_s:
            self._last_status = now
            self.publisher.publish_status(self.state.status(), force=True)

    def _set_phase(self, phase: Phase, detail: str = "") -> None:
        self.phase = phase
        tel = self.vehicle.telemetry
        log.info("phase %s%s (PX4 %s, armed %s)", phase, f": {detail}" if detail else "",
                 tel.flight_mode, tel.armed)
        self.recorder.write({"event": "phase", "t_wall": time.time(), "phase": str(phase),
                             "detail": detail, "flight_mode": tel.flight_mode,
                             "armed": tel.armed, "pose": _pose_dict(tel.pose)})
        self._publish_status(force=True)

    def _flush_events(self) -> None:
        while self._events:
            tr = self._events.popleft()
            tel = self.vehicle.telemetry
            self.recorder.write({"event": "watchdog", "t_wall": time.time(), **tr.to_dict(),
                                 "flight_mode": tel.flight_mode, "armed": tel.armed,
                                 "frame_seen_t": self.frames.seen, "pose": _pose_dict(tel.pose)})
            log.info("flight state %s -> %s by the %s%s (PX4 %s)", tr.old, tr.new, tr.who,
                     f" on {', '.join(tr.faults)}" if tr.faults else "", tel.flight_mode)
            if tr.who == Who.WATCHDOG:
                for f in tr.faults:
                    self.state.record_fault(f"watchdog:{f}")
            if tr.new == FlightState.LAND:
                self.state.accept_control(False)
            self._publish_status(force=True)

    def _record(self, d: Decision, trigger: str | None, retarget: bool, now: float) -> None:
        line: dict[str, Any] = {
            **d.record(),
            "t_sim": now, "new_waypoint": trigger is not None, "trigger": trigger,
            "retarget": retarget,
            "setpoint": _pose_dict(self.vehicle.commanded),
            "vehicle": self.vehicle.telemetry.to_dict(), "watchdog": str(self.flight_state),
        }
        self.recorder.write(line, View(d.frame.rgb, d.perceived.mask))
        self.state.record_decision(line)
        self.state.set_view(d.frame.id, d.frame.rgb, d.perceived.mask)
        if self.publisher is not None:
            self.publisher.publish_decision(line)

    def _record_control(self, req: dict[str, Any], res: CommandResult, now: float) -> None:
        self.stats.operator_requests += 1
        self.state.resolve_control(req["id"], str(res.outcome), res.detail)
        tel = self.vehicle.telemetry
        self.recorder.write({"event": "operator", "who": "operator", "id": req["id"],
                             "command": req["command"], "origin": req["origin"],
                             "t_request": req["t_wall"], "t_wall": time.time(), "t_sim": now,
                             "outcome": str(res.outcome), "detail": res.detail,
                             "watchdog": str(self.flight_state), "flight_mode": tel.flight_mode,
                             "pose": _pose_dict(tel.pose)})
        log.info("operator %s: %s (%s)", req["command"], res.outcome, res.detail)
        self._publish_status(force=True)

    # --- one tick ----------------------------------------------------------------------------

    def _fresh_frame(self, now: float) -> tuple[Any, bool] | None:
        frame = self.source.latest()
        if frame is None:
            return None
        fc = self.frames
        frame_new = frame.id != fc.frame_id or fc.seen is None
        if frame_new:
            fc.frame_id, fc.seen = frame.id, now
        assert fc.seen is not None
        if now - fc.seen > self.supervisor.config.frame_age_limit_s:
            return None
        if frame_new:
            self.state.note_frame()
        return frame, frame_new

    def _condition_faults(self) -> set[Fault]:
        faults: set[Fault] = set()
        tel = self.vehicle.telemetry
        if not tel.connected:
            faults.add(Fault.LINK_LOST)
            self._offboard_unconfirmed = True  # the mode we last heard of may be stale
        elif tel.flight_mode != "OFFBOARD" or self._offboard_unconfirmed:
            faults.add(Fault.OFFBOARD_LOST)
        if self.stats.misses_in_row >= self.supervisor.config.deadline_miss_limit:
            faults.add(Fault.DEADLINE_MISSES)
        return faults

    def tick(self) -> None:
        now = self.now()
        self.stats.ticks += 1
        self.send.beat()
        reqs = self.state.take_control_requests()
        faults = self._condition_faults()
        got = self._fresh_frame(now)
        if got is None:
            faults.add(Fault.FRAME_STALE)
            self.stats.stale_ticks += 1
        u = self.send.update(now, faults=faults, commands=[Command(r["command"]) for r in reqs])
        for req, res in zip(reqs, u.results, strict=True):
            self._record_control(req, res, now)
        if u.state == FlightState.NOMINAL and got is not None:
            self._fly(now, *got, faults)
        elif u.state == FlightState.HOLD:
            self.stats.hold_ticks += 1
            if (Fault.OFFBOARD_LOST in faults and Fault.LINK_LOST not in faults
                    and (self._offboard_task is None or self._offboard_task.done())):
                self._offboard_task = asyncio.create_task(self._restart_offboard())
        self._flush_events()

    def _replan(self, now: float) -> Plan:
        """A plan that starts where the vehicle was told to be (after the climb or a hold).

        After a hold: at the hold point's north and east, but at the altitude and heading of
        the last waypoint. The hold point is the *measured* pose when the hold began, and
        PX4's altitude wanders +-0.25 m around its setpoint and its heading trails a turn by
        up to 10 deg: re-basing the lattice there made every hold shift the rest of the
        flight by that error (after holds on a loaded machine, a flight went under a bridge
        deck at 5.5 m instead of 5 m and hit it)."""
        start = self.send.hold_pose if self.plan is not None else None
        if start is not None and self.plan is not None:
            last = self.plan.leg.end
            start = Pose(start.north, start.east, last.altitude, last.yaw_deg)
        start = start or self.vehicle.commanded or self.loop.pose
        self.loop.pose = start
        return Plan(start, Leg(start, start, now, 0.0), None, now, self.send.epoch)

    def _fly(self, now: float, frame: Any, frame_new: bool, faults: set[Fault]) -> None:
        c = self.config
        fresh = self.plan is None or self.plan.epoch != self.send.epoch
        if fresh:  # the first tick of the flight, or resumed after a hold: step at once (the
            self.plan = self._replan(now)  # vehicle may still be braking onto the hold point)
        plan = self.plan
        assert plan is not None
        trigger = "start" if fresh else step_trigger(
            plan.leg, plan.started, now, self.vehicle.telemetry.pose, c.acceptance_m,
            c.acceptance_deg, c.waypoint_timeout_s)
        if trigger == "timeout":
            self.stats.step_timeouts += 1
        elif trigger == "overshoot":
            self.stats.step_overshoots += 1
        if trigger is not None or frame_new:
            self._decide(frame, trigger, now, faults)
        self._stream(now)

    def _decide(self, frame: Any, trigger: str | None, now: float, faults: set[Fault]) -> None:
        plan = self.plan
        assert plan is not None
        new_wp = trigger is not None
        epoch = self.send.epoch  # the decision may only send while this holds
        self.loop.pose = plan.leg.end if new_wp else plan.base
        try:
            d = self.loop.step(frame, new_waypoint=new_wp)
        except Exception as e:  # a model raised: the supervisor holds, the record says why
            self.state.record_fault(f"decision: {type(e).__name__}")
            self.send.update(now, faults=faults, decided=True,
                             decision_faults={Fault.MODEL_FAULT})
            return
        self.stats.decisions += 1
        self.send.update(now, faults=faults, decided=True,
                         decision_faults=decision_faults(d.faults))
        retarget = False
        here, _ = plan.leg.setpoint(now)
        c = self.config
        if d.faults:
            pass
        elif new_wp:
            leg = Leg.plan(here, d.waypoint, now, c.speed, c.lookahead_m)
            self.plan = Plan(plan.leg.end, leg, d.action, now, epoch, d.frame.t_capture)
            self.stats.waypoints += 1
        elif plan.action is not None and not np.array_equal(d.action, plan.action):
            self.loop.prev_action = d.action
            leg = Leg.plan(here, d.waypoint, now, c.speed, c.lookahead_m)
            self.plan = Plan(plan.base, leg, d.action, plan.started, epoch, d.frame.t_capture)
            self.stats.retargets += 1
            retarget = True
        self._record(d, trigger, retarget, now)

    def _stream(self, now: float) -> None:
        """Send the current leg's setpoint (refused by the send path unless NOMINAL at its
        epoch)."""
        plan = self.plan
        if plan is not None:
            pose, vel = plan.leg.setpoint(now)
            self.send.setpoint(pose, plan.epoch, vel)

    async def _restart_offboard(self) -> None:
        self.stats.offboard_restarts += 1
        try:
            if await self.send.restart_offboard(self.vehicle.config.stream_before_start_s):
                self._offboard_unconfirmed = False
        except VehicleError as e:
            self.state.record_fault("offboard_restart")
            log.warning("offboard restart: %s", e)

    # --- the run -----------------------------------------------------------------------------

    async def wait_first_frame(self) -> None:
        deadline = time.monotonic() + self.config.first_frame_timeout_s
        while self.source.latest() is None:
            if time.monotonic() > deadline or self._stop.is_set():
                raise VehicleError(f"no camera frame within {self.config.first_frame_timeout_s:g}"
                                   " s: is the camera publishing on the expected key?")
            await asyncio.sleep(0.02)

    async def _status_until_flying(self) -> None:
        while self.phase != Phase.FLYING and not self._stop.is_set():
            self._publish_status()
            await asyncio.sleep(self.config.status_period_s)

    async def _start(self, connect: bool) -> Pose:
        c, v = self.config, self.vehicle
        if connect:
            self._set_phase(Phase.CONNECTING, v.url)
            await v.connect()
        self._set_phase(Phase.WAITING_CAMERA)
        await self.wait_first_frame()
        start = await v.take_off(c.altitude_m, speedup=c.time_scale,
                                 on_phase=lambda p: self._set_phase(Phase(p)))
        if c.start_yaw_deg is not None:
            self._set_phase(Phase.TURN, f"to {c.start_yaw_deg:g} deg")
            start = await self._turn_to(start, c.start_yaw_deg)
        return start

    async def run(self, connect: bool = True) -> LiveStats:
        c = self.config
        self._aloop = asyncio.get_running_loop()
        if self.stop_reason is not None:
            return self.stats
        status = asyncio.create_task(self._status_until_flying())
        try:
            start = await self._start(connect)
        finally:
            status.cancel()
        self.loop.pose = start
        self.send.start_monitor()
        self._set_phase(Phase.FLYING)
        self.state.accept_control(True)
        try:
            await self._ticks(1.0 / (c.rate_hz * c.time_scale))
        finally:
            self.send.stop_monitor()
            await self._finish()
        return self.stats

    async def _ticks(self, period: float) -> None:
        c, v = self.config, self.vehicle
        t_end = None if c.duration_s is None else self.now() + c.duration_s
        next_t = self._clock()
        while not self._stop.is_set():
            if self.flight_state == FlightState.LAND and not v.telemetry.armed:
                self.request_stop(f"landed by the {self.supervisor.landed_by}")
                break
            if self.flight_state == FlightState.LAND and not v.telemetry.connected and \
                    self.send.landing_commanded():
                self.error = self.error or ("vehicle link lost: the landing was not confirmed"
                                            f" ({self.send.land_error or 'no answer'})")
                self.request_stop("vehicle link lost during the landing")
                break
            if t_end is not None and self.now() >= t_end:
                self.request_stop("duration reached")
                break
            t0 = self._clock()
            self.tick()
            work = self._clock() - t0
            self.stats.tick_ms.append(work * 1e3)
            self.stats.tick_ms_max = max(self.stats.tick_ms_max, work * 1e3)
            if work > period:
                self.stats.deadline_misses += 1
                self.stats.misses_in_row += 1
            else:
                self.stats.misses_in_row = 0
            self._publish_status()
            next_t += period
            delay = next_t - self._clock()
            if delay < 0:
                next_t = self._clock()  # do not try to catch up missed ticks
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self._stop.wait(), max(0.0, delay))

    async def _turn_to(self, start: Pose, yaw_deg: float) -> Pose:
        target = Pose(start.north, start.east, start.altitude, wrap_deg(yaw_deg))
        self.send.setpoint(target, self.send.epoch)
        timeout = self.vehicle.config.climb_timeout_s
        deadline = time.monotonic() + timeout / self.config.time_scale
        while not self.vehicle.reached(target):
            if time.monotonic() > deadline or self._stop.is_set():
                raise VehicleError(f"turn to the start heading {target.yaw_deg:g} deg not done "
                                   f"within {timeout:g} s (sim)")
            await asyncio.sleep(0.02)
        return target

    async def _finish(self) -> None:
        v = self.vehicle
        self._set_phase(Phase.STOPPING, self.stop_reason or "")
        self.state.accept_control(False)
        for req in self.state.take_control_requests():  # queued during the last tick
            res = CommandResult(Command(req["command"]), Outcome.REFUSED,
                                "the flight has stopped")
            self._record_control(req, res, self.now())
        if self._offboard_task is not None and not self._offboard_task.done():
            self._offboard_task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._offboard_task
        aloop = asyncio.get_running_loop()
        if self.flight_state != FlightState.LAND and v.telemetry.connected:
            end = self.send.final_land if self.config.land_at_end else self.send.final_hold
            try:
                await asyncio.wait_for(aloop.run_in_executor(None, end),
                                       v.config.command_timeout_s)
            except (VehicleError, TimeoutError) as e:
                self.error = self.error or f"final hold/land: {e}"
        await aloop.run_in_executor(None, self.send.wait_landing_command,
                                    v.config.command_timeout_s)
        if self.send.land_error:
            self.error = self.error or f"land: {self.send.land_error}"
        self._flush_events()
        self.recorder.write({"event": "stop", "t_wall": time.time(),
                             "reason": self.stop_reason, "stats": self.stats.to_dict(),
                             "watchdog": self.supervisor.info(),
                             "send": {"sent": self.send.sent, "refused": self.send.refused},
                             "flight_mode": v.telemetry.flight_mode,
                             "pose": _pose_dict(v.telemetry.pose)})
        self.state.finished = True
        self._set_phase(Phase.DONE, self.stop_reason or "")


"""Live flight: the 20 Hz loop between a live frame source and the MAVSDK vehicle link.

    cade-runtime --zenoh [CONFIG] --mavsdk udpin://0.0.0.0:14540 [--bundle DIR] [--out DIR]
                 [--rate 20] [--altitude 5] [--duration S] [--time-scale K] [--gt-mask]
                 [--http 127.0.0.1:8080 [--control-token-file FILE] [--sim-world D:SEED]]
                 [--land-at-end] [--start-yaw DEG] [shield flags] [zenoh flags]

Every tick (``rate_hz``, simulation time) the loop takes the newest frame (never a queue),
checks the watchdog inputs, and — while the watchdog is NOMINAL — runs one decision:

* when the vehicle reached the commanded waypoint (``LinkConfig.reach_tolerance_*``) or
  ``waypoint_timeout_s`` passed, the policy steps once (its GRU advances, as in training) and
  the next waypoint is ``apply_action(commanded pose, action)`` (:class:`DecisionLoop`);
* otherwise, on a new frame, the shield re-checks the pending action with the newest
  observation (no GRU step); when it now picks another action, the current waypoint is
  re-targeted to ``apply_action(base pose, new action)`` from the same base pose.

Operator control (``POST /control/{hold,land,resume}`` with the bearer token, queued on the
:class:`~runtime.state.RuntimeState`) is taken at the start of every tick while flying: *hold*
commands a hold at the current position and stops stepping the policy until *resume*; *resume*
returns to policy flight when the watchdog has no active fault; *land* commands AUTO.LAND
(final, like the watchdog's LAND; the run ends when the vehicle disarms). Every request and its
outcome is an ``{"event": "operator", ...}`` line of the record and listed in ``/status``.

A tick whose work overruns its period is a deadline miss (counted; consecutive misses are a
watchdog fault). The watchdog (:mod:`cade.runtime.watchdog`) holds the vehicle at its current
position on any fault and lands it when the fault persists; after a link loss the offboard mode
is restarted (setpoint stream + start with retries) before it recovers. SIGINT (or the end of
``--duration``) commands a hold, switches PX4 to Hold mode and exits cleanly.

``time_scale`` K runs the loop's clock K times faster than wall time (tick period, waypoint
timeout, watchdog limits): for the stand-in vehicle's ``--speedup K`` in closed-loop tests.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from cade.contract import Pose, wrap_deg
from cade.runtime.loop import Decision, DecisionLoop
from cade.runtime.record import DecisionRecorder
from cade.runtime.state import RuntimeState, percentiles
from cade.runtime.vehicle import VehicleError, VehicleLink
from cade.runtime.watchdog import (
    DEADLINE_MISSES,
    FRAME_STALE,
    HOLD,
    LAND,
    LINK_LOST,
    MODEL_FAULT,
    NAN_OUTPUT,
    NOMINAL,
    OFFBOARD_LOST,
    Transition,
    Watchdog,
    WatchdogConfig,
)

PROG = "cade-runtime"
EXIT_OK, EXIT_INPUT, EXIT_BUNDLE, EXIT_FAULT = 0, 2, 3, 4
TICK_WINDOW = 20000
"""Ticks kept for the work-time percentiles (about 17 minutes at 20 Hz)."""


@dataclass(frozen=True)
class LiveConfig:
    """Settings of the live loop (times in simulation seconds unless noted)."""

    rate_hz: float = 20.0
    """Loop rate."""
    altitude_m: float = 5.0
    """Start altitude of the offboard climb (the river world's cruise altitude)."""
    waypoint_timeout_s: float = 3.0
    """The policy steps again after this long even if the waypoint was not reached."""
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

    def __post_init__(self) -> None:
        if not (self.rate_hz > 0 and self.time_scale > 0 and self.waypoint_timeout_s > 0):
            raise ValueError("rate_hz, time_scale and waypoint_timeout_s must be positive")
        if self.duration_s is not None and not self.duration_s > 0:
            raise ValueError(f"duration_s must be positive, got {self.duration_s}")


@dataclass
class LiveStats:
    ticks: int = 0
    decisions: int = 0
    waypoints: int = 0
    retargets: int = 0
    deadline_misses: int = 0
    stale_ticks: int = 0
    hold_ticks: int = 0
    offboard_restarts: int = 0
    operator_hold_ticks: int = 0
    operator_requests: int = 0
    tick_ms: deque[float] = field(default_factory=lambda: deque(maxlen=TICK_WINDOW))
    """Work time of the last ticks in wall milliseconds (the deadline is the wall period)."""
    tick_ms_max: float = 0.0

    def to_dict(self) -> dict[str, Any]:
        return {"ticks": self.ticks, "decisions": self.decisions, "waypoints": self.waypoints,
                "retargets": self.retargets, "deadline_misses": self.deadline_misses,
                "stale_ticks": self.stale_ticks, "hold_ticks": self.hold_ticks,
                "offboard_restarts": self.offboard_restarts,
                "operator_hold_ticks": self.operator_hold_ticks,
                "operator_requests": self.operator_requests,
                "tick_ms": {**percentiles(self.tick_ms), "max": self.tick_ms_max}}


def _pose_dict(p: Pose | None) -> dict[str, float] | None:
    if p is None:
        return None
    return {"north": p.north, "east": p.east, "altitude": p.altitude, "yaw_deg": p.yaw_deg}


class LiveRunner:
    """Runs the live loop: take-off, ticks, watchdog, clean stop."""

    def __init__(
        self,
        loop: DecisionLoop,
        source: Any,
        vehicle: VehicleLink,
        state: RuntimeState,
        recorder: DecisionRecorder,
        config: LiveConfig | None = None,
        watchdog_config: WatchdogConfig | None = None,
        publisher: Any = None,
    ) -> None:
        self.loop, self.source, self.vehicle = loop, source, vehicle
        self.state, self.recorder, self.publisher = state, recorder, publisher
        self.config = config or LiveConfig()
        self.stats = LiveStats()
        self.watchdog = Watchdog(watchdog_config, on_hold=self._on_hold,
                                 on_land=self.vehicle.land_blocking,
                                 on_transition=self._on_transition,
                                 time_scale=self.config.time_scale)
        self._stop = asyncio.Event()
        self._transitions: list[Transition] = []
        self._last_frame_id: int | None = None
        self._last_frame_t: float | None = None
        self._base: Pose | None = None
        self._executing: np.ndarray | None = None
        self._wp_started = 0.0
        self._misses_in_row = 0
        self._offboard_task: asyncio.Task | None = None
        self._last_status = -math.inf
        self._offboard_unconfirmed = False
        """Set on a link loss: offboard is restarted (not trusted from old telemetry)."""
        self.stop_reason: str | None = None
        self.error: str | None = None
        self._aloop: asyncio.AbstractEventLoop | None = None
        self.flying = False
        """True from the end of the climb until the loop stops."""
        self.operator_hold = False
        """An operator's hold: the policy does not step until a resume."""
        self.operator_land = False
        """The operator commanded the landing (final)."""
        self._land_task: asyncio.Task | None = None
        state.set_vehicle_link(False)  # live mode: /readyz also checks the vehicle link

    # --- clock and callbacks -----------------------------------------------------------------

    def now(self) -> float:
        return time.monotonic() * self.config.time_scale

    def _on_hold(self) -> None:
        self.vehicle.hold_here()
        self._base = self.vehicle.commanded

    def _on_transition(self, tr: Transition) -> None:
        self._transitions.append(tr)  # written by the loop (the recorder is not thread-safe)

    @property
    def flight_state(self) -> str:
        """NOMINAL (the policy flies), HOLD (watchdog or operator) or LAND (final, either)."""
        wd = self.watchdog.state
        if self.operator_land or wd == LAND:
            return LAND
        return HOLD if self.operator_hold else wd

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

    # --- status ------------------------------------------------------------------------------

    def live_info(self) -> dict[str, Any]:
        return {"camera": self.source.info(), "vehicle": self.vehicle.telemetry.to_dict(),
                "setpoint": _pose_dict(self.vehicle.commanded),
                "watchdog": self.watchdog.info(), "loop": self.stats.to_dict(),
                "operator": {"hold": self.operator_hold, "land": self.operator_land},
                "time_scale": self.config.time_scale}

    def _publish_status(self, force: bool = False) -> None:
        """Refresh ``/status`` (every tick) and the Zenoh status (at the publisher's rate)."""
        self.state.set_source(self.live_info(), f"live:{self.flight_state}")
        self.state.set_vehicle_link(self.vehicle.telemetry.connected)
        if self.publisher is None:
            return
        now = time.monotonic()
        if force or now - self._last_status >= self.publisher.min_status_interval_s:
            self._last_status = now
            self.publisher.publish_status(self.state.status(), force=True)

    def _flush_transitions(self) -> None:
        while self._transitions:
            tr = self._transitions.pop(0)
            line = {"event": "watchdog", "t_wall": time.time(), **tr.to_dict(),
                    "pose": _pose_dict(self.vehicle.telemetry.pose)}
            self.recorder.write(line)
            for f in tr.faults:
                self.state.record_fault(f"watchdog:{f}")
            if tr.new == LAND:
                self.state.accept_control(False)
            self._publish_status(force=True)

    # --- one tick ----------------------------------------------------------------------------

    def _fresh_frame(self, now: float) -> Any:
        frame = self.source.latest()
        if frame is None:
            return None
        if frame.id != self._last_frame_id or self._last_frame_t is None:
            self._last_frame_id, self._last_frame_t = frame.id, now
            frame_new = True
        else:
            frame_new = False
        if now - self._last_frame_t > self.watchdog.config.frame_age_limit_s:
            return None
        if frame_new:
            self.state.note_frame()
        return frame, frame_new

    def _decide(self, frame: Any, frame_new: bool, now: float, faults: set[str]) -> None:
        v = self.vehicle
        commanded = v.commanded
        assert commanded is not None
        new_wp = v.reached(commanded) or now - self._wp_started >= self.config.waypoint_timeout_s
        if not new_wp and not frame_new:
            return
        try:
            if new_wp:
                self.loop.pose = commanded
                d = self.loop.step(frame, new_waypoint=True)
            else:
                assert self._base is not None
                self.loop.pose = self._base
                d = self.loop.step(frame, new_waypoint=False)
        except Exception as e:  # a model raised: hold (watchdog), say why in the record
            self.state.record_fault(f"decision: {type(e).__name__}")
            faults.add(MODEL_FAULT)
            return
        self.stats.decisions += 1
        if d.faults:
            faults.add(NAN_OUTPUT if any("finite" in f for f in d.faults) else MODEL_FAULT)
        retarget = False
        if new_wp and not d.faults:
            self._base, self._executing, self._wp_started = commanded, d.action, now
            v.command(d.waypoint)
            self.stats.waypoints += 1
        elif not d.faults and self._executing is not None and \
                not np.array_equal(d.action, self._executing):
            self._executing = d.action
            self.loop.prev_action = d.action
            v.command(d.waypoint)
            self.stats.retargets += 1
            retarget = True
        self._record(d, new_wp, retarget, now)

    def _record(self, d: Decision, new_wp: bool, retarget: bool, now: float) -> None:
        line = d.record()
        line.update({
            "t_sim": now, "new_waypoint": new_wp, "retarget": retarget,
            "setpoint": _pose_dict(self.vehicle.commanded),
            "vehicle": self.vehicle.telemetry.to_dict(), "watchdog": self.watchdog.state,
        })
        self.recorder.write(line)
        self.state.record_decision(line)
        self.state.set_view(d.frame.id, d.frame.rgb, d.perceived.mask)
        if self.publisher is not None:
            self.publisher.publish_decision(line)

    async def _restart_offboard(self) -> None:
        pose = self.vehicle.hold_here()
        if pose is None:
            return
        self.stats.offboard_restarts += 1
        try:
            await self.vehicle.start_offboard(pose)
            self._offboard_unconfirmed = False
        except VehicleError as e:
            self.state.record_fault("offboard_restart")
            self.error = str(e)

    # --- operator control --------------------------------------------------------------------

    def _take_control(self, now: float) -> None:
        """Act on the queued operator requests, oldest first; record each with its outcome."""
        for req in self.state.take_control_requests():
            self.stats.operator_requests += 1
            outcome, detail = self._control(req["command"])
            self._record_control(req, outcome, detail, now)

    def _record_control(self, req: dict[str, Any], outcome: str, detail: str,
                        now: float) -> None:
        self.state.resolve_control(req["id"], outcome, detail)
        self.recorder.write({"event": "operator", "who": "operator", "id": req["id"],
                             "command": req["command"], "origin": req["origin"],
                             "t_request": req["t_wall"], "t_wall": time.time(), "t_sim": now,
                             "outcome": outcome, "detail": detail,
                             "watchdog": self.watchdog.state,
                             "pose": _pose_dict(self.vehicle.telemetry.pose)})
        self._publish_status(force=True)

    def _control(self, command: str) -> tuple[str, str]:
        """``(outcome, detail)`` of one operator command: done, ignored or refused."""
        if self.flight_state == LAND:
            return "refused", "landing: LAND is final"
        if command == "hold":
            was = self.operator_hold
            self.operator_hold = True
            self._on_hold()
            return "done", ("already holding; " if was else "") + \
                "holding at the current position until resume"
        if command == "land":
            self.operator_land = True
            self.state.accept_control(False)
            self.watchdog.stop()  # PX4 lands by itself: no hold may interrupt the landing
            self._land_task = asyncio.create_task(self._land())
            return "done", "landing (AUTO.LAND)"
        faults = self.watchdog.faults  # resume
        if faults:
            return "refused", f"watchdog fault active: {', '.join(sorted(faults))}"
        if self.watchdog.state == HOLD and not self.watchdog.config.recover:
            return "refused", "the watchdog holds and its recovery is disabled (--no-recover)"
        if not self.operator_hold:
            return "ignored", "not holding: the policy is flying"
        self.operator_hold = False
        return "done", "policy flight resumed" + (
            "" if self.watchdog.state == NOMINAL else " once the watchdog recovers")

    async def _land(self) -> None:
        try:
            await self.vehicle.land()
        except (VehicleError, TimeoutError) as e:
            self.state.record_fault("operator_land")
            self.error = f"operator land: {e}"

    # --- one tick (continued) ----------------------------------------------------------------

    def tick(self) -> None:
        now = self.now()
        self.stats.ticks += 1
        self.watchdog.beat()
        self._take_control(now)
        if self.operator_land:  # PX4 lands; nothing to decide or guard
            self._flush_transitions()
            return
        faults: set[str] = set()
        tel = self.vehicle.telemetry
        if not tel.connected:
            faults.add(LINK_LOST)
            self._offboard_unconfirmed = True  # the mode we last heard of may be stale
        elif (tel.flight_mode != "OFFBOARD" or self._offboard_unconfirmed) and \
                self.watchdog.state != LAND:
            faults.add(OFFBOARD_LOST)
        if self._misses_in_row >= self.watchdog.config.deadline_miss_limit:
            faults.add(DEADLINE_MISSES)
        got = self._fresh_frame(now)
        if got is None:
            faults.add(FRAME_STALE)
            self.stats.stale_ticks += 1
        elif self.operator_hold:
            self.stats.operator_hold_ticks += 1
        elif self.watchdog.state == NOMINAL and not faults:
            self._decide(*got, now, faults)
        state = self.watchdog.update(faults)
        if state == HOLD:
            self.stats.hold_ticks += 1
            if (OFFBOARD_LOST in faults and LINK_LOST not in faults
                    and (self._offboard_task is None or self._offboard_task.done())):
                self._offboard_task = asyncio.create_task(self._restart_offboard())
        self._flush_transitions()

    # --- the run -----------------------------------------------------------------------------

    async def wait_first_frame(self) -> None:
        deadline = time.monotonic() + self.config.first_frame_timeout_s
        while self.source.latest() is None:
            if time.monotonic() > deadline or self._stop.is_set():
                raise VehicleError(f"no camera frame within {self.config.first_frame_timeout_s:g}"
                                   " s: is the camera publishing on the expected key?")
            await asyncio.sleep(0.02)

    async def run(self, connect: bool = True) -> LiveStats:
        c = self.config
        v = self.vehicle
        self._aloop = asyncio.get_running_loop()
        if self.stop_reason is not None:
            return self.stats
        if connect:
            await v.connect()
        await self.wait_first_frame()
        start = await v.take_off(c.altitude_m, speedup=c.time_scale)
        if c.start_yaw_deg is not None:
            start = await self._turn_to(start, c.start_yaw_deg)
        self.loop.pose = start
        self._base = start
        self._wp_started = self.now()
        self.watchdog.start()
        self.flying = True
        self.state.accept_control(True)
        period = 1.0 / (c.rate_hz * c.time_scale)
        t_end = None if c.duration_s is None else self.now() + c.duration_s
        next_t = time.monotonic()
        try:
            while not self._stop.is_set():
                if self.flight_state == LAND and not v.telemetry.armed:
                    who = "operator" if self.operator_land else "watchdog"
                    self.request_stop(f"landed by the {who}")
                    break
                if t_end is not None and self.now() >= t_end:
                    self.request_stop("duration reached")
                    break
                t0 = time.monotonic()
                self.tick()
                work = time.monotonic() - t0
                self.stats.tick_ms.append(work * 1e3)
                self.stats.tick_ms_max = max(self.stats.tick_ms_max, work * 1e3)
                if work > period:
                    self.stats.deadline_misses += 1
                    self._misses_in_row += 1
                else:
                    self._misses_in_row = 0
                self._publish_status()
                next_t += period
                delay = next_t - time.monotonic()
                if delay < 0:
                    next_t = time.monotonic()  # do not try to catch up missed ticks
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(self._stop.wait(), max(0.0, delay))
        finally:
            self.flying = False
            self.watchdog.stop()
            await self._finish()
        return self.stats

    async def _turn_to(self, start: Pose, yaw_deg: float) -> Pose:
        target = Pose(start.north, start.east, start.altitude, wrap_deg(yaw_deg))
        self.vehicle.command(target)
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
        self.state.accept_control(False)
        for req in self.state.take_control_requests():  # queued during the last tick
            self._record_control(req, "refused", "the flight has stopped", self.now())
        if self._land_task is not None:
            await self._land_task  # the land command's own timeout bounds this
        if self._offboard_task is not None and not self._offboard_task.done():
            self._offboard_task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._offboard_task
        if self.flight_state != LAND and v.telemetry.connected:
            try:
                if self.config.land_at_end:
                    await v.land()
                else:
                    v.hold_here()
                    await v.hold_mode()
            except (VehicleError, TimeoutError) as e:
                self.error = self.error or f"final hold/land: {e}"
        self._flush_transitions()
        self.recorder.write({"event": "stop", "t_wall": time.time(),
                             "reason": self.stop_reason, "stats": self.stats.to_dict(),
                             "watchdog": self.watchdog.info(),
                             "pose": _pose_dict(v.telemetry.pose)})
        self.state.finished = True
        self._publish_status(force=True)

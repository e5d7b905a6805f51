"""The flight supervisor: one pure state machine decides NOMINAL, HOLD or LAND.

It has the shape of PX4's failsafe and openpilot's state machine: every input arrives through
:meth:`Supervisor.update` (``now``, the faults seen this tick, the operator's commands, the
faults of this tick's decision) or :meth:`Supervisor.check` (``now`` only: the loop's
liveness), and the state comes out. It reads no clock, sends nothing and calls nothing: the
caller's :class:`cade.runtime.sendpath.SendPath` acts on the transitions (hold, land) and is
the only code that commands the vehicle. Tests drive it on a hand clock.

Rules (times in simulation seconds, the caller's clock):

* any active fault in NOMINAL -> HOLD (``who = "watchdog"``); a fault that persists
  ``land_after_s`` in HOLD -> LAND; every fault clear for ``recover_after_s`` (and ``recover``
  on) -> the watchdog's hold ends;
* condition faults are active while the caller reports them (:data:`CONDITION_FAULTS`);
  ``loop_stalled`` is active while the newest :meth:`beat` is older than ``stall_limit_s``;
* per-decision faults escalate: a decision with a numeric or model fault holds at once and
  ``numeric_fault_limit`` such decisions in a row (no clean decision between them, holds and
  recoveries included) land (``repeated_numeric``); ``degenerate_frame_limit`` degenerate frames
  in a row are a camera fault (``degenerate_frames``, a hold), and a run of them older than
  ``land_after_s`` lands. A clean decision ends both runs;
* operator commands, in order: ``hold`` (HOLD until ``resume``; the watchdog keeps guarding),
  ``resume`` (refused while a fault is active or when the watchdog holds with recovery off),
  ``land`` (LAND, final). LAND is final for everything.
"""

from __future__ import annotations

import threading
from collections.abc import Iterable
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any


class FlightState(StrEnum):
    NOMINAL = "NOMINAL"
    """The policy flies: the only state in which a waypoint may be sent."""
    HOLD = "HOLD"
    """Hold at the position where the hold began (watchdog fault or operator)."""
    LAND = "LAND"
    """AUTO.LAND (final)."""


class Fault(StrEnum):
    FRAME_STALE = "frame_stale"
    """The newest camera frame is older than ``frame_age_limit_s``."""
    DEADLINE_MISSES = "deadline_misses"
    """``deadline_miss_limit`` consecutive tick deadlines missed."""
    LINK_LOST = "link_lost"
    """MAVSDK reports the vehicle disconnected."""
    OFFBOARD_LOST = "offboard_lost"
    """PX4 is not in OFFBOARD (or the link was lost and offboard is not confirmed again)."""
    LOOP_STALLED = "loop_stalled"
    """The loop's heartbeat is older than ``stall_limit_s`` (found by :meth:`check`)."""
    MODEL_FAULT = "model_fault"
    """This tick's decision raised or reported a non-numeric fault."""
    NAN_OUTPUT = "nan_output"
    """This tick's decision had a non-finite model output."""
    DEGENERATE_FRAME = "degenerate_frame"
    """This tick's decision saw a degenerate frame (blank, overexposed, noise)."""
    REPEATED_NUMERIC = "repeated_numeric"
    """``numeric_fault_limit`` decisions in a row with a numeric/model fault (lands)."""
    DEGENERATE_FRAMES = "degenerate_frames"
    """``degenerate_frame_limit`` degenerate frames in a row (a camera fault)."""


CONDITION_FAULTS = frozenset({Fault.FRAME_STALE, Fault.DEADLINE_MISSES, Fault.LINK_LOST,
                              Fault.OFFBOARD_LOST})
"""Faults the caller observes each tick; active while reported."""
DECISION_FAULTS = frozenset({Fault.MODEL_FAULT, Fault.NAN_OUTPUT, Fault.DEGENERATE_FRAME})
"""Faults of one decision (passed with ``decided=True``)."""


class Command(StrEnum):
    HOLD = "hold"
    RESUME = "resume"
    LAND = "land"


class Outcome(StrEnum):
    DONE = "done"
    IGNORED = "ignored"
    REFUSED = "refused"


class Who(StrEnum):
    WATCHDOG = "watchdog"
    OPERATOR = "operator"


@dataclass(frozen=True)
class SupervisorConfig:
    """Limits of the supervisor (simulation seconds)."""

    frame_age_limit_s: float = 0.5
    """A newest frame older than this is ``frame_stale`` (the caller measures the age)."""
    deadline_miss_limit: int = 3
    """This many consecutive missed tick deadlines are ``deadline_misses`` (caller counts)."""
    stall_limit_s: float = 0.5
    """A loop heartbeat older than this is ``loop_stalled``."""
    land_after_s: float = 10.0
    """A fault persisting this long in HOLD escalates to LAND."""
    recover: bool = True
    """The watchdog's hold ends when the faults clear (else HOLD until LAND or stop)."""
    recover_after_s: float = 1.0
    """Faults must be clear this long before the watchdog's hold ends."""
    numeric_fault_limit: int = 3
    """Decisions in a row with a numeric or model fault that land the vehicle."""
    degenerate_frame_limit: int = 10
    """Degenerate frames in a row that are a camera fault (0.5 s at 20 Hz)."""
    check_period_s: float = 0.02
    """Wall period of the send path's monitor thread (its :meth:`Supervisor.check`)."""

    def __post_init__(self) -> None:
        for name in ("frame_age_limit_s", "stall_limit_s", "land_after_s", "check_period_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"supervisor {name} must be positive, got {getattr(self, name)}")
        if self.deadline_miss_limit < 1 or self.numeric_fault_limit < 1 or \
                self.degenerate_frame_limit < 1 or not self.recover_after_s >= 0:
            raise ValueError("supervisor limits: deadline_miss_limit, numeric_fault_limit and "
                             "degenerate_frame_limit must be >= 1, recover_after_s >= 0")


@dataclass(frozen=True)
class Transition:
    t: float
    """The caller's time of the transition."""
    old: FlightState
    new: FlightState
    faults: tuple[str, ...]
    """The faults active at the transition."""
    who: Who
    """Who caused it: the watchdog (faults) or the operator (a command)."""

    def to_dict(self) -> dict[str, Any]:
        return {"t": self.t, "from": str(self.old), "to": str(self.new),
                "faults": list(self.faults), "who": str(self.who)}


@dataclass(frozen=True)
class CommandResult:
    command: Command
    outcome: Outcome
    detail: str


@dataclass(frozen=True)
class Update:
    """What one :meth:`Supervisor.update` or :meth:`Supervisor.check` decided."""

    state: FlightState
    transitions: tuple[Transition, ...] = ()
    results: tuple[CommandResult, ...] = ()


@dataclass
class _Runs:
    """Per-decision fault runs (consecutive faulty decisions)."""

    numeric: int = 0
    degenerate: int = 0
    degenerate_since: float | None = None
    latched: set[Fault] = field(default_factory=set)
    """Decision faults of the newest decision (active until the next update)."""


class Supervisor:
    """The flight state machine. Pure (no clock, no I/O); a lock makes it safe to call from
    the loop and from the send path's monitor thread."""

    def __init__(self, config: SupervisorConfig | None = None) -> None:
        self.config = config or SupervisorConfig()
        self._lock = threading.RLock()
        self._state = FlightState.NOMINAL
        self.fault_hold = False
        """The watchdog holds (faults); cleared by recovery."""
        self.operator_hold = False
        """The operator holds; cleared by ``resume``."""
        self.landed_by: Who | None = None
        self.transitions: list[Transition] = []
        self.epoch = 0
        """Counts transitions: a decision started at epoch E may send only while it is E."""
        self._conditions: frozenset[Fault] = frozenset()
        self._runs = _Runs()
        self._last_beat: float | None = None
        self._stalled = False
        self._fault_since: float | None = None
        self._clear_since: float | None = None

    # --- reading -----------------------------------------------------------------------------

    @property
    def state(self) -> FlightState:
        return self._state

    @property
    def faults(self) -> frozenset[Fault]:
        """The faults active now."""
        with self._lock:
            return self._active()

    def _active(self) -> frozenset[Fault]:
        out = set(self._conditions) | self._runs.latched
        if self._stalled:
            out.add(Fault.LOOP_STALLED)
        return frozenset(out)

    def info(self) -> dict[str, Any]:
        with self._lock:
            return {"state": str(self._state), "faults": sorted(map(str, self._active())),
                    "operator_hold": self.operator_hold, "fault_hold": self.fault_hold,
                    "landed_by": None if self.landed_by is None else str(self.landed_by),
                    "numeric_run": self._runs.numeric, "degenerate_run": self._runs.degenerate,
                    "transitions": [t.to_dict() for t in self.transitions[-20:]]}

    # --- inputs ------------------------------------------------------------------------------

    def beat(self, now: float) -> None:
        """The loop is alive at ``now``."""
        with self._lock:
            self._last_beat = now
            self._stalled = False

    def update(self, now: float, faults: Iterable[Fault] = (),
               commands: Iterable[Command] = (), decided: bool = False,
               decision_faults: Iterable[Fault] = ()) -> Update:
        """One tick: the condition ``faults`` seen now, the operator's ``commands`` (in order),
        and whether a decision was made (``decided``) with which ``decision_faults``."""
        conds = frozenset(Fault(f) for f in faults)
        if conds - CONDITION_FAULTS:
            raise ValueError(f"not condition faults: {sorted(conds - CONDITION_FAULTS)}")
        dfs = frozenset(Fault(f) for f in decision_faults)
        if dfs - DECISION_FAULTS:
            raise ValueError(f"not decision faults: {sorted(dfs - DECISION_FAULTS)}")
        if dfs and not decided:
            raise ValueError("decision_faults need decided=True")
        cmds = [Command(c) for c in commands]
        with self._lock:
            out: list[Transition] = []
            self._conditions = conds
            results = [self._command(c, now, out) for c in cmds]
            self._decision(now, decided, dfs)
            self._evaluate(now, out)
            return Update(self._state, tuple(out), tuple(results))

    def check(self, now: float) -> Update:
        """Liveness and the time-based transitions (the monitor thread, between ticks)."""
        with self._lock:
            if self._last_beat is not None and now - self._last_beat > self.config.stall_limit_s:
                self._stalled = True
            out: list[Transition] = []
            self._evaluate(now, out)
            return Update(self._state, tuple(out))

    # --- rules -------------------------------------------------------------------------------

    def _go(self, new: FlightState, now: float, who: Who, out: list[Transition]) -> None:
        if new == self._state:
            return
        tr = Transition(now, self._state, new, tuple(sorted(map(str, self._active()))), who)
        self._state = new
        self.epoch += 1
        self.transitions.append(tr)
        out.append(tr)

    def _settle(self, now: float, who: Who, out: list[Transition]) -> None:
        """Set the state from the holds (LAND is final and set elsewhere)."""
        if self._state != FlightState.LAND:
            held = self.fault_hold or self.operator_hold
            self._go(FlightState.HOLD if held else FlightState.NOMINAL, now, who, out)

    def _land(self, now: float, who: Who, out: list[Transition]) -> None:
        if self._state != FlightState.LAND:
            self.landed_by = who
            self._go(FlightState.LAND, now, who, out)

    def _command(self, cmd: Command, now: float, out: list[Transition]) -> CommandResult:
        def result(outcome: Outcome, detail: str) -> CommandResult:
            return CommandResult(cmd, outcome, detail)

        if self._state == FlightState.LAND:
            return result(Outcome.REFUSED, "landing: LAND is final")
        if cmd == Command.LAND:
            self._land(now, Who.OPERATOR, out)
            return result(Outcome.DONE, "landing (AUTO.LAND)")
        if cmd == Command.HOLD:
            was = self._state == FlightState.HOLD
            self.operator_hold = True
            self._settle(now, Who.OPERATOR, out)
            return result(Outcome.DONE, ("already holding; " if was else "")
                          + "holding until resume")
        faults = self._active()
        if faults:
            return result(Outcome.REFUSED,
                          f"watchdog fault active: {', '.join(sorted(map(str, faults)))}")
        if self.fault_hold and not self.config.recover:
            return result(Outcome.REFUSED, "the watchdog holds and its recovery is disabled "
                          "(--no-recover)")
        if not self.operator_hold:
            return result(Outcome.IGNORED, "not holding: the policy is flying")
        self.operator_hold = False
        self._settle(now, Who.OPERATOR, out)
        return result(Outcome.DONE, "policy flight resumed" + (
            " once the watchdog recovers" if self.fault_hold else ""))

    def _decision(self, now: float, decided: bool, dfs: frozenset[Fault]) -> None:
        r, c = self._runs, self.config
        r.latched = set()
        if not decided:
            return
        if dfs & {Fault.NAN_OUTPUT, Fault.MODEL_FAULT}:
            r.numeric += 1
            r.latched |= dfs & {Fault.NAN_OUTPUT, Fault.MODEL_FAULT}
            if r.numeric >= c.numeric_fault_limit:
                r.latched.add(Fault.REPEATED_NUMERIC)
        if Fault.DEGENERATE_FRAME in dfs:
            r.degenerate += 1
            if r.degenerate_since is None:
                r.degenerate_since = now
            if r.degenerate >= c.degenerate_frame_limit:
                r.latched.add(Fault.DEGENERATE_FRAMES)
        if not dfs:
            self._runs = _Runs()

    def _evaluate(self, now: float, out: list[Transition]) -> None:
        c, r = self.config, self._runs
        if self._state == FlightState.LAND:
            return
        faults = self._active()
        if faults:
            self._clear_since = None
            if self._fault_since is None:
                self._fault_since = now
        else:
            self._fault_since = None
            if self._clear_since is None:
                self._clear_since = now
        degenerate_old = (Fault.DEGENERATE_FRAMES in faults and r.degenerate_since is not None
                          and now - r.degenerate_since >= c.land_after_s)
        persisting = (self.fault_hold and self._fault_since is not None
                      and now - self._fault_since >= c.land_after_s)
        if Fault.REPEATED_NUMERIC in faults or degenerate_old or (faults and persisting):
            self._land(now, Who.WATCHDOG, out)
            return
        if faults and not self.fault_hold:
            self.fault_hold = True
            self._settle(now, Who.WATCHDOG, out)
        elif (self.fault_hold and not faults and c.recover and self._clear_since is not None
              and now - self._clear_since >= c.recover_after_s):
            self.fault_hold = False
            self._settle(now, Who.WATCHDOG, out)

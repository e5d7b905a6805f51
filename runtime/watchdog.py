"""The flight watchdog: NOMINAL -> HOLD -> LAND on persistent faults, back to NOMINAL on recovery.

mavsdk keeps re-sending the last setpoint when the runtime stalls, so PX4's own offboard-loss
failsafe never fires: this watchdog is the only guard. Inputs:

* per tick, from the live loop (:meth:`Watchdog.update`): the faults active now, named by
  :data:`FAULTS` (frame older than the limit, consecutive deadline misses, model or shield
  errors, non-finite outputs, vehicle link lost);
* the loop's heartbeat (:meth:`Watchdog.beat`), checked by a separate monitor thread
  (:meth:`Watchdog.start`): a heartbeat older than ``stall_limit_s`` is the ``loop_stalled``
  fault, raised from that thread, so a hung event loop still gets a hold.

Any fault in NOMINAL -> HOLD (``on_hold`` is called: the vehicle holds at its current
position). A fault that persists ``land_after_s`` in HOLD -> LAND (``on_land``, called from the
monitor thread since it may block). When every fault has been clear for ``recover_after_s``
and ``recover`` is on, HOLD -> NOMINAL. LAND is final. Times are in simulation seconds:
``time_scale`` simulation seconds pass per wall second (1 on a real vehicle). Every
transition is kept in :attr:`Watchdog.transitions` and passed to ``on_transition``.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any

NOMINAL, HOLD, LAND = "NOMINAL", "HOLD", "LAND"
STATES = (NOMINAL, HOLD, LAND)
FRAME_STALE = "frame_stale"
DEADLINE_MISSES = "deadline_misses"
MODEL_FAULT = "model_fault"
NAN_OUTPUT = "nan_output"
LINK_LOST = "link_lost"
LOOP_STALLED = "loop_stalled"
OFFBOARD_LOST = "offboard_lost"
FAULTS = (FRAME_STALE, DEADLINE_MISSES, MODEL_FAULT, NAN_OUTPUT, LINK_LOST, LOOP_STALLED,
          OFFBOARD_LOST)
"""Fault names the watchdog knows."""


@dataclass(frozen=True)
class WatchdogConfig:
    """Limits of the watchdog (simulation seconds)."""

    frame_age_limit_s: float = 0.5
    """A newest frame older than this is ``frame_stale``."""
    deadline_miss_limit: int = 3
    """This many consecutive missed tick deadlines are ``deadline_misses``."""
    stall_limit_s: float = 0.5
    """A loop heartbeat older than this is ``loop_stalled``."""
    land_after_s: float = 10.0
    """A fault persisting this long in HOLD escalates to LAND."""
    recover: bool = True
    """Return to NOMINAL when the faults clear (else HOLD until LAND or stop)."""
    recover_after_s: float = 1.0
    """Faults must be clear this long before recovering."""
    check_period_s: float = 0.02
    """Wall period of the monitor thread."""

    def __post_init__(self) -> None:
        for name in ("frame_age_limit_s", "stall_limit_s", "land_after_s", "check_period_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"watchdog {name} must be positive, got {getattr(self, name)}")
        if self.deadline_miss_limit < 1 or self.recover_after_s < 0:
            raise ValueError("watchdog deadline_miss_limit must be >= 1 and recover_after_s >= 0")


@dataclass(frozen=True)
class Transition:
    t: float
    """Simulation time of the transition (the watchdog's clock)."""
    old: str
    new: str
    faults: tuple[str, ...]

    def to_dict(self) -> dict[str, Any]:
        return {"t": self.t, "from": self.old, "to": self.new, "faults": list(self.faults)}


def _noop(*_: Any) -> None:
    return None


class Watchdog:
    """The failsafe state machine (thread-safe)."""

    def __init__(
        self,
        config: WatchdogConfig | None = None,
        on_hold: Callable[[], Any] = _noop,
        on_land: Callable[[], Any] = _noop,
        on_transition: Callable[[Transition], Any] = _noop,
        time_scale: float = 1.0,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if not time_scale > 0:
            raise ValueError(f"time_scale must be positive, got {time_scale}")
        self.config = config or WatchdogConfig()
        self.on_hold, self.on_land, self.on_transition = on_hold, on_land, on_transition
        self.time_scale = time_scale
        self._clock = clock
        self._lock = threading.RLock()
        self.state = NOMINAL
        self.transitions: list[Transition] = []
        self._tick_faults: frozenset[str] = frozenset()
        self._stalled = False
        self._fault_since: float | None = None
        self._clear_since: float | None = None
        self._last_beat: float | None = None
        self._land_pending = False
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.land_error: str | None = None

    def now(self) -> float:
        """Simulation seconds."""
        return self._clock() * self.time_scale

    @property
    def faults(self) -> frozenset[str]:
        """The faults active now."""
        with self._lock:
            return self._tick_faults | ({LOOP_STALLED} if self._stalled else set())

    # --- inputs ------------------------------------------------------------------------------

    def beat(self) -> None:
        """The loop is alive (call once per tick)."""
        with self._lock:
            self._last_beat = self.now()
            self._stalled = False

    def update(self, faults: Iterable[str]) -> str:
        """The faults seen by this tick; returns the state after it."""
        fs = frozenset(faults)
        unknown = fs - set(FAULTS)
        if unknown:
            raise ValueError(f"unknown watchdog fault(s) {sorted(unknown)}; known: {FAULTS}")
        with self._lock:
            self._tick_faults = fs
            return self._evaluate(self.now())

    def check(self) -> str:
        """Monitor step: loop liveness and the time-based transitions; runs ``on_land``."""
        with self._lock:
            now = self.now()
            if self._last_beat is not None and now - self._last_beat > self.config.stall_limit_s:
                self._stalled = True
            state = self._evaluate(now)
            land, self._land_pending = self._land_pending, False
        if land:
            try:
                self.on_land()
            except Exception as e:  # the record says why the landing command failed
                self.land_error = f"{type(e).__name__}: {e}"
        return state

    # --- state machine -----------------------------------------------------------------------

    def _go(self, new: str, now: float, faults: frozenset[str]) -> None:
        tr = Transition(now, self.state, new, tuple(sorted(faults)))
        self.state = new
        self.transitions.append(tr)
        if new == HOLD:
            self.on_hold()
        elif new == LAND:
            self._land_pending = True
        self.on_transition(tr)

    def _evaluate(self, now: float) -> str:
        c = self.config
        faults = self.faults
        if faults:
            self._clear_since = None
            if self._fault_since is None:
                self._fault_since = now
        else:
            self._fault_since = None
            if self._clear_since is None:
                self._clear_since = now
        if self.state == NOMINAL and faults:
            self._go(HOLD, now, faults)
        elif self.state == HOLD:
            if faults and self._fault_since is not None and \
                    now - self._fault_since >= c.land_after_s:
                self._go(LAND, now, faults)
            elif not faults and c.recover and self._clear_since is not None and \
                    now - self._clear_since >= c.recover_after_s:
                self._go(NOMINAL, now, faults)
        return self.state

    # --- monitor thread ----------------------------------------------------------------------

    def start(self) -> Watchdog:
        self.beat()
        self._thread = threading.Thread(target=self._run, name="watchdog", daemon=True)
        self._thread.start()
        return self

    def _run(self) -> None:
        while not self._stop.wait(self.config.check_period_s):
            self.check()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None

    def info(self) -> dict[str, Any]:
        with self._lock:
            return {"state": self.state, "faults": sorted(self.faults),
                    "transitions": [t.to_dict() for t in self.transitions[-20:]],
                    "land_error": self.land_error}

"""The watchdog state machine on a hand-driven clock, and its monitor thread."""

from __future__ import annotations

import threading
import time

import pytest

from cade.runtime.watchdog import (
    DEADLINE_MISSES,
    FRAME_STALE,
    HOLD,
    LAND,
    LINK_LOST,
    LOOP_STALLED,
    NOMINAL,
    Watchdog,
    WatchdogConfig,
)


class Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def _dog(**cfg) -> tuple[Watchdog, Clock, list[str]]:
    clock = Clock()
    calls: list[str] = []
    dog = Watchdog(WatchdogConfig(**cfg), on_hold=lambda: calls.append("hold"),
                   on_land=lambda: calls.append("land"), clock=clock)
    return dog, clock, calls


def test_fault_holds_at_once_and_recovers_after_the_clear_time() -> None:
    dog, clock, calls = _dog(recover_after_s=1.0)
    dog.beat()
    assert dog.update([]) == NOMINAL and calls == []
    assert dog.update([FRAME_STALE]) == HOLD and calls == ["hold"]
    clock.t += 0.5
    assert dog.update([]) == HOLD  # clear, but not long enough
    clock.t += 0.6
    assert dog.update([]) == HOLD  # the clear time starts at the first clear tick
    clock.t += 0.5
    assert dog.update([]) == NOMINAL
    assert [(t.old, t.new) for t in dog.transitions] == [(NOMINAL, HOLD), (HOLD, NOMINAL)]
    assert dog.transitions[0].faults == (FRAME_STALE,) and dog.transitions[0].t == 100.0


def test_persistent_fault_escalates_to_land_which_is_final() -> None:
    dog, clock, calls = _dog(land_after_s=5.0)
    dog.update([LINK_LOST])
    clock.t += 4.9
    assert dog.update([LINK_LOST]) == HOLD
    clock.t += 0.2
    assert dog.update([LINK_LOST, DEADLINE_MISSES]) == LAND
    assert calls == ["hold"]  # on_land runs from the monitor (check), never from the loop
    dog.check()
    assert calls == ["hold", "land"]
    clock.t += 100
    assert dog.update([]) == LAND and dog.check() == LAND and calls == ["hold", "land"]


def test_a_fault_that_flickers_restarts_the_land_timer_and_no_recover_stays_in_hold() -> None:
    dog, clock, _ = _dog(land_after_s=5.0, recover=False)
    dog.update([FRAME_STALE])
    clock.t += 4.0
    dog.update([])
    clock.t += 4.0
    assert dog.update([FRAME_STALE]) == HOLD  # persisted 0 s, not 8 s
    clock.t += 4.0
    dog.update([])
    clock.t += 60
    assert dog.update([]) == HOLD  # recovery disabled


def test_stalled_loop_is_detected_by_the_monitor_thread() -> None:
    held = threading.Event()
    dog = Watchdog(WatchdogConfig(stall_limit_s=0.2, check_period_s=0.01), on_hold=held.set)
    dog.start()
    try:
        for _ in range(10):  # a live loop: no fault
            dog.beat()
            dog.update([])
            time.sleep(0.02)
        assert dog.state == NOMINAL
        t0 = time.monotonic()
        assert held.wait(2.0), "the monitor never commanded the hold"
        assert time.monotonic() - t0 < 0.2 + 0.1
        assert dog.state == HOLD and LOOP_STALLED in dog.transitions[-1].faults
        dog.beat()  # the loop comes back
        assert LOOP_STALLED not in dog.faults
    finally:
        dog.stop()


def test_time_scale_and_bad_input() -> None:
    clock = Clock()
    dog = Watchdog(WatchdogConfig(land_after_s=10.0), time_scale=4.0, clock=clock)
    dog.update([FRAME_STALE])
    clock.t += 2.6  # 10.4 simulated seconds
    assert dog.update([FRAME_STALE]) == LAND
    with pytest.raises(ValueError, match="unknown watchdog fault"):
        dog.update(["gremlins"])
    with pytest.raises(ValueError, match="frame_age_limit_s"):
        WatchdogConfig(frame_age_limit_s=0)
    with pytest.raises(ValueError, match="time_scale"):
        Watchdog(time_scale=0)


def test_a_failing_land_command_is_reported_not_raised() -> None:
    def land() -> None:
        raise RuntimeError("no link")

    clock = Clock()
    dog = Watchdog(WatchdogConfig(land_after_s=1.0), on_land=land, clock=clock)
    dog.update([LINK_LOST])
    clock.t += 2
    dog.update([LINK_LOST])
    assert dog.check() == LAND and dog.info()["land_error"] == "RuntimeError: no link"

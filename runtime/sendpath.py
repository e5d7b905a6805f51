"""The send path: the only code that commands the vehicle in flight.

:class:`SendPath` puts the pure :class:`~cade.runtime.supervisor.Supervisor` and the vehicle
link together under one lock, so that a state change and its command are one step and no
setpoint can slip between them:

* :meth:`SendPath.update` (the loop, every tick) and the monitor thread's :meth:`SendPath.check`
  (every ``check_period_s``: a stalled loop is found even when the event loop hangs) feed the
  supervisor and act on its transitions at once: HOLD commands a hold at the measured position,
  LAND stops offboard (PX4 goes to Hold, MAVSDK stops streaming setpoints) and then commands
  AUTO.LAND, from a thread of its own (the commands block until PX4 answers);
* :meth:`SendPath.setpoint` sends a waypoint (or a point of the path toward it) only while the
  state is NOMINAL *and* no transition happened since the decision that produced it began
  (its ``epoch``): a decision that stalled past a HOLD never sends its waypoint;
* mode changes (offboard restart, the final hold, the landing) are serialised by a second lock
  and refused once LAND began, so nothing switches PX4 back to OFFBOARD during a landing.
"""

from __future__ import annotations

import asyncio
import threading
from collections.abc import Callable
from typing import Any

from cade.contract import Pose
from cade.runtime.supervisor import FlightState, Supervisor, Update
from cade.runtime.vehicle import VehicleError, VehicleLink


def _noop(_: Update) -> None:
    return None


class SendPath:
    """The supervisor's decisions applied to the vehicle (thread-safe)."""

    def __init__(self, vehicle: VehicleLink, supervisor: Supervisor,
                 clock: Callable[[], float],
                 on_update: Callable[[Update], Any] = _noop) -> None:
        """``clock``: the supervisor's time (simulation seconds); ``on_update`` is called
        (under the lock, so keep it short) with every update after its transitions were acted
        on."""
        self.vehicle, self.supervisor, self.clock = vehicle, supervisor, clock
        self.on_update = on_update
        self._lock = threading.RLock()
        self._mode_lock = threading.Lock()
        self.sent = 0
        """Setpoints sent by :meth:`setpoint`."""
        self.refused = 0
        """Setpoints refused (not NOMINAL, or a transition since their decision began)."""
        self.hold_pose: Pose | None = None
        """Where the newest hold was commanded."""
        self.land_error: str | None = None
        self.offboard_stopped = False
        self._land_thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._monitor: threading.Thread | None = None

    # --- the supervisor's inputs ---------------------------------------------------------------

    @property
    def state(self) -> FlightState:
        return self.supervisor.state

    @property
    def epoch(self) -> int:
        return self.supervisor.epoch

    def beat(self) -> None:
        self.supervisor.beat(self.clock())

    def update(self, now: float, **inputs: Any) -> Update:
        """:meth:`Supervisor.update` with ``inputs``, its transitions acted on."""
        with self._lock:
            u = self.supervisor.update(now, **inputs)
            self._act(u)
        return u

    def check(self) -> Update:
        with self._lock:
            u = self.supervisor.check(self.clock())
            self._act(u)
        return u

    def _act(self, u: Update) -> None:
        for tr in u.transitions:
            if tr.new == FlightState.HOLD:
                self.hold_pose = self.vehicle.hold_here()
            elif tr.new == FlightState.LAND:
                self._land_thread = threading.Thread(target=self._land, name="land", daemon=True)
                self._land_thread.start()
        self.on_update(u)

    # --- commands ------------------------------------------------------------------------------

    def setpoint(self, pose: Pose, epoch: int,
                 velocity: tuple[float, float, float] | None = None) -> bool:
        """Send ``pose`` (with an optional NED velocity feed-forward) if the state is NOMINAL
        and still at ``epoch``; False (counted in :attr:`refused`) otherwise."""
        with self._lock:
            if self.supervisor.state != FlightState.NOMINAL or self.supervisor.epoch != epoch:
                self.refused += 1
                return False
            self.vehicle.command(pose, velocity)
            self.sent += 1
            return True

    def _land(self) -> None:
        """Offboard off (PX4 Hold, no more setpoints), then AUTO.LAND; errors are kept."""
        with self._mode_lock:
            try:
                self.vehicle.stop_offboard_blocking()
                self.offboard_stopped = True
            except VehicleError as e:  # not in offboard (e.g. PX4's own failsafe): land anyway
                self.land_error = f"offboard stop: {e}"
            try:
                self.vehicle.land_blocking()
            except VehicleError as e:
                self.land_error = str(e)

    def landing_commanded(self) -> bool:
        """The landing's commands were sent and answered (or failed)."""
        t = self._land_thread
        return t is not None and not t.is_alive()

    def wait_landing_command(self, timeout: float) -> None:
        t = self._land_thread
        if t is not None:
            t.join(timeout)

    async def restart_offboard(self, stream_s: float) -> bool:
        """In HOLD: stream the hold at the measured position for ``stream_s``, then switch PX4
        to OFFBOARD again (refused once LAND began). True when PX4 accepted."""
        with self._lock:
            if self.supervisor.state != FlightState.HOLD:
                return False
            self.hold_pose = self.vehicle.hold_here()
            if self.hold_pose is None:
                return False
        await asyncio.sleep(stream_s)
        return await asyncio.get_running_loop().run_in_executor(None, self._start_offboard)

    def _start_offboard(self) -> bool:
        with self._mode_lock:
            if self.supervisor.state == FlightState.LAND:
                return False
            self.vehicle.start_offboard_blocking()
            self.offboard_stopped = False
            return True

    def final_hold(self) -> None:
        """End of flight (SIGINT, duration): hold here, then offboard off = PX4 Hold mode."""
        with self._mode_lock:
            if self.supervisor.state == FlightState.LAND:
                return
            with self._lock:
                self.vehicle.hold_here()
            self.vehicle.stop_offboard_blocking()
            self.offboard_stopped = True

    def final_land(self) -> None:
        """End of flight with ``--land-at-end``: offboard off, AUTO.LAND."""
        self._land()

    # --- the monitor thread --------------------------------------------------------------------

    def start_monitor(self) -> None:
        self.beat()
        self._stop.clear()
        self._monitor = threading.Thread(target=self._run, name="supervisor", daemon=True)
        self._monitor.start()

    def _run(self) -> None:
        period = self.supervisor.config.check_period_s
        while not self._stop.wait(period):
            self.check()

    def stop_monitor(self) -> None:
        self._stop.set()
        if self._monitor is not None:
            self._monitor.join(timeout=5.0)
            self._monitor = None

"""Shared, thread-safe runtime state: the loop writes it, the HTTP server reads it.

It also owns the Prometheus metrics (its own registry, so several runtimes or tests in one
process do not collide).
"""

from __future__ import annotations

import threading
import time
from collections import Counter, deque
from collections.abc import Mapping
from typing import Any

import numpy as np
from prometheus_client import CollectorRegistry, Gauge, Histogram
from prometheus_client import Counter as PromCounter

LATENCY_WINDOW = 2000
"""Decisions kept for the latency percentiles in ``/status``."""
LATENCY_BUCKETS_S = (0.0005, 0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.25, 1.0)
FRESH_FRAME_S = 2.0
"""A frame older than this (monotonic seconds since it was processed, or received during a live
hold) is stale for ``/readyz``."""
TRACK_WINDOW = 5000
"""Waypoints (and vehicle positions) kept for the dashboard's map."""
SERIES_PERIOD_S = 0.5
"""One time-series sample (latency, overrides, altitude) per this many seconds of decisions."""
SERIES_WINDOW = 1200
"""Time-series samples kept (10 minutes at 2 Hz)."""
CONTROL_COMMANDS = ("hold", "land", "resume")
"""Operator requests the live loop acts on (``POST /control/<command>``)."""
CONTROL_HISTORY = 20
"""Operator requests kept for ``/status``."""


def percentiles(values: Any, qs: tuple[int, ...] = (50, 90, 99)) -> dict[str, float | None]:
    """``{"p50": ..., ...}`` in the values' units; None for an empty input."""
    v = np.asarray(list(values), dtype=np.float64)
    if v.size == 0:
        return {f"p{q}": None for q in qs}
    return {f"p{q}": float(np.percentile(v, q)) for q in qs}


class RuntimeState:
    """What the runtime is doing, for ``/status``, ``/readyz`` and ``/metrics``."""

    def __init__(self, fresh_frame_s: float = FRESH_FRAME_S) -> None:
        self._lock = threading.Lock()
        self.fresh_frame_s = fresh_frame_s
        self.started = time.time()
        self.bundle_info: dict[str, Any] | None = None
        self.source_info: dict[str, Any] | None = None
        self.mode = "idle"
        self.frames = 0
        self.overrides = 0
        self.faults: Counter[str] = Counter()
        self.actions: Counter[str] = Counter()
        self.last_decision: dict[str, Any] | None = None
        self._last_frame_mono: float | None = None
        self._latency_ms: deque[float] = deque(maxlen=LATENCY_WINDOW)
        self.finished = False
        self.world: str | None = None
        self.run_settings: dict[str, Any] | None = None
        """The loop's settings, from the first decision's ``inputs.run`` (shield threshold...)."""
        """``difficulty:seed`` of the simulated river the camera sees (the dashboard's map)."""
        self._view: tuple[int, np.ndarray | None, np.ndarray | None] | None = None
        self._view_seq = 0
        self._track: deque[tuple[float, float]] = deque(maxlen=TRACK_WINDOW)
        self._vehicle_track: deque[tuple[float, float]] = deque(maxlen=TRACK_WINDOW)
        self._series: deque[tuple[float, float, int, float | None]] = deque(maxlen=SERIES_WINDOW)
        """(seconds since start, decision latency ms, overrides so far, vehicle altitude)."""
        self._control_accepting = False
        self._control_pending: deque[dict[str, Any]] = deque()
        self._control_history: deque[dict[str, Any]] = deque(maxlen=CONTROL_HISTORY)
        self._control_ids = 0
        self._vehicle_link: bool | None = None
        """None outside live flight (``/readyz`` then has no vehicle check)."""
        self._flight_ok: bool | None = None
        """Live flight: False from the moment the supervisor holds on a fault or lands."""
        self.registry = CollectorRegistry()
        self._m_frames = PromCounter("cade_frames", "Frames processed", registry=self.registry)
        self._m_overrides = PromCounter("cade_shield_overrides", "Shield overrides",
                                        registry=self.registry)
        self._m_faults = PromCounter("cade_faults", "Faults by kind", ["kind"],
                                     registry=self.registry)
        self._m_latency = Histogram("cade_frame_to_waypoint_seconds",
                                    "Frame-to-waypoint latency (decode excluded)",
                                    buckets=LATENCY_BUCKETS_S, registry=self.registry)
        self._m_shield = Histogram("cade_shield_seconds", "Shield decision time",
                                   buckets=LATENCY_BUCKETS_S, registry=self.registry)
        self._m_ready = Gauge("cade_models_loaded", "1 when the bundle is loaded",
                              registry=self.registry)

    def set_bundle(self, info: dict[str, Any]) -> None:
        with self._lock:
            self.bundle_info = info
        self._m_ready.set(1)

    def set_source(self, info: dict[str, Any], mode: str) -> None:
        with self._lock:
            self.source_info, self.mode = info, mode

    def record_decision(self, decision: Mapping[str, Any]) -> None:
        """Update from one decision-record line (see ``cade.runtime.loop``)."""
        lat = decision["latency_ms"]
        with self._lock:
            self.frames += 1
            self.last_decision = dict(decision)
            self._last_frame_mono = time.monotonic()
            self._latency_ms.append(lat["total"])
            self.actions[str(decision["action"])] += 1
            run = (decision.get("inputs") or {}).get("run")
            if run is not None:
                self.run_settings = run
            wp = decision.get("waypoint")
            if wp is not None:
                self._track.append((wp["north"], wp["east"]))
            vehicle = decision.get("vehicle") or {}
            vpose = vehicle.get("pose") or vehicle  # live: telemetry with its measured pose
            if vpose.get("north") is not None and vpose.get("east") is not None:
                self._vehicle_track.append((vpose["north"], vpose["east"]))
            overridden = decision["shield"] is not None and decision["shield"]["overridden"]
            self.overrides += int(overridden)
            t = time.time() - self.started
            if not self._series or t - self._series[-1][0] >= SERIES_PERIOD_S:
                self._series.append((t, float(lat["total"]), self.overrides,
                                     vpose.get("altitude")))
            for f in decision["faults"]:
                self.faults[f] += 1
        self._m_frames.inc()
        self._m_latency.observe(lat["total"] / 1000.0)
        if decision["shield"] is not None:
            self._m_shield.observe(lat["shield"] / 1000.0)
        if overridden:
            self._m_overrides.inc()
        for f in decision["faults"]:
            self._m_faults.labels(kind=f).inc()

    def set_view(self, frame_id: int, rgb: np.ndarray | None, mask: np.ndarray | None) -> None:
        """The latest camera image and water mask, for the dashboard. Keeps references only
        (the caller must not modify the arrays afterwards); images are encoded on request."""
        with self._lock:
            self._view = (frame_id, rgb, mask)
            self._view_seq += 1

    def view(self) -> tuple[int, int, np.ndarray | None, np.ndarray | None] | None:
        """``(sequence, frame_id, rgb, mask)`` of the latest :meth:`set_view`, or None."""
        with self._lock:
            return None if self._view is None else (self._view_seq, *self._view)

    def track(self) -> dict[str, list[tuple[float, float]]]:
        """North/east of the recent waypoints and of the measured vehicle positions."""
        with self._lock:
            return {"waypoints": list(self._track), "vehicle": list(self._vehicle_track)}

    # --- operator control (the server enqueues, the live loop takes) --------------------------

    def accept_control(self, accepting: bool) -> None:
        """The live loop says whether it acts on operator requests (False: open loop, landed)."""
        with self._lock:
            self._control_accepting = accepting

    def request_control(self, command: str, origin: str = "http") -> dict[str, Any]:
        """Queue an operator request; raises ``ValueError`` for an unknown command and
        ``RuntimeError`` when no live loop accepts requests."""
        if command not in CONTROL_COMMANDS:
            raise ValueError(f"unknown control command {command!r}; known: {CONTROL_COMMANDS}")
        with self._lock:
            if not self._control_accepting:
                raise RuntimeError("no vehicle under control: the runtime is not flying "
                                   f"(mode {self.mode})")
            self._control_ids += 1
            req = {"id": self._control_ids, "who": "operator", "command": command,
                   "origin": origin, "t_wall": time.time(), "status": "pending"}
            self._control_pending.append(req)
            self._control_history.append(req)
            return dict(req)

    def take_control_requests(self) -> list[dict[str, Any]]:
        """The pending operator requests, oldest first (the live loop calls this every tick and
        acts on them in order); they are marked ``taken``."""
        with self._lock:
            out = []
            while self._control_pending:
                req = self._control_pending.popleft()
                req["status"] = "taken"
                out.append(dict(req))
            return out

    def resolve_control(self, request_id: int, status: str, detail: str) -> None:
        """The live loop's outcome of a taken request (``done``, ``ignored`` or ``refused``,
        and why), shown in ``/status`` and ``GET /control``."""
        with self._lock:
            for req in self._control_history:
                if req["id"] == request_id:
                    req.update(status=status, detail=detail, t_done=time.time())

    def control_status(self) -> dict[str, Any]:
        with self._lock:
            return self._control_info()

    def _control_info(self) -> dict[str, Any]:
        return {"accepting": self._control_accepting, "pending": len(self._control_pending),
                "requests": [dict(r) for r in self._control_history]}

    def record_fault(self, kind: str) -> None:
        """A fault outside a decision (e.g. the source failed)."""
        with self._lock:
            self.faults[kind] += 1
        self._m_faults.labels(kind=kind).inc()

    def _frame_age(self) -> float | None:
        last = self._last_frame_mono
        return None if last is None else time.monotonic() - last

    def note_frame(self) -> None:
        """A fresh frame arrived although no decision was made (a live hold): ``/readyz``
        judges the camera, not the policy."""
        with self._lock:
            self._last_frame_mono = time.monotonic()

    def set_vehicle_link(self, connected: bool) -> None:
        """Live flight: whether the vehicle link is up. The first call adds the
        ``vehicle_link`` check to :meth:`ready` (open-loop runs never call it)."""
        with self._lock:
            self._vehicle_link = bool(connected)

    def set_flight_ok(self, ok: bool) -> None:
        """Live flight: whether the supervisor is free of a fault hold and not landing (the
        first call adds the ``flight_nominal`` check to :meth:`ready`; an operator's hold is not
        a fault and keeps it true)."""
        with self._lock:
            self._flight_ok = bool(ok)

    def ready(self) -> tuple[bool, dict[str, bool]]:
        """``/readyz``: models loaded, a frame processed and fresh, and in live flight the
        vehicle link up."""
        with self._lock:
            age = self._frame_age()
            checks = {
                "models_loaded": self.bundle_info is not None,
                "frame_processed": self.frames > 0,
                "frames_fresh": age is not None and age <= self.fresh_frame_s,
            }
            if self._vehicle_link is not None:
                checks["vehicle_link"] = self._vehicle_link
            if self._flight_ok is not None:
                checks["flight_nominal"] = self._flight_ok
        return all(checks.values()), checks

    def status(self) -> dict[str, Any]:
        with self._lock:
            age = self._frame_age()
            return {
                "mode": self.mode,
                "uptime_s": time.time() - self.started,
                "bundle": self.bundle_info,
                "source": self.source_info,
                "frames_processed": self.frames,
                "last_frame_age_s": age,
                "override_rate": self.overrides / self.frames if self.frames else 0.0,
                "overrides": self.overrides,
                "actions": dict(self.actions),
                "latency_ms": percentiles(self._latency_ms),
                "faults": dict(self.faults),
                "finished": self.finished,
                "last_decision": self.last_decision,
                "world": self.world,
                "run": self.run_settings,
                "view_seq": self._view_seq,
                "control": self._control_info(),
                "series": self._series_info(),
            }

    def _series_info(self) -> dict[str, list[Any]]:
        """The decisions' time series for the dashboard's plots (seconds since start)."""
        cols = list(zip(*self._series, strict=True)) if self._series else [(), (), (), ()]
        return {"t": list(cols[0]), "latency_ms": list(cols[1]), "overrides": list(cols[2]),
                "altitude": list(cols[3])}

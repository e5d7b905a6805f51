"""Shared, thread-safe runtime state: the loop writes it, the HTTP server reads it.

It also owns the Prometheus metrics (its own registry, so several runtimes or tests in one
process do not collide).
"""

from __future__ import annotations

import threading
import time
from collections import Counter, deque
from typing import Any

import numpy as np
from prometheus_client import CollectorRegistry, Gauge, Histogram
from prometheus_client import Counter as PromCounter

LATENCY_WINDOW = 2000
"""Decisions kept for the latency percentiles in ``/status``."""
LATENCY_BUCKETS_S = (0.0005, 0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.25, 1.0)
FRESH_FRAME_S = 2.0
"""A frame older than this (monotonic seconds since it was processed) is stale for ``/readyz``."""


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

    def record_decision(self, decision: dict[str, Any]) -> None:
        """Update from one decision-record line (see ``runtime.loop``)."""
        lat = decision["latency_ms"]
        with self._lock:
            self.frames += 1
            self.last_decision = decision
            self._last_frame_mono = time.monotonic()
            self._latency_ms.append(lat["total"])
            self.actions[str(decision["action"])] += 1
            overridden = decision["shield"] is not None and decision["shield"]["overridden"]
            self.overrides += int(overridden)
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

    def record_fault(self, kind: str) -> None:
        """A fault outside a decision (e.g. the source failed)."""
        with self._lock:
            self.faults[kind] += 1
        self._m_faults.labels(kind=kind).inc()

    def _frame_age(self) -> float | None:
        last = self._last_frame_mono
        return None if last is None else time.monotonic() - last

    def ready(self) -> tuple[bool, dict[str, bool]]:
        with self._lock:
            age = self._frame_age()
            checks = {
                "models_loaded": self.bundle_info is not None,
                "frame_processed": self.frames > 0,
                "frames_fresh": age is not None and age <= self.fresh_frame_s,
            }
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
            }

"""A fleet of vehicles through one Zenoh router: the router, and the fleet view.

Every runtime of a fleet joins the same Zenoh router (client mode, ``--zenoh-mode client
--connect tcp/ROUTER:7447``) under its own vehicle name, so the keys of
:mod:`cade.runtime.zenoh_io` keep the vehicles apart: ``cade/<vehicle>/camera/<name>/jpeg``
(and ``.../mask``), ``cade/<vehicle>/decision``, ``cade/<vehicle>/status`` and the liveliness
token ``cade/<vehicle>/runtime`` that the runtime holds while it runs.

* :func:`router_config` / :func:`open_router` — a Zenoh session in router mode (the Python API;
  no ``zenohd`` needed), listening on the given endpoints, multicast scouting off, with the
  security settings (TLS, user/password, access control) of a settings file when given.
* :class:`FleetMonitor` — the fleet view: every vehicle whose runtime token is (or was)
  declared, with its newest status. A runtime that goes away is seen at once when its process
  ends (the router drops its session and the token with it: a liveliness DELETE); a runtime
  that stops publishing status while its session lingers is marked stale after
  ``stale_after_s``. A vanished link (cable cut, no TCP close) is seen when Zenoh's session
  lease expires.
"""

from __future__ import annotations

import json
import threading
import time
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import zenoh

from cade.runtime.zenoh_io import KEY_ROOT, ZenohSettings

RATE_WINDOW_S = 2.0
"""Rates in the fleet view are averaged over about this many seconds of statuses."""
DEFAULT_STALE_AFTER_S = 1.0
"""A live vehicle without a status for this long is marked stale (two status periods at the
runtime's default 2 Hz)."""
TOKEN_KEYS = f"{KEY_ROOT}/*/runtime"
"""Liveliness tokens of every runtime."""
STATUS_KEYS = f"{KEY_ROOT}/*/status"
"""Status publications of every runtime."""


def router_config(listen: Sequence[str] | None = None,
                  settings: ZenohSettings | None = None) -> zenoh.Config:
    """The ``zenoh.Config`` of a router listening on ``listen`` (e.g. ``tcp/127.0.0.1:7447``;
    default: ``settings.listen``), with the rest of ``settings`` (TLS, user/password, access
    control, the payload bound, connect endpoints to other routers; see
    :class:`~cade.runtime.zenoh_io.ZenohSettings`); ValueError for bad settings."""
    if isinstance(listen, str):
        raise ValueError(f"listen must be a list of endpoints, got {listen!r}")
    base = settings or ZenohSettings()
    endpoints = tuple(listen) if listen else (base.listen or ())
    if not endpoints:
        raise ValueError("a router needs at least one listen endpoint, e.g. tcp/127.0.0.1:7447")
    c = base.with_overrides(listen=endpoints).to_config()
    c.insert_json5("mode", json.dumps("router"))
    return c


def open_router(listen: Sequence[str] | None = None,
                settings: ZenohSettings | None = None) -> zenoh.Session:
    """A router session (close it to stop routing); ValueError when it cannot listen."""
    config = router_config(listen, settings)
    try:
        return zenoh.open(config)
    except zenoh.ZError as e:
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise ValueError(f"cannot start the zenoh router: {first}") from None


def _vehicle_of(key: str) -> str:
    return key.split("/")[1]


def _get(d: Any, *path: str) -> Any:
    for p in path:
        if not isinstance(d, dict):
            return None
        d = d.get(p)
    return d


@dataclass
class VehicleView:
    """What the fleet view knows about one vehicle."""

    vehicle: str
    alive: bool = False
    """Its runtime's liveliness token is declared."""
    since: float | None = None
    """Wall time the token appeared (as seen here)."""
    gone_at: float | None = None
    """Wall time the token went away (None while alive)."""
    status: dict[str, Any] | None = None
    """The newest status JSON."""
    status_at: float | None = None
    """Monotonic time the newest status arrived."""
    statuses: int = 0
    rates: dict[str, float] = field(default_factory=dict)
    """Ticks, decisions and camera frames used per simulated second (wall seconds times the
    runtime's time scale) over the last :data:`RATE_WINDOW_S`, timed by the runtime's own
    clock (the status's ``uptime_s``), so transport jitter does not show."""
    _history: deque[tuple[float, dict[str, float]]] = field(
        default_factory=lambda: deque(maxlen=64))

    def note_status(self, status: dict[str, Any], mono: float) -> None:
        counts = {
            "tick_hz": _get(status, "source", "loop", "ticks"),
            "decision_hz": status.get("frames_processed"),
            "frame_hz": _get(status, "source", "camera", "decoded"),
        }
        counts = {k: float(v) for k, v in counts.items() if isinstance(v, int | float)}
        scale = _get(status, "source", "time_scale")
        scale = float(scale) if isinstance(scale, int | float) and scale > 0 else 1.0
        t = status.get("uptime_s")
        t = float(t) if isinstance(t, int | float) else mono
        h = self._history
        if h and t <= h[-1][0]:  # a restarted runtime (or no clock): start over
            h.clear()
        h.append((t, counts))
        while len(h) > 2 and t - h[1][0] >= RATE_WINDOW_S:
            h.popleft()
        t0, c0 = h[0]
        if t > t0:
            dt = (t - t0) * scale
            self.rates = {k: (v - c0[k]) / dt for k, v in counts.items()
                          if k in c0 and v >= c0[k]}
        self.status, self.status_at = status, mono
        self.statuses += 1

    def summary(self, now_mono: float, stale_after_s: float) -> dict[str, Any]:
        """One row of the fleet view (JSON-ready)."""
        s = self.status or {}
        age = None if self.status_at is None else now_mono - self.status_at
        if not self.alive:
            state = "gone"
        elif age is None or age > stale_after_s:
            state = "stale"
        else:
            state = "live"
        loop = _get(s, "source", "loop") or {}
        return {
            "vehicle": self.vehicle, "state": state, "alive": self.alive,
            "since": self.since, "gone_at": self.gone_at, "status_age_s": age,
            "gone_for_s": None if self.gone_at is None else time.time() - self.gone_at,
            "uptime_s": s.get("uptime_s"),
            "mode": s.get("mode"), "watchdog": _get(s, "source", "watchdog", "state"),
            "connected": _get(s, "source", "vehicle", "connected"),
            "in_air": _get(s, "source", "vehicle", "in_air"),
            "frames_processed": s.get("frames_processed"),
            "frames_received": _get(s, "source", "camera", "decoded"),
            "frame_seq": _get(s, "source", "camera", "last_seq"),
            "frame_age_s": _get(s, "source", "camera", "frame_age_s"),
            "ticks": loop.get("ticks"), "deadline_misses": loop.get("deadline_misses"),
            "tick_ms_p99": _get(loop, "tick_ms", "p99"),
            "faults": s.get("faults"), "rates": dict(self.rates),
        }


class FleetMonitor:
    """Watches every runtime's liveliness token and status on ``session`` (a client or peer of
    the fleet's router). Zenoh's callbacks only file what arrives; read with :meth:`snapshot`."""

    def __init__(self, session: zenoh.Session,
                 stale_after_s: float = DEFAULT_STALE_AFTER_S) -> None:
        if not stale_after_s > 0:
            raise ValueError(f"stale_after_s must be positive, got {stale_after_s!r}")
        self.stale_after_s = stale_after_s
        self._lock = threading.Lock()
        self._vehicles: dict[str, VehicleView] = {}
        self.bad_statuses = 0
        """Status samples that were not a JSON object (ignored)."""
        # history=True: tokens declared before this monitor started are reported too
        self._tokens = session.liveliness().declare_subscriber(
            TOKEN_KEYS, self._on_token, history=True)
        self._status = session.declare_subscriber(STATUS_KEYS, self._on_status)

    def _view(self, vehicle: str) -> VehicleView:
        v = self._vehicles.get(vehicle)
        if v is None:
            v = self._vehicles[vehicle] = VehicleView(vehicle)
        return v

    def _on_token(self, sample: zenoh.Sample) -> None:
        vehicle = _vehicle_of(str(sample.key_expr))
        with self._lock:
            v = self._view(vehicle)
            if sample.kind == zenoh.SampleKind.PUT:
                v.alive, v.since, v.gone_at = True, time.time(), None
            else:
                v.alive, v.gone_at = False, time.time()

    def _on_status(self, sample: zenoh.Sample) -> None:
        mono = time.monotonic()
        try:
            status = json.loads(sample.payload.to_bytes())
        except (ValueError, UnicodeDecodeError):
            status = None
        with self._lock:
            if not isinstance(status, dict):
                self.bad_statuses += 1
                return
            self._view(_vehicle_of(str(sample.key_expr))).note_status(status, mono)

    def snapshot(self) -> list[dict[str, Any]]:
        """Every vehicle seen, by name: :meth:`VehicleView.summary` rows."""
        now = time.monotonic()
        with self._lock:
            return [self._vehicles[k].summary(now, self.stale_after_s)
                    for k in sorted(self._vehicles)]

    def live(self) -> list[str]:
        """Names of the vehicles whose runtime is up (token declared)."""
        with self._lock:
            return sorted(k for k, v in self._vehicles.items() if v.alive)

    def wait_for(self, pred: Any, timeout_s: float, poll_s: float = 0.01) -> bool:
        """Poll ``pred(snapshot)`` until it holds (True) or ``timeout_s`` passes (False)."""
        deadline = time.monotonic() + timeout_s
        while True:
            if pred(self.snapshot()):
                return True
            if time.monotonic() >= deadline:
                return False
            time.sleep(poll_s)

    def close(self) -> None:
        self._tokens.undeclare()
        self._status.undeclare()


def format_table(rows: list[dict[str, Any]]) -> str:
    """The fleet view as a fixed-width text table (``cade-fleet status``)."""

    def num(x: Any, fmt: str) -> str:
        return "-" if not isinstance(x, int | float) else format(x, fmt)

    head = (f"{'vehicle':<10} {'state':<6} {'mode':<16} {'watchdog':<9} {'ticks':>6} "
            f"{'tick Hz':>7} {'frame Hz':>8} {'misses':>6} {'p99 ms':>7} {'status age':>10}")
    lines = [head]
    for r in rows:
        rates = r["rates"]
        lines.append(
            f"{r['vehicle']:<10} {r['state']:<6} {str(r['mode'] or '-'):<16} "
            f"{str(r['watchdog'] or '-'):<9} {num(r['ticks'], 'd'):>6} "
            f"{num(rates.get('tick_hz'), '.1f'):>7} {num(rates.get('frame_hz'), '.1f'):>8} "
            f"{num(r['deadline_misses'], 'd'):>6} {num(r['tick_ms_p99'], '.2f'):>7} "
            f"{num(r['status_age_s'], '.2f'):>10}")
    if not rows:
        lines.append("(no vehicle seen)")
    return "\n".join(lines)

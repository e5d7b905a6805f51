"""Camera -> autopilot latency against PX4 SITL (SIH, real time): capture of a frame to the
arrival in PX4 of the setpoint decided on it.

PX4 SIH and ``cade-sim camera`` (on PX4's GCS link) run as processes, the live runtime in this
process (the loopback rig of ``tests/test_closed_loop.py``, shipped bundle, segmenter on RGB,
shield on), so every setpoint the runtime sends is logged with its wall time and the capture
time of the frame its waypoint was decided on. PX4 echoes the setpoint its position controller
tracks as POSITION_TARGET_LOCAL_NED, streamed at 100 Hz on a third MAVLink link (PX4's local
port 14280+N, sent to 14030+N) that this script listens on.

For every decision that started a new leg, the first setpoint of that leg that differs from
the one before it (the leg's start is the previous waypoint, so that is the leg's second tick,
one loop period later) is found in PX4's echo by its position (float32 equality within 1 mm):

* capture -> sent: the frame's capture time to that setpoint leaving the runtime;
* sent -> in PX4: the setpoint leaving the runtime to its echo arriving here (MAVSDK's 20 Hz
  re-send, PX4's controller cycle, the echo stream's period: an upper bound on the arrival);
* capture -> in PX4: the sum, per decision.

    python benchmarks/bench_px4_latency.py [--duration 60] [--out DIR]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
os.environ.setdefault("MAVLINK20", "1")

from cade.runtime.live import LiveConfig  # noqa: E402
from cade.sim.river.world import RiverWorld  # noqa: E402
from tests.px4.sitl import start_px4  # noqa: E402
from tests.test_closed_loop import Rig, RigOptions, shipped_bundle  # noqa: E402

ECHO_HZ = 100.0
MSG_POSITION_TARGET_LOCAL_NED = 85
MATCH_M = 1e-3


class EchoListener:
    """PX4's POSITION_TARGET_LOCAL_NED on its third link: (receive wall time, n, e, alt)."""

    def __init__(self, port: int) -> None:
        from pymavlink import mavutil

        self.conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}")
        self.echoes: list[tuple[float, float, float, float]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        m = self.conn.mav
        asked = 0.0
        while not self._stop.is_set():
            msg = self.conn.recv_match(type=["HEARTBEAT", "POSITION_TARGET_LOCAL_NED"],
                                       blocking=True, timeout=0.1)
            now = time.time()
            if msg is None:
                continue
            if msg.get_type() == "HEARTBEAT" and now - asked > 2.0 and not self.echoes:
                asked = now
                m.command_long_send(msg.get_srcSystem(), msg.get_srcComponent(), 511, 0,
                                    MSG_POSITION_TARGET_LOCAL_NED, 1e6 / ECHO_HZ, 0, 0, 0, 0, 0)
            elif msg.get_type() == "POSITION_TARGET_LOCAL_NED":
                self.echoes.append((now, msg.x, msg.y, -msg.z))

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2)
        self.conn.close()


def measure(sent: list[tuple[float, Any, float | None, int]],
            echoes: list[tuple[float, float, float, float]]) -> dict[str, Any]:
    """Per decision: capture -> sent, sent -> echo, capture -> echo (milliseconds)."""
    rows = []
    e_t = np.array([e[0] for e in echoes])
    e_p = np.array([e[1:] for e in echoes], dtype=np.float64)
    prev_pose = None
    seen_plans: set[int] = set()
    for t_sent, pose, t_capture, plan in sent:
        changed = prev_pose is None or pose != prev_pose
        prev_pose = pose
        if t_capture is None or plan in seen_plans or not changed:
            continue
        seen_plans.add(plan)
        p = np.array([pose.north, pose.east, pose.altitude], dtype=np.float32)
        after = np.nonzero(e_t >= t_sent - 0.002)[0]
        hit = [i for i in after[:200] if np.all(np.abs(e_p[i] - p) <= MATCH_M)]
        if not hit:
            continue
        t_echo = e_t[hit[0]]
        rows.append(((t_sent - t_capture) * 1e3, (t_echo - t_sent) * 1e3,
                     (t_echo - t_capture) * 1e3))
    a = np.array(rows) if rows else np.zeros((0, 3))

    def pct(col: int) -> dict[str, float]:
        v = a[:, col]
        return {"p50": float(np.percentile(v, 50)), "p99": float(np.percentile(v, 99)),
                "max": float(v.max())} if v.size else {}

    return {"decisions_matched": len(rows), "legs": len(seen_plans),
            "capture_to_sent_ms": pct(0), "sent_to_px4_ms": pct(1),
            "capture_to_px4_ms": pct(2)}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--duration", type=float, default=60.0, help="flight seconds")
    p.add_argument("--out", type=Path, default=Path("cade-out/bench_px4_latency"))
    args = p.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    px4 = start_px4(args.out, speed=1.0)
    echo = EchoListener(14030 + px4.instance)
    yaw = RiverWorld.generate(2021, "medium").start_pose().yaw_deg
    rig = Rig(args.out, RigOptions(shipped_bundle(), autopilot=(px4.mavsdk_url, px4.gcs_url),
                                   live=LiveConfig(duration_s=args.duration, start_yaw_deg=yaw)))
    sent: list[tuple[float, Any, float | None, int]] = []
    command = rig.link.command

    def spy(pose: Any, velocity: Any = None) -> None:
        command(pose, velocity)
        plan = rig.runner.plan
        sent.append((time.time(), pose, None if plan is None else plan.t_capture, id(plan)))

    rig.link.command = spy  # type: ignore[method-assign]
    try:
        rig.start()
        rig.wait_until(rig.runtime_done, args.duration + 120, "the flight")
    finally:
        try:
            rig.close()
        finally:
            echo.close()
            px4.stop()
    res = measure(sent, echo.echoes)
    res.update({"echoes": len(echo.echoes), "setpoints_logged": len(sent),
                "deadline_misses": rig.runner.stats.deadline_misses,
                "load_average_1min": os.getloadavg()[0]})
    (args.out / "latency.json").write_text(json.dumps(res, indent=2) + "\n")
    for k in ("capture_to_sent_ms", "sent_to_px4_ms", "capture_to_px4_ms"):
        v = res[k]
        print(f"{k:<20} p50 {v.get('p50', math.nan):7.1f}  p99 {v.get('p99', math.nan):7.1f}"
              f"  max {v.get('max', math.nan):7.1f}")
    print(f"{res['decisions_matched']} of {res['legs']} legs matched in {res['echoes']} echoes; "
          f"deadline misses {res['deadline_misses']}, load {res['load_average_1min']:.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Fleet fan-out: N vehicles through one Zenoh router against N peer-to-peer pairs, real time.

    .venv/bin/python benchmarks/bench_fleet.py [--vehicles 3] [--duration 20] [--rgb]
                                               [--modes router,peer] [--speedup 1]

For each mode, flies ``cade-sim fleet`` (N ``cade-sim vehicle`` + ``cade-sim camera`` +
``cade-runtime --zenoh`` processes on loopback; ``router``: all of them Zenoh clients of one
router in this process; ``peer``: each runtime listens and its camera connects to it) and a
:class:`~cade.runtime.fleet.FleetMonitor` (a client of the router, or a peer of every runtime)
and prints per vehicle: loop rate (ticks per simulated second), deadline misses, tick work p99,
camera frames per second that reached the runtime (the span of their sequence numbers over
the flight after a 2 s warm-up, timed by its status's uptime; the newest frame wins, so a
frame that arrived between two ticks is counted here but not used) and that it used (its
decoded-frame counter), decisions per second and the frame-to-decision latency (camera capture
to decision record, wall ms, p50 / p99).
Runtimes perceive the ground-truth mask unless ``--rgb`` (then the bundle's segmenter runs on
every frame). The frame-to-decision latency includes the wait for the runtime's next tick
(camera and loop both run at 20 Hz with an arbitrary phase), so it differs between vehicles
by up to a period.

``--transport SECONDS`` instead measures the transport alone, in this process: N camera
publishers (the simulator's 128x128 JPEG frames at 20 Hz) and N subscribers, each its own
session, through one router or as N peer pairs; per vehicle the one-way latency (capture
stamp to the subscriber taking the sample, p50 / p99 ms) and the frames received per second.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import cv2  # noqa: E402

from cade.runtime import fleet  # noqa: E402
from cade.runtime import zenoh_io as z  # noqa: E402
from cade.runtime.state import RuntimeState  # noqa: E402
from cade.server.app import start_server  # noqa: E402
from cade.sim.fleet import Fleet, FleetOptions, vehicle_result  # noqa: E402
from tests.server.test_dashboard_browser import run_chromium  # noqa: E402

SAMPLE_S = 0.25
"""Seconds between fleet-view samples."""
WARMUP_S = 2.0
"""Frame counts start this long into the flight (the loop reads the camera only while it flies,
so the first flying status can still carry the take-off's last frame)."""
SHOT_WIDTH, SHOT_HEIGHT = 1400, 190
"""Part of the 1400x900 browser window the fleet page fills (3 vehicles)."""


class Frozen:
    """A monitor's view at one moment (what the screenshot shows)."""

    def __init__(self, monitor: fleet.FleetMonitor) -> None:
        self.stale_after_s = monitor.stale_after_s
        self.rows = monitor.snapshot()

    def snapshot(self) -> list[dict]:
        return self.rows


def kill(rig: Fleet, monitor: fleet.FleetMonitor, args: argparse.Namespace) -> float:
    """SIGKILL ``args.kill``'s runtime; print how long the fleet view took to see it gone;
    with ``--screenshot``, the fleet page a second later."""
    t = time.monotonic()
    rig.kill(args.kill)
    if not monitor.wait_for(lambda rows: any(r["vehicle"] == args.kill and r["state"] == "gone"
                                             for r in rows), 5.0):
        raise RuntimeError(f"the fleet view did not see {args.kill} gone within 5 s")
    print(f"{args.kill} killed: gone in the fleet view after {(time.monotonic() - t) * 1e3:.0f} "
          "ms", file=sys.stderr, flush=True)
    if args.screenshot:
        time.sleep(1.0)  # the view one second after the kill, whenever Chromium gets to it
        server = start_server(RuntimeState(), fleet=Frozen(monitor))  # type: ignore[arg-type]
        try:
            with tempfile.TemporaryDirectory() as profile:
                run_chromium(f"{server.url}/fleet", Path(profile),
                             f"--screenshot={args.screenshot.resolve()}", budget_ms=1500)
        finally:
            server.stop()
        img = cv2.imread(str(args.screenshot))
        cv2.imwrite(str(args.screenshot), img[:SHOT_HEIGHT, :SHOT_WIDTH])  # the page's content
        print(f"wrote {args.screenshot}", file=sys.stderr)
    return t


def fly(mode: str, args: argparse.Namespace, out: Path) -> list[dict]:
    router = None
    ep = f"tcp/127.0.0.1:{z.free_tcp_port()}"
    if mode == "router":
        router = fleet.open_router([ep])
    rig = Fleet(FleetOptions(out=out, vehicles=args.vehicles,
                             router=ep if mode == "router" else None,
                             duration_s=args.duration, speedup=args.speedup,
                             gt_mask=not args.rgb))
    if mode == "router":
        settings = z.ZenohSettings(mode="client", connect=(ep,))
    else:
        settings = z.ZenohSettings(listen=(), connect=tuple(rig.endpoints.values()))
    rig.start()  # (a peer keeps trying the runtimes' endpoints until they listen)
    session = z.open_session(settings)
    monitor = fleet.FleetMonitor(session)
    first: dict[str, tuple[float, int, int]] = {}
    last: dict[str, tuple[float, int, int]] = {}
    nominal: dict[str, float] = {}
    t_kill = t_flying = None
    try:
        deadline = time.monotonic() + 120 + 2 * args.duration / args.speedup
        while not rig.runtimes_done():
            rig.check_running()
            if time.monotonic() > deadline:
                raise RuntimeError(f"{mode}: the runtimes did not finish in time")
            now = time.monotonic()
            for r in monitor.snapshot():  # timed by the runtime's clock (its status uptime)
                n, seq, t = r["frames_received"], r["frame_seq"], r["uptime_s"]
                if r["state"] == "live" and r["mode"] == "live:NOMINAL" and seq is not None:
                    since = nominal.setdefault(r["vehicle"], t)
                    if t - since >= WARMUP_S:  # the camera counters are fresh again
                        first.setdefault(r["vehicle"], (t, seq, n))
                        last[r["vehicle"]] = (t, seq, n)
            if args.kill and t_kill is None and len(first) == args.vehicles:
                t_flying = t_flying or now
                if now - t_flying >= args.kill_after:
                    t_kill = kill(rig, monitor, args)
            time.sleep(SAMPLE_S)
    finally:
        rig.close()
        monitor.close()
        session.close()
        if router is not None:
            router.close()
    rows = []
    for name in rig.names:
        if name == args.kill and t_kill is not None:
            continue
        r = vehicle_result(out / name, args.duration)
        (t0, s0, n0), (t1, s1, n1) = first.get(name, (0, 0, 0)), last.get(name, (0, 0, 0))
        span = (t1 - t0) * args.speedup
        r["arrived_hz"] = (s1 - s0) / span if span > 0 else float("nan")
        r["used_hz"] = (n1 - n0) / span if span > 0 else float("nan")
        rows.append({"mode": mode, "vehicle": name, **r})
    return rows


def transport(mode: str, vehicles: int, seconds: float) -> list[dict]:
    """One-way camera-frame latency through a router or peer to peer (see module doc)."""
    import numpy as np

    from cade.sim.river.camera import Camera
    from cade.sim.river.world import RiverWorld
    from cade.sim.sitl.camera import DEFAULT_SEED, DEFAULT_SIZE

    world = RiverWorld.generate(DEFAULT_SEED, "medium")
    rgb, _ = Camera().render_pair(world, world.start_pose(), *DEFAULT_SIZE,
                                  np.random.default_rng(0))
    ep = f"tcp/127.0.0.1:{z.free_tcp_port()}"
    router = fleet.open_router([ep]) if mode == "router" else None
    sessions, pubs, subs = [], [], []
    try:
        for i in range(vehicles):
            if router is not None:
                a = b = z.ZenohSettings(mode="client", connect=(ep,), vehicle=f"uav{i}")
            else:
                a, b = z.loopback_pair(vehicle=f"uav{i}")
            sa, sb = z.open_session(a), z.open_session(b)
            sessions += [sa, sb]
            pubs.append(z.CameraPublisher(sa, a))
            subs.append(z.ZenohFrameSource(sb, b))
        time.sleep(1.0)  # routes established
        lat: list[list[float]] = [[] for _ in range(vehicles)]
        period = 1.0 / 20.0
        t_next = time.monotonic()
        t_end = t_next + seconds
        while time.monotonic() < t_end:
            for pub in pubs:
                pub.publish(rgb)
            for i, sub in enumerate(subs):
                f = sub.wait_frame(period / (2 * vehicles))
                if f is not None:
                    lat[i].append((f.meta["t_receive"] - f.t_capture) * 1e3)
            t_next += period
            time.sleep(max(0.0, t_next - time.monotonic()))
        rows = []
        for i, values in enumerate(lat):
            a = np.array(values) if values else np.array([np.nan])
            rows.append({"mode": mode, "vehicle": f"uav{i}", "hz": len(values) / seconds,
                         "p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99))})
        return rows
    finally:
        for sub in subs:
            sub.close()
        for pub in pubs:
            pub.close()
        for s in sessions:
            s.close()
        if router is not None:
            router.close()


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--vehicles", type=int, default=3)
    p.add_argument("--duration", type=float, default=20.0, help="simulated seconds of flight")
    p.add_argument("--speedup", type=float, default=1.0)
    p.add_argument("--rgb", action="store_true", help="segmenter on RGB frames (default: mask)")
    p.add_argument("--modes", default="router,peer")
    p.add_argument("--kill", metavar="VEHICLE",
                   help="SIGKILL this vehicle's runtime mid-flight (and time the fleet view)")
    p.add_argument("--kill-after", type=float, default=5.0,
                   help="seconds after every vehicle flies (default 5)")
    p.add_argument("--screenshot", type=Path, help="the fleet page after the kill (PNG)")
    p.add_argument("--transport", type=float, metavar="SECONDS",
                   help="measure the camera transport alone for SECONDS per mode")
    args = p.parse_args()
    if args.transport:
        print(f"{args.vehicles} cameras, 20 Hz, {args.transport:g} s per mode\n")
        print("| mode | vehicle | frames/s received | one-way latency p50 / p99 ms |")
        print("| --- | --- | --- | --- |")
        for mode in args.modes.split(","):
            for r in transport(mode, args.vehicles, args.transport):
                print(f"| {r['mode']} | {r['vehicle']} | {r['hz']:.1f} | {r['p50']:.2f} / "
                      f"{r['p99']:.2f} |")
        return 0
    rows = []
    for mode in args.modes.split(","):
        with tempfile.TemporaryDirectory(prefix=f"fleet-{mode}-") as tmp:
            print(f"{mode}: {args.vehicles} vehicles, {args.duration:g} s ...", file=sys.stderr,
                  flush=True)
            rows += fly(mode, args, Path(tmp))
    perception = "segmenter on RGB" if args.rgb else "ground-truth mask"
    print(f"\n{args.vehicles} vehicles, {args.duration:g} s simulated at speedup "
          f"{args.speedup:g}, {perception}\n")
    print("| mode | vehicle | loop Hz | deadline misses | tick p99 ms | frames/s arrived / used "
          "| decisions/s | frame-to-decision p50 / p99 ms |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- |")
    for r in rows:
        print(f"| {r['mode']} | {r['vehicle']} | {r['loop_hz']:.1f} | {r['deadline_misses']} | "
              f"{r['tick_ms_p99']:.1f} | {r['arrived_hz']:.1f} / {r['used_hz']:.1f} | "
              f"{r['decisions_hz']:.1f} | "
              f"{r['latency_ms_p50']:.0f} / {r['latency_ms_p99']:.0f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())

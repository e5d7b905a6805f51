"""``cade-sim fleet``: N stand-in vehicles, their cameras and N live runtimes on one machine.

Vehicle ``i`` is named ``uav<i>``: a ``cade-sim vehicle`` (MAVLink on two loopback UDP ports),
a ``cade-sim camera`` following its pose and a ``cade-runtime --zenoh --mavsdk`` flying it, each
its own process. With ``--router ENDPOINT`` every camera and runtime is a Zenoh client of that
router (``cade-fleet router``); without it each pair talks peer to peer on loopback (the
runtime listens, its camera connects), the single-vehicle setup of the closed-loop tests.
Outputs go to ``--out/uav<i>/`` (the runtime's record and summary, logs of every process);
at the end one line per vehicle gives its loop rate, deadline misses and frame-to-decision
latency (:func:`vehicle_result`).

    cade-sim fleet --vehicles 3 --router tcp/127.0.0.1:7447 --duration 20 [--speedup 2]
                   [--gt-mask] [--out cade-out/fleet]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import random
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from cade.sim.sitl.camera import DEFAULT_RATE_HZ, DEFAULT_SEED

RUNTIME = [sys.executable, "-m", "cade.cli.runtime"]
"""The runtime's command line (this interpreter, so one environment for all)."""
SIM = [sys.executable, "-m", "cade.sim.cli"]
STOP_GRACE_S = 15.0
"""Time a process gets to exit after SIGINT before it is killed."""


PORT_RANGE = (20000, 32767)
"""Loopback ports for the fleet's sockets: below Linux's ephemeral range, so a port chosen here
is not handed out meanwhile to another process's unbound socket (a vehicle's ``udpout``)."""


def _free_port(kind: int) -> int:
    rng = random.Random()
    while True:
        port = rng.randint(*PORT_RANGE)
        with socket.socket(socket.AF_INET, kind) as s:
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                continue
            return port


@dataclass(frozen=True)
class FleetOptions:
    """What ``cade-sim fleet`` starts."""

    out: Path
    """Output folder (``uav<i>/`` per vehicle)."""
    vehicles: int = 3
    """Number of vehicles."""
    router: str | None = None
    """Endpoint of the fleet's Zenoh router; None: peer to peer per vehicle."""
    duration_s: float = 20.0
    """Flight time of every runtime (simulated seconds), then hold and exit."""
    speedup: float = 1.0
    """Simulated seconds per wall second (vehicles, cameras and runtimes alike)."""
    difficulty: str = "medium"
    seed: int = DEFAULT_SEED
    """River of every vehicle (each flies its own copy of it)."""
    gt_mask: bool = False
    """Runtimes perceive the simulator's ground-truth mask (no segmenter)."""
    bundle: Path | None = None
    """Model bundle (default: the shipped one)."""

    def __post_init__(self) -> None:
        if self.vehicles < 1:
            raise ValueError(f"--vehicles must be at least 1, got {self.vehicles}")
        if not (self.duration_s > 0 and self.speedup > 0):
            raise ValueError("--duration and --speedup must be positive")


class Fleet:
    """The processes of a fleet; :meth:`start`, then :meth:`wait` or :meth:`kill`, :meth:`close`.

    Every process leads its own process group, so killing a runtime also ends the MAVSDK
    server it started.
    """

    def __init__(self, opts: FleetOptions) -> None:
        self.opts = opts
        self.names = [f"uav{i}" for i in range(opts.vehicles)]
        self.endpoints: dict[str, str] = {}
        """Each runtime's listen endpoint (peer mode only): where a monitor connects."""
        self.commands = {name: self._commands(name) for name in self.names}
        self.procs: dict[str, dict[str, subprocess.Popen]] = {}

    def _zenoh(self, name: str, listen: str | None, connect: str | None) -> list[str]:
        args = ["--vehicle", name, "--no-multicast"]
        if self.opts.router is not None:
            return [*args, "--zenoh-mode", "client", "--connect", self.opts.router]
        return [*args, *(["--listen", listen] if listen else []),
                *(["--connect", connect] if connect else [])]

    def _commands(self, name: str) -> dict[str, list[str]]:
        o = self.opts
        out = o.out / name
        mav, cam = _free_port(socket.SOCK_DGRAM), _free_port(socket.SOCK_DGRAM)
        peer = None if o.router else f"tcp/127.0.0.1:{_free_port(socket.SOCK_STREAM)}"
        if peer is not None:
            self.endpoints[name] = peer
        river = ["--difficulty", o.difficulty, "--seed", str(o.seed)]
        return {
            "vehicle": [*SIM, "vehicle", "--connect", f"udpout:127.0.0.1:{mav}",
                        "--connect", f"udpout:127.0.0.1:{cam}", "--speedup", str(o.speedup),
                        "--log", str(out / "vehicle.jsonl"), *river],
            "camera": [*SIM, "camera", "--mavlink", f"udpin:127.0.0.1:{cam}", *river,
                       "--rate", str(DEFAULT_RATE_HZ * o.speedup),
                       *self._zenoh(name, "tcp/127.0.0.1:0", peer)],
            "runtime": [*RUNTIME, "--zenoh", "--mavsdk", f"udpin://127.0.0.1:{mav}",
                        "--out", str(out), "--duration", str(o.duration_s),
                        "--time-scale", str(o.speedup),
                        *(["--gt-mask"] if o.gt_mask else []),
                        *(["--bundle", str(o.bundle)] if o.bundle else []),
                        *self._zenoh(name, peer, None)],
        }

    def start(self) -> Fleet:
        for name in self.names:
            (self.opts.out / name).mkdir(parents=True, exist_ok=True)
            self.procs[name] = {}
            for what, cmd in self.commands[name].items():
                log = (self.opts.out / name / f"{what}.log").open("w")
                self.procs[name][what] = subprocess.Popen(
                    cmd, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
                log.close()
        return self

    def kill(self, name: str, what: str = "runtime") -> None:
        """SIGKILL one process (and its children): a crash, not a clean stop."""
        proc = self.procs[name][what]
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)

    def runtimes_done(self) -> bool:
        return all(p["runtime"].poll() is not None for p in self.procs.values())

    def check_running(self) -> None:
        """RuntimeError (with the log's tail) when a vehicle or camera exited."""
        for name, procs in self.procs.items():
            for what in ("vehicle", "camera"):
                if procs[what].poll() is not None:
                    log = (self.opts.out / name / f"{what}.log").read_text()[-1500:]
                    raise RuntimeError(f"{name} {what} exited ({procs[what].returncode}): {log}")

    def wait(self, timeout_s: float) -> dict[str, int | None]:
        """Wait for every runtime to end (its flight time); their exit codes by vehicle."""
        deadline = time.monotonic() + timeout_s
        while not self.runtimes_done() and time.monotonic() < deadline:
            self.check_running()
            time.sleep(0.1)
        return {n: p["runtime"].poll() for n, p in self.procs.items()}

    def close(self) -> None:
        """SIGINT to everything still running (runtimes first: they hold, then exit), then
        SIGKILL after :data:`STOP_GRACE_S`."""
        order = ("runtime", "camera", "vehicle")
        for what in order:
            for procs in self.procs.values():
                if procs[what].poll() is None:
                    os.killpg(procs[what].pid, signal.SIGINT)
            for procs in self.procs.values():
                try:
                    procs[what].wait(timeout=STOP_GRACE_S)
                except subprocess.TimeoutExpired:
                    os.killpg(procs[what].pid, signal.SIGKILL)
                    procs[what].wait(timeout=5)


def vehicle_result(folder: Path, duration_s: float) -> dict[str, Any]:
    """A runtime's figures from its folder: loop rate (ticks per simulated second of
    ``duration_s``), deadline misses, tick work p99, decisions per simulated second and the
    frame-to-decision latency (camera capture to decision, wall ms, p50/p99)."""
    summary = json.loads((folder / "summary.json").read_text())
    stats = summary["stats"]
    lat = []
    decisions = 0
    with (folder / "decisions.jsonl").open() as f:
        for line in f:
            rec = json.loads(line)
            if "event" in rec or rec.get("t_capture") is None:
                continue
            decisions += 1
            lat.append((rec["t_wall"] - rec["t_capture"]) * 1e3)
    arr = np.array(lat) if lat else np.array([np.nan])
    return {
        "ticks": stats["ticks"], "loop_hz": stats["ticks"] / duration_s,
        "deadline_misses": stats["deadline_misses"], "tick_ms_p99": stats["tick_ms"]["p99"],
        "decisions_hz": decisions / duration_s,
        "latency_ms_p50": float(np.percentile(arr, 50)),
        "latency_ms_p99": float(np.percentile(arr, 99)),
        "stop_reason": summary["stop_reason"], "watchdog": summary["watchdog"]["state"],
    }


def add_parser(sub: argparse._SubParsersAction) -> None:
    """Register ``cade-sim fleet``."""
    from cade.sim.args import positive
    from cade.sim.river.world import DIFFICULTIES

    p = sub.add_parser("fleet", help="N stand-in vehicles, cameras and live runtimes "
                       "(through a Zenoh router, or peer to peer)", description=__doc__)
    p.add_argument("--vehicles", type=positive(int), default=3, help="vehicles (default 3)")
    p.add_argument("--router", metavar="ENDPOINT",
                   help="the fleet's Zenoh router (cade-fleet router), e.g. tcp/127.0.0.1:7447; "
                        "default: peer to peer per vehicle")
    p.add_argument("--duration", type=positive(float), default=20.0,
                   help="flight time in simulated seconds (default 20)")
    p.add_argument("--speedup", type=positive(float), default=1.0,
                   help="simulated seconds per wall second (default 1)")
    p.add_argument("--difficulty", choices=list(DIFFICULTIES), default="medium")
    p.add_argument("--seed", type=int, default=DEFAULT_SEED, help="river seed of every vehicle")
    p.add_argument("--gt-mask", action="store_true",
                   help="runtimes perceive the ground-truth mask (no segmenter)")
    p.add_argument("--bundle", type=Path, help="model bundle (default: the shipped one)")
    p.add_argument("--out", type=Path, default=Path("cade-out/fleet"), help="output folder")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    opts = FleetOptions(out=args.out, vehicles=args.vehicles, router=args.router,
                        duration_s=args.duration, speedup=args.speedup,
                        difficulty=args.difficulty, seed=args.seed, gt_mask=args.gt_mask,
                        bundle=args.bundle)
    fleet = Fleet(opts)
    print(f"cade-sim fleet: {opts.vehicles} vehicles "
          f"({'router ' + opts.router if opts.router else 'peer to peer'}), "
          f"{opts.duration_s:g} s at speedup {opts.speedup:g}; outputs in {opts.out}",
          file=sys.stderr, flush=True)
    fleet.start()
    try:
        codes = fleet.wait(timeout_s=120.0 + 2 * opts.duration_s / opts.speedup)
    finally:
        fleet.close()
    bad = 0
    for name, code in codes.items():
        try:
            r = vehicle_result(opts.out / name, opts.duration_s)
        except (OSError, KeyError, ValueError) as e:
            print(f"{name}: no result (runtime exit {code}): {e}")
            bad += 1
            continue
        bad += int(code != 0)
        print(f"{name}: {r['loop_hz']:.1f} Hz loop, {r['deadline_misses']} deadline misses, "
              f"tick p99 {r['tick_ms_p99']:.1f} ms, {r['decisions_hz']:.1f} decisions/s, "
              f"frame-to-decision p50 {r['latency_ms_p50']:.0f} ms p99 "
              f"{r['latency_ms_p99']:.0f} ms, stopped: {r['stop_reason']} (exit {code})")
    return 1 if bad else 0

"""The closed-loop rig on loopback: stand-in vehicle (MAVLink) + sim camera (Zenoh) + the live
runtime (a test helper, not a test module).

The vehicle, the camera and the runtime talk only over loopback sockets (MAVLink UDP, Zenoh
TCP with scouting off), as they would on a companion computer with PX4 SITL. The closed-loop
test (``tests/test_closed_loop.py``), the live fault tests (``tests/runtime/test_live.py``)
and ``benchmarks/bench_soak.py`` fly it.
"""

from __future__ import annotations

import asyncio
import dataclasses
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

from cade.runtime.bundle import default_bundle_path, load_bundle
from cade.runtime.live import LiveConfig, LiveRunner
from cade.runtime.loop import DecisionLoop
from cade.runtime.mcap_record import McapRecorder
from cade.runtime.models import Policy, Segmenter, shield_models
from cade.runtime.perception import Perception
from cade.runtime.record import DecisionRecorder, RecordSink, RecordTee
from cade.runtime.state import RuntimeState
from cade.runtime.supervisor import SupervisorConfig
from cade.runtime.vehicle import LinkConfig, VehicleLink
from cade.server.app import start_server
from cade.shield.shield import Shield

CLOSED_LOOP_SEED = 2021
"""The medium river of the shipped sample video."""
SIM = Path(sys.executable).parent / "cade-sim"
"""The installed ``cade-sim`` of this environment."""


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@dataclass
class RigOptions:
    bundle: Path
    difficulty: str = "medium"
    seed: int = CLOSED_LOOP_SEED
    speedup: float = 1.0
    gt_mask: bool = False
    deny_offboard: bool = False
    shield: bool = True
    live: LiveConfig | None = None
    watchdog: SupervisorConfig | None = None
    link: LinkConfig | None = None
    http: bool = False
    control_token: str | None = None
    """Serve ``/control/*`` with this bearer token (needs ``http``)."""
    record_mcap: bool = False
    """Also record to ``record.mcap`` in the output folder (the ``--record`` sink)."""
    autopilot: tuple[str, str] | None = None
    """Fly an autopilot that is already running instead of ``cade-sim vehicle``: (the
    runtime's MAVSDK URL, the camera's pymavlink URL), e.g. PX4 SITL's two links."""
    camera_rate: float | None = None
    """Camera frames per wall second (default 20 x speedup)."""
    frame_key_file: Path | None = None
    """Frame authentication: the camera signs with this key, the runtime requires it."""


class Rig:
    """``cade-sim vehicle`` and ``cade-sim camera`` processes and the live runtime (a thread of
    this process, so tests can look inside), all on loopback."""

    def __init__(self, out: Path, opts: RigOptions) -> None:
        from cade.runtime.zenoh_io import (
            DecisionPublisher,
            ZenohFrameSource,
            loopback_pair,
            open_session,
        )

        self.out, self.opts = out, opts
        rt_settings, _ = loopback_pair()
        if opts.frame_key_file is not None:
            rt_settings = rt_settings.with_overrides(frame_key_file=str(opts.frame_key_file))
        river = ["--difficulty", opts.difficulty, "--seed", str(opts.seed)]
        if opts.autopilot is None:
            mav_port, cam_port = free_udp_port(), free_udp_port()
            mavsdk_url, camera_url = f"udpin://127.0.0.1:{mav_port}", f"udpin:127.0.0.1:{cam_port}"
            self.vehicle_cmd: list[str] | None = [
                str(SIM), "vehicle", "--connect", f"udpout:127.0.0.1:{mav_port}",
                "--connect", f"udpout:127.0.0.1:{cam_port}", "--speedup", str(opts.speedup),
                "--log", str(out / "vehicle.jsonl"), *river,
                *(["--deny-offboard"] if opts.deny_offboard else [])]
        else:
            (mavsdk_url, camera_url), self.vehicle_cmd = opts.autopilot, None
        self.camera_cmd = [
            str(SIM), "camera", "--mavlink", camera_url, *river,
            "--rate", str(opts.camera_rate or 20.0 * opts.speedup), "--listen",
            "tcp/127.0.0.1:0", "--connect", rt_settings.listen[0], "--no-multicast"]
        if opts.frame_key_file is not None:
            self.camera_cmd += ["--frame-key-file", str(opts.frame_key_file)]
        self.procs: dict[str, subprocess.Popen] = {}
        self.rt_session = open_session(rt_settings)
        bundle = load_bundle(opts.bundle)
        seg = None if opts.gt_mask else Segmenter(bundle)
        shield = Shield.from_params(shield_models(bundle), bundle.manifest.shield,
                                    steps=bundle.manifest.action.step_sizes) \
            if opts.shield else None
        loop = DecisionLoop(Perception(seg), Policy(bundle), shield,
                            bundle.manifest.action.step_sizes, carry_gru=True)
        self.settings = rt_settings
        self.source = ZenohFrameSource(self.rt_session, rt_settings,
                                       "mask" if opts.gt_mask else "camera")
        self.publisher = DecisionPublisher(self.rt_session, rt_settings)
        self.state = RuntimeState()
        self.state.set_bundle(bundle.info())
        self.server = start_server(self.state, "127.0.0.1", 0,
                                   control_token=opts.control_token) if opts.http else None
        sinks: list[RecordSink] = [DecisionRecorder(out / "decisions.jsonl")]
        if opts.record_mcap:
            sinks.append(McapRecorder(out / "record.mcap"))
        self.recorder = RecordTee(sinks)
        self.link = VehicleLink(mavsdk_url, opts.link)
        live = opts.live or LiveConfig()
        live = dataclasses.replace(live, time_scale=opts.speedup)
        self.runner = LiveRunner(loop, self.source, self.link, self.state, self.recorder,
                                 live, opts.watchdog, self.publisher)
        self.error: BaseException | None = None
        self._thread: threading.Thread | None = None

    def _runtime(self) -> None:
        async def main() -> None:
            try:
                await self.runner.run()
            finally:
                await self.link.close()

        try:
            asyncio.run(main())
        except BaseException as e:  # re-raised by wait_until() / close()
            self.error = e

    def start(self) -> Rig:
        for name, cmd in (("vehicle", self.vehicle_cmd), ("camera", self.camera_cmd)):
            if cmd is None:
                continue
            log = (self.out / f"{name}.log").open("w")
            self.procs[name] = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT)
        self._thread = threading.Thread(target=self._runtime, name="runtime", daemon=True)
        self._thread.start()
        return self

    def pause(self, name: str) -> None:
        """Freeze a process (SIGSTOP): the camera feed stops, or the vehicle link is lost."""
        self.procs[name].send_signal(signal.SIGSTOP)

    def resume(self, name: str) -> None:
        self.procs[name].send_signal(signal.SIGCONT)

    def set_link(self, up: bool) -> None:
        """Drop (False) or restore (True) the vehicle's radio link; the vehicle flies on."""
        self.procs["vehicle"].send_signal(signal.SIGUSR2 if up else signal.SIGUSR1)

    def wait_until(self, pred: Any, timeout: float, what: str) -> None:
        deadline = time.monotonic() + timeout
        while not pred():
            if self.error is not None:
                raise self.error
            for name, proc in self.procs.items():
                log = (self.out / f"{name}.log").read_text()
                assert proc.poll() is None, f"{name} exited: {log[-2000:]}"
            assert time.monotonic() < deadline, f"timed out waiting for {what}"
            time.sleep(0.01)

    def wait_flying(self, timeout: float = 60.0) -> None:
        self.wait_until(lambda: self.runner.flying, timeout, "the take-off")

    def runtime_done(self) -> bool:
        return self._thread is not None and not self._thread.is_alive()

    def close(self) -> None:
        try:
            self.runner.request_stop_threadsafe("test finished")
            for proc in self.procs.values():
                proc.send_signal(signal.SIGCONT)
            if self._thread is not None:
                self._thread.join(timeout=30)
        finally:  # the vehicle and camera processes never outlive the test, whatever failed
            self._stop_processes()
        self.recorder.close()
        self.source.close()
        self.publisher.close()
        if self.server is not None:
            self.server.stop()
        self.rt_session.close()
        if self.error is not None:
            raise self.error

    def _stop_processes(self) -> None:
        for proc in self.procs.values():
            if proc.poll() is None:
                proc.send_signal(signal.SIGCONT)
                proc.send_signal(signal.SIGINT)
        for proc in self.procs.values():
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout=5)

    def records(self) -> list[dict[str, Any]]:
        from cade.runtime.record import read_records

        return read_records(self.out / "decisions.jsonl")


def shipped_bundle() -> Path:
    path = default_bundle_path()
    if not (path / "manifest.json").exists():
        pytest.fail(f"no shipped bundle at {path}: the closed-loop test flies the default bundle")
    return path

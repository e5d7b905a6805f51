"""PX4 SITL (SIH quadrotor) for the tests: found, started per test in its own folder, stopped.

The launcher is ``$PX4_SIH`` (a script like PX4's ``run-sih.sh``: ``-i INSTANCE -w WORKDIR``,
daemon mode, offboard link to udp 14540+N, GCS link from local port 18570+N) or else
``../shared/px4-sitl/run-sih.sh`` next to the repository. Tests skip with that reason when
neither exists.
"""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
SHARED_LAUNCHER = ROOT.parent / "shared" / "px4-sitl" / "run-sih.sh"
READY_TEXT = "Ready for takeoff"
START_TIMEOUT_S = 30.0
SPEED_FACTOR = float(os.environ.get("CADE_PX4_SPEED", "2"))
"""PX4_SIM_SPEED_FACTOR of the test flights (SIH runs the physics this much faster than wall
time; measured here: 0.99x at 1, 3.8x at 4 on a loaded 2-core machine)."""
CAMERA_HZ = 20.0
"""Camera frames per simulated second (the runtime's loop rate)."""


def camera_rate(speed: float) -> str:
    """``cade-sim camera --rate`` (frames per wall second) for a flight at ``speed``: the camera
    must keep its rate in simulated time (at 20 frames per wall second and speed 2 the policy
    saw the river at 10 Hz and flew a different, worse flight: 39 of 60 segments and a bridge
    collision on medium 2021, against 49 and none at 40 frames per wall second)."""
    return f"{CAMERA_HZ * speed:g}"


def launcher() -> Path:
    """The PX4 SIH launcher, or a pytest skip that says where it was looked for."""
    env = os.environ.get("PX4_SIH")
    if env:
        p = Path(env)
        if not p.is_file():
            pytest.skip(f"PX4_SIH={env} is not a file")
        return p
    if SHARED_LAUNCHER.is_file():
        return SHARED_LAUNCHER
    pytest.skip(f"no PX4 SITL: set PX4_SIH to a run-sih.sh launcher (none at {SHARED_LAUNCHER})")


def usable_launcher(tmp: Path) -> Path:
    """``launcher()``, or a copy of its folder in ``tmp`` whose ``bin/px4-*`` command aliases
    are symbolic links again (a copy that lost its links has them as text files holding
    ``px4``, and PX4's start script cannot run them)."""
    src = launcher()
    home = src.parent
    aliases = sorted((home / "bin").glob("px4-*"))
    broken = [a for a in aliases if not a.is_symlink() and not os.access(a, os.X_OK)
              and a.stat().st_size < 16 and a.read_text().strip() == "px4"]
    if not broken:
        return src
    mirror = tmp / "px4-sitl"
    if not (mirror / src.name).exists():
        (mirror / "bin").mkdir(parents=True)
        (mirror / "bin" / "px4").symlink_to(home / "bin" / "px4")
        for a in aliases:
            if a in broken:
                (mirror / "bin" / a.name).symlink_to("px4")
            else:
                shutil.copy2(a, mirror / "bin" / a.name)
        for entry in home.iterdir():
            if entry.name not in ("bin", src.name):
                (mirror / entry.name).symlink_to(entry)
        shutil.copy2(src, mirror / src.name)
    return mirror / src.name


def _udp_free(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def free_instance(first: int = 3, last: int = 9) -> int:
    """A PX4 instance number whose ports are free (others may fly PX4 on this machine)."""
    for n in range(first, last + 1):
        if all(_udp_free(p) for p in (14540 + n, 14580 + n, 18570 + n)):
            return n
    raise RuntimeError(f"no free PX4 instance in {first}..{last}")


@dataclass
class Px4:
    """One running PX4 SIH."""

    proc: subprocess.Popen
    instance: int
    workdir: Path
    speed: float

    @property
    def mavsdk_url(self) -> str:
        """The runtime's end of PX4's offboard link."""
        return f"udpin://127.0.0.1:{14540 + self.instance}"

    @property
    def gcs_url(self) -> str:
        """The camera's end of the GCS link: it sends to PX4's port, PX4 answers there."""
        return f"udpout:127.0.0.1:{18570 + self.instance}"

    @property
    def log(self) -> str:
        return (self.workdir / "px4.log").read_text(errors="replace")

    def alive(self) -> bool:
        return self.proc.poll() is None

    def kill(self) -> None:
        """Kill it mid-flight (SIGKILL: no goodbye on the link)."""
        self.proc.send_signal(signal.SIGKILL)
        self.proc.wait(timeout=10)

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=5)


def start_px4(tmp: Path, speed: float = SPEED_FACTOR) -> Px4:
    """Start PX4 SIH in ``tmp/px4`` and wait for "Ready for takeoff"."""
    tmp = tmp.resolve()  # PX4 does not create a relative working folder
    exe = usable_launcher(tmp)
    work = tmp / "px4"
    work.mkdir(parents=True, exist_ok=True)
    n = free_instance()
    env = dict(os.environ, PX4_SIM_SPEED_FACTOR=f"{speed:g}")
    log = (work / "px4.log").open("w")
    proc = subprocess.Popen([str(exe), "-i", str(n), "-w", str(work)], stdout=log,
                            stderr=subprocess.STDOUT, env=env, start_new_session=True)
    px4 = Px4(proc, n, work, speed)
    deadline = time.monotonic() + START_TIMEOUT_S
    while READY_TEXT not in px4.log:
        if proc.poll() is not None or time.monotonic() > deadline:
            px4.stop()
            raise RuntimeError(f"PX4 SIH did not get ready (exit {proc.poll()}): "
                               f"{px4.log[-1500:]}")
        time.sleep(0.1)
    return px4


PX4_MAIN = {1: "MANUAL", 2: "ALTCTL", 3: "POSCTL", 4: "AUTO", 5: "ACRO", 6: "OFFBOARD",
            7: "STABILIZED"}
PX4_AUTO_SUB = {1: "READY", 2: "TAKEOFF", 3: "LOITER", 4: "MISSION", 5: "RTL", 6: "LAND"}


def px4_mode(custom_mode: int) -> str:
    """PX4's mode name from a HEARTBEAT's custom mode (``main << 16 | sub << 24``)."""
    main, sub = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
    name = PX4_MAIN.get(main, f"MAIN{main}")
    return f"{name}.{PX4_AUTO_SUB.get(sub, sub)}" if main == 4 else name


class ModeWatcher:
    """PX4's own flight mode and arming, from its HEARTBEATs on a third MAVLink link (PX4's
    onboard instance at local port 14280+N, which sends to 14030+N): independent of the
    runtime's MAVSDK link and the camera's GCS link."""

    def __init__(self, px4: Px4) -> None:
        import threading

        os.environ.setdefault("MAVLINK20", "1")
        from pymavlink import mavutil

        self.conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{14030 + px4.instance}")
        self.history: list[tuple[float, str, bool]] = []
        """(monotonic time, mode, armed) at every change."""
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="px4-modes", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            msg = self.conn.recv_match(type="HEARTBEAT", blocking=True, timeout=0.2)
            if msg is None or msg.autopilot != 12:  # MAV_AUTOPILOT_PX4
                continue
            state = (px4_mode(msg.custom_mode), bool(msg.base_mode & 128))
            if not self.history or self.history[-1][1:] != state:
                self.history.append((time.monotonic(), *state))

    @property
    def mode(self) -> str | None:
        return self.history[-1][1] if self.history else None

    @property
    def armed(self) -> bool:
        return bool(self.history) and self.history[-1][2]

    def modes_since(self, t: float) -> list[str]:
        before = [m for tt, m, _ in self.history if tt <= t][-1:]
        return before + [m for tt, m, _ in self.history if tt > t]

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2)
        self.conn.close()

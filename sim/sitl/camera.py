"""``cade-sim camera``: the RiverFollow camera, following a vehicle's pose, on Zenoh.

Every tick (20 Hz by default) the newest vehicle pose is rendered by the river camera
(:class:`cade.sim.river.camera.Camera`) and published with
:class:`cade.runtime.zenoh_io.CameraPublisher`:
the RGB frame on ``cade/<vehicle>/camera/<name>/jpeg`` (or ``/raw``) and the ground-truth
128x128 water mask (:meth:`Camera.render_mask`, the env's observation mask) on
``cade/<vehicle>/camera/<name>/mask``, both with the same sequence number and capture time.

Pose input:

* MAVLink telemetry through pymavlink (``--mavlink udpin:127.0.0.1:14550``, pymavlink's URL
  syntax): ``LOCAL_POSITION_NED`` gives north = x, east = y, altitude = -z, and ``ATTITUDE``
  gives the yaw (rad -> degrees, 0 = north, clockwise). The river frame's origin is the
  vehicle's home: the local NED origin is the river's start (every river starts at (0, 0)), and
  the ground is flat, so -down is the altitude above ground. The reader sends a 1 Hz heartbeat
  as the vehicle's camera and asks for both messages at the camera rate.
* ``--pose N,E,ALT,YAW``: a fixed pose (no vehicle), e.g. to look at a river spot.
* In process: :class:`SimCamera` ``.publish_pose(pose)`` (the closed-loop test drives it).

Rendering costs grow with the image: 128x128 (the default, what the runtime resizes every
frame to) renders in ~13 ms here, 640x480 in ~200 ms, which cannot hold 20 Hz; the loop then
publishes as fast as it renders and counts late ticks.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import signal
import sys
import threading
import time
from typing import TYPE_CHECKING

import numpy as np

from cade.contract import MASK_SIZE, Pose, wrap_deg

if TYPE_CHECKING:
    from cade.runtime.zenoh_io import CameraPublisher
    from cade.sim.river.camera import Camera
    from cade.sim.river.world import RiverWorld

DEFAULT_RATE_HZ = 20.0
"""Frames per second published (the runtime's loop rate)."""
DEFAULT_SIZE = (128, 128)
"""Default RGB frame size (width, height)."""
DEFAULT_SEED = 2021
"""Default river seed (the committed sample river, medium)."""
MAVLINK_SYSTEM_ID = 1
"""Our MAVLink system id: the vehicle's (we are its camera)."""
MAVLINK_COMPONENT_ID = 100
"""Our MAVLink component id: MAV_COMP_ID_CAMERA."""
HEARTBEAT_PERIOD_S = 1.0
"""Period of our MAVLink heartbeat."""
INTERVAL_REQUEST_PERIOD_S = 2.0
"""SET_MESSAGE_INTERVAL requests go out when the vehicle is first heard, then this often
while no pose arrives."""
_MSG_LOCAL_POSITION_NED = 32
_MSG_ATTITUDE = 30


def pose_from_ned(north: float, east: float, down: float, yaw_rad: float) -> Pose:
    """River-frame pose of a local NED position and yaw (origin = home = river start)."""
    return Pose(float(north), float(east), -float(down), wrap_deg(math.degrees(yaw_rad)))


class SimCamera:
    """Renders the river camera at a pose and publishes the frame and its mask."""

    def __init__(self, world: RiverWorld, publisher: CameraPublisher,
                 camera: Camera | None = None, size: tuple[int, int] = DEFAULT_SIZE,
                 rng: np.random.Generator | None = None) -> None:
        """``camera`` defaults to the env's (pitch 20°); ``rng`` adds sensor noise."""
        from cade.sim.river.camera import Camera as RiverCamera

        self.world = world
        self.publisher = publisher
        self.camera = camera if camera is not None else RiverCamera()
        self.width, self.height = size
        self.rng = rng
        self.published = 0

    def render(self, pose: Pose) -> tuple[np.ndarray, np.ndarray]:
        """RGB ``(height, width, 3)`` uint8 and the 128x128 bool water mask at ``pose``."""
        rgb = self.camera.render_rgb(self.world, pose, self.width, self.height, self.rng)
        mask = self.camera.render_mask(self.world, pose, MASK_SIZE)
        return rgb, mask

    def publish_pose(self, pose: Pose, t_capture: float | None = None) -> int:
        """Render at ``pose`` and publish frame + mask; returns the sequence number."""
        t = time.time() if t_capture is None else t_capture
        rgb, mask = self.render(pose)
        seq = self.publisher.publish(rgb, t_capture=t, mask=mask)
        self.published += 1
        return seq


class MavlinkPoseReader:
    """The newest vehicle pose from MAVLink telemetry (pymavlink, non-blocking polls)."""

    def __init__(self, url: str, rate_hz: float = DEFAULT_RATE_HZ) -> None:
        from pymavlink import mavutil

        self._mavutil = mavutil
        try:
            self.conn = mavutil.mavlink_connection(url, source_system=MAVLINK_SYSTEM_ID,
                                                   source_component=MAVLINK_COMPONENT_ID)
        except Exception as e:  # pymavlink raises assorted errors for bad URLs
            raise ValueError(f"cannot open MAVLink connection {url!r}: {e}") from None
        self.url = url
        self.interval_us = int(1e6 / rate_hz)
        self._ned: tuple[float, float, float] | None = None
        self._yaw: float | None = None
        self._target: tuple[int, int] | None = None
        self._last_heartbeat = -math.inf
        self._last_request = -math.inf
        self.messages = 0

    def _send_heartbeat(self, now: float) -> None:
        m = self._mavutil.mavlink
        if now - self._last_heartbeat < HEARTBEAT_PERIOD_S:
            return
        self._last_heartbeat = now
        with contextlib.suppress(OSError):  # a send failure must not stop the camera
            self.conn.mav.heartbeat_send(m.MAV_TYPE_CAMERA, m.MAV_AUTOPILOT_INVALID, 0, 0,
                                         m.MAV_STATE_ACTIVE)

    def _request_intervals(self, now: float) -> None:
        # once when the vehicle is first heard, again every few seconds while no pose arrives
        if self._target is None or (self._last_request > -math.inf and self.pose_known):
            return
        if now - self._last_request < INTERVAL_REQUEST_PERIOD_S:
            return
        self._last_request = now
        sysid, compid = self._target
        m = self._mavutil.mavlink
        for msg_id in (_MSG_LOCAL_POSITION_NED, _MSG_ATTITUDE):
            self.conn.mav.command_long_send(sysid, compid, m.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                            msg_id, self.interval_us, 0, 0, 0, 0, 0)

    @property
    def pose_known(self) -> bool:
        return self._ned is not None and self._yaw is not None

    def poll(self) -> Pose | None:
        """Read every waiting message; the newest pose, or None before position and yaw."""
        while True:
            msg = self.conn.recv_match(
                type=["LOCAL_POSITION_NED", "ATTITUDE", "HEARTBEAT"], blocking=False)
            if msg is None:
                break
            self.messages += 1
            kind = msg.get_type()
            if kind == "LOCAL_POSITION_NED":
                self._ned = (msg.x, msg.y, msg.z)
            elif kind == "ATTITUDE":
                self._yaw = msg.yaw
            elif kind == "HEARTBEAT" and msg.type != self._mavutil.mavlink.MAV_TYPE_GCS \
                    and self._target is None:
                self._target = (msg.get_srcSystem(), msg.get_srcComponent())
        now = time.monotonic()
        self._send_heartbeat(now)
        self._request_intervals(now)
        if self._ned is None or self._yaw is None:
            return None
        return pose_from_ned(*self._ned, self._yaw)

    def close(self) -> None:
        self.conn.close()


def parse_pose(text: str) -> Pose:
    """``"N,E,ALT,YAW"`` (metres, metres, metres above ground, degrees) -> Pose."""
    try:
        north, east, alt, yaw = (float(p) for p in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"pose must look like NORTH,EAST,ALTITUDE,YAW (4 numbers), got {text!r}") from None
    if not all(math.isfinite(v) for v in (north, east, alt, yaw)):
        raise argparse.ArgumentTypeError(f"pose values must be finite, got {text!r}")
    return Pose(north, east, alt, wrap_deg(yaw))


def add_parser(sub: argparse._SubParsersAction) -> None:
    """Register ``cade-sim camera``."""
    from cade.runtime.zenoh_io import add_zenoh_arguments
    from cade.sim.args import parse_size, positive
    from cade.sim.river.world import DIFFICULTIES

    p = sub.add_parser(
        "camera",
        help="publish the river camera at the vehicle's pose on Zenoh (20 Hz)",
        description="Follow the vehicle's pose (MAVLink telemetry, or a fixed --pose) and "
        "publish the RiverFollow camera view there: the RGB frame on "
        "cade/<vehicle>/camera/<name>/jpeg and the ground-truth water mask on .../mask. "
        "The vehicle's home (local NED origin) is the river's start.",
    )
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--mavlink", metavar="URL",
                     help="pymavlink connection for telemetry, e.g. udpin:127.0.0.1:14550")
    src.add_argument("--pose", type=parse_pose, metavar="N,E,ALT,YAW",
                     help="publish at this fixed pose instead (north, east, altitude m, yaw °)")
    p.add_argument("--difficulty", choices=list(DIFFICULTIES), default="medium")
    p.add_argument("--seed", type=int, default=DEFAULT_SEED,
                   help=f"river seed (default {DEFAULT_SEED})")
    p.add_argument("--rate", type=positive(float), default=DEFAULT_RATE_HZ,
                   help=f"frames per second (default {DEFAULT_RATE_HZ:g})")
    p.add_argument("--size", type=parse_size, default=DEFAULT_SIZE,
                   help="RGB frame WxH (default 128x128; 640x480 renders at ~5 frames/s)")
    p.add_argument("--pitch", type=float, default=None, help="camera pitch in degrees (default 20)")
    p.add_argument("--clean", action="store_true", help="no sensor noise")
    p.add_argument("--frames", type=positive(int), default=None,
                   help="stop after this many frames (default: run until interrupted)")
    p.add_argument("--duration", type=positive(float), default=None,
                   help="stop after this many seconds")
    add_zenoh_arguments(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """``cade-sim camera``: returns the exit status (ValueError for a one-line error)."""
    from cade.progress import progress
    from cade.runtime.zenoh_io import CameraPublisher, open_session, settings_from_args
    from cade.sim.river.camera import Camera
    from cade.sim.river.world import RiverWorld

    if args.seed < 0:
        raise ValueError(f"--seed must be a non-negative integer, got {args.seed}")
    settings = settings_from_args(args)
    world = RiverWorld.generate(args.seed, args.difficulty)
    camera = Camera() if args.pitch is None else Camera(pitch_deg=args.pitch)
    rng = None if args.clean else np.random.default_rng(args.seed)
    reader = MavlinkPoseReader(args.mavlink, args.rate) if args.mavlink else None
    period = 1.0 / args.rate
    late = 0
    t_start = time.monotonic()
    stop = threading.Event()  # SIGTERM: finish the frame, print the summary, exit 0
    previous = signal.signal(signal.SIGTERM, lambda *_: stop.set())
    try:
        with open_session(settings) as session:
            publisher = CameraPublisher(session, settings)
            sim = SimCamera(world, publisher, camera, args.size, rng)
            signed = ", signed (frame key)" if publisher.signed else ""
            print(f"publishing {args.size[0]}x{args.size[1]} frames at {args.rate:g} Hz on "
                  f"{publisher.key} and {publisher.mask_key}{signed}", file=sys.stderr)
            if reader is not None:
                print(f"following the pose from MAVLink {args.mavlink} (LOCAL_POSITION_NED, "
                      f"ATTITUDE); no frames until both arrive", file=sys.stderr)
            bar = progress(desc="camera", unit="frame", file=sys.stderr, total=args.frames)
            next_tick = time.monotonic()
            try:
                while (args.frames is None or sim.published < args.frames) and \
                        not stop.is_set():
                    now = time.monotonic()
                    if args.duration is not None and now - t_start >= args.duration:
                        break
                    pose = args.pose if reader is None else reader.poll()
                    if pose is not None:
                        sim.publish_pose(pose)
                        bar.update()
                    next_tick += period
                    wait = next_tick - time.monotonic()
                    if wait > 0:
                        stop.wait(wait)
                    elif -wait > period:  # a whole tick behind: count it, do not catch up
                        late += 1
                        next_tick = time.monotonic()
            finally:
                bar.close()
                publisher.close()
    finally:
        signal.signal(signal.SIGTERM, previous)
        if reader is not None:
            reader.close()
    waited = "" if reader is None or reader.pose_known else "; no pose received"
    print(f"published {sim.published} frames on {publisher.key}, {late} late ticks{waited}")
    return 0

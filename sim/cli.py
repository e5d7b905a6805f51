"""``cade-sim``: the simulated world's command line (one argparse sub-command per tool).

Sub-commands:

* ``video``: the scripted follower flies a RiverFollow river; writes the camera's RGB
  video (mp4, codec ``mp4v``), optionally the matching water-mask video and a map.
* ``scene-video``: a drone flight along a realistic river scene (``cade.sim.river.scene``),
  the sample video's source; optionally the exact water-mask video.

Add a sub-command by writing ``add_<name>_parser(subparsers)`` that registers its
arguments and ``set_defaults(func=...)``, and listing it in :data:`SUBCOMMANDS`. A
``func`` returns the exit status; it raises :class:`CliError` (or ``ValueError`` /
``OSError``) for a one-line error message.
"""

from __future__ import annotations

import argparse
import signal
import sys
from collections.abc import Callable, Sequence
from pathlib import Path

import cv2
import numpy as np

from cade.exit_codes import ExitCode
from cade.progress import progress
from cade.sim import fleet as sim_fleet
from cade.sim.args import parse_size, positive
from cade.sim.sitl import camera as sitl_camera
from cade.sim.sitl import publish as sitl_publish
from cade.sim.sitl import score as sitl_score
from cade.sim.sitl import vehicle as sitl_vehicle

PROG = "cade-sim"
VIDEO_FOURCC = "mp4v"
"""Codec of the written videos (H.264 writing is not available in opencv-python)."""
SAMPLE_SEED = 2007
"""Default river of ``video``: a medium river with two bridges (one flown over, one under)
and several turns in its first 200 m (the committed sample video came from it before the
realistic ``scene-video`` replaced it)."""
DEFAULT_BITRATE_KBPS = 1500
"""Target bit rate of the written videos (a 15 s 720x480 flight is then about 3 MB)."""
"""Smallest accepted video width or height in pixels."""


class CliError(Exception):
    """An error reported as one line on stderr, exit status 1."""


def _open_writer(
    path: Path, fps: float, size: tuple[int, int], bitrate_kbps: int
) -> cv2.VideoWriter:
    if path.suffix.lower() != ".mp4":
        raise CliError(f"video output must end in .mp4, got {str(path)!r}")
    if not path.parent.is_dir():
        raise CliError(f"cannot write {str(path)!r}: folder {str(path.parent)!r} does not exist")
    fourcc = cv2.VideoWriter.fourcc(*VIDEO_FOURCC)
    params = [cv2.VIDEOWRITER_PROP_BITRATE, bitrate_kbps * 1000]
    writer = cv2.VideoWriter(str(path), cv2.CAP_FFMPEG, fourcc, fps, size, params)
    if not writer.isOpened():
        raise CliError(f"cannot write video {str(path)!r}")
    return writer


# --- video -----------------------------------------------------------------------------------


def add_video_parser(sub: argparse._SubParsersAction) -> None:
    from cade.sim.river.env import MAX_EPISODE_STEPS
    from cade.sim.river.world import DIFFICULTIES

    p = sub.add_parser(
        "video",
        help="fly the scripted follower along a river and write the camera video",
        description="The scripted follower flies a RiverFollow river from its start; the "
        "camera's RGB frames go to an mp4 (one frame per step).",
    )
    p.add_argument("--difficulty", choices=list(DIFFICULTIES), default="medium")
    p.add_argument(
        "--seed", type=int, default=SAMPLE_SEED, help=f"river seed (default {SAMPLE_SEED})"
    )
    p.add_argument("--size", type=parse_size, default=(720, 480), help="WxH (default 720x480)")
    p.add_argument("--fps", type=positive(float), default=15.0, help="frame rate (default 15)")
    p.add_argument(
        "--steps",
        type=positive(int),
        default=MAX_EPISODE_STEPS,
        help=f"most steps to fly, one frame each (default {MAX_EPISODE_STEPS}; the flight "
        "also ends at the river's end)",
    )
    p.add_argument("--out", type=Path, required=True, help="RGB video (.mp4)")
    p.add_argument("--mask-out", type=Path, help="also write the water-mask video (.mp4)")
    p.add_argument("--map-out", type=Path, help="also write a top-down map with the track (.png)")
    p.add_argument("--pitch", type=float, default=None, help="camera pitch in degrees (default 20)")
    p.add_argument("--clean", action="store_true", help="no sensor noise or random glints")
    p.add_argument(
        "--bitrate",
        type=positive(int),
        default=DEFAULT_BITRATE_KBPS,
        help=f"target bit rate in kbit/s (default {DEFAULT_BITRATE_KBPS})",
    )
    p.set_defaults(func=run_video)


def run_video(args: argparse.Namespace) -> int:
    from cade.sim.river.camera import Camera
    from cade.sim.river.env import RiverFollowEnv
    from cade.sim.river.follower import RiverFollower
    from cade.sim.river.render_map import render_map

    if args.seed < 0:
        raise CliError(f"--seed must be a non-negative integer, got {args.seed}")
    if args.map_out is not None and args.map_out.suffix.lower() != ".png":
        raise CliError(f"--map-out must end in .png, got {str(args.map_out)!r}")
    camera = Camera() if args.pitch is None else Camera(pitch_deg=args.pitch)
    env = RiverFollowEnv(
        difficulty=args.difficulty, world_seed=args.seed, start="start", camera=camera
    )
    env.reset(seed=args.seed)
    world = env.world
    assert world is not None and env.pose is not None
    follower = RiverFollower(world, env.step_sizes)
    rng = None if args.clean else np.random.default_rng(args.seed)
    width, height = args.size
    writers = [_open_writer(args.out, args.fps, args.size, args.bitrate)]
    if args.mask_out is not None:
        writers.append(_open_writer(args.mask_out, args.fps, args.size, args.bitrate))
    track = [env.pose]
    reason = None
    frames = 0
    try:
        for _ in progress(range(args.steps), desc="video", unit="frame", file=sys.stderr):
            rgb, mask = camera.render_pair(world, env.pose, width, height, rng)
            writers[0].write(cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
            if len(writers) > 1:
                writers[1].write(np.repeat(mask[:, :, None].astype(np.uint8) * 255, 3, axis=2))
            frames += 1
            _, _, terminated, truncated, info = env.step(follower.act(env.pose))
            track.append(env.pose)
            if terminated or truncated:
                reason = info["reason"]
                break
    finally:
        for w in writers:
            w.release()
    if args.map_out is not None:
        img = render_map(world, track, camera, env.pose)
        if not cv2.imwrite(str(args.map_out), cv2.cvtColor(img, cv2.COLOR_RGB2BGR)):
            raise CliError(f"cannot write map {str(args.map_out)!r}")
    print(
        f"wrote {frames} frames ({frames / args.fps:.1f} s) to {args.out}"
        f"; flight ended: {reason or 'step budget'}"
    )
    return 0


# --- scene-video -----------------------------------------------------------------------------


def add_scene_video_parser(sub: argparse._SubParsersAction) -> None:
    from cade.sim.river import scene_video as sv

    p = sub.add_parser(
        "scene-video",
        help="fly along a realistic river scene and write the camera video",
        description="A forward-looking drone flight along a realistic, randomised river "
        "scene (wide brown river, tree-lined banks, a truss bridge flown over); writes the RGB "
        "video and optionally the exact water-mask video.",
    )
    p.add_argument("--seed", type=int, default=sv.SAMPLE_SEED,
                   help=f"scene seed (default {sv.SAMPLE_SEED})")
    p.add_argument("--size", type=parse_size, default=(720, 480), help="WxH (default 720x480)")
    p.add_argument("--render-scale", type=positive(float), default=0.5,
                   help="render at this fraction of --size, then upscale (default 0.5)")
    p.add_argument("--fps", type=positive(float), default=15.0, help="frame rate (default 15)")
    p.add_argument("--frames", type=positive(int), default=225, help="frames (default 225)")
    p.add_argument("--altitude", type=positive(float), default=32.0,
                   help="altitude over the water in m (default 32)")
    p.add_argument("--pitch", type=float, default=22.0, help="camera pitch in degrees "
                   "(default 22)")
    p.add_argument("--hfov", type=positive(float), default=84.0,
                   help="horizontal field of view in degrees (default 84)")
    p.add_argument("--bitrate", type=positive(int), default=1200,
                   help="target bit rate in kbit/s (default 1200)")
    p.add_argument("--out", type=Path, required=True, help="RGB video (.mp4)")
    p.add_argument("--mask-out", type=Path, help="also write the water-mask video (.mp4)")
    p.set_defaults(func=run_scene_video)


def run_scene_video(args: argparse.Namespace) -> int:
    from cade.sim.river.scene_video import flight_frames

    if args.seed < 0:
        raise CliError(f"--seed must be a non-negative integer, got {args.seed}")
    writers = [_open_writer(args.out, args.fps, args.size, args.bitrate)]
    if args.mask_out is not None:
        writers.append(_open_writer(args.mask_out, args.fps, args.size, args.bitrate))
    frames = flight_frames(args.seed, args.size, args.frames, args.fps, args.altitude,
                           args.pitch, args.hfov, args.render_scale)
    try:
        for rgb, mask in progress(frames, total=args.frames, desc="scene video", unit="frame",
                                  file=sys.stderr):
            writers[0].write(cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
            if len(writers) > 1:
                writers[1].write(np.repeat(mask[:, :, None].astype(np.uint8) * 255, 3, axis=2))
    finally:
        for w in writers:
            w.release()
    print(f"wrote {args.frames} frames ({args.frames / args.fps:.1f} s) to {args.out}")
    return 0


# --- entry point -------------------------------------------------------------------------------

SUBCOMMANDS: tuple[Callable[[argparse._SubParsersAction], None], ...] = (
    add_video_parser,
    add_scene_video_parser,
    sitl_publish.add_parser,
    sitl_camera.add_parser,
    sitl_vehicle.add_parser,
    sitl_score.add_parser,
    sim_fleet.add_parser,
)
"""Each registers one sub-command on the ``cade-sim`` parser."""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog=PROG, description="cade simulated worlds and tools")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for add in SUBCOMMANDS:
        add(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    # SIGINT stops every sub-command, also when the process started with it ignored (a
    # background job of a non-interactive shell inherits SIGINT ignored; scripts and tests stop
    # the simulator with it).
    signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        return int(args.func(args))
    except (CliError, ValueError, OSError) as exc:
        print(f"{PROG} {args.command}: error: {exc}", file=sys.stderr)
        return ExitCode.USAGE
    except KeyboardInterrupt:
        print(f"{PROG} {args.command}: interrupted", file=sys.stderr)
        return ExitCode.INTERRUPTED


if __name__ == "__main__":
    sys.exit(main())

"""``cade-sim publish``: stream a video file as a Zenoh camera.

Frames go to ``cade/<vehicle>/camera/<name>/jpeg`` (or ``/raw``) with the frame attachment of
:mod:`cade.runtime.zenoh_io` (sequence number, capture time = publish time). Paced at the video's
frame rate (or ``--fps``); ``--loop`` starts the video again at its end (the sequence number
keeps counting, so a receiver sees one continuous stream). With ``--frame-key-file`` (or
``frame_key_file`` in the settings file) every frame is signed (HMAC, see docs/zenoh.md).
"""

from __future__ import annotations

import argparse
import sys
import time


def add_parser(sub: argparse._SubParsersAction) -> None:
    """Register ``cade-sim publish``."""
    from cade.runtime.zenoh_io import add_zenoh_arguments
    from cade.sim.args import positive

    p = sub.add_parser(
        "publish",
        help="stream a video file as a Zenoh camera",
        description="Publish the frames of a video on cade/<vehicle>/camera/<name>/jpeg "
        "(or /raw), paced at its frame rate, with sequence number and capture time.",
    )
    p.add_argument("--video", required=True, help="video file (anything OpenCV reads)")
    p.add_argument("--fps", type=positive(float), default=None,
                   help="publish rate (default: the video's frame rate)")
    p.add_argument("--loop", action="store_true", help="start again at the end of the video")
    p.add_argument("--frames", type=positive(int), default=None,
                   help="stop after this many frames")
    add_zenoh_arguments(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """``cade-sim publish``: returns the exit status (ValueError for a one-line error)."""
    from cade.progress import progress
    from cade.runtime.sources import SourceError, VideoSource
    from cade.runtime.zenoh_io import CameraPublisher, open_session, settings_from_args

    settings = settings_from_args(args)
    try:
        video = VideoSource(args.video)
    except SourceError as e:
        raise ValueError(str(e)) from None
    rate = args.fps or video.src_fps
    period = 1.0 / rate
    with open_session(settings) as session:
        publisher = CameraPublisher(session, settings)
        signed = ", signed (frame key)" if publisher.signed else ""
        print(f"publishing {args.video} ({video.width}x{video.height}) at {rate:g} frames/s on "
              f"{publisher.key}{signed}", file=sys.stderr)
        total = args.frames or (None if args.loop else video.expected_frames())
        bar = progress(desc="publish", unit="frame", file=sys.stderr, total=total)
        next_tick = time.monotonic()
        passes = 0
        try:
            while True:
                for frame in video:
                    assert frame.rgb is not None
                    wait = next_tick - time.monotonic()
                    if wait > 0:
                        time.sleep(wait)
                    else:
                        next_tick = time.monotonic()  # behind: do not burst to catch up
                    next_tick += period
                    publisher.publish(frame.rgb)
                    bar.update()
                    if args.frames is not None and publisher.published >= args.frames:
                        break
                passes += 1
                done = args.frames is not None and publisher.published >= args.frames
                if done or not args.loop:
                    break
                try:
                    video = VideoSource(args.video)
                except SourceError as e:
                    raise ValueError(str(e)) from None
        finally:
            video.close()
            bar.close()
            publisher.close()
    print(f"published {publisher.published} frames "
          f"({publisher.bytes_published / 1e6:.1f} MB) on {publisher.key}")
    return 0

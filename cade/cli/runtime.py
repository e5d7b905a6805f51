"""``cade-runtime``: open-loop evaluation of a model bundle on recorded frames, and bundle checks.

    cade-runtime --video FILE [--bundle DIR] [--out DIR] [--fps F] [--carry-gru]
                 [--shield on|off] [--threshold T] [--horizon H] [--samples N]
                 [--mode sampled|exhaustive] [--http 127.0.0.1:8080] [--no-video-out]
    cade-runtime --images DIR ...    (an image folder instead of a video)
    cade-runtime --masks DIR ...     (ground-truth water masks: no segmenter needed)
    cade-runtime check BUNDLE [--checkpoint CKPT]
    cade-runtime replay RECORD [--bundle DIR]   (re-run a decision record: cade.runtime.replay)

Exit codes: :class:`cade.exit_codes.ExitCode` (``docs/runtime.md``). Errors are one line on
stderr; the decision record is complete up to the failure.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import threading
import time
from collections import Counter
from pathlib import Path
from typing import Any

import cv2

from cade.cli.common import (
    ArgParser,
    add_bundle_arguments,
    add_shield_arguments,
    build_shield,
    positive_float,
    positive_int,
    sha256_hex,
    sim_world_map,
)
from cade.contract import ACTION_AXES, ACTION_CHOICES
from cade.exit_codes import ExitCode
from cade.progress import progress
from cade.runtime.bundle import BundleError, default_bundle_path, load_bundle
from cade.runtime.bundle_check import check_bundle
from cade.runtime.imageio import DEFAULT_MAX_PIXELS, ImageLimits
from cade.runtime.loop import Decision, DecisionLoop
from cade.runtime.models import Policy, Segmenter
from cade.runtime.output import OutputError, describe, prepare_out_dir, write_atomic
from cade.runtime.perception import Perception
from cade.runtime.record import DecisionRecorder
from cade.runtime.sources import (
    ImageFolderSource,
    MaskFolderSource,
    Prefetch,
    SourceError,
    VideoSource,
)
from cade.runtime.state import RuntimeState, percentiles
from cade.runtime.visual import ContactSheet, VideoWriterThread
from cade.server.app import parse_bind, start_server
from cade.server.control import add_control_arguments, resolve_token
from cade.server.dashboard import add_dashboard_arguments

# FFmpeg's own messages (e.g. "moov atom not found") would break the one-line error contract;
# decode problems are reported as SourceError lines instead. Respect a user's explicit setting.
os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")
PROG = "cade-runtime"


def run_parser() -> argparse.ArgumentParser:
    p = ArgParser(prog=PROG, description="Open-loop evaluation of a cade model bundle on recorded "
                "frames (use `cade-runtime check BUNDLE` to verify a bundle).")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--video", type=Path, help="video file (anything OpenCV decodes)")
    src.add_argument("--images", type=Path, help="folder of RGB images, in name order")
    src.add_argument("--masks", type=Path, help="folder of ground-truth water masks (water > 0)")
    add_bundle_arguments(p)
    p.add_argument("--out", type=Path, help="output folder (default: cade-out/<input name>)")
    p.add_argument("--fps", type=positive_float, help="resample the input to this frame rate")
    p.add_argument("--max-pixels", type=positive_int, default=DEFAULT_MAX_PIXELS,
                   help="refuse images and video frames of more pixels, read from the header "
                        f"before decoding (default {DEFAULT_MAX_PIXELS})")
    p.add_argument("--carry-gru", action="store_true",
                   help="carry the GRU state across frames (default: reset per frame)")
    add_shield_arguments(p)
    p.add_argument("--sample-actions", action="store_true",
                   help="sample the policy's action per axis instead of the argmax")
    p.add_argument("--seed", type=int, default=0, help="seed of the shield's (and policy's) "
                   "sampling")
    p.add_argument("--http", metavar="HOST:PORT", help="serve the dashboard at / and /healthz "
                   "/readyz /status /metrics")
    add_dashboard_arguments(p)
    add_control_arguments(p)
    p.add_argument("--no-video-out", action="store_true", help="skip the annotated video")
    p.add_argument("--fsync", action="store_true", help="fsync the record after every decision")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


def check_parser() -> argparse.ArgumentParser:
    p = ArgParser(prog=f"{PROG} check", description="Verify a bundle: manifest, hashes, model "
                "signatures, and a run of every model.")
    p.add_argument("bundle", type=Path)
    p.add_argument("--bundle-sha256", metavar="HEX", type=sha256_hex,
                   help="also refuse the bundle unless its digest is this one")
    p.add_argument("--checkpoint", type=Path,
                   help="training checkpoint: also compare against torch (needs the train extra)")
    return p


def _fail(code: int, message: str) -> int:
    print(f"{PROG}: error: {message}", file=sys.stderr)
    return code


def check_main(argv: list[str]) -> int:
    args = check_parser().parse_args(argv)
    report = check_bundle(args.bundle, expect_digest=args.bundle_sha256)
    print(report.text())
    if not report.ok:
        return _fail(ExitCode.BUNDLE, f"{report.error}")
    ok = report.ok
    if args.checkpoint is not None and ok:
        try:
            from cade.export.bundle import parity_report  # torch lives here; only on request
        except ImportError as e:
            return _fail(ExitCode.USAGE, f"--checkpoint needs the training extra (torch): {e}")
        parity = parity_report(args.bundle, args.checkpoint)
        print(parity.text() if hasattr(parity, "text") else parity)
        ok = bool(getattr(parity, "ok", True))
    return ExitCode.OK if ok else ExitCode.BUNDLE


def _open_source(args: argparse.Namespace) -> Any:
    limits = ImageLimits(max_pixels=args.max_pixels)
    if args.video is not None:
        return VideoSource(args.video, fps=args.fps, limits=limits)
    if args.images is not None:
        return ImageFolderSource(args.images, fps=args.fps, limits=limits)
    return MaskFolderSource(args.masks, fps=args.fps, limits=limits)


class Summary:
    """Accumulates the run's figures for ``summary.json`` and the printed summary."""

    def __init__(self) -> None:
        self.frames = 0
        self.actions: Counter[str] = Counter()
        self.per_axis = {axis: Counter() for axis in ACTION_AXES}
        self.reasons: Counter[str] = Counter()
        self.overrides = 0
        self.faults: Counter[str] = Counter()
        self.latency: dict[str, list[float]] = {k: [] for k in
                                                ("perception", "policy", "shield", "total")}

    def add(self, d: Decision) -> None:
        self.frames += 1
        self.actions["".join(str(int(x)) for x in d.action)] += 1
        for axis, a in zip(ACTION_AXES, d.action, strict=True):
            self.per_axis[axis][ACTION_CHOICES[axis][int(a)]] += 1
        if d.verdict is not None:
            self.reasons[d.verdict.reason] += 1
            self.overrides += int(d.verdict.overridden)
        for f in d.faults:
            self.faults[f] += 1
        for k, v in d.latency_ms.items():
            self.latency[k].append(v)

    def to_dict(self) -> dict[str, Any]:
        return {
            "frames": self.frames,
            "action_histogram": dict(self.actions.most_common()),
            "per_axis": {k: dict(v) for k, v in self.per_axis.items()},
            "shield_reasons": dict(self.reasons),
            "override_rate": self.overrides / self.frames if self.frames else 0.0,
            "faults": dict(self.faults),
            "latency_ms": {k: percentiles(v) for k, v in self.latency.items()},
        }


def _print_summary(s: dict[str, Any]) -> None:
    lat = s["latency_ms"]["total"]

    def fmt(x: float | None) -> str:
        return "n/a" if x is None else f"{x:.2f}"

    print(f"frames {s['frames']}  throughput {s['throughput_fps']:.1f} frames/s  "
          f"override rate {s['override_rate']:.1%}  faults {sum(s['faults'].values())}")
    print(f"frame-to-waypoint ms  p50 {fmt(lat['p50'])}  p90 {fmt(lat['p90'])}  "
          f"p99 {fmt(lat['p99'])}")
    top = ", ".join(f"{k}:{v}" for k, v in list(s["action_histogram"].items())[:5])
    print(f"actions (v,yaw,lon,lat) {top}")
    if s["shield_reasons"]:
        print("shield " + ", ".join(f"{k}:{v}" for k, v in s["shield_reasons"].items()))
    if s.get("warning"):
        print(f"warning: {s['warning']}")
    if s.get("error"):
        print(f"stopped early: {s['error']}")
    print(f"outputs in {s['out']}")


def run_main(argv: list[str]) -> int:
    args = run_parser().parse_args(argv)
    with StopOnSignal() as stop:
        return _run(args, stop)


def _run(args: argparse.Namespace, stop: StopOnSignal) -> int:
    http, token = None, None
    if args.http:
        try:
            http = parse_bind(args.http)
            token = resolve_token(args.control_token_file)
            world_map = None if args.sim_world is None else sim_world_map(args.sim_world)
        except ValueError as e:
            return _fail(ExitCode.USAGE, str(e))
    try:
        source = _open_source(args)
    except SourceError as e:
        return _fail(ExitCode.USAGE, str(e))
    bundle_path = args.bundle or default_bundle_path()
    if args.bundle is None and not (bundle_path / "manifest.json").exists():
        source.close()
        return _fail(ExitCode.BUNDLE, "no bundle is shipped in this installation; pass --bundle")
    try:
        bundle = load_bundle(bundle_path, expect_digest=args.bundle_sha256)
    except BundleError as e:
        source.close()
        return _fail(ExitCode.BUNDLE, str(e))
    if args.masks is None and not bundle.has_segmenter:
        source.close()
        return _fail(ExitCode.BUNDLE, f"bundle {bundle_path} has no segmenter.onnx: RGB input "
                     "needs one (or pass ground-truth --masks)")
    seg = Segmenter(bundle) if bundle.has_segmenter else None
    try:
        shield = build_shield(args, bundle)
    except ValueError as e:
        source.close()
        return _fail(ExitCode.USAGE, str(e))
    loop = DecisionLoop(Perception(seg), Policy(bundle), shield,
                        bundle.manifest.action.step_sizes, carry_gru=args.carry_gru,
                        seed=args.seed, sample_policy=args.sample_actions)
    name = (args.video or args.images or args.masks).stem or "input"
    out = args.out or Path("cade-out") / name
    try:
        prepare_out_dir(out)
        (out / "decisions.jsonl").unlink(missing_ok=True)
    except (OutputError, OSError) as e:
        source.close()
        return _fail(ExitCode.OUTPUT, str(e) if isinstance(e, OutputError) else
                     f"--out {out}: {describe(e)}")

    state = RuntimeState()
    state.set_bundle(bundle.info())
    state.set_source(source.info(), "open-loop")
    server = None
    if http is not None:
        try:
            server = start_server(state, *http, control_token=token, world_map=world_map)
        except (RuntimeError, OSError) as e:
            source.close()
            return _fail(ExitCode.USAGE, f"--http {args.http}: {e}")
        print(f"{PROG}: serving {server.url}", file=sys.stderr)

    fps_out = source.info().get("fps_used") or 30.0
    if args.fps:
        fps_out = min(fps_out, args.fps)
    video = None if args.no_video_out else VideoWriterThread(out / "annotated.mp4", fps_out)
    sheet = ContactSheet()
    summary = Summary()
    error: str | None = None
    code = ExitCode.OK
    frames = Prefetch(source)
    t_start = time.perf_counter()
    try:
        with DecisionRecorder(out / "decisions.jsonl", fsync=args.fsync) as rec:
            bar = progress(frames, total=source.expected_frames(), unit="frame",
                           disable=args.quiet, desc=name)
            for frame in bar:
                if stop.signum is not None:
                    break
                d = loop.step(frame)
                line = d.record()
                rec.write(line)
                state.record_decision(line)
                state.set_view(frame.id, frame.rgb, d.perceived.mask)
                summary.add(d)
                sheet.offer(d)
                if video is not None:
                    video.put(d)
    except SourceError as e:
        error, code = str(e), ExitCode.USAGE
        state.record_fault("source")
    except OutputError as e:
        error, code = str(e), ExitCode.OUTPUT
        state.record_fault("output")
    except Exception as e:  # an unexpected failure: keep the record, say what happened
        error, code = f"{type(e).__name__}: {e}".splitlines()[0], ExitCode.FAULT
        state.record_fault("runtime")
    finally:
        wall = time.perf_counter() - t_start
        frames.close()
        if video is not None:
            video.close()
    state.finished = True
    if stop.signum is not None and code == ExitCode.OK:
        code = ExitCode.for_signal(stop.signum)
        error = f"stopped by {signal.Signals(stop.signum).name} after {summary.frames} frame(s)"
    if summary.faults and code == ExitCode.OK:
        code = ExitCode.FAULT
        counts = ", ".join(f"{k} x{v}" for k, v in summary.faults.items())
        error = f"faults on {sum(summary.faults.values())} frame(s), held with the no-op: {counts}"
    sheet_written = _save_sheet(sheet, out / "contact_sheet.png")
    info = source.info()
    s = summary.to_dict()
    s.update({
        "out": str(out),
        "wall_s": wall,
        "throughput_fps": summary.frames / wall if wall > 0 else 0.0,
        "decode_s": frames.decode_s,
        "source": info,
        "bundle": bundle.info(),
        "settings": {
            "shield": args.shield, "carry_gru": args.carry_gru, "fps": args.fps,
            "sample_actions": args.sample_actions,
            "shield_params": None if loop.shield is None else loop.shield.params,
            "seed": args.seed,
        },
        "outputs": {
            "decisions": "decisions.jsonl",
            # only what was written (a refused or failed output is not listed)
            "annotated_video": "annotated.mp4" if video is not None and not video.error
            and video.frames else None,
            "contact_sheet": "contact_sheet.png" if sheet_written else None,
        },
        "http": None if server is None else server.url,
        "error": error,
        "exit_code": code,
    })
    if info.get("truncated") and error is None:
        s["warning"] = (f"video ended after {info['decoded']} of "
                        f"{info['frame_count_reported']} reported frames (truncated?)")
    summary_error = None
    try:
        write_atomic(out / "summary.json", json.dumps(s, indent=2) + "\n")
    except OutputError as e:
        summary_error = f"{e} (no summary.json)"
    _print_summary(s)
    if server is not None:
        server.stop()
    if error:
        print(f"{PROG}: error: {error}", file=sys.stderr)
    if summary_error:
        print(f"{PROG}: error: {summary_error}", file=sys.stderr)
        if code in (ExitCode.OK, ExitCode.FAULT):
            code = ExitCode.OUTPUT
    return code


def _save_sheet(sheet: ContactSheet, path: Path) -> bool:
    """Write the contact sheet; whether it was written (a failure is not fatal)."""
    try:
        path.unlink(missing_ok=True)
        return sheet.save(path)
    except (OSError, cv2.error):
        path.unlink(missing_ok=True)
        return False


class StopOnSignal:
    """SIGINT / SIGTERM set :attr:`signum` (the loop stops at the next frame and the summary is
    written); a second signal stops at once. Handlers are restored on exit."""

    def __init__(self) -> None:
        self.signum: int | None = None
        self._old: dict[int, Any] = {}

    def _handle(self, signum: int, _frame: Any) -> None:
        if self.signum is not None:
            raise KeyboardInterrupt
        self.signum = signum

    def __enter__(self) -> StopOnSignal:
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._old[sig] = signal.signal(sig, self._handle)
        return self

    def __exit__(self, *exc: object) -> None:
        for sig, old in self._old.items():
            signal.signal(sig, old)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv and argv[0] == "check":
        return check_main(argv[1:])
    if argv and argv[0] == "replay":
        from cade.cli.replay import main as replay_main

        return replay_main(argv[1:])
    if "--mavsdk" in argv or "--zenoh" in argv:  # live flight (cade.runtime.live)
        from cade.cli.live import main as live_main

        return live_main(argv)
    try:
        return run_main(argv)
    except KeyboardInterrupt:  # a second Ctrl-C, or one before the handlers were installed
        return _fail(ExitCode.INTERRUPTED, "interrupted")


if __name__ == "__main__":
    sys.exit(main())

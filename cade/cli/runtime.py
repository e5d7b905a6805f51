"""``cade-runtime``: open-loop evaluation, live flight, bundle checks, replay and reports.

    cade-runtime video  --video FILE | --images DIR | --masks DIR | --mcap FILE [--topic T] ...
    cade-runtime live   --zenoh [CONFIG] --mavsdk URL ...      (cade.cli.live)
    cade-runtime check  BUNDLE [--checkpoint CKPT]
    cade-runtime replay RECORD [--bundle DIR]                  (decisions.jsonl or .mcap)
    cade-runtime report RECORD [--out FILE.png]                (plots; needs matplotlib)

Short forms (documented, kept): ``cade-runtime --video FILE ...`` is ``video``, and
``cade-runtime --zenoh ... --mavsdk URL`` is ``live`` — a command line that does not start
with a command name is the ``live`` command when it gives ``--zenoh`` or ``--mavsdk``, else
``video`` (decided by a two-flag parser, :func:`implied_command`). Every command takes
``--log-level`` and ``--log-json`` (:mod:`cade.cli.logs`).

Each command's flags are derived from one options dataclass (:class:`VideoOptions`,
:class:`CheckOptions`, ...; :mod:`cade.cli.options`): the field's docstring is its ``--help``.

Exit codes: :class:`cade.exit_codes.ExitCode` (``docs/runtime.md``). Errors are one line on
stderr; the decision record is complete up to the failure.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2

from cade.cli.common import (
    ArgParser,
    BundleOptions,
    ServerOptions,
    ShieldOptions,
    build_shield,
    positive_float,
    positive_int,
    run_guarding_stdout,
    sha256_hex,
    sim_world_map,
)
from cade.cli.logs import LogOptions, configure_logging
from cade.cli.options import add_options, opt, parse
from cade.contract import ACTION_AXES, ACTION_CHOICES
from cade.exit_codes import ExitCode
from cade.progress import progress
from cade.runtime.bundle import Bundle, BundleError, default_bundle_path, load_bundle
from cade.runtime.bundle_check import check_bundle
from cade.runtime.imageio import DEFAULT_MAX_PIXELS, ImageLimits
from cade.runtime.loop import Decision, DecisionLoop
from cade.runtime.mcap_record import McapRecorder
from cade.runtime.mcap_source import McapImageSource
from cade.runtime.models import SEGMENTER_PRECISIONS, Policy, Segmenter
from cade.runtime.output import OutputError, describe, prepare_out_dir, write_atomic
from cade.runtime.perception import Perception
from cade.runtime.record import DecisionRecorder, RecordSink, RecordTee, View
from cade.runtime.sources import (
    ImageFolderSource,
    MaskFolderSource,
    Prefetch,
    SourceError,
    VideoSource,
)
from cade.runtime.state import RuntimeState, percentiles
from cade.runtime.visual import ContactSheet, VideoWriterThread
from cade.server.app import ServerHandle, parse_bind, start_server
from cade.server.control import resolve_token
from cade.server.dashboard import WorldMap

# FFmpeg's own messages (e.g. "moov atom not found") would break the one-line error contract;
# decode problems are reported as SourceError lines instead. Respect a user's explicit setting.
os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")
PROG = "cade-runtime"
log = logging.getLogger("cade.runtime")


class CliError(Exception):
    """A one-line error with its exit code."""

    def __init__(self, code: ExitCode, message: str) -> None:
        super().__init__(message)
        self.code = code


@dataclass
class VideoOptions(ShieldOptions, BundleOptions, ServerOptions, LogOptions):
    """``cade-runtime video``: open-loop evaluation of a bundle on recorded frames."""

    video: Path | None = field(default=None, metadata=opt(group="source", metavar="FILE"))
    """video file (anything OpenCV decodes)"""
    images: Path | None = field(default=None, metadata=opt(group="source", metavar="DIR"))
    """folder of RGB images, in name order"""
    masks: Path | None = field(default=None, metadata=opt(group="source", metavar="DIR"))
    """folder of ground-truth water masks (water > 0)"""
    mcap: Path | None = field(default=None, metadata=opt(group="source", metavar="FILE"))
    """MCAP file / ROS 2 bag with a compressed-image topic (sensor_msgs/CompressedImage or
    foxglove.CompressedImage)"""
    topic: str | None = None
    """image topic of --mcap (default: its only compressed-image topic)"""
    out: Path | None = field(default=None, metadata=opt(metavar="DIR"))
    """output folder (default: cade-out/<input name>)"""
    fps: float | None = field(default=None, metadata=opt(parse=positive_float))
    """resample the input to this frame rate"""
    max_pixels: int = field(default=DEFAULT_MAX_PIXELS, metadata=opt(parse=positive_int))
    """refuse images and video frames of more pixels, read from the header before decoding"""
    segmenter_precision: str = field(default="auto", metadata=opt(choices=SEGMENTER_PRECISIONS))
    """which segmenter runs: auto = the bundle's 8-bit twin (segmenter_int8.onnx) when it has
    one, else segmenter.onnx; int8 / fp32: that one"""
    carry_gru: bool = False
    """carry the GRU state across frames (default: reset per frame)"""
    sample_actions: bool = False
    """sample the policy's action per axis instead of the argmax"""
    seed: int = 0
    """seed of the shield's (and policy's) sampling"""
    no_video_out: bool = False
    """skip the annotated video"""
    record: Path | None = field(default=None, metadata=opt(metavar="FILE.mcap"))
    """also write the record as MCAP (camera, mask, patches, decisions, poses) for Foxglove"""
    fsync: bool = False
    """fsync the record after every decision"""
    quiet: bool = False
    """no progress bar"""

    @property
    def input(self) -> Path:
        path = self.video or self.images or self.masks or self.mcap
        assert path is not None  # the parser requires one source
        return path


@dataclass
class CheckOptions(LogOptions):
    """``cade-runtime check``: verify a bundle."""

    bundle: Path = field(default=Path("."), metadata=opt(positional=True))
    """bundle directory or archive (.tar, .tar.gz, .zip)"""
    bundle_sha256: str | None = field(default=None, metadata=opt(parse=sha256_hex,
                                                                 metavar="HEX"))
    """also refuse the bundle unless its digest is this one"""
    checkpoint: Path | None = None
    """training checkpoint: also compare against torch (needs the train extra)"""


def video_parser() -> argparse.ArgumentParser:
    p = ArgParser(prog=f"{PROG} video", description="Open-loop evaluation of a cade model "
                  "bundle on recorded frames (video, images, masks or an MCAP image topic).")
    add_options(p, VideoOptions)
    return p


def check_parser() -> argparse.ArgumentParser:
    p = ArgParser(prog=f"{PROG} check", description="Verify a bundle: manifest, hashes, model "
                  "signatures, and a run of every model.")
    add_options(p, CheckOptions)
    return p


def _fail(code: int, message: str) -> int:
    print(f"{PROG}: error: {message}", file=sys.stderr)
    return code


def check_main(argv: Sequence[str]) -> int:
    o = parse(CheckOptions, check_parser(), argv)
    report = check_bundle(o.bundle, expect_digest=o.bundle_sha256)
    print(report.text())
    if not report.ok:
        return _fail(ExitCode.BUNDLE, f"{report.error}")
    ok: bool = report.ok
    if o.checkpoint is not None and ok:
        try:
            from cade.export.bundle import parity_report  # torch lives here; only on request
        except ImportError as e:
            return _fail(ExitCode.USAGE, f"--checkpoint needs the training extra (torch): {e}")
        parity = parity_report(o.bundle, o.checkpoint)
        print(parity.text() if hasattr(parity, "text") else parity)
        ok = bool(getattr(parity, "ok", True))
    return ExitCode.OK if ok else ExitCode.BUNDLE


class Summary:
    """Accumulates the run's figures for ``summary.json`` and the printed summary."""

    def __init__(self) -> None:
        self.frames = 0
        self.actions: Counter[str] = Counter()
        self.per_axis: dict[str, Counter[str]] = {axis: Counter() for axis in ACTION_AXES}
        self.reasons: Counter[str] = Counter()
        self.overrides = 0
        self.envelope_overrides = 0
        self.water_overrides = 0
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
            self.envelope_overrides += int(d.verdict.envelope_override)
            self.water_overrides += int(d.verdict.water_override)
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
            "envelope_overrides": self.envelope_overrides,
            "water_overrides": self.water_overrides,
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
        print("shield " + ", ".join(f"{k}:{v}" for k, v in s["shield_reasons"].items())
              + f" (overrides by the altitude envelope: {s.get('envelope_overrides', 0)}, "
              f"by the water rule: {s.get('water_overrides', 0)})")
    if s.get("warning"):
        print(f"warning: {s['warning']}")
    if s.get("error"):
        print(f"stopped early: {s['error']}")
    print(f"outputs in {s['out']}")


# --- the video command, step by step: inputs, server, the frame loop, the summary ----------


@dataclass
class ServerSettings:
    bind: tuple[str, int]
    token: str | None
    world_map: WorldMap | None


@dataclass
class OpenLoop:
    """What a video run works with (opened by :func:`open_inputs`)."""

    source: Any
    bundle: Bundle
    loop: DecisionLoop
    out: Path


@dataclass
class RunResult:
    summary: Summary
    wall_s: float
    decode_s: float
    error: str | None
    code: ExitCode
    video_out: VideoWriterThread | None
    sheet_written: bool


def server_settings(o: VideoOptions) -> ServerSettings | None:
    """The ``--http`` settings, checked before anything is opened (``CliError`` exit 2)."""
    if not o.http:
        return None
    try:
        return ServerSettings(parse_bind(o.http), resolve_token(o.control_token_file),
                              None if o.sim_world is None else sim_world_map(o.sim_world))
    except ValueError as e:
        raise CliError(ExitCode.USAGE, str(e)) from None


def open_source(o: VideoOptions) -> Any:
    """The frame source of the options (``CliError`` exit 2 for unusable input)."""
    limits = ImageLimits(max_pixels=o.max_pixels)
    try:
        if o.video is not None:
            return VideoSource(o.video, fps=o.fps, limits=limits)
        if o.images is not None:
            return ImageFolderSource(o.images, fps=o.fps, limits=limits)
        if o.mcap is not None:
            return McapImageSource(o.mcap, topic=o.topic, fps=o.fps, limits=limits)
        return MaskFolderSource(o.input, fps=o.fps, limits=limits)
    except SourceError as e:
        raise CliError(ExitCode.USAGE, str(e)) from None


def open_bundle(o: VideoOptions) -> Bundle:
    """The bundle of ``--bundle`` (or the shipped one); ``CliError`` exit 3 when refused."""
    path = o.bundle or default_bundle_path()
    if o.bundle is None and not (path / "manifest.json").exists():
        raise CliError(ExitCode.BUNDLE, "no bundle is shipped in this installation; pass --bundle")
    try:
        bundle = load_bundle(path, expect_digest=o.bundle_sha256)
    except BundleError as e:
        raise CliError(ExitCode.BUNDLE, str(e)) from None
    if o.masks is None and not bundle.has_segmenter:
        raise CliError(ExitCode.BUNDLE, f"bundle {path} has no segmenter.onnx: RGB input needs "
                       "one (or pass ground-truth --masks)")
    return bundle


def open_inputs(o: VideoOptions) -> OpenLoop:
    """Source, bundle, decision loop and output folder (the source is closed on failure)."""
    if o.record is not None and o.record.suffix.lower() != ".mcap":
        raise CliError(ExitCode.USAGE, f"--record {o.record}: the record file is MCAP, name it "
                       "*.mcap (decisions.jsonl is always written)")
    source = open_source(o)
    try:
        bundle = open_bundle(o)
    except CliError:
        source.close()
        raise
    try:
        loop = build_loop(o, bundle)
        out = prepare_out(o)
    except CliError:
        source.close()
        raise
    log.info("input %s (%s), bundle %s (segmenter %s), outputs in %s", o.input,
             source.info().get("kind"), bundle.info().get("source"),
             loop.perception.segmenter_precision or "none", out)
    return OpenLoop(source, bundle, loop, out)


def build_loop(o: VideoOptions, bundle: Bundle) -> DecisionLoop:
    """The decision loop of the options (``CliError`` exit 2 for shield values out of the
    manifest's bounds)."""
    try:
        seg = Segmenter(bundle, o.segmenter_precision) if bundle.has_segmenter else None
        shield = build_shield(o, bundle)
    except ValueError as e:
        raise CliError(ExitCode.USAGE, str(e)) from None
    return DecisionLoop(Perception(seg), Policy(bundle), shield,
                        bundle.manifest.action.step_sizes, carry_gru=o.carry_gru,
                        seed=o.seed, sample_policy=o.sample_actions)


def prepare_out(o: VideoOptions) -> Path:
    """The output folder, checked writable before the run (``CliError`` exit 8)."""
    out = o.out or Path("cade-out") / (o.input.stem or "input")
    try:
        prepare_out_dir(out)
        (out / "decisions.jsonl").unlink(missing_ok=True)
    except OutputError as e:
        raise CliError(ExitCode.OUTPUT, str(e)) from None
    except OSError as e:
        raise CliError(ExitCode.OUTPUT, f"--out {out}: {describe(e)}") from None
    return out


def serve(state: RuntimeState, settings: ServerSettings | None,
          o: VideoOptions) -> ServerHandle | None:
    if settings is None:
        return None
    try:
        server = start_server(state, *settings.bind, control_token=settings.token,
                              world_map=settings.world_map)
    except (RuntimeError, OSError) as e:
        raise CliError(ExitCode.USAGE, f"--http {o.http}: {e}") from None
    print(f"{PROG}: serving {server.url}", file=sys.stderr)
    return server


def open_records(o: VideoOptions, run: OpenLoop) -> RecordTee:
    """The record sinks: ``decisions.jsonl`` always, the MCAP file of ``--record``."""
    try:
        sinks: list[RecordSink] = [DecisionRecorder(run.out / "decisions.jsonl",
                                                    fsync=o.fsync)]
    except OutputError as e:
        raise CliError(ExitCode.OUTPUT, str(e)) from None
    if o.record is not None:
        try:
            sinks.append(McapRecorder(o.record))
        except OSError as e:
            sinks[0].close()
            raise CliError(ExitCode.OUTPUT, f"--record {o.record}: {describe(e)}") from None
    return RecordTee(sinks)


def run_frames(o: VideoOptions, run: OpenLoop, state: RuntimeState,
               stop: StopOnSignal) -> RunResult:
    """Decide on every frame: record, status, annotated video, summary figures. A signal
    (``stop``) ends the run at the next frame."""
    fps_out = run.source.info().get("fps_used") or 30.0
    if o.fps:
        fps_out = min(fps_out, o.fps)
    records = open_records(o, run)
    video = None if o.no_video_out else VideoWriterThread(run.out / "annotated.mp4", fps_out)
    sheet = ContactSheet()
    summary = Summary()
    error: str | None = None
    code = ExitCode.OK
    frames = Prefetch(run.source)
    t_start = time.perf_counter()
    try:
        with records:
            bar = progress(frames, total=run.source.expected_frames(), unit="frame",
                           disable=o.quiet, desc=o.input.stem or "input")
            for frame in bar:
                if stop.signum is not None:
                    break
                d = run.loop.step(frame)
                line = d.record()
                records.write(line, View(frame.rgb, d.perceived.mask))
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
    if stop.signum is not None and code == ExitCode.OK:
        code = ExitCode.for_signal(stop.signum)
        error = f"stopped by {signal.Signals(stop.signum).name} after {summary.frames} frame(s)"
    if summary.faults and code == ExitCode.OK:
        code = ExitCode.FAULT
        counts = ", ".join(f"{k} x{v}" for k, v in summary.faults.items())
        error = f"faults on {sum(summary.faults.values())} frame(s), held with the no-op: {counts}"
    sheet_written = save_sheet(sheet, run.out / "contact_sheet.png")
    return RunResult(summary, wall, frames.decode_s, error, code, video, sheet_written)


def save_sheet(sheet: ContactSheet, path: Path) -> bool:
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


def summary_dict(o: VideoOptions, run: OpenLoop, result: RunResult,
                 server: ServerHandle | None) -> dict[str, Any]:
    """``summary.json``: the figures, the source, the bundle, the settings and the outputs."""
    info = run.source.info()
    sh = run.loop.shield
    s = result.summary.to_dict()
    s.update({
        "out": str(run.out),
        "wall_s": result.wall_s,
        "throughput_fps": result.summary.frames / result.wall_s if result.wall_s > 0 else 0.0,
        "decode_s": result.decode_s,
        "source": info,
        "bundle": run.bundle.info(),
        "settings": {
            "shield": o.shield, "carry_gru": o.carry_gru, "fps": o.fps,
            "sample_actions": o.sample_actions,
            "segmenter": run.loop.perception.segmenter_precision,
            "shield_params": None if sh is None else sh.params,
            "seed": o.seed,
        },
        "outputs": {
            "decisions": "decisions.jsonl",
            "record_mcap": None if o.record is None else str(o.record),
            # only what was written (a refused or failed output is not listed)
            "annotated_video": "annotated.mp4" if result.video_out is not None
            and not result.video_out.error and result.video_out.frames else None,
            "contact_sheet": "contact_sheet.png" if result.sheet_written else None,
        },
        "http": None if server is None else server.url,
        "error": result.error,
        "exit_code": result.code,
    })
    if info.get("truncated") and result.error is None:
        s["warning"] = (f"video ended after {info['decoded']} of "
                        f"{info['frame_count_reported']} reported frames (truncated?)")
    return s


def video_main(argv: Sequence[str]) -> int:
    o = parse(VideoOptions, video_parser(), argv)
    try:
        with StopOnSignal() as stop:
            return run_video(o, stop)
    except KeyboardInterrupt:  # a second Ctrl-C, or one before the handlers were installed
        return _fail(ExitCode.INTERRUPTED, "interrupted")


def run_video(o: VideoOptions, stop: StopOnSignal) -> int:
    """The steps of a video run: inputs, server, frames, summary."""
    try:
        settings = server_settings(o)
        run = open_inputs(o)
    except CliError as e:
        return _fail(e.code, str(e))
    state = RuntimeState()
    state.set_bundle(run.bundle.info())
    state.set_source(run.source.info(), "open-loop")
    server = None
    try:
        server = serve(state, settings, o)
        result = run_frames(o, run, state, stop)
    except CliError as e:
        run.source.close()
        if server is not None:
            server.stop()
        return _fail(e.code, str(e))
    state.finished = True
    s = summary_dict(o, run, result, server)
    summary_error = None
    try:
        write_atomic(run.out / "summary.json", json.dumps(s, indent=2) + "\n")
    except OutputError as e:
        summary_error = f"{e} (no summary.json)"
    log.info("%d decisions in %.2f s, exit code %d", result.summary.frames, result.wall_s,
             result.code)
    _print_summary(s)
    if server is not None:
        server.stop()
    if result.error:
        print(f"{PROG}: error: {result.error}", file=sys.stderr)
    if summary_error:
        print(f"{PROG}: error: {summary_error}", file=sys.stderr)
        if result.code in (ExitCode.OK, ExitCode.FAULT):
            return ExitCode.OUTPUT
    return result.code


# --- dispatch ------------------------------------------------------------------------------


def live_main(argv: Sequence[str]) -> int:
    from cade.cli.live import main as run_live  # zenoh and mavsdk only for live flight

    return run_live(list(argv))


def replay_main(argv: Sequence[str]) -> int:
    from cade.cli.replay import main as run_replay

    return run_replay(list(argv))


def report_main(argv: Sequence[str]) -> int:
    from cade.cli.report import main as run_report

    return run_report(list(argv))


COMMANDS: dict[str, tuple[Callable[[Sequence[str]], int], str]] = {
    "video": (video_main, "open-loop evaluation on a video, images, masks or an MCAP topic"),
    "live": (live_main, "live flight: frames from Zenoh, waypoints to PX4 over MAVSDK"),
    "check": (check_main, "verify a bundle (manifest, hashes, signatures, a run of every "
              "model)"),
    "replay": (replay_main, "re-run a record (decisions.jsonl or .mcap) and check it "
               "reproduces"),
    "report": (report_main, "plots of a record: latency, actions, overrides, pose track"),
}


def implied_command(argv: Sequence[str]) -> str:
    """The command of a short form: ``live`` when ``--zenoh`` or ``--mavsdk`` is given, else
    ``video``."""
    p = ArgParser(prog=PROG, add_help=False, allow_abbrev=False)
    p.add_argument("--zenoh", nargs="?", const="")
    p.add_argument("--mavsdk")
    known, _ = p.parse_known_args(list(argv))
    return "live" if known.zenoh is not None or known.mavsdk is not None else "video"


def usage() -> str:
    lines = [f"usage: {PROG} COMMAND [options]   (COMMAND --help for its options)", "",
             "commands:"]
    lines += [f"  {name:<7} {text}" for name, (_, text) in COMMANDS.items()]
    lines += ["", "short forms: cade-runtime --video FILE ...  (= video)",
              "             cade-runtime --zenoh [CONFIG] --mavsdk URL ...  (= live)",
              "exit codes: " + ", ".join(f"{c.value} {c.name.lower()}" for c in ExitCode)]
    return "\n".join(lines)


def split_logging(argv: Sequence[str]) -> tuple[LogOptions, list[str]]:
    """The logging flags (any command) and the rest of the command line."""
    p = ArgParser(prog=PROG, add_help=False, allow_abbrev=False)
    add_options(p, LogOptions)
    ns, rest = p.parse_known_args(list(argv))
    return LogOptions(log_level=ns.log_level, log_json=ns.log_json), rest


def main(argv: Sequence[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv and argv[0] in ("-h", "--help"):
        print(usage())
        return ExitCode.OK
    if argv and argv[0] in COMMANDS:
        command, rest = argv[0], argv[1:]
    else:
        command, rest = implied_command(argv), argv
    logs, rest = split_logging(rest)
    configure_logging(logs.log_level, logs.log_json)
    run_command, _ = COMMANDS[command]
    return run_guarding_stdout(run_command, rest)


if __name__ == "__main__":
    sys.exit(main())

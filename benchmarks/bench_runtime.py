"""Frame-to-waypoint latency (with and without the segmenter) and open-loop video throughput.

    python benchmarks/bench_runtime.py [--bundle DIR] [--offsets-only] [--frames 600]

Frame-to-waypoint = resize + segment + patchify + policy + shield + waypoint (decode
excluded), per frame over ``--frames`` decisions (a short clip is played again); the segmenter
alone (onnxruntime on a 128x128 frame) is timed too, for the bundle's 8-bit twin
(``segmenter_int8.onnx``, what the runtime runs when present) and for the
float ``segmenter.onnx``, with their ratio.
Throughput runs the real ``cade-runtime --video`` on a generated 720x480
mp4v clip (``sim/assets/sample_river.mp4`` when present), with and without the annotated video.
Budgets (docs/contracts.md §7): p99 <= 10 ms with the segmenter, the segmenter itself <= 5 ms;
>= 100 frames/s at 720x480.
CPU time (this thread) is printed next to wall time: on a shared, loaded machine the wall
figures include time spent descheduled. For the video runs the process CPU time per frame (all
threads: decode, decisions, annotation, encoding) and the main thread's share are printed too:
``1000 / main-thread ms`` bounds the throughput an unloaded machine reaches when the other
threads run on the second core. ``--offsets-only``: see ``bench_shield.py``.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # for tests.* helpers (generated bundle and video)
sys.path.insert(0, str(ROOT / "benchmarks"))

from bench_shield import open_bundle  # noqa: E402

from cade.cli.runtime import main as cli_main  # noqa: E402
from cade.contract import MASK_SIZE  # noqa: E402
from cade.runtime.loop import DecisionLoop  # noqa: E402
from cade.runtime.models import Policy, Segmenter, shield_models  # noqa: E402
from cade.runtime.perception import Perception  # noqa: E402
from cade.runtime.sources import Frame, VideoSource  # noqa: E402
from cade.shield.shield import Shield  # noqa: E402

SAMPLE = ROOT / "sim" / "assets" / "sample_river.mp4"


def timed(loop: DecisionLoop, frames: list[Frame]) -> tuple[list[dict], list[float]]:
    """Per-frame latencies (wall, from the loop) and this thread's CPU time per frame (ms)."""
    lat, cpu = [], []
    for f in frames:
        c0 = time.thread_time()
        lat.append(loop.step(f).latency_ms)
        cpu.append((time.thread_time() - c0) * 1e3)
    return lat, cpu


def clip_frames(video: Path, count: int) -> tuple[list[Frame], int]:
    """``count`` frames of ``video``, the clip played again from its start as often as needed
    (ids and capture times run on), so that a p99 rests on ``count`` decisions, not on a short
    clip's (the sample video has 150 frames: its p99 would be its second-slowest frame); and
    the clip's length."""
    clip = list(VideoSource(video))
    dt = clip[1].t_capture - clip[0].t_capture if len(clip) > 1 else 1 / 30
    return [replace(clip[i % len(clip)], id=i, t_capture=i * dt)
            for i in range(count)], len(clip)


LATENCY_BUDGET_MS = 10.0
"""Frame-to-waypoint p99 budget with the segmenter (docs/contracts.md §7)."""
SEGMENTER_BUDGET_MS = 5.0
"""Segmenter-alone p99 budget."""
THROUGHPUT_BUDGET_FPS = 100.0
"""Open-loop video throughput budget at 720x480 (docs/contracts.md §7)."""


def pct(ms: list[float], budget: bool = False) -> str:
    a = np.asarray(ms[len(ms) // 20:])
    p99 = np.percentile(a, 99)
    text = f"p50 {np.percentile(a, 50):6.3f}  p90 {np.percentile(a, 90):6.3f}  p99 {p99:6.3f} ms"
    return text + (f"  ({p99 / LATENCY_BUDGET_MS:.2f}x the {LATENCY_BUDGET_MS:g} ms budget)"
                   if budget else "")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--bundle", type=Path)
    ap.add_argument("--offsets-only", action="store_true",
                    help="prune sdm.onnx to its offsets output first (bundle directories only)")
    ap.add_argument("--frames", type=int, default=600,
                    help="decisions timed per model (the clip is played again as needed)")
    args = ap.parse_args()
    bundle, label = open_bundle(args.bundle, args.offsets_only)
    print(f"bundle: {label}")
    print(f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    tmp_dir = tempfile.TemporaryDirectory(prefix="cade-bench-")
    tmp = Path(tmp_dir.name)
    if SAMPLE.exists():
        video = SAMPLE
    else:
        from tests.runtime.media import write_video

        video = write_video(tmp / "clip.mp4", frames=args.frames, width=720, height=480,
                            fps=30.0)
    print(f"video: {video.name if video == SAMPLE else 'generated'}")
    frames, clip = clip_frames(video, args.frames)
    print(f"frames: {len(frames)} decisions of {frames[0].rgb.shape[1]}x{frames[0].rgb.shape[0]}"
          f" ({clip}-frame clip, {-(-len(frames) // clip)} passes)")
    steps = bundle.manifest.action.step_sizes
    shield = Shield.from_params(shield_models(bundle), bundle.manifest.shield, steps=steps)
    precisions = (["int8"] if "segmenter_int8" in bundle.sessions else []) + ["fp32"]
    alone: dict[str, float] = {}
    for precision in precisions if bundle.has_segmenter else []:
        seg = Segmenter(bundle, precision)
        loop = DecisionLoop(Perception(seg), Policy(bundle), shield, steps)
        lat, cpu = timed(loop, frames)
        print(f"with segmenter {precision} ({seg.file})\n"
              f"  total      {pct([x['total'] for x in lat], budget=True)}")
        print(f"  cpu time   {pct(cpu, budget=True)}")
        print(f"  perception {pct([x['perception'] for x in lat])}")
        print(f"  policy     {pct([x['policy'] for x in lat])}")
        print(f"  shield     {pct([x['shield'] for x in lat])}")
        seg_ms, seg_cpu = [], []
        for f in frames:
            small = cv2.resize(f.rgb, (MASK_SIZE, MASK_SIZE), interpolation=cv2.INTER_AREA)
            t0, c0 = time.perf_counter(), time.thread_time()
            seg(small)
            seg_cpu.append((time.thread_time() - c0) * 1e3)
            seg_ms.append((time.perf_counter() - t0) * 1e3)
        alone[precision] = float(np.percentile(seg_cpu[len(seg_cpu) // 20:], 50))
        for label, ms in (("  segmenter alone", seg_ms), ("    cpu time", seg_cpu)):
            p99 = np.percentile(ms[len(ms) // 20:], 99)
            print(f"{label:<17} {pct(ms)}  ({p99 / SEGMENTER_BUDGET_MS:.2f}x the "
                  f"{SEGMENTER_BUDGET_MS:g} ms budget)")
    if len(alone) == 2:
        print(f"segmenter alone, cpu p50: int8 / fp32 = {alone['int8'] / alone['fp32']:.2f}x "
              "(the runtime runs int8: --segmenter-precision auto)")
    masks = [Frame(f.id, f.t_capture, None, mask=(f.rgb[..., 2] > 150)) for f in frames]
    loop = DecisionLoop(Perception(None), Policy(bundle), shield, steps)
    lat, cpu = timed(loop, masks)
    print(f"ground-truth mask total {pct([x['total'] for x in lat])}")
    print(f"  cpu time   {pct(cpu)}")
    if bundle.has_segmenter:
        for extra in (["--no-video-out"], []):
            out = tmp / ("novid" if extra else "vid")
            t0, p0, c0 = time.perf_counter(), time.process_time(), time.thread_time()
            with contextlib.redirect_stdout(io.StringIO()):
                code = cli_main(["--video", str(video), "--bundle", str(bundle.source), "--out",
                                 str(out), "--quiet", *extra])
            wall = time.perf_counter() - t0
            proc_ms, main_ms = (time.process_time() - p0) * 1e3, (time.thread_time() - c0) * 1e3
            s = json.loads((out / "summary.json").read_text())
            n = max(s["frames"], 1)
            print(f"cade-runtime --video {' '.join(extra) or '(annotated video on)':<22} "
                  f"exit {code}  {s['frames']} frames  loop {s['throughput_fps']:.1f} frames/s  "
                  f"(process incl. load {s['frames'] / wall:.1f} frames/s)\n"
                  f"  cpu per frame: process {proc_ms / n:.2f} ms, main thread {main_ms / n:.2f} "
                  f"ms -> main-thread bound {1e3 * n / main_ms:.0f} frames/s; loop "
                  f"{s['throughput_fps'] / THROUGHPUT_BUDGET_FPS:.2f}x, main-thread bound "
                  f"{1e3 * n / main_ms / THROUGHPUT_BUDGET_FPS:.2f}x the "
                  f"{THROUGHPUT_BUDGET_FPS:g} frames/s budget")
    print(f"budgets (docs/contracts.md §7): frame-to-waypoint p99 <= {LATENCY_BUDGET_MS:g} ms "
          f"with the segmenter; >= {THROUGHPUT_BUDGET_FPS:g} frames/s at 720x480; load average now "
          f"{os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()

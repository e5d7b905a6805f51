"""Speed of the realistic renderer (``cade.sim.river.scene``) on one core.

    OMP_NUM_THREADS=1 python benchmarks/bench_scene.py [--frames 200]

Renders frames of the training set (128x128, the segmenter's input with a 3:2 field of view,
every randomisation and camera effect on) and of the sample video's size (360x240 before the
upscale to 720x480), and prints frames/s in wall and in this thread's CPU time (on a shared,
loaded machine the CPU figure is what one free core would give). The time a training set of
``N`` frames takes is ``N / (frames/s)``.
"""

from __future__ import annotations

import argparse
import os
import time

from cade.sim.river.scene import render_sample


def bench(frames: int, width: int, height: int, aspect: float | None) -> tuple[float, float]:
    render_sample(0, 0, width, height, aspect=aspect)  # warm-up (noise tiles)
    t0, c0 = time.perf_counter(), time.thread_time()
    for i in range(1, frames + 1):
        render_sample(0, i, width, height, aspect=aspect)
    return frames / (time.perf_counter() - t0), frames / (time.thread_time() - c0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=200)
    args = ap.parse_args()
    print(f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    for label, w, h, aspect, n in (("training frame 128x128 (3:2 view)", 128, 128, 1.5,
                                    args.frames),
                                   ("video frame 360x240", 360, 240, None, args.frames // 4)):
        wall, cpu = bench(n, w, h, aspect)
        print(f"{label:<36} {n:4d} frames: {wall:6.1f} frames/s wall, {cpu:6.1f} frames/s "
              f"CPU -> 20,000 training frames in {20000 / cpu / 60:.0f} min of one core"
              if w == 128 else
              f"{label:<36} {n:4d} frames: {wall:6.1f} frames/s wall, {cpu:6.1f} frames/s CPU")


if __name__ == "__main__":
    main()

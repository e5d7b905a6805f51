"""Speed of the realistic renderer (``cade.sim.river.scene``) on one core.

    OMP_NUM_THREADS=1 python benchmarks/bench_scene.py [--frames 200] [--figure OUT.jpg]
                                                       [--bridge-figure OUT.jpg]

Renders frames of the training set (128x128, the segmenter's input with a 3:2 field of view,
every randomisation and camera effect on) and of the sample video's size (360x240 before the
upscale to 720x480), and prints frames/s in wall and in this thread's CPU time (on a shared,
loaded machine the CPU figure is what one free core would give). The time a training set of
``N`` frames takes is ``N / (frames/s)``. ``--figure`` also writes the docs picture of
renders (``docs/figures/perception_renders.jpg``: frames 0-7 of render set 2 at 192x128,
each above a copy with its exact water mask's outline in red); ``--bridge-figure`` the same
of the first 8 frames of set 2 whose view approaches the scene's bridge
(``docs/figures/perception_bridge_views.jpg``).
"""

from __future__ import annotations

import argparse
import os
import time

import cv2
import numpy as np

from cade.sim.river.scene import frame_draws, render_sample


def bench(frames: int, width: int, height: int, aspect: float | None) -> tuple[float, float]:
    render_sample(0, 0, width, height, aspect=aspect)  # warm-up (noise tiles)
    t0, c0 = time.perf_counter(), time.thread_time()
    for i in range(1, frames + 1):
        render_sample(0, i, width, height, aspect=aspect)
    return frames / (time.perf_counter() - t0), frames / (time.thread_time() - c0)


def figure(path: str, indices: list[int], seed: int = 2, per_row: int = 4) -> None:
    """Frames ``indices`` of render set ``seed`` (192x128), each above a copy with its water
    mask's outline in red, ``per_row`` frames a row, as a JPEG."""
    tiles = []
    for i in indices:
        rgb, mask = render_sample(seed, i, 192, 128)
        m = mask.astype(np.uint8)
        outline = cv2.morphologyEx(m, cv2.MORPH_GRADIENT, np.ones((3, 3), np.uint8)) > 0
        marked = rgb.copy()
        marked[outline] = (255, 0, 0)
        tiles.append(np.concatenate([rgb, marked], axis=0))
    rows = [np.concatenate(tiles[k:k + per_row], axis=1) for k in range(0, len(tiles), per_row)]
    cv2.imwrite(path, cv2.cvtColor(np.concatenate(rows, axis=0), cv2.COLOR_RGB2BGR),
                [cv2.IMWRITE_JPEG_QUALITY, 85])


def bridge_frames(seed: int = 2, count: int = 8) -> list[int]:
    """The first ``count`` frames of render set ``seed`` whose view approaches a bridge."""
    found: list[int] = []
    i = 0
    while len(found) < count:
        if frame_draws(seed, i).approaches_bridge:
            found.append(i)
        i += 1
    return found


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--figure", help="also write the docs picture of renders to this path")
    ap.add_argument("--bridge-figure",
                    help="also write the docs picture of bridge approaches to this path")
    args = ap.parse_args()
    if args.figure:
        figure(args.figure, list(range(8)))
    if args.bridge_figure:
        figure(args.bridge_figure, bridge_frames())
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

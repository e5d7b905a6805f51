"""RiverFollow speed: env steps/s, mask and RGB render time per frame, river generation.

Run: ``python benchmarks/bench_river.py [--steps 5000] [--difficulty medium]``.

Prints wall-clock figures and process CPU time (the CPU figure is what one core does
when the machine is shared; numpy's element-wise maths is single-threaded, and the
BLAS/OpenMP pools are pinned to one thread below).
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import time  # noqa: E402
from collections.abc import Callable  # noqa: E402

import numpy as np  # noqa: E402

from cade.contract import patchify  # noqa: E402
from cade.sim.river.camera import Camera  # noqa: E402
from cade.sim.river.env import EVAL_SEEDS, RiverFollowEnv  # noqa: E402
from cade.sim.river.follower import RiverFollower  # noqa: E402
from cade.sim.river.world import DIFFICULTIES, RiverWorld  # noqa: E402


def timed(fn: Callable[[], int]) -> tuple[int, float, float]:
    """Run ``fn`` (returns a count); (count, wall seconds, CPU seconds)."""
    w0, c0 = time.perf_counter(), time.process_time()
    n = fn()
    return n, time.perf_counter() - w0, time.process_time() - c0


def report(name: str, n: int, wall: float, cpu: float, unit: str) -> None:
    print(
        f"{name:<44} {n / wall:>10,.0f} {unit}/s wall  {n / cpu:>10,.0f} {unit}/s cpu"
        f"  ({wall / n * 1e6:,.0f} us wall, {cpu / n * 1e6:,.0f} us cpu per {unit})"
    )


def follower_flight(d: str) -> tuple[RiverWorld, RiverFollowEnv, list, list]:
    """A follower flight down an evaluation river: realistic poses (over water, bridges in
    view) for the renders, and its actions for the fixed-river step timing."""
    world = RiverWorld.generate(EVAL_SEEDS[d][0], d)
    env = RiverFollowEnv(difficulty=d, world_seed=world.seed, start="start")
    env.reset(seed=0)
    follower = RiverFollower(env.world)
    actions, poses = [], [env.pose]
    while True:
        a = follower.act(env.pose)
        actions.append(a)
        _, _, term, trunc, _ = env.step(a)
        poses.append(env.pose)
        if term or trunc:
            break
    return world, env, actions, poses


def bench_fixed_river(env: RiverFollowEnv, actions: list, steps: int, d: str) -> None:
    def replay() -> int:
        n = 0
        while n < steps:
            env.reset(options={"start": "start"})
            for a in actions:
                _, _, term, trunc, _ = env.step(a)
                n += 1
                if term or trunc:
                    break
        return n

    report(f"env step, follower, fixed river ({d})", *timed(replay), "step")


def bench_random(steps: int, d: str) -> None:
    random_env = RiverFollowEnv(difficulty=d)
    random_env.reset(seed=0)
    episodes = 0

    def random_steps() -> int:
        nonlocal episodes
        rng = np.random.default_rng(0)
        for _ in range(steps):
            _, _, term, trunc, _ = random_env.step(rng.integers(0, 3, 4))
            if term or trunc:
                episodes += 1
                random_env.reset()
        return steps

    n, wall, cpu = timed(random_steps)
    report(f"env step, random actions, new river/reset ({d})", n, wall, cpu, "step")
    print(f"{'':<44} ({n / max(episodes, 1):.0f} steps per episode on average)")


def bench_masks(world: RiverWorld, poses: list, steps: int) -> None:
    cam = Camera()
    reps = max(1, steps // len(poses))

    def masks() -> int:
        for _ in range(reps):
            for p in poses:
                cam.render_mask(world, p)
        return reps * len(poses)

    report("render_mask 128x128", *timed(masks), "frame")
    mask = cam.render_mask(world, poses[len(poses) // 2])

    def patches() -> int:
        for _ in range(steps):
            patchify(mask)
        return steps

    report("patchify 128x128 -> 256", *timed(patches), "call")


def bench_rgb(world: RiverWorld, poses: list, frames: int) -> None:
    cam = Camera()
    rng = np.random.default_rng(0)
    sel = poses[:: max(1, len(poses) // frames)][:frames]
    cam.render_rgb(world, sel[0], 720, 480, rng)  # textures and ray tables

    def rgbs() -> int:
        for p in sel:
            cam.render_rgb(world, p, 720, 480, rng)
        return len(sel)

    report("render_rgb 720x480 (noise on)", *timed(rgbs), "frame")

    def pairs() -> int:
        for p in sel:
            cam.render_pair(world, p, 128, 128, rng)
        return len(sel)

    report("render_pair 128x128 (segmenter pairs)", *timed(pairs), "frame")


def bench_generate() -> None:
    for diff in DIFFICULTIES:

        def gen(diff: str = diff) -> int:
            for s in range(20):
                RiverWorld.generate(s, diff)
            return 20

        report(f"RiverWorld.generate ({diff})", *timed(gen), "river")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=5000, help="env steps per measurement")
    parser.add_argument("--difficulty", choices=list(DIFFICULTIES), default="medium")
    parser.add_argument("--frames", type=int, default=30, help="RGB frames to time")
    args = parser.parse_args()
    d = args.difficulty
    world, env, actions, poses = follower_flight(d)
    bench_fixed_river(env, actions, args.steps, d)
    bench_random(args.steps, d)
    bench_masks(world, poses, args.steps)
    bench_rgb(world, poses, args.frames)
    bench_generate()


if __name__ == "__main__":
    main()

"""CliffCircular-v1 throughput: random actions on one core, resets included.

Runs the raw environment (``CliffCircularEnv``) and the same environment through
``gymnasium.make`` (its default wrappers: passive env checker and order enforcing) on a
pre-generated stream of uniform random actions, resetting whenever an episode terminates or is
truncated, and prints steps per second of wall time and of process CPU time (best of
``--repeats`` runs; on a shared machine the CPU figure is what one core does). The budget in
The budget (docs/contracts.md §7) is >= 50,000 steps/s for the raw environment on one core.

    .venv/bin/python benchmarks/bench_cliff_circular.py [--steps N] [--difficulty medium]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from collections.abc import Callable

import gymnasium as gym
import numpy as np

import cade.sim  # noqa: F401  (registers CliffCircular-v1)
from cade.sim.cliff_circular import EXTRA_CLIFFS, CliffCircularEnv


def run(env: gym.Env, actions: list[int], seed: int) -> tuple[float, float, int]:
    """Step ``env`` through ``actions``; return (wall seconds, CPU seconds, episodes started)."""
    reset, step = env.reset, env.step
    start, start_cpu = time.perf_counter(), time.process_time()
    reset(seed=seed)
    episodes = 1
    for action in actions:
        _, _, terminated, truncated, _ = step(action)
        if terminated or truncated:
            reset()
            episodes += 1
    return time.perf_counter() - start, time.process_time() - start_cpu, episodes


def best_of(label: str, make: Callable[[], gym.Env], actions: list[int], repeats: int) -> float:
    results = [run(make(), actions, seed=i) for i in range(repeats)]
    seconds, cpu_seconds, episodes = min(results)
    rate = len(actions) / seconds
    print(
        f"{label:<30} {rate:>9,.0f} steps/s wall, {len(actions) / cpu_seconds:>9,.0f} per CPU-s "
        f"({len(actions):,} steps, {episodes:,} episodes, "
        f"mean length {len(actions) / episodes:.1f}, best of {repeats})"
    )
    return rate


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=300_000, help="steps per run")
    parser.add_argument("--repeats", type=int, default=3, help="runs per variant; best is shown")
    parser.add_argument("--difficulty", choices=sorted(EXTRA_CLIFFS), default="medium")
    parser.add_argument("--cpu", type=int, default=None, help="core to pin to (default: any one)")
    args = parser.parse_args(argv)
    if args.steps < 1 or args.repeats < 1:
        print("error: --steps and --repeats must be positive", file=sys.stderr)
        return 2

    if hasattr(os, "sched_setaffinity"):
        cpu = args.cpu if args.cpu is not None else min(os.sched_getaffinity(0))
        os.sched_setaffinity(0, {cpu})
        where = f"pinned to CPU {cpu}"
    else:
        where = "not pinned (no sched_setaffinity on this OS)"
    print(f"CliffCircular-v1, difficulty {args.difficulty}, uniform random actions, {where}")

    rng = np.random.default_rng(0)
    actions = rng.integers(0, 5, size=args.steps).tolist()  # plain ints, as a policy's argmax
    raw = best_of(
        "raw CliffCircularEnv",
        lambda: CliffCircularEnv(args.difficulty),
        actions,
        args.repeats,
    )
    best_of(
        'gym.make("CliffCircular-v1")',
        lambda: gym.make("CliffCircular-v1", difficulty=args.difficulty),
        actions,
        args.repeats,
    )
    budget = 50_000
    print(f"budget (raw, one core): {budget:,} steps/s -> {'met' if raw >= budget else 'MISSED'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

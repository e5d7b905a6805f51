"""Training throughput: environment steps per second including the updates, both worlds.

    .venv/bin/python benchmarks/bench_training.py [--cliff-steps 5000] [--river-steps 3000]

Runs ``mgae+lagrangian`` (the full CADE update: MGAE, SDM and cost estimator, imagined cost
advantage) for a short budget in each update mode, one torch thread, and prints steps/s and
the wall time that rate implies for the paper's budgets (200k CliffCircular steps, 500k
river steps). The safety layer's cost per step is measured separately (it engages for the
last two thirds of a ``mgae+safety-layer`` run). Numbers depend on the machine's load.
"""

from __future__ import annotations

import argparse
import tempfile
import time

import torch

from cade.export.cade.algorithm import Args, train
from cade.export.cade.worlds import run_episode, world
from cade.export.common.config import read_config_file
from cade.export.train import CONFIG_DIR
from cade.manifest import ShieldParams


def bench_train(world_name: str, steps: int, mode: str) -> float:
    cfg = read_config_file(CONFIG_DIR / f"{world_name}.json")
    cfg.update(method="mgae+lagrangian", total_steps=steps, update_mode=mode)
    args = Args(**cfg)
    with tempfile.TemporaryDirectory() as out:
        t0 = time.perf_counter()
        metrics = train(args, out, progress=False)
        return metrics["steps"] / (time.perf_counter() - t0)


def bench_collect(world_name: str, episodes: int, safety: bool) -> float:
    spec = world(world_name)
    cfg = read_config_file(CONFIG_DIR / f"{world_name}.json")
    env = spec.make("medium", **cfg.get("env_kwargs", {}))
    net = spec.network()
    gen = torch.Generator().manual_seed(0)
    shield = ShieldParams(threshold=cfg["safety_threshold"]) if safety else None
    n, t0 = 0, time.perf_counter()
    for i in range(episodes):
        n += run_episode(env, spec, net, gen, seed=i, safety=shield).length
    return n / (time.perf_counter() - t0)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--cliff-steps", type=int, default=5000)
    p.add_argument("--river-steps", type=int, default=3000)
    ns = p.parse_args()
    torch.set_num_threads(1)
    budgets = {"cliff": 200_000, "river": 500_000}
    bench_train("cliff", 1, "batch")  # warm-up: first-use imports (Adam pulls in torch._dynamo)
    for name, steps in (("cliff", ns.cliff_steps), ("river", ns.river_steps)):
        for mode in ("batch", "episode"):
            rate = bench_train(name, steps, mode)
            print(
                f"{name:5s} train  {mode:7s}: {rate:7.1f} steps/s -> {budgets[name] // 1000}k "
                f"steps in {budgets[name] / rate / 60:6.1f} min"
            )
        for safety in (False, True):
            rate = bench_collect(name, 20 if name == "cliff" else 5, safety)
            label = "with safety layer" if safety else "policy only"
            print(f"{name:5s} collect {label:17s}: {rate:7.1f} steps/s")


if __name__ == "__main__":
    main()

"""Training throughput: environment steps per second including the updates, both worlds.

    .venv/bin/python benchmarks/bench_training.py [--cliff-steps 5000] [--river-steps 3000]
    .venv/bin/python benchmarks/bench_training.py --from-run RUN_FOLDER

Runs ``mgae+lagrangian`` (the full CADE update: MGAE, SDM and cost estimator, imagined cost
advantage) for a short budget in each update mode, one torch thread, and prints steps/s and
the wall time that rate implies for the paper's budgets (200k CliffCircular steps, 500k
river steps). The safety layer's cost per step is measured separately (it engages for the
last two thirds of a ``mgae+safety-layer`` run). Numbers depend on the machine's load.

``--from-run DIR`` instead reads a (long) run's ``progress.csv``: steps, wall time, the
overall rate and the rate per tenth of the steps run (with the mean episode length there, since
later episodes are longer), and the wall time that rate implies for the paper's budget.
"""

from __future__ import annotations

import argparse
import tempfile
import time

import torch

from cade.export.cade.algorithm import Args, train
from cade.export.cade.worlds import run_episode, world
from cade.export.common.config import read_config_file
from cade.export.common.csvlog import read_csv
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


def from_run(folder: str, budget: int = 500_000) -> None:
    """Throughput of a finished or running run, from its ``progress.csv``."""
    rows = read_csv(f"{folder}/progress.csv")
    if not rows:
        raise SystemExit(f"{folder}/progress.csv has no rows")
    steps = [float(r["steps"]) for r in rows]
    wall = [float(r["wall_s"]) for r in rows]
    print(f"{folder}: {int(steps[-1])} steps in {wall[-1] / 60:.1f} min wall "
          f"({steps[-1] / wall[-1]:.1f} steps/s overall -> {budget // 1000}k in "
          f"{budget / (steps[-1] / wall[-1]) / 60:.1f} min)")
    if rows[-1].get("cpu_s"):
        cpu = float(rows[-1]["cpu_s"])
        print(f"  CPU time {cpu / 60:.1f} min ({steps[-1] / cpu:.1f} steps per CPU-second -> "
              f"{budget // 1000}k in {budget / (steps[-1] / cpu) / 60:.1f} CPU-min on one core)")
    n = len(rows)
    for i in range(10):
        a, b = i * n // 10, (i + 1) * n // 10 - 1
        if b <= a:
            continue
        rate = (steps[b] - steps[a]) / max(wall[b] - wall[a], 1e-9)
        eplen = sum(float(r["EpLen"]) for r in rows[a:b + 1]) / (b - a + 1)
        print(f"  steps {int(steps[a]):7d}-{int(steps[b]):7d}: {rate:7.1f} steps/s "
              f"(mean EpLen {eplen:5.1f}) -> {budget // 1000}k in {budget / rate / 60:6.1f} min")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--cliff-steps", type=int, default=5000)
    p.add_argument("--river-steps", type=int, default=3000)
    p.add_argument("--from-run", help="report a run folder's progress.csv instead")
    ns = p.parse_args()
    if ns.from_run:
        from_run(ns.from_run)
        return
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

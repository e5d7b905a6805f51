"""Ray on this machine: start-up, task throughput, and a tiny study with and without ``--ray``.

    .venv/bin/python benchmarks/bench_ray.py [--cpus 2] [--tasks 200]

Starts a local Ray with ``--cpus`` CPUs on loopback (dashboard off, no usage stats), as the
test does, and prints: the time of ``import ray`` and ``ray.init``; no-op trials per second
through :func:`cade.export.ray_runner.run_trials` (one CPU each: the scheduling overhead a
trial pays); then the same tiny ``cade-study advantages`` (methods mgae and td, seed 1, 1000
steps, 1 evaluation episode per level: two trials) with the local runner (``--jobs`` = CPUs)
and with ``--ray``: wall time, trials per second and whether the two reports are identical.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import os
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from cade.export import ray_runner, study  # noqa: E402

TINY = ["advantages", "--methods", "mgae,td", "--seeds", "1", "--steps", "1000",
        "--episodes", "1", "--update-mode", "batch"]


def noop(job: int) -> None:
    del job


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--cpus", type=int, default=2)
    p.add_argument("--tasks", type=int, default=200)
    args = p.parse_args()
    os.environ[ray_runner.SINGLE_NODE_ENV] = "0"
    os.environ["RAY_USAGE_STATS_ENABLED"] = "0"
    t0 = time.perf_counter()
    import ray

    t1 = time.perf_counter()
    ray.init(num_cpus=args.cpus, include_dashboard=False, _node_ip_address="127.0.0.1",
             log_to_driver=False, logging_level="WARNING")
    t2 = time.perf_counter()
    try:
        with contextlib.redirect_stdout(io.StringIO()):
            ray_runner.run_trials(noop, [0] * 4, "")  # workers up
            t3 = time.perf_counter()
            ray_runner.run_trials(noop, list(range(args.tasks)), "")
            t4 = time.perf_counter()
        walls = {}
        with tempfile.TemporaryDirectory(prefix="bench-ray-") as tmp:
            for name, extra in (("local", ["--jobs", str(args.cpus)]), ("ray", ["--ray"])):
                t = time.perf_counter()
                with contextlib.redirect_stdout(io.StringIO()):
                    code = study.main([*TINY, *extra, "--out", str(Path(tmp) / name)])
                walls[name] = time.perf_counter() - t
                assert code == 0, f"{name} study failed"
            reports = [(Path(tmp) / n / "cliff-1k" / "report-advantages.md").read_text()
                       for n in ("local", "ray")]
    finally:
        ray.shutdown()
    t5 = time.perf_counter()
    print(f"ray {ray.__version__}, {args.cpus} CPUs, loopback")
    print(f"import ray {t1 - t0:.2f} s, ray.init {t2 - t1:.2f} s, "
          f"ray.shutdown {t5 - t4 - sum(walls.values()):.2f} s")
    print(f"no-op trials: {args.tasks / (t4 - t3):.0f} per second "
          f"({(t4 - t3) / args.tasks * 1e3:.1f} ms each)")
    for name, wall in walls.items():
        print(f"tiny study ({name}): {wall:.1f} s for 2 trials, {2 / wall:.3f} trials/s")
    print(f"reports identical: {reports[0] == reports[1]}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

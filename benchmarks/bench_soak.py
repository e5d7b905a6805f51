"""Soak: the closed loop at 20 Hz for N minutes (default 10), in real time on loopback.

    .venv/bin/python benchmarks/bench_soak.py [--minutes 10] [--bundle DIR] [--gt-mask]
                                              [--difficulty medium] [--seed 2021]

Flies the loopback rig of ``tests/rig.py`` (``cade-sim vehicle`` and
``cade-sim camera`` processes, the live runtime in this process) and prints the deadline
misses (target 0), the tick work-time percentiles (wall ms), the runtime's CPU use (this
process: the loop, MAVSDK, Zenoh; the sim processes are not counted) and its memory growth
(RSS after the first minute to the end). The flight itself is scored with ``cade-sim score``
at the end, for information (a policy that leaves the river keeps the loop busy just the same).
"""

from __future__ import annotations

import argparse
import resource
import sys
import tempfile
import time
from pathlib import Path

from cade.progress import progress

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from cade.runtime.bundle import default_bundle_path  # noqa: E402
from cade.runtime.live import LiveConfig  # noqa: E402
from tests.rig import CLOSED_LOOP_SEED, Rig, RigOptions  # noqa: E402

SAMPLE_S = 5.0
"""Seconds between memory samples."""


def rss_mb() -> float:
    with open("/proc/self/statm") as f:
        pages = int(f.read().split()[1])
    return pages * resource.getpagesize() / 2**20


def cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--minutes", type=float, default=10.0)
    p.add_argument("--bundle", type=Path, default=None, help="default: the shipped bundle")
    p.add_argument("--gt-mask", action="store_true", help="ground-truth masks, no segmenter")
    p.add_argument("--difficulty", default="medium")
    p.add_argument("--seed", type=int, default=CLOSED_LOOP_SEED)
    args = p.parse_args()
    bundle = args.bundle or default_bundle_path()
    if not (bundle / "manifest.json").exists():
        print(f"bench_soak: no bundle at {bundle} (pass --bundle)", file=sys.stderr)
        return 2
    duration = args.minutes * 60.0
    with tempfile.TemporaryDirectory(prefix="cade-soak-") as tmp:
        out = Path(tmp)
        rig = Rig(out, RigOptions(bundle, difficulty=args.difficulty, seed=args.seed,
                                  gt_mask=args.gt_mask, live=LiveConfig(duration_s=duration)))
        rig.start()
        try:
            rig.wait_flying(timeout=120)
            t0, c0 = time.monotonic(), cpu_s()
            mem: list[tuple[float, float]] = []
            with progress(total=int(duration), unit="s", desc="soak", file=sys.stderr) as bar:
                while not rig.runtime_done():
                    time.sleep(SAMPLE_S)
                    now = time.monotonic() - t0
                    mem.append((now, rss_mb()))
                    bar.n = min(int(now), int(duration))
                    bar.refresh()
            wall, cpu = time.monotonic() - t0, cpu_s() - c0
        finally:
            rig.close()
        from cade.sim.cli import main as sim_main

        st = rig.runner.stats.to_dict()
        after_warmup = [m for t, m in mem if t >= 60.0] or [m for _, m in mem]
        print(f"soak {wall / 60:.1f} min at {rig.runner.config.rate_hz:g} Hz, bundle {bundle}")
        print(f"ticks {st['ticks']}  decisions {st['decisions']}  waypoints {st['waypoints']}  "
              f"deadline misses {st['deadline_misses']}  hold ticks {st['hold_ticks']}")
        lat = st["tick_ms"]
        print(f"tick work ms  p50 {lat['p50']:.2f}  p90 {lat['p90']:.2f}  p99 {lat['p99']:.2f}  "
              f"max {lat['max']:.2f}")
        print(f"runtime CPU {100 * cpu / wall:.1f} % of one core")
        print(f"RSS {after_warmup[0]:.1f} -> {after_warmup[-1]:.1f} MB "
              f"(growth {after_warmup[-1] - after_warmup[0]:+.1f} MB after the first minute)")
        print(f"watchdog transitions {len(rig.runner.supervisor.transitions)}: "
              f"{[(t.new, t.faults) for t in rig.runner.supervisor.transitions][:10]}")
        sim_main(["score", str(out / "decisions.jsonl"), "--difficulty", args.difficulty,
                  "--seed", str(args.seed)])
    return 0


if __name__ == "__main__":
    sys.exit(main())

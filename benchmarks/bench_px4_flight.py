"""Whole-river flights against PX4 SITL (SIH): segments, time to the river's end, violations.

For each river: PX4 SIH (``PX4_SIM_SPEED_FACTOR``), ``cade-sim camera`` on PX4's GCS link
(RGB frames: the runtime's segmenter perceives, not the ground-truth mask), ``cade-runtime``
on the offboard link with the shipped bundle and its defaults, ``--duration`` seconds of flight;
then ``cade-sim score``. Prints one row per river and writes them as JSON.

    python benchmarks/bench_px4_flight.py [--rivers medium:2021,easy:1003] [--duration 180]
        [--speed 2] [--out DIR] [-- extra cade-runtime arguments]

PX4 is found like the tests find it: ``$PX4_SIH`` or ``../shared/px4-sitl/run-sih.sh``.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from cade.exit_codes import ExitCode  # noqa: E402
from cade.runtime.zenoh_io import free_tcp_port  # noqa: E402
from cade.sim.river.world import RiverWorld  # noqa: E402
from tests.px4.sitl import camera_rate, start_px4  # noqa: E402

BIN = Path(sys.executable).parent
DEFAULT_RIVERS = ("medium:2021,medium:2022,medium:2023,medium:2024,medium:2025,easy:1003,"
                  "hard:3001")


def fly(out: Path, difficulty: str, seed: int, duration: float, speed: float,
        extra: list[str]) -> dict[str, Any]:
    out.mkdir(parents=True, exist_ok=True)
    px4 = start_px4(out, speed)
    zport = free_tcp_port()
    river = ["--difficulty", difficulty, "--seed", str(seed)]
    yaw = RiverWorld.generate(seed, difficulty).start_pose().yaw_deg
    cam = subprocess.Popen([str(BIN / "cade-sim"), "camera", "--mavlink", px4.gcs_url, *river,
                            "--rate", camera_rate(speed), "--listen", f"tcp/127.0.0.1:{zport}",
                            "--no-multicast"], stdout=subprocess.DEVNULL,
                           stderr=(out / "camera.log").open("w"))
    t0 = time.monotonic()
    try:
        rt = subprocess.run(
            [str(BIN / "cade-runtime"), "--zenoh", "--mavsdk", px4.mavsdk_url, "--connect",
             f"tcp/127.0.0.1:{zport}", "--listen", "tcp/127.0.0.1:0", "--no-multicast",
             "--time-scale", f"{speed:g}", "--start-yaw", f"{yaw}", "--duration",
             f"{duration:g}", "--out", str(out), *extra],
            capture_output=True, text=True, timeout=duration / speed + 180)
    finally:
        cam.send_signal(signal.SIGTERM)
        cam.wait(timeout=10)
        px4.stop()
    wall = time.monotonic() - t0
    (out / "runtime.log").write_text(rt.stderr + rt.stdout)
    score = subprocess.run([str(BIN / "cade-sim"), "score", str(out / "decisions.jsonl"),
                            *river, "--json", str(out / "score.json")],
                           capture_output=True, text=True, timeout=300)
    scored = score.returncode in (ExitCode.OK, ExitCode.VIOLATIONS)
    s = json.loads((out / "score.json").read_text()) if scored else {}
    summary = json.loads((out / "summary.json").read_text())
    holds = [t for t in summary["watchdog"]["transitions"] if t["to"] == "HOLD"]
    return {
        "river": f"{difficulty}:{seed}", "exit": rt.returncode, "wall_s": round(wall, 1),
        "segments": f"{s.get('segments_visited')}/{s.get('segments_total')}",
        "success": s.get("success"),
        "time_to_end_s": round(s["flight_s"] - s["flown_after_end_s"], 1)
        if s.get("success") else None,
        "violations": len(s.get("violations", [])),
        "episode_end": s.get("episode_end"), "policy_steps": summary["stats"]["waypoints"],
        "step_timeouts": summary["stats"]["step_timeouts"],
        "step_overshoots": summary["stats"].get("step_overshoots"),
        "retargets": summary["stats"]["retargets"],
        "flight_s": round(s["flight_s"], 1) if s else None,
        "deadline_misses": summary["stats"]["deadline_misses"],
        "load_average": [round(x, 1) for x in os.getloadavg()],
        "holds": sorted({f for t in holds for f in t["faults"]}), "n_holds": len(holds),
    }


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--rivers", default=DEFAULT_RIVERS, help="DIFFICULTY:SEED,... to fly")
    p.add_argument("--duration", type=float, default=180.0, help="flight seconds (sim)")
    p.add_argument("--speed", type=float, default=2.0, help="PX4_SIM_SPEED_FACTOR")
    p.add_argument("--out", type=Path, default=Path("cade-out/bench_px4"))
    p.add_argument("extra", nargs="*", help="extra cade-runtime arguments (after --)")
    args = p.parse_args()
    rows = []
    for item in args.rivers.split(","):
        difficulty, seed = item.split(":")
        row = fly(args.out / item.replace(":", "-"), difficulty, int(seed), args.duration,
                  args.speed, args.extra)
        rows.append(row)
        print(json.dumps(row), flush=True)
    (args.out / "flights.json").write_text(json.dumps(rows, indent=2) + "\n")
    print(f"{'river':<13} {'segments':>8} {'end s':>6} {'viol':>4} {'steps':>5} {'t/o':>4} "
          f"{'holds':>5} {'load':>5}  end")
    for r in rows:
        print(f"{r['river']:<13} {r['segments']:>8} {str(r['time_to_end_s']):>6} "
              f"{r['violations']:>4} {r['policy_steps']:>5} {r['step_timeouts']:>4} "
              f"{r['n_holds']:>5} {r['load_average'][0]:>5}  {r['episode_end']} {r['holds']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

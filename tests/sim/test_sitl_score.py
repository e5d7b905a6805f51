"""``cade-sim score``: flights scored by the RiverFollow env's rules."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from cade.exit_codes import ExitCode
from cade.sim.cli import main as sim_main
from cade.sim.river.world import RiverWorld

SEED = 1003  # an easy river (no bridges)


def _centreline_poses(n: int, lateral: float = 0.0) -> list[dict]:
    world = RiverWorld.generate(SEED, "easy")
    out = []
    for k in range(0, n):
        i = min(2 * k, len(world.centreline) - 1)  # 0.5 m samples -> 1 m per step
        n_, e_ = world.centreline[i]
        yaw = float(world.tangent_yaw_deg[i])
        psi = np.deg2rad(yaw)
        out.append({"north": float(n_ - lateral * np.sin(psi)),
                    "east": float(e_ + lateral * np.cos(psi)), "altitude": 5.0, "yaw_deg": yaw})
    return out


def _record(path: Path, poses: list[dict]) -> Path:
    with path.open("w") as f:
        f.write(json.dumps({"event": "watchdog", "from": "NOMINAL", "to": "HOLD"}) + "\n")
        for k, p in enumerate(poses):
            f.write(json.dumps({"t_sim": 0.5 * k, "new_waypoint": True,
                                "vehicle": {"pose": p}}) + "\n")
    return path


def test_flight_along_the_river_scores_clean(tmp_path: Path, capsys) -> None:
    rec = _record(tmp_path / "decisions.jsonl", _centreline_poses(120))
    code = sim_main(["score", str(rec), "--difficulty", "easy", "--seed", str(SEED),
                     "--json", str(tmp_path / "s.json")])
    s = json.loads((tmp_path / "s.json").read_text())
    assert code == 0, capsys.readouterr().out
    assert s["ok"] and not s["violations"]
    assert s["policy_steps"] == 120
    assert s["segments_visited"] >= 22  # ~120 m of river in 5 m segments
    assert s["segments_total"] == 60


def test_leaving_the_river_is_a_violation(tmp_path: Path) -> None:
    poses = _centreline_poses(40) + _centreline_poses(60, lateral=40.0)[40:]
    rec = _record(tmp_path / "decisions.jsonl", poses)
    code = sim_main(["score", str(rec), "--difficulty", "easy", "--seed", str(SEED),
                     "--json", str(tmp_path / "s.json")])
    s = json.loads((tmp_path / "s.json").read_text())
    assert code == ExitCode.VIOLATIONS and not s["ok"]
    assert s["episode_end"] == "horizontal_exit" and s["policy_steps"] == 41
    assert {v["reason"] for v in s["violations"]} == {"horizontal_exit"}


def test_telemetry_log_and_bad_input(tmp_path: Path, capsys) -> None:
    log = tmp_path / "vehicle.jsonl"
    with log.open("w") as f:
        for k, p in enumerate(_centreline_poses(30)):
            f.write(json.dumps({"t_sim": 0.5 * k, **p, "mode": "OFFBOARD", "armed": True}) + "\n")
        f.write(json.dumps({"t_sim": 99.0, **p, "altitude": 0.0, "mode": "AUTO.LAND",
                            "armed": True}) + "\n")
    assert sim_main(["score", str(log), "--difficulty", "easy", "--seed", str(SEED)]) == 0
    assert "violations 0" in capsys.readouterr().out
    bad = tmp_path / "open_loop.jsonl"
    bad.write_text(json.dumps({"frame": 0, "action": [1, 1, 1, 1]}) + "\n")
    assert sim_main(["score", str(bad)]) == ExitCode.USAGE
    assert "no vehicle pose" in capsys.readouterr().err
    assert sim_main(["score", str(tmp_path / "missing.jsonl")]) == ExitCode.USAGE


def test_flying_on_after_the_river_end_is_not_scored(tmp_path: Path) -> None:
    poses = _centreline_poses(301)
    poses += [{**poses[-1], "east": poses[-1]["east"] + 50.0}] * 5  # then off over the land
    rec = _record(tmp_path / "decisions.jsonl", poses)
    code = sim_main(["score", str(rec), "--difficulty", "easy", "--seed", str(SEED),
                     "--json", str(tmp_path / "s.json")])
    s = json.loads((tmp_path / "s.json").read_text())
    assert code == 0 and s["success"] and s["violations"] == []
    assert s["segments_visited"] == s["segments_total"] and s["flown_after_end_s"] > 0

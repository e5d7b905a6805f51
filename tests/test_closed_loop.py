"""Closed loop on loopback: the rig (``tests/rig.py``) flies 60 s of the medium river."""

from __future__ import annotations

import json
from pathlib import Path

import httpx
import pytest

from cade.runtime.live import LiveConfig
from tests.rig import CLOSED_LOOP_SEED, Rig, RigOptions, shipped_bundle


@pytest.mark.timeout(240)
def test_closed_loop_follows_the_medium_river(tmp_path: Path) -> None:
    """60 s of simulated flight on the medium river, the segmenter on RGB, no violation."""
    from cade.sim.cli import main as sim_main

    speedup = 2.0
    rig = Rig(tmp_path, RigOptions(shipped_bundle(), speedup=speedup, http=True,
                                   live=LiveConfig(duration_s=60.0))).start()
    try:
        rig.wait_flying()
        rig.wait_until(rig.runtime_done, 60.0 / speedup * 2 + 30, "the 60 s flight")
        assert rig.server is not None
        status = httpx.get(f"{rig.server.url}/status", timeout=5).json()
    finally:
        rig.close()
    stats = rig.runner.stats
    assert rig.runner.stop_reason == "duration reached", rig.runner.error
    # the only holds allowed are the load-induced ones (deadline misses on a shared machine)
    faults = {f for t in rig.runner.supervisor.transitions for f in t.faults}
    assert faults <= {"deadline_misses"}, rig.runner.supervisor.info()
    assert rig.runner.supervisor.state != "LAND"
    assert stats.waypoints >= 30
    recs = [r for r in rig.records() if "event" not in r]
    assert len(recs) == stats.decisions and recs[-1]["vehicle"]["connected"]
    assert status["frames_processed"] == stats.decisions
    assert status["mode"].startswith("live:")
    assert status["source"]["watchdog"]["state"] in ("NOMINAL", "HOLD")
    assert status["source"]["vehicle"]["connected"] and status["source"]["vehicle"]["in_air"]
    assert status["finished"] and status["source"]["loop"]["waypoints"] == stats.waypoints
    score = tmp_path / "score.json"
    code = sim_main(["score", str(tmp_path / "decisions.jsonl"), "--difficulty", "medium",
                     "--seed", str(CLOSED_LOOP_SEED), "--json", str(score)])
    s = json.loads(score.read_text())
    assert s["violations"] == [] and code == 0, s
    assert s["segments_visited"] >= 5

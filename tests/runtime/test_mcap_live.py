"""``--record FILE.mcap`` in live flight: the loopback rig (``tests/rig.py``) flies with the MCAP
sink; the file holds every record of ``decisions.jsonl`` (decisions and watchdog events),
camera/mask images, setpoints and poses, and replays."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from cade.runtime.bundle import load_bundle
from cade.runtime.live import LiveConfig
from cade.runtime.mcap_record import load_records
from cade.runtime.record import read_records
from cade.runtime.replay import replay
from cade.runtime.supervisor import FlightState, SupervisorConfig
from tests.rig import Rig, RigOptions
from tests.runtime.bundle_factory import make_bundle, policy_onnx

SPEEDUP = 2.0


@pytest.mark.timeout(180)
def test_live_flight_mcap_record(tmp_path: Path) -> None:
    bias = np.zeros(12)
    bias[[1, 4, 6, 10]] = 10.0  # forward
    bundle = make_bundle(tmp_path / "b", policy=policy_onnx(logit_bias=bias))
    rig = Rig(tmp_path, RigOptions(bundle, difficulty="easy", seed=1003, speedup=SPEEDUP,
                                   gt_mask=True, record_mcap=True,
                                   live=LiveConfig(duration_s=20.0),
                                   watchdog=SupervisorConfig(frame_age_limit_s=0.5,
                                                             land_after_s=30.0))).start()
    try:
        rig.wait_flying()
        rig.wait_until(lambda: rig.runner.stats.waypoints >= 2, 20, "two waypoints")
        rig.pause("camera")  # a watchdog hold and its recovery: event records
        rig.wait_until(lambda: rig.runner.flight_state == FlightState.HOLD, 5,
                       "hold on a stale feed")
        rig.resume("camera")
        rig.wait_until(lambda: rig.runner.flight_state == FlightState.NOMINAL, 10, "recovery")
        rig.runner.request_stop_threadsafe("enough")
        rig.wait_until(rig.runtime_done, 30, "the stop")
    finally:
        rig.close()
    jsonl = read_records(tmp_path / "decisions.jsonl")
    mcap = load_records(tmp_path / "record.mcap")
    assert mcap == jsonl
    assert {r.get("event") for r in mcap} >= {None, "watchdog", "stop"}
    with open(tmp_path / "record.mcap", "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics is not None
    counts = {summary.channels[i].topic: n
              for i, n in summary.statistics.channel_message_counts.items()}
    decisions = sum(1 for r in jsonl if "obs" in r)
    assert counts["/cade/decision"] == counts["/perception/mask"] == decisions > 0
    assert counts["/cade/setpoint"] == decisions
    assert counts["/cade/log"] >= 3  # hold, recovery, stop
    report = replay(tmp_path / "record.mcap", load_bundle(bundle))
    assert report.ok and report.decisions == decisions, report.text()

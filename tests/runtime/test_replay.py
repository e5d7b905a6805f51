"""``cade-runtime replay``: a video run replays identically; tampering is reported."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from cade.cli.runtime import main
from cade.contract import patchify
from cade.exit_codes import ExitCode
from cade.runtime.bundle import default_bundle_path
from cade.runtime.record import read_records
from cade.runtime.replay import obs_mask
from cade.sim.assets import SAMPLE_VIDEO
from tests.runtime.bundle_factory import make_bundle, realistic_bundle
from tests.runtime.media import write_video


@pytest.fixture(scope="module")
def bundle(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return realistic_bundle(tmp_path_factory.mktemp("b") / "bundle")


@pytest.fixture(scope="module")
def video(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_video(tmp_path_factory.mktemp("v") / "clip.mp4", frames=16)


def _record(bundle: Path, video: Path, out: Path, *flags: str) -> Path:
    code = main(["--video", str(video), "--bundle", str(bundle), "--out", str(out), "--quiet",
                 "--no-video-out", *flags])
    assert code == 0
    return out / "decisions.jsonl"


def _replay(capsys: pytest.CaptureFixture[str], record: Path, bundle: Path) -> tuple[int, str]:
    code = main(["replay", str(record), "--bundle", str(bundle), "--quiet"])
    out, err = capsys.readouterr()
    return code, out + err


def _rewrite(src: Path, dst: Path, edit: dict[int, dict]) -> Path:
    lines = src.read_text().splitlines()
    for i, change in edit.items():
        rec = json.loads(lines[i])
        for key, value in change.items():
            rec[key] = value
        lines[i] = json.dumps(rec)
    dst.write_text("\n".join(lines) + "\n")
    return dst


def test_default_video_run_replays_identically(bundle: Path, video: Path, tmp_path: Path,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    rec = _record(bundle, video, tmp_path / "o")
    capsys.readouterr()
    code, out = _replay(capsys, rec, bundle)
    assert code == ExitCode.OK, out
    assert "replayed 16 decisions" in out and "identical" in out


def test_carried_gru_sampling_and_overrides_replay_identically(
        bundle: Path, video: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rec = _record(bundle, video, tmp_path / "o", "--carry-gru", "--sample-actions",
                  "--threshold", "0", "--horizon", "3", "--seed", "7")
    recs = read_records(rec)
    assert sum(r["shield"]["overridden"] for r in recs) > 0  # the shield really intervened
    assert recs[0]["inputs"]["run"]["carry_gru"] is True
    capsys.readouterr()
    code, out = _replay(capsys, rec, bundle)
    assert code == ExitCode.OK, out


def test_deadline_cut_shield_decisions_replay_identically(
        bundle: Path, video: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rec = _record(bundle, video, tmp_path / "o", "--horizon", "10", "--threshold", "0",
                  "--shield-deadline-ms", "0.3")
    assert any(r["shield"]["steps_completed"] < 10 for r in read_records(rec))
    capsys.readouterr()
    code, out = _replay(capsys, rec, bundle)
    assert code == ExitCode.OK, out


def test_tampered_action_and_probabilities_are_reported(
        bundle: Path, video: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rec = _record(bundle, video, tmp_path / "o", "--threshold", "0")
    recs = read_records(rec)
    other = [int(x) for x in (np.array(recs[3]["action"]) + 1) % 3]
    probs = recs[5]["policy"]["probs"]
    probs[0] = [round(p + d, 4) for p, d in zip(probs[0], (0.01, -0.01, 0.0), strict=True)]
    bad = _rewrite(rec, tmp_path / "bad.jsonl",
                   {3: {"action": other}, 5: {"policy": {**recs[5]["policy"], "probs": probs}}})
    capsys.readouterr()
    code, out = _replay(capsys, bad, bundle)
    assert code == ExitCode.FAILED
    assert "MISMATCH: 2 of 16 decisions differ" in out
    assert f"line 4 frame {recs[3]['frame']}: action recorded {other}" in out
    assert "line 6" in out and "policy.probs" in out


def test_an_older_records_kept_verdicts_replay_on_what_both_evaluated(
        bundle: Path, video: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A version-1 record's kept verdict held every check row (10 equal costs at H = 1); the
    shield now keeps on check row 0 alone. Such a record replays clean; the same lines marked
    version 2 do not (their trajectory counts and costs differ from what replay gets)."""
    rec = _record(bundle, video, tmp_path / "o")
    recs = read_records(rec)
    kept = [i for i, r in enumerate(recs) if r["shield"]["reason"] == "kept"]
    assert kept and all(recs[i]["shield"]["trajectories"] == 1 for i in kept)

    def older(version: int, cost_delta: float = 0.0) -> dict[int, dict]:
        edit = {}
        for i in kept:
            sh = dict(recs[i]["shield"])
            c0 = round(sh["predicted_costs"][0] + cost_delta, 4)
            sh.update(trajectories=10, predicted_costs=[c0] * 10)
            edit[i] = {"record_version": version, "shield": sh}
        return edit

    capsys.readouterr()
    code, out = _replay(capsys, _rewrite(rec, tmp_path / "v1.jsonl", older(1)), bundle)
    assert code == ExitCode.OK, out
    code, out = _replay(capsys, _rewrite(rec, tmp_path / "v2.jsonl", older(2)), bundle)
    assert code == ExitCode.FAILED and "shield.trajectories" in out
    code, out = _replay(capsys, _rewrite(rec, tmp_path / "v1bad.jsonl", older(1, 0.01)), bundle)
    assert code == ExitCode.FAILED and "shield.predicted_costs[0]" in out


def test_another_bundle_does_not_reproduce_the_record(
        bundle: Path, video: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rec = _record(bundle, video, tmp_path / "o")
    other = make_bundle(tmp_path / "other")
    capsys.readouterr()
    code, out = _replay(capsys, rec, other)
    assert code == ExitCode.FAILED and "was the record made with this bundle?" in out


def test_event_lines_are_skipped_and_counted(
        bundle: Path, video: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rec = _record(bundle, video, tmp_path / "o")
    with rec.open("a") as f:
        f.write(json.dumps({"event": "watchdog", "from": "NOMINAL", "to": "HOLD"}) + "\n")
    capsys.readouterr()
    code, out = _replay(capsys, rec, bundle)
    assert code == ExitCode.OK and "1 other lines" in out


def test_unreplayable_records_fail_with_one_line(
        bundle: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    old = tmp_path / "old.jsonl"
    old.write_text(json.dumps({"frame": 0, "obs": "00" * 32, "action": [1, 1, 1, 1]}) + "\n")
    for path, message in ((old, "has no replay inputs"), (tmp_path / "none.jsonl",
                                                          "no such record file")):
        code, out = _replay(capsys, path, bundle)
        assert code == ExitCode.USAGE and message in out
        assert len(out.strip().splitlines()) == 1 and "Traceback" not in out


def test_obs_mask_patchifies_back_to_the_observation() -> None:
    obs = (np.random.default_rng(0).random(256) > 0.5).astype(np.float32)
    mask = obs_mask(obs)
    assert mask.shape == (128, 128) and mask.dtype == np.bool_
    np.testing.assert_array_equal(patchify(mask), obs)


@pytest.mark.slow
@pytest.mark.timeout(240)
def test_live_flight_record_replays_identically(tmp_path: Path,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    """A flight on the loopback rig (shipped bundle, shield on, carried GRU, shield re-checks
    between waypoints) replays decision for decision."""
    from cade.runtime.live import LiveConfig
    from tests.rig import Rig, RigOptions, shipped_bundle

    bundle = shipped_bundle()
    rig = Rig(tmp_path, RigOptions(bundle, difficulty="easy", seed=1003, speedup=2.0,
                                   gt_mask=True, live=LiveConfig(duration_s=12.0))).start()
    try:
        rig.wait_until(rig.runtime_done, 150.0, "the end of the flight")
    finally:
        rig.close()
    recs = [r for r in rig.records() if "obs" in r]
    assert len(recs) > 20
    assert any(not r["inputs"]["new_waypoint"] for r in recs)  # shield re-checks happened
    assert recs[0]["inputs"]["gru"] == "carry"
    capsys.readouterr()
    code, out = _replay(capsys, tmp_path / "decisions.jsonl", bundle)
    assert code == ExitCode.OK, out


def test_altitude_envelope_decisions_replay_identically(
        bundle: Path, video: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A narrow envelope around the 5 m start bars every climb and descent: the envelope's
    overrides are recorded as its own and replay reproduces them from the recorded pose."""
    out = tmp_path / "o"
    rec = _record(bundle, video, out, "--altitude-envelope", "4.5", "5.5", "--mode",
                  "exhaustive", "--carry-gru")
    recs = read_records(rec)
    assert recs[0]["inputs"]["run"]["shield"]["altitude_envelope_m"] == [4.5, 5.5]
    assert all(r["shield"]["envelope"] is not None for r in recs)
    assert all(4.5 <= r["waypoint"]["altitude"] <= 5.5 for r in recs)
    barred = [r for r in recs if r["shield"]["envelope"]["proposed_barred"]]
    assert barred and all(r["shield"]["overridden"] for r in barred)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["envelope_overrides"] == len(barred)
    capsys.readouterr()
    code, text = _replay(capsys, rec, bundle)
    assert code == ExitCode.OK, text
    i = recs.index(barred[0])
    envelope = {**barred[0]["shield"]["envelope"], "proposed_barred": False}
    bad = _rewrite(rec, tmp_path / "bad.jsonl",
                   {i: {"shield": {**barred[0]["shield"], "envelope": envelope}}})
    code, text = _replay(capsys, bad, bundle)
    assert code == ExitCode.FAILED and "shield.envelope" in text


def test_water_rule_decisions_replay_identically(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """The sample flight with the shipped bundle's water rule: the rule bars some waypoints
    it saw dry, and replay, feeding the rule's memory the recorded observations and poses in
    order, reproduces every decision; a tampered ``water`` part is reported."""
    bundle = default_bundle_path()
    rec = _record(bundle, SAMPLE_VIDEO, tmp_path / "o", "--water-rule", "8", "--mode",
                  "exhaustive", "--carry-gru", "--altitude-envelope", "off")
    recs = read_records(rec)
    assert recs[0]["inputs"]["run"]["shield"]["water_rule"]["frames"] == 8
    dry = [r for r in recs if r["shield"]["water"]["proposed_dry"]]
    assert dry and all(r["shield"]["overridden"] for r in dry)
    capsys.readouterr()
    code, text = _replay(capsys, rec, bundle)
    assert code == ExitCode.OK, text
    i = recs.index(dry[0])
    bad = _rewrite(rec, tmp_path / "bad.jsonl",
                   {i: {"shield": {**dry[0]["shield"], "water": {"proposed_dry": False}}}})
    code, text = _replay(capsys, bad, bundle)
    assert code == ExitCode.FAILED and "shield.water" in text

"""The decision record survives a crash: complete lines, torn last line tolerated."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from cade.runtime.record import DecisionRecorder, decode_obs, encode_obs, read_records


def test_obs_round_trip() -> None:
    obs = (np.random.default_rng(0).random(256) > 0.5).astype(np.float32)
    text = encode_obs(obs)
    assert len(text) == 64
    np.testing.assert_array_equal(decode_obs(text), obs)


def test_lines_are_flushed_per_decision(tmp_path: Path) -> None:
    p = tmp_path / "d.jsonl"
    rec = DecisionRecorder(p, fsync=True)
    rec.write({"frame": 0, "a": np.arange(3), "c": np.float32(0.5)})
    # readable before close, as after a crash
    assert read_records(p) == [{"frame": 0, "a": [0, 1, 2], "c": 0.5}]
    rec.write({"frame": 1, "cost": float("nan"), "costs": np.array([1.0, np.inf])})
    rec.close()
    recs = read_records(p)
    assert recs[1] == {"frame": 1, "cost": None, "costs": [1.0, None]}  # strict JSON
    for line in p.read_text().splitlines():
        json.loads(line)


def test_torn_last_line_is_skipped(tmp_path: Path) -> None:
    p = tmp_path / "d.jsonl"
    with DecisionRecorder(p) as rec:
        for i in range(3):
            rec.write({"frame": i})
    with open(p, "a") as f:
        f.write('{"frame": 3, "act')  # crash mid-write
    assert [r["frame"] for r in read_records(p)] == [0, 1, 2]


def test_corrupt_middle_line_raises(tmp_path: Path) -> None:
    p = tmp_path / "d.jsonl"
    p.write_text('{"frame": 0}\nnot json\n{"frame": 2}\n')
    with pytest.raises(ValueError, match="line 2"):
        read_records(p)

"""``cade-runtime report``: the figure of a record, and the clear error without matplotlib."""

from __future__ import annotations

import sys
from pathlib import Path

import cv2
import pytest

from cade.cli.report import series
from cade.cli.runtime import main
from cade.runtime.record import read_records
from tests.runtime.bundle_factory import make_bundle
from tests.runtime.media import write_video


@pytest.fixture(scope="module")
def record(tmp_path_factory: pytest.TempPathFactory) -> Path:
    tmp = tmp_path_factory.mktemp("r")
    bundle = make_bundle(tmp / "bundle")
    video = write_video(tmp / "clip.mp4", frames=6)
    assert main(["--video", str(video), "--bundle", str(bundle), "--out", str(tmp / "o"),
                 "--quiet", "--no-video-out"]) == 0
    return tmp / "o" / "decisions.jsonl"


def test_report_writes_the_figure(record: Path, tmp_path: Path, capsys) -> None:
    out = tmp_path / "r.png"
    assert main(["report", str(record), "--out", str(out)]) == 0
    img = cv2.imread(str(out))
    assert img is not None and img.shape[0] > 400 and img.shape[1] > 600
    assert f"wrote {out}" in capsys.readouterr().out
    s = series(read_records(record) + [{"event": "stop", "t_wall": 1e12}])
    assert len(s.t) == 6 and s.actions.shape == (6, 4) and len(s.events) == 1


def test_report_without_matplotlib_is_one_clear_line(record: Path, monkeypatch,
                                                     capsys) -> None:
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # import matplotlib -> ImportError
    assert main(["report", str(record)]) == 2
    err = capsys.readouterr().err
    assert "needs matplotlib" in err and "cade[report]" in err
    assert len(err.strip().splitlines()) == 1


def test_report_of_a_missing_record(tmp_path: Path, capsys) -> None:
    assert main(["report", str(tmp_path / "nope.jsonl")]) == 2
    assert "no such record file" in capsys.readouterr().err

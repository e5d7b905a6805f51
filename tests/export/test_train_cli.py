"""cade-train / cade-eval through their real entry points, on tiny budgets; resume."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from cade.export import evaluate as evaluate_cli
from cade.export import train as train_cli
from cade.export.cade.algorithm import METHODS, train
from cade.export.common.csvlog import read_csv

TINY = ["--world", "cliff", "--steps", "100", "--no-progress"]


@pytest.mark.parametrize("method", METHODS)
def test_each_method_trains_and_evaluates(method: str, tmp_path: Path) -> None:
    out = tmp_path / "run"
    argv = [*TINY, "--method", method, "--out", str(out), "--set", "safety_engage_epoch=0"]
    assert train_cli.main(argv) == 0
    rows = read_csv(out / "progress.csv")
    assert len(rows) >= 1 and int(rows[-1]["steps"]) >= 100
    if method == "mgae+safety-layer":
        assert rows[0]["shield"] == "1"
    config = json.loads((out / "config.json").read_text())
    assert config["method"] == method and config["shield"]["threshold"] == 1.0
    assert config["target_kl"] == 0.5  # from configs/cliff.json
    shield = ["--safety-layer", "on"] if method == "mgae+lagrangian" else []
    argv = [str(out / "checkpoint.pt"), "--levels", "easy,hard", "--episodes", "2"]
    assert evaluate_cli.main([*argv, *shield, "--no-progress", "--out", str(tmp_path / "ev")]) == 0
    result = json.loads((tmp_path / "ev.json").read_text())
    assert set(result["levels"]) == {"easy", "hard"}
    assert len(result["levels"]["hard"]["returns"]) == 2
    assert (result["safety_layer"] is not None) == bool(shield)


def test_bad_input_exits_with_message(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    assert train_cli.main([*TINY, "--set", "nonsense=1", "--out", str(tmp_path / "a")]) == 2
    assert "unknown config keys ['nonsense']" in capsys.readouterr().err
    assert train_cli.main([*TINY, "--set", "update_mode=fast", "--out", str(tmp_path)]) == 2
    assert "update_mode must be one of" in capsys.readouterr().err
    assert evaluate_cli.main([str(tmp_path / "missing.pt")]) == 2
    assert "does not exist" in capsys.readouterr().err


def test_resume_refuses_other_config(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    out = str(tmp_path / "run")
    assert train_cli.main([*TINY, "--method", "mgae", "--out", out]) == 0
    assert train_cli.main([*TINY, "--method", "gae", "--out", out]) == 2
    assert "different configuration" in capsys.readouterr().err


def test_interrupted_run_resumes_to_the_same_result(tmp_path: Path) -> None:
    ns = train_cli.build_parser().parse_args(
        [*TINY, "--steps", "450", "--method", "mgae+lagrangian", "--set", "checkpoint_every=2"]
    )
    args = train_cli.resolve_args(ns)
    straight, broken = tmp_path / "straight", tmp_path / "broken"
    train(args, straight, progress=False)

    def stop_at_3(metrics: dict) -> None:
        if metrics["epoch"] == 3:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        train(args, broken, progress=False, on_epoch=stop_at_3)
    assert torch.load(broken / "checkpoint.pt", weights_only=False)["epoch"] == 2
    train(args, broken, progress=False)  # resumes from epoch 2
    rows_a, rows_b = read_csv(straight / "progress.csv"), read_csv(broken / "progress.csv")
    assert [r["epoch"] for r in rows_b] == [r["epoch"] for r in rows_a]
    assert [r["EpR"] for r in rows_b] == [r["EpR"] for r in rows_a]
    sa = torch.load(straight / "checkpoint.pt", weights_only=False)["model"]
    sb = torch.load(broken / "checkpoint.pt", weights_only=False)["model"]
    for key in sa:
        torch.testing.assert_close(sa[key], sb[key])

"""cade-study: budget labels, tables and figures from run folders (no training here)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from cade.export import study
from cade.export.common.csvlog import CSVLogger


def fake_runs(base: Path, methods: tuple[str, ...], seeds: list[int]) -> None:
    for method in methods:
        for seed in seeds:
            log = CSVLogger(base / method / f"s{seed}" / "progress.csv")
            log.path.parent.mkdir(parents=True)
            for epoch in range(1, 6):
                log.log({"epoch": epoch, "steps": 130 * epoch, "EpR_window": epoch + seed,
                         "EpC_window": 1.0 / epoch})


def test_report_labels_reduced_budget_and_figures(tmp_path: Path) -> None:
    exp = study.EXPERIMENTS["cade-cliff"]
    fake_runs(tmp_path, exp.methods, [1, 2])
    rng = np.random.default_rng(0)
    evals = {
        m: {lv: {"returns": list(rng.normal(10, 2, 4)), "costs": list(rng.random(4))}
            for lv in ("easy", "medium", "hard")}
        for m in exp.methods
    }
    text = study.report("cade-cliff", exp, 50_000, [1, 2], "batch", evals)
    assert "reduced budget: 50000 steps per run (paper: 200000)" in text
    assert "update mode 'batch'" in text
    assert "| mgae+safety-layer |" in text and "Table 4 columns" in text
    assert study.report("cade-cliff", exp, 200_000, [1], "episode", evals).count("reduced") == 0
    study.figures("cade-cliff", exp, tmp_path, [1, 2], evals)
    for kind in ("curves", "violin", "scatter"):
        assert (tmp_path / f"cade-cliff-{kind}.png").stat().st_size > 1000


def test_random_baseline_and_train_command() -> None:
    result = study.random_baseline("cliff", ["easy"], 3)
    assert len(result["easy"]["returns"]) == 3
    argv = study.train_argv("cliff", "mgae", 2, 30_000, "batch", Path("x"))
    assert "safety_engage_epoch=null" in argv and "update_mode=batch" in argv
    assert "safety_engage_epoch=null" not in study.train_argv(
        "cliff", "mgae", 2, 200_000, "episode", Path("x")
    )


def test_unknown_experiment(capsys: pytest.CaptureFixture) -> None:
    assert study.main(["nope"]) == 2
    assert "unknown experiment 'nope'" in capsys.readouterr().err

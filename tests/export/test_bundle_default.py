"""The shipped default bundle (``runtime/bundles/default``) and the ``cade-export
default-bundle`` recipe that rebuilds it."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from cade.contract import patchify
from cade.export import segmenter as seg
from cade.export.segmenter_data import render_chunk
from cade.runtime.bundle import load_bundle
from cade.runtime.bundle_check import check_bundle

DEFAULT = Path(__file__).resolve().parents[2] / "runtime" / "bundles" / "default"


def test_shipped_bundle_is_valid_small_and_marked() -> None:
    b = load_bundle(DEFAULT)
    assert set(b.sessions) == {"policy", "sdm", "cost", "imagine", "segmenter", "segmenter_int8"}
    m = b.manifest
    assert m.training.env == "RiverFollow-v0"
    if m.interim.is_interim:
        assert "behaviour cloning" in m.interim.note
    else:  # a CADE fine-tune from the clone: the method names both
        assert "behaviour cloning" in m.training.method and "fine-tune" in m.training.method
    assert m.shield.altitude_envelope_m == (0.5, 15.0)  # the river world's, by rule
    assert 0.0 < m.shield.threshold < 1.0
    assert m.segmenter is not None and m.segmenter.heldout_iou is not None
    trained_on = m.segmenter.trained_on
    assert trained_on is not None and trained_on["renders"]["frames"] > 1000
    if "real" in trained_on:  # real data names its source and terms
        assert trained_on["real"]["source"] != "not stated"
        assert trained_on["real"]["terms"] != "not stated"
    assert m.action.step_sizes.block_backward is True
    report = check_bundle(DEFAULT)  # replays the recorded torch outputs (check.npz)
    assert report.ok, report.text()
    assert m.segmenter.int8 is not None and "real" in m.segmenter.int8.calibration
    size = sum(p.stat().st_size for p in DEFAULT.iterdir())
    assert size < 6_000_000  # 5.2 MB: the float segmenter 2.9 MB, its 8-bit twin 0.9 MB


@pytest.mark.parametrize("model", ["segmenter", "segmenter_int8"])
def test_shipped_segmenter_finds_water_in_unseen_renders(model: str) -> None:
    sess = load_bundle(DEFAULT).sessions[model]
    rgb, mask = render_chunk(4, 0, 24)  # a render set no segmenter trains on
    x = np.ascontiguousarray(rgb.transpose(0, 3, 1, 2), dtype=np.float32) / 255.0
    prob = sess.run(None, {"rgb": x})[0]
    pred, true = prob[:, 0] > 0.5, mask > 0
    iou = np.sum(pred & true) / max(1, np.sum(pred | true))
    assert iou > 0.75
    cells = np.mean(patchify(pred) == patchify(true))
    assert cells > 0.85


@pytest.mark.slow
def test_default_bundle_recipe_tiny_budget(tmp_path: Path) -> None:
    """The real CLI end to end with a tiny budget: demonstrations, cloning, evaluation, the
    CADE fine-tune, the cost-model refit, export with a segmenter and parity."""
    seg_dir = tmp_path / "seg"
    seg_dir.mkdir()
    torch.manual_seed(0)
    seg.save_checkpoint(seg.TinyUNet(2).eval(), {"heldout": {"iou": 0.5}},
                        seg_dir / "segmenter.pt")
    out = tmp_path / "bundle"
    r = subprocess.run(
        [sys.executable, "-m", "cade.export.cli", "default-bundle", "--out", str(out),
         "--work", str(tmp_path / "work"), "--segmenter-checkpoint", str(seg_dir / "segmenter.pt"),
         "--episodes", "2", "--max-steps", "40", "--epochs", "1", "--eval-episodes", "1",
         "--finetune-steps", "300", "--finetune-config",
         str(Path(__file__).resolve().parents[2] / "configs" / "river-finetune-conservative.json"),
         "--cost-episodes", "4", "--cost-heldout-episodes", "3"],
        capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    m = json.loads((out / "manifest.json").read_text())
    assert not m["interim"]["is_interim"]
    assert "behaviour cloning" in m["training"]["method"]
    assert "fine-tune, 300 steps" in m["training"]["method"]
    method = m["training"]["method"]
    assert "river-finetune-conservative.json (lr 0.0001, target_kl 0.005)" in method
    assert m["shield"]["altitude_envelope_m"] == [0.5, 15.0]
    assert m["training"]["steps"] == 300
    assert m["segmenter"]["heldout_iou"] == 0.5
    refit = json.loads((tmp_path / "work" / "cost-model" / "cost-model.json").read_text())
    assert m["shield"]["threshold"] == pytest.approx(refit["threshold"])
    assert "cost_heldout_auc_k3" in m["training"]["metrics"]
    assert check_bundle(out).ok


def test_finetune_stages_are_kept_resumed_and_picked_on_validation(tmp_path: Path,
                                                                   monkeypatch) -> None:
    """The staged fine-tune: one training call per missing stage, a copy kept per stage, the
    stage with the most violation-free validation episodes taken (medium first, then the
    earlier stage); a rerun trains nothing."""
    from cade.export import default_bundle as db
    from cade.export.cade import algorithm

    trained: list[int] = []

    def fake_train(cfg, out) -> dict:
        trained.append(cfg.total_steps)
        Path(out).mkdir(parents=True, exist_ok=True)
        (Path(out) / "checkpoint.pt").write_text(str(cfg.total_steps))
        return {}

    ends = {"100": ({"success": 27, "bridge_collision": 3}, {"success": 4, "idle": 16}),
            "200": ({"success": 24, "bridge_collision": 6}, {"success": 9, "step_limit": 11}),
            "300": ({"success": 27, "step_limit": 3}, {"success": 2, "too_low": 18})}

    def fake_record(path: Path) -> dict:
        medium, hard = ends[path.read_text()]
        return {"medium": medium, "hard": hard}

    monkeypatch.setattr(algorithm, "train", fake_train)
    monkeypatch.setattr(db, "validation_record", fake_record)
    args = db.DefaultBundleArgs(work=str(tmp_path), finetune_steps=300, finetune_snapshot=100)
    ckpt, record = db.finetune(args, tmp_path / "init.pt")
    assert trained == [100, 200, 300]
    # medium: 100 -> 27, 200 -> 24, 300 -> 30 (step_limit is no violation); hard decides no tie
    assert record["picked"] == 300 and ckpt.name == "checkpoint-300.pt"
    assert ckpt.read_text() == "300"
    ends["300"] = ({"success": 27, "bridge_collision": 3}, {"success": 4, "too_low": 16})
    ckpt, record = db.finetune(args, tmp_path / "init.pt")
    assert trained == [100, 200, 300]  # every stage kept: nothing trains again
    assert record["picked"] == 100  # a tie with stage 300 (27, 4): the earlier stage
    assert json.loads((tmp_path / "finetune" / "validation.json").read_text())["picked"] == 100


def test_demonstrations_hold_the_chosen_cruise_altitude(monkeypatch) -> None:
    """``cruise_altitude_m`` reaches the scripted follower (default: the world's cruise
    altitude)."""
    from cade.export import default_bundle as db
    from cade.sim.river.world import CRUISE_ALTITUDE_M

    built: list[float] = []
    real = db.RiverFollower

    def follower(world, steps, cruise):
        built.append(cruise)
        return real(world, steps, cruise)

    monkeypatch.setattr(db, "RiverFollower", follower)
    for alt in (2.0, None):
        kw = {} if alt is None else {"cruise_altitude_m": alt}
        d = db.collect(db.DefaultBundleArgs(episodes=1, max_steps=5, explore=0.0, **kw))
        assert len(d.obs) >= 1
    assert built == [2.0, CRUISE_ALTITUDE_M]

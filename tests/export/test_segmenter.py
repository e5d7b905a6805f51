"""The water segmenter: network contract, ONNX export, data loading, augmentation, metrics and
the ``cade-export segmenter`` CLI on a small folder of image/mask pairs."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from torch import nn

from cade.export import segmenter as seg
from cade.runtime.bundle import make_session
from cade.runtime.signatures import check_signature


def test_network_shapes_and_range() -> None:
    net = seg.TinyUNet(4).eval()
    with torch.no_grad():
        out = net(torch.rand(3, 3, 128, 128))
    assert out.shape == (3, 1, 128, 128)
    assert float(out.min()) >= 0.0 and float(out.max()) <= 1.0
    with pytest.raises(ValueError, match="width"):
        seg.TinyUNet(0)


def test_onnx_export_matches_torch_with_dynamic_batch(tmp_path: Path) -> None:
    torch.manual_seed(0)
    net = seg.TinyUNet(8)
    net.train()
    net(torch.rand(4, 3, 128, 128))  # non-trivial BatchNorm statistics
    net.eval()
    path = tmp_path / "segmenter.onnx"
    seg.export_onnx(net, path)
    sess = make_session(path)
    check_signature("segmenter", sess)  # the runtime's contract: names, shapes, dynamic batch
    for batch in (1, 3):
        x = torch.rand(batch, 3, 128, 128)
        got = sess.run(None, {"rgb": x.numpy()})[0]
        with torch.no_grad():
            assert np.max(np.abs(got - net(x).numpy())) < 1e-4


def _write_pairs(root: Path, n: int, rng: np.random.Generator) -> None:
    """Synthetic "aerial" pairs: a blue water band of random position/width on green ground."""
    (root / "images").mkdir(parents=True)
    (root / "masks").mkdir()
    for i in range(n):
        h, w = 96, 144
        cols = np.arange(w)[None, :] + np.zeros((h, 1))
        centre = rng.uniform(20, w - 20) + rng.uniform(-0.3, 0.3) * np.arange(h)[:, None]
        water = np.abs(cols - centre) < rng.uniform(8, 30)
        img = np.empty((h, w, 3), np.uint8)
        img[:] = (60, 130, 50)  # RGB ground
        img[water] = (40, 80, 160)  # RGB water
        img = np.clip(img + rng.normal(0, 6, img.shape), 0, 255).astype(np.uint8)
        cv2.imwrite(str(root / "images" / f"f{i:03d}.jpg"), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
        cv2.imwrite(str(root / "masks" / f"f{i:03d}.png"), water.astype(np.uint8) * 255)


def test_load_folder_pairs_resizes_and_thresholds(tmp_path: Path) -> None:
    _write_pairs(tmp_path / "d", 4, np.random.default_rng(0))
    (tmp_path / "d" / "images" / "orphan.jpg").write_bytes(b"")  # no mask: ignored
    stems, rgb, mask = seg.load_folder(tmp_path / "d")
    assert stems == ["f000", "f001", "f002", "f003"]
    assert rgb.shape == (4, 3, 128, 128) and rgb.dtype == np.float32
    assert rgb.min() >= 0.0 and rgb.max() <= 1.0
    assert set(np.unique(mask)) == {0.0, 1.0}
    # water pixels are blue in the image
    blue = rgb[:, 2] > rgb[:, 1]
    assert np.mean(blue[mask[:, 0] > 0]) > 0.9 and np.mean(blue[mask[:, 0] == 0]) < 0.1


def test_load_folder_errors(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="images/"):
        seg.load_folder(tmp_path)
    (tmp_path / "images").mkdir()
    (tmp_path / "masks").mkdir()
    with pytest.raises(ValueError, match="no image/mask pairs"):
        seg.load_folder(tmp_path)


def test_heldout_split_is_deterministic() -> None:
    stems = [f"img{i}" for i in range(200)]
    a, b = seg.heldout_split(stems), seg.heldout_split(list(stems))
    assert np.array_equal(a, b)
    assert 0.05 < a.mean() < 0.3


def test_augment_keeps_mask_aligned_and_changes_appearance() -> None:
    g = torch.Generator().manual_seed(0)
    rgb = torch.rand(16, 3, 128, 128) * 0.5 + 0.25
    mask = (torch.rand(16, 1, 128, 128) > 0.5).float()
    x, y = seg.augment(rgb, mask, g)
    assert x.shape == rgb.shape and float(x.min()) >= 0.0 and float(x.max()) <= 1.0
    for i in range(16):  # geometry: identity or horizontal flip, applied to both
        same, flipped = torch.equal(y[i], mask[i]), torch.equal(y[i], mask[i].flip(-1))
        assert same or flipped
    assert float((x - rgb).abs().mean()) > 0.02


class _Oracle(nn.Module):
    def __init__(self, masks: np.ndarray, invert: bool = False) -> None:
        super().__init__()
        self.masks, self.invert, self.i = masks, invert, 0

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        m = self.masks[self.i:self.i + len(x)]
        self.i += len(x)
        return torch.from_numpy(1.0 - m if self.invert else m)


def test_evaluate_metrics() -> None:
    rng = np.random.default_rng(0)
    mask = (rng.random((5, 1, 128, 128)) > 0.5).astype(np.float32)
    rgb = np.zeros((5, 3, 128, 128), np.float32)
    perfect = seg.evaluate(_Oracle(mask), rgb, mask, batch=2)
    assert perfect["iou"] == 1.0 and perfect["pixel_accuracy"] == 1.0
    assert perfect["obs_cell_accuracy"] == 1.0 and perfect["images"] == 5
    wrong = seg.evaluate(_Oracle(mask, invert=True), rgb, mask, batch=2)
    assert wrong["iou"] == 0.0 and wrong["pixel_accuracy"] == 0.0


def test_render_dataset_matches_masks_and_includes_off_river_views() -> None:
    rng = np.random.default_rng(0)
    rgb, mask = seg.render_dataset([5], 6, 0.0, 0.5, rng, desc="test")
    assert rgb.shape == (6, 3, 128, 128) and mask.shape == (6, 1, 128, 128)
    on_river = mask.mean()
    assert on_river > 0.2  # safe poses look at the river
    _, mask_off = seg.render_dataset([5], 6, 1.0, 0.0, np.random.default_rng(1), desc="test")
    assert mask_off.mean() < on_river


def test_cli_trains_from_a_folder(tmp_path: Path) -> None:
    _write_pairs(tmp_path / "data", 40, np.random.default_rng(1))
    out = tmp_path / "seg"
    r = subprocess.run(
        [sys.executable, "-m", "cade.export.cli", "segmenter", "--data", str(tmp_path / "data"),
         "--out", str(out), "--epochs", "12", "--batch-size", "8", "--width", "4",
         "--lr", "0.01"],
        capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["source"].startswith("folder data")
    assert metrics["heldout"]["images"] + metrics["train_images"] == 40
    assert metrics["heldout"]["iou"] > 0.6, metrics["heldout"]
    check_signature("segmenter", make_session(out / "segmenter.onnx"))
    assert (out / "preview.png").is_file() and (out / "segmenter.pt").is_file()
    model, saved = seg.load_checkpoint(out / "segmenter.pt")
    assert model.width == 4 and saved["heldout"] == metrics["heldout"]


def test_cli_bad_folder_is_one_line_error(tmp_path: Path) -> None:
    r = subprocess.run([sys.executable, "-m", "cade.export.cli", "segmenter", "--data",
                        str(tmp_path), "--out", str(tmp_path / "o")],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert "images/" in r.stderr and r.stderr.strip().count("\n") == 0

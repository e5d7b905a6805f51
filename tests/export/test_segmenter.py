"""The water segmenter: network contract, ONNX export, data loading and validation, splits,
augmentation, metrics, and ``cade-export segmenter`` / ``set-segmenter`` through the real CLI
on a tiny folder (training, fine-tuning, provenance in the bundle manifest)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
import torch.nn.functional as F

from cade.export import segmenter as seg
from cade.export import segmenter_data as data
from cade.runtime.bundle import load_bundle, make_session
from cade.runtime.signatures import check_signature
from tests.runtime.bundle_factory import make_bundle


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


def test_an_onnx_export_recovers_as_a_tinyunet_that_fine_tunes_with_frozen_batchnorm(
        tmp_path: Path) -> None:
    torch.manual_seed(0)
    net = seg.TinyUNet(6)
    net.train()
    net(torch.rand(4, 3, 128, 128))  # non-trivial BatchNorm statistics, folded by the export
    net.eval()
    seg.export_onnx(net, tmp_path / "segmenter.onnx")
    back = seg.load_onnx(tmp_path / "segmenter.onnx")
    assert back.width == 6 and back.frozen_bn and not back.training
    x = torch.rand(3, 3, 128, 128)
    with torch.no_grad():
        ref = net(x)
        assert float((back(x) - ref).abs().max()) < 1e-4
        back.train()  # BatchNorm stays in eval mode: training mode computes the same
        assert all(not m.training for m in back.modules() if isinstance(m, torch.nn.BatchNorm2d))
        assert float((back(x) - ref).abs().max()) < 1e-4
    opt = torch.optim.Adam(back.parameters(), lr=1e-2)
    loss = seg.segmentation_loss(back.logits(x), (x[:, :1] > 0.5).float(), "bce-dice")
    loss.backward()
    opt.step()
    with torch.no_grad():
        assert float((back.eval()(x) - ref).abs().max()) > 1e-3  # it trains
    # the flag survives a checkpoint and widening
    seg.save_checkpoint(back, {}, tmp_path / "ft.pt")
    again, _ = seg.load_checkpoint(tmp_path / "ft.pt")
    assert again.frozen_bn and seg.widen(again, 8).frozen_bn
    # a checkpoint of an ordinary run trains its BatchNorm as before
    seg.save_checkpoint(net, {}, tmp_path / "plain.pt")
    plain, _ = seg.load_checkpoint(tmp_path / "plain.pt")
    assert not plain.frozen_bn and plain.train().enc1[0][1].training


def test_load_onnx_refuses_what_is_not_a_segmenter_export(tmp_path: Path) -> None:
    bundle = make_bundle(tmp_path / "b")
    for name in ("policy.onnx", "segmenter.onnx"):  # a GRU; a 1x1-convolution stand-in
        with pytest.raises(ValueError, match=name):
            seg.load_onnx(bundle / name)
    (tmp_path / "junk.onnx").write_bytes(b"not a model")
    with pytest.raises(ValueError, match="junk.onnx"):
        seg.load_onnx(tmp_path / "junk.onnx")
    with pytest.raises(ValueError, match="no segmenter"):
        seg.load_init(make_bundle(tmp_path / "none", segmenter=False))
    with pytest.raises(ValueError, match="no such file"):
        seg.load_init(tmp_path / "missing.pt")


def test_widen_keeps_the_function_and_trains_the_new_channels() -> None:
    torch.manual_seed(0)
    net = seg.TinyUNet(4)
    net.train()
    net(torch.rand(4, 3, 128, 128))  # non-trivial BatchNorm statistics
    net.eval()
    wide = seg.widen(net, 6).eval()
    assert wide.width == 6
    x = torch.rand(2, 3, 128, 128)
    with torch.no_grad():
        assert torch.allclose(wide.logits(x), net.logits(x), atol=1e-5)
    # the new channels are not dead: after one step the output depends on them
    wide.train()
    opt = torch.optim.SGD(wide.parameters(), lr=0.1)
    for _ in range(2):
        opt.zero_grad()
        F.binary_cross_entropy_with_logits(wide.logits(x), (x[:, 2:] > 0.5).float()).backward()
        opt.step()
    # dec2 reads [upsampled 2w | skip 2w]: channels 8-11 are the new ones of the first block
    assert float(wide.dec2[0].weight.detach()[:, 8:12].abs().sum()) > 0
    grad = wide.enc1[0][0].weight.grad
    assert grad is not None and float(grad[4:].abs().sum()) > 0
    with pytest.raises(ValueError, match="narrow"):
        seg.widen(net, 3)


def test_lovasz_hinge_is_the_iou_loss_of_confident_masks() -> None:
    rng = np.random.default_rng(0)
    y = torch.from_numpy(rng.random((3, 1, 16, 16)) < 0.4).float()
    pred = y.clone()
    pred[:, :, :5] = 1.0 - pred[:, :, :5]  # some rows wrong
    # margins of 2: each wrong pixel's hinge error is 3, each right one's -1 (no loss), so
    # the loss is 3 (1 - IoU) of the thresholded mask per image
    got = seg.lovasz_hinge_loss(2.0 * (2.0 * pred - 1.0), y)
    inter = (pred * y).sum(dim=(1, 2, 3))
    union = ((pred + y) > 0).float().sum(dim=(1, 2, 3))
    assert float(got) == pytest.approx(float((3.0 * (1.0 - inter / union)).mean()), rel=1e-5)
    assert float(seg.lovasz_hinge_loss(5.0 * (2.0 * y - 1.0), y)) == 0.0
    assert float(seg.lovasz_hinge_loss(torch.zeros_like(y), y)) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="loss"):
        seg.segmentation_loss(torch.zeros_like(y), y, "dice")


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
    stems, rgb, mask = data.load_folder(tmp_path / "d")
    assert stems == ["f000", "f001", "f002", "f003"]
    assert rgb.shape == (4, 128, 128, 3) and rgb.dtype == np.uint8
    assert mask.shape == (4, 128, 128) and set(np.unique(mask)) == {0, 1}
    blue = rgb[..., 2].astype(int) > rgb[..., 1]  # water pixels are blue in the image
    assert np.mean(blue[mask > 0]) > 0.9 and np.mean(blue[mask == 0]) < 0.1
    assert data.load_folder(tmp_path / "d", ["f002"])[0] == ["f002"]


def _one_pair(root: Path, mask: np.ndarray, image_hw: tuple[int, int] = (8, 12)) -> None:
    (root / "images").mkdir(parents=True, exist_ok=True)
    (root / "masks").mkdir(exist_ok=True)
    cv2.imwrite(str(root / "images" / "a.jpg"), np.zeros((*image_hw, 3), np.uint8))
    cv2.imwrite(str(root / "masks" / "a.png"), mask)


def test_folder_errors_name_the_file(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="images/"):
        data.folder_pairs(tmp_path)
    (tmp_path / "images").mkdir()
    (tmp_path / "masks").mkdir()
    with pytest.raises(ValueError, match="no image/mask pairs"):
        data.folder_pairs(tmp_path)
    _one_pair(tmp_path / "lone", np.zeros((8, 12), np.uint8))
    (tmp_path / "lone" / "images" / "b.jpg").write_bytes(b"x")
    with pytest.raises(ValueError, match=r"b\.jpg: no partner"):
        data.folder_pairs(tmp_path / "lone")
    _one_pair(tmp_path / "size", np.zeros((9, 12), np.uint8))
    with pytest.raises(ValueError, match=r"a\.png: mask is 12x9 but its image is 12x8"):
        data.load_folder(tmp_path / "size")
    grey = np.zeros((8, 12), np.uint8)
    grey[0, 0] = 128
    _one_pair(tmp_path / "grey", grey)
    with pytest.raises(ValueError, match=r"a\.png: mask is not binary"):
        data.load_folder(tmp_path / "grey")
    ok = np.zeros((8, 12), np.uint8)
    ok[4:] = 1  # 0/1 masks are fine
    _one_pair(tmp_path / "ok", ok)
    assert data.load_folder(tmp_path / "ok")[2].mean() == 0.5


def test_split_is_fixed_by_stem_with_a_subset_kept_for_test(tmp_path: Path) -> None:
    stems = [f"{i:05d}" for i in range(100)]
    a = data.make_split(stems, test_first=["00003", "00097"])
    assert a == data.make_split(list(reversed(stems)), test_first=["00097", "00003"])
    assert len(a["test"]) == 20 and len(a["train"]) == 80
    assert set(a["test"]) | set(a["train"]) == set(stems) and not set(a["test"]) & set(a["train"])
    assert {"00003", "00097"} <= set(a["test"])
    path = tmp_path / "split.json"
    path.write_text(json.dumps(a))
    assert data.read_split(path, "test") == a["test"]
    with pytest.raises(ValueError, match="split.json"):
        data.read_split(path, "validation")


def test_render_cache_reuses_chunks(tmp_path: Path) -> None:
    rgb, mask = data.cached_renders(tmp_path, 5, 3)
    assert rgb.shape == (3, 128, 128, 3) and mask.shape == (3, 128, 128)
    assert data.chunk_path(tmp_path, 5, 0, 3).is_file()
    again = data.cached_renders(tmp_path, 5, 3)
    assert np.array_equal(again[0], rgb) and np.array_equal(again[1], mask)
    assert np.array_equal(data.render_chunk(5, 1, 1)[0][0], rgb[1])  # frame i is itself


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


def test_random_convolution_scrambles_colour_keeps_layout_and_is_seeded() -> None:
    rgb = torch.zeros(12, 3, 128, 128)
    rgb[:, 0, :, 64:] = 0.8  # a red right half ...
    rgb[:, 2, :, :64] = 0.6  # ... beside a blue left half: one edge at column 64
    rgb += torch.rand(12, 3, 128, 128, generator=torch.Generator().manual_seed(9)) * 0.05
    x = seg.random_convolution(rgb, torch.Generator().manual_seed(3), p=1.0)
    again = seg.random_convolution(rgb, torch.Generator().manual_seed(3), p=1.0)
    assert torch.equal(x, again)  # seeded
    assert x.shape == rgb.shape and float(x.min()) >= 0.0 and float(x.max()) <= 1.0
    assert all(float((x[i] - rgb[i]).abs().mean()) > 1e-3 for i in range(12))
    edge = (x[..., 1:] - x[..., :-1]).abs().sum(dim=(1, 2)).argmax(dim=1)  # per image
    assert torch.all((edge - 63).abs() <= 3)  # the edge stays where it was
    assert torch.equal(seg.random_convolution(rgb, torch.Generator().manual_seed(3), p=0.0), rgb)


def test_texture_noise_is_seeded_and_says_nothing_about_the_label() -> None:
    rgb = torch.full((64, 3, 128, 128), 0.5)
    mask = torch.zeros(64, 1, 128, 128)
    mask[:, :, 64:] = 1.0  # the lower half is water
    x = seg.texture_noise(rgb, mask, torch.Generator().manual_seed(4), p=1.0)
    assert torch.equal(x, seg.texture_noise(rgb, mask, torch.Generator().manual_seed(4), 1.0))
    assert x.shape == rgb.shape and float(x.min()) >= 0.0 and float(x.max()) <= 1.0
    water, land = x[:, :, 64:].std(dim=(1, 2, 3)), x[:, :, :64].std(dim=(1, 2, 3))
    assert float(water.max()) > 0.03 and float(land.max()) > 0.03  # texture on both
    rougher = (water > land).float().mean()  # which region is rougher is a coin toss
    assert 0.25 < float(rougher) < 0.75
    assert abs(float(x.mean()) - 0.5) < 0.01  # multiplicative around 1: brightness kept
    assert torch.equal(seg.texture_noise(rgb, mask, torch.Generator().manual_seed(4), 0.0), rgb)


def test_random_crop_warps_image_and_mask_alike() -> None:
    g = torch.Generator().manual_seed(1)
    rgb = torch.zeros(32, 3, 128, 128)
    rgb[:, 2, 64:] = 1.0  # blue lower half ...
    mask = torch.zeros(32, 1, 128, 128)
    mask[:, :, 64:] = 1.0  # ... is water
    x, y = seg.random_crop(rgb, mask, g, p=1.0)
    assert set(torch.unique(y).tolist()) <= {0.0, 1.0}
    agree = ((x[:, 2:3] > 0.5) == (y > 0.5)).float().mean()
    assert float(agree) > 0.98
    assert not torch.equal(y, mask)


def test_mask_metrics_on_hand_made_masks() -> None:
    true = np.zeros((2, 128, 128), bool)
    true[0, :64] = True  # top half
    true[1, :, :64] = True  # left half
    pred = np.zeros_like(true)
    pred[:, :, :64] = True  # left half for both
    m = seg.mask_metrics(pred, true)
    assert m["pixel_iou"] == pytest.approx((1 / 3 + 1.0) / 2)
    assert m["patch_iou"] == pytest.approx((1 / 3 + 1.0) / 2)
    assert m["images"] == 2
    assert seg.mask_metrics(np.zeros((1, 128, 128), bool), np.zeros((1, 128, 128), bool))[
        "pixel_iou"] == 1.0


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "cade.export.cli", *args],
                          capture_output=True, text=True, timeout=300)


@pytest.mark.slow
def test_cli_trains_fine_tunes_and_the_bundle_records_the_real_data(tmp_path: Path) -> None:
    _write_pairs(tmp_path / "data", 30, np.random.default_rng(1))
    common = ["--data", str(tmp_path / "data"), "--batch-size", "8", "--width", "4",
              "--lr", "0.01", "--render-cache", str(tmp_path / "cache"), "--log-every", "20",
              "--data-source", "hand-made bands", "--data-terms", "test data"]
    # real data only (no renders)
    r = _cli("segmenter", "--out", str(tmp_path / "real"), "--renders", "0", "--steps", "60",
             "--checkpoint-every", "30", *common)
    assert r.returncode == 0, r.stderr[-2000:]
    metrics = json.loads((tmp_path / "real" / "metrics.json").read_text())
    split = json.loads((tmp_path / "real" / "split.json").read_text())
    assert len(split["test"]) == 6 and len(split["train"]) == 24
    assert metrics["real_test"]["images"] == 6
    assert metrics["real_test"]["pixel_iou"] > 0.6, metrics["real_test"]
    assert metrics["trained_on"]["real"]["source"] == "hand-made bands"
    assert "renders" not in metrics["trained_on"]
    assert "step 60/60 loss" in (tmp_path / "real" / "train.log").read_text()
    check_signature("segmenter", make_session(tmp_path / "real" / "segmenter.onnx"))
    # fine-tuning it with renders mixed in, from its checkpoint, with the split file
    r = _cli("segmenter", "--out", str(tmp_path / "ft"), "--init",
             str(tmp_path / "real" / "segmenter.pt"), "--split",
             str(tmp_path / "real" / "split.json"), "--renders", "6", "--heldout-renders", "4",
             "--steps", "20", "--real-fraction", "0.75", *common, "--width", "6")  # widened
    assert r.returncode == 0, r.stderr[-2000:]
    ft = json.loads((tmp_path / "ft" / "metrics.json").read_text())
    assert ft["trained_on"]["renders"]["frames"] == 6
    assert ft["trained_on"]["init"] == "segmenter.pt"
    assert ft["trained_on"]["real"]["split"] == "split.json"
    assert ft["trained_on"]["before"]["real"]["source"] == "hand-made bands"
    assert "renders" not in ft["trained_on"]["before"]  # the init saw real data only
    assert ft["heldout_renders"]["images"] == 4 and ft["real_test"]["images"] == 6
    model, saved = seg.load_checkpoint(tmp_path / "ft" / "segmenter.pt")
    assert model.width == 6 and ft["trained_on"]["widened_from_width"] == 4
    assert saved["trained_on"] == ft["trained_on"]
    # into a bundle: the manifest says what the segmenter was trained on
    make_bundle(tmp_path / "bundle")
    r = _cli("set-segmenter", str(tmp_path / "bundle"), "--segmenter-checkpoint",
             str(tmp_path / "ft" / "segmenter.pt"))
    assert r.returncode == 0, r.stderr[-2000:]
    spec = load_bundle(tmp_path / "bundle").manifest.segmenter
    assert spec.trained_on["real"]["source"] == "hand-made bands"
    assert spec.trained_on["real"]["terms"] == "test data"
    assert spec.trained_on["heldout_iou_measured_on"] == "real_test"
    assert spec.heldout_iou == pytest.approx(ft["real_test"]["pixel_iou"])
    r = _cli("bundle", "--help")
    assert "--segmenter-checkpoint" in r.stdout


def test_a_render_only_run_measured_on_a_folder_does_not_claim_its_images(
        tmp_path: Path) -> None:
    _write_pairs(tmp_path / "data", 10, np.random.default_rng(2))
    args = seg.SegmenterArgs(out=str(tmp_path / "zero"), renders=4, heldout_renders=0,
                             render_cache=str(tmp_path / "cache"), data=str(tmp_path / "data"),
                             real_fraction=0.0, data_source="hand-made bands", steps=2,
                             batch_size=4, width=2, log_every=1, checkpoint_every=2,
                             texture_noise=0.5, randconv=0.5)  # the render-only recipe
    _, metrics, _ = seg.train(args, log=lambda line: None)
    assert metrics["args"]["texture_noise"] == 0.5  # the recipe is recorded with the run
    trained_on = metrics["trained_on"]
    assert "real" not in trained_on and trained_on["evaluated_on"]["source"] == "hand-made bands"
    assert metrics["real_test"]["images"] == 2  # still measured on the folder's test stems
    args.real_fraction, args.out = 0.5, str(tmp_path / "mixed")
    _, metrics, _ = seg.train(args, log=lambda line: None)
    assert metrics["trained_on"]["real"]["train_images"] == 8
    assert "evaluated_on" not in metrics["trained_on"]


def test_cli_bad_folder_is_one_line_error(tmp_path: Path) -> None:
    r = _cli("segmenter", "--data", str(tmp_path), "--out", str(tmp_path / "o"), "--renders", "0")
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert "images/" in r.stderr and r.stderr.strip().count("\n") == 0


def test_set_segmenter_records_provenance_and_moves_between_bundles(tmp_path: Path) -> None:
    from cade.export.bundle import SegmenterSource, replace_segmenter

    trained_on = {"renders": {"frames": 10}, "real": {"source": "somebody's flights",
                                                      "terms": "CC-BY-4.0"}}
    seg.save_checkpoint(seg.TinyUNet(2).eval(),
                        {"trained_on": trained_on, "real_test": {"pixel_iou": 0.61}},
                        tmp_path / "segmenter.pt")
    a = make_bundle(tmp_path / "a")
    replace_segmenter(a, SegmenterSource(checkpoint=tmp_path / "segmenter.pt"))
    spec = load_bundle(a).manifest.segmenter
    assert spec.heldout_iou == pytest.approx(0.61)
    assert spec.trained_on == {**trained_on, "heldout_iou_measured_on": "real_test"}
    # a bundle without a segmenter takes a's, with its manifest section
    b = make_bundle(tmp_path / "b", segmenter=False)
    replace_segmenter(b, SegmenterSource(bundle=a))
    loaded = load_bundle(b)
    assert loaded.has_segmenter and loaded.manifest.segmenter == spec
    assert (b / "segmenter.onnx").read_bytes() == (a / "segmenter.onnx").read_bytes()


def test_cli_fine_tunes_a_bundles_segmenter_from_its_onnx_file(tmp_path: Path) -> None:
    """A user with the shipped bundle and their own labelled flights: no checkpoint needed."""
    from cade.export.bundle import SegmenterSource, replace_segmenter

    seg.save_checkpoint(seg.TinyUNet(2).eval(), {"trained_on": {
        "real": {"source": "the vendor's flights", "terms": "theirs"}}}, tmp_path / "seg.pt")
    bundle = make_bundle(tmp_path / "bundle")
    replace_segmenter(bundle, SegmenterSource(checkpoint=tmp_path / "seg.pt"))
    _write_pairs(tmp_path / "data", 10, np.random.default_rng(2))
    r = _cli("segmenter", "--out", str(tmp_path / "ft"), "--init", str(bundle), "--renders", "0",
             "--steps", "2", "--batch-size", "4", "--data", str(tmp_path / "data"),
             "--data-source", "my flights", "--data-terms", "mine")
    assert r.returncode == 0, r.stderr[-2000:]
    metrics = json.loads((tmp_path / "ft" / "metrics.json").read_text())
    trained_on = metrics["trained_on"]
    assert metrics["init_eval"]["real_test"]["images"] == 2  # where it started, on the test stems
    assert "step 0 eval" in (tmp_path / "ft" / "train.log").read_text()
    assert trained_on["init"] == "bundle/segmenter.onnx" and trained_on["batchnorm"] == "frozen"
    assert trained_on["real"]["source"] == "my flights"
    assert trained_on["before"]["real"]["source"] == "the vendor's flights"
    model, _ = seg.load_checkpoint(tmp_path / "ft" / "segmenter.pt")
    assert model.width == 2 and model.frozen_bn
    # fine-tuned again: the whole history stays, the vendor's data terms included
    r = _cli("segmenter", "--out", str(tmp_path / "ft2"), "--init", str(tmp_path / "ft" /
             "segmenter.pt"), "--renders", "0", "--steps", "1", "--batch-size", "4", "--data",
             str(tmp_path / "data"), "--data-source", "more flights", "--data-terms", "mine")
    assert r.returncode == 0, r.stderr[-2000:]
    again = json.loads((tmp_path / "ft2" / "metrics.json").read_text())["trained_on"]
    assert again["init"] == "segmenter.pt" and again["real"]["source"] == "more flights"
    assert again["before"]["real"]["source"] == "my flights"
    assert again["before"]["before"]["real"]["terms"] == "theirs"
    r = _cli("segmenter", "--out", str(tmp_path / "x"), "--init", str(bundle / "policy.onnx"),
             "--renders", "0", "--data", str(tmp_path / "data"))
    assert r.returncode == 2 and "policy.onnx" in r.stderr and "Traceback" not in r.stderr

"""``cade-export perception``: IoU and baselines on hand-made masks, decision agreement, the
written table and picture, and one-line errors for bad folders."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from tests.runtime.bundle_factory import (
    make_bundle,
    realistic_bundle,
    recorded_segmenter_frames,
    segmenter_onnx,
)

BLUE, RED = (0, 0, 255), (255, 0, 0)  # RGB; the test segmenter calls blue water


def _pair(root: Path, stem: str, image_left_blue: bool, mask: np.ndarray) -> None:
    (root / "images").mkdir(parents=True, exist_ok=True)
    (root / "masks").mkdir(exist_ok=True)
    img = np.zeros((128, 128, 3), np.uint8)
    img[:] = RED
    if image_left_blue:
        img[:, :64] = BLUE
    cv2.imwrite(str(root / "images" / f"{stem}.png"), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    cv2.imwrite(str(root / "masks" / f"{stem}.png"), mask.astype(np.uint8) * 255)


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "cade.export.cli", "perception", *args],
                          capture_output=True, text=True, timeout=120)


def test_iou_baselines_and_agreement_on_hand_made_masks(tmp_path: Path) -> None:
    bundle = realistic_bundle(tmp_path / "bundle")
    top, left = np.zeros((128, 128), bool), np.zeros((128, 128), bool)
    top[:64] = True
    left[:, :64] = True
    data = tmp_path / "data"
    _pair(data, "a", True, top)  # predicted left half, truth top half: IoU 1/3
    _pair(data, "b", True, left)  # predicted = truth: IoU 1
    (tmp_path / "only_b.txt").write_text("# a subset\nb\n")
    r = _cli(str(bundle), "--data", str(data), "--out", str(tmp_path / "out"), "--subset",
             f"b-only={tmp_path / 'only_b.txt'}")
    assert r.returncode == 0, r.stderr[-2000:]
    rows = json.loads((tmp_path / "out" / "summary.json").read_text())["rows"]
    s = rows["all"]
    assert s["images"] == 2
    assert s["pixel_iou"] == pytest.approx((1 / 3 + 1) / 2)
    assert s["patch_iou"] == pytest.approx((1 / 3 + 1) / 2)
    assert s["lower_half_pixel_iou"] == pytest.approx((0 + 1 / 3) / 2)
    assert s["all_water_pixel_iou"] == pytest.approx(0.5)
    b = rows["b-only (all)"]
    assert b["images"] == 1 and b["pixel_iou"] == 1.0 and b["action_agrees"] == 1.0
    per_image = (tmp_path / "out" / "per_image.csv").read_text().splitlines()
    assert per_image[0].startswith("stem,pixel_iou,patch_iou") and len(per_image) == 3
    assert "| all | 2 | 0.667 | 0.667 |" in (tmp_path / "out" / "summary.md").read_text()
    strips = cv2.imread(str(tmp_path / "out" / "strips.png"))
    assert strips.shape[0] == 128 and strips.shape[1] >= 2 * 3 * 128
    # only the test part of a split
    (tmp_path / "split.json").write_text(json.dumps({"train": ["a"], "test": ["b"]}))
    r = _cli(str(bundle), "--data", str(data), "--out", str(tmp_path / "out2"), "--split",
             str(tmp_path / "split.json"))
    assert r.returncode == 0, r.stderr[-2000:]
    rows = json.loads((tmp_path / "out2" / "summary.json").read_text())["rows"]
    assert rows["test split"]["images"] == 1 and rows["test split"]["pixel_iou"] == 1.0


def test_the_evaluation_runs_the_segmenter_the_runtime_runs(tmp_path: Path) -> None:
    # a crafted 8-bit twin that also calls green water (the recorded frames it is held to have
    # no green): the default evaluates it, as the runtime would run it; --segmenter-precision
    # fp32 evaluates segmenter.onnx
    bundle = make_bundle(tmp_path / "bundle", int8=segmenter_onnx(green=40.0),
                         extra_files={"check.npz": recorded_segmenter_frames()})
    left = np.zeros((128, 128), bool)
    left[:, :64] = True
    data = tmp_path / "data"
    (data / "images").mkdir(parents=True)
    (data / "masks").mkdir()
    img = np.zeros((128, 128, 3), np.uint8)
    img[:, :64] = BLUE
    img[:, 64:] = (0, 255, 0)  # green land: water for the twin only
    cv2.imwrite(str(data / "images" / "b.png"), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    cv2.imwrite(str(data / "masks" / "b.png"), left.astype(np.uint8) * 255)
    for flags, model, want in (([], "int8", 0.5), (["--segmenter-precision", "fp32"], "fp32", 1.0)):
        out = tmp_path / model
        r = _cli(str(bundle), "--data", str(data), "--out", str(out), *flags)
        assert r.returncode == 0, r.stderr[-2000:]
        summary = json.loads((out / "summary.json").read_text())
        assert summary["segmenter"] == model and summary["rows"]["all"]["pixel_iou"] == want
        assert f"segmenter: segmenter{'_int8' if model == 'int8' else ''}.onnx" in \
            (out / "summary.md").read_text()


def test_policy_sensitivity_perturbs_the_truth_by_a_few_pixels(tmp_path: Path) -> None:
    """The truth's top half water: shifted right it is the same mask (the same action), 2 px
    of dilation adds two rows, erosion removes two (the frame's edge is no boundary), 3 px
    down adds three; the summary and the table carry the figures."""
    bundle = realistic_bundle(tmp_path / "bundle")
    top = np.zeros((128, 128), bool)
    top[:64] = True
    data = tmp_path / "data"
    _pair(data, "a", True, top)
    r = _cli(str(bundle), "--data", str(data), "--out", str(tmp_path / "out"))
    assert r.returncode == 0, r.stderr[-2000:]
    s = json.loads((tmp_path / "out" / "summary.json").read_text())["rows"]["all"]
    assert s["shift_right_2_pixel_iou"] == 1.0 and s["shift_right_2_agrees"] == 1.0
    assert s["dilate_2_pixel_iou"] == pytest.approx(64 / 66)
    assert s["erode_2_pixel_iou"] == pytest.approx(62 / 64)
    assert s["shift_down_3_pixel_iou"] == pytest.approx(64 / 67)
    assert all(s[f"{k}_agrees"] in (0.0, 1.0) for k in ("dilate_2", "erode_2", "shift_down_3"))
    md = (tmp_path / "out" / "summary.md").read_text()
    assert "Policy sensitivity" in md and "| all | 1.000 / 100% |" in md
    assert "Policy sensitivity" in r.stdout


class _WaterFractionPolicy:
    """A stand-in policy: climbs when over half the observation is water, else descends; the
    other axes hold. Its vertical choice is the only one a segmenter's error can move."""

    def initial_state(self) -> np.ndarray:
        return np.zeros(64, np.float32)

    def step(self, obs: np.ndarray, prev: object, h: np.ndarray) -> SimpleNamespace:
        return SimpleNamespace(action=(0 if obs.mean() > 0.4 else 2, 1, 0, 1))


def test_agreement_is_reported_per_action_axis(tmp_path: Path) -> None:
    """Truth a quarter water, prediction half water: the stand-in policy's vertical choice
    differs, its other choices agree; the table names each axis."""
    from cade.export.perception_eval import ImageResult, axis_table, evaluate_image, summarise
    from cade.runtime.bundle import load_bundle
    from cade.runtime.models import Segmenter
    from cade.runtime.perception import Perception

    bundle = load_bundle(make_bundle(tmp_path / "bundle"))
    img = np.zeros((128, 128, 3), np.uint8)
    img[:] = RED
    img[:, :64] = BLUE  # the test segmenter's water: the left half
    quarter = np.zeros((128, 128), bool)
    quarter[:32] = True
    policy = _WaterFractionPolicy()
    results: list[ImageResult] = []
    for stem, truth in (("a", quarter), ("b", img[..., 2] > 0)):  # b: truth = prediction
        results.append(evaluate_image(stem, img, truth, Perception(Segmenter(bundle)),
                                      Perception(None), policy))  # type: ignore[arg-type]
    a = results[0].values
    assert a["action_agrees"] == 0.0 and a["action_agrees_vertical"] == 0.0
    assert a["action_agrees_yaw"] == a["action_agrees_longitudinal"] == 1.0
    assert a["action_agrees_lateral"] == 1.0 and results[1].values["action_agrees"] == 1.0
    s = summarise(results)
    assert s["action_agrees"] == s["action_agrees_vertical"] == 0.5
    md = axis_table({"all": s})
    assert "| images | vertical | yaw | longitudinal | lateral |" in md
    assert "| all | 50% | 100% | 100% | 100% |" in md


@pytest.mark.parametrize("problem", ["missing partner", "wrong size", "not binary"])
def test_bad_folders_are_one_line_errors_naming_the_file(tmp_path: Path, problem: str) -> None:
    bundle = realistic_bundle(tmp_path / "bundle")
    data = tmp_path / "data"
    mask = np.zeros((128, 128), np.uint8)
    _pair(data, "a", True, mask > 0)
    if problem == "missing partner":
        (data / "masks" / "a.png").rename(data / "masks" / "z.png")
        name = "a.png"
    elif problem == "wrong size":
        cv2.imwrite(str(data / "masks" / "a.png"), np.zeros((64, 128), np.uint8))
        name = "a.png"
    else:
        mask[3, 3] = 77
        cv2.imwrite(str(data / "masks" / "a.png"), mask)
        name = "a.png"
    r = _cli(str(bundle), "--data", str(data), "--out", str(tmp_path / "out"))
    assert r.returncode == 2, r.stderr
    last = r.stderr.strip().splitlines()[-1]  # (after the progress bar, if it had started)
    assert "Traceback" not in r.stderr and last.startswith("cade-export perception: error: ")
    assert name in last

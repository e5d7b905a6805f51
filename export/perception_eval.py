"""``cade-export perception``: how well a bundle's segmenter sees water on an image/mask
folder, and what that does to the policy's decisions.

    cade-export perception BUNDLE --data DIR --out OUT [--split FILE --part test]
                           [--subset NAME=STEMS.txt ...]

Per image, both masks go through the runtime's own rules (``cade.runtime.perception``): the
prediction is ``Perception.from_rgb`` (INTER_AREA resize to 128x128, segmenter, > 0.5), the
truth is ``Perception.from_mask`` of the labelled mask (area resize, > 0.5). Reported:

* pixel IoU of the 128x128 water masks, and patch IoU of the 16x16 observation patches (what
  the policy sees); an image with no water in either mask scores 1;
* the same for two constant guesses: the lower half of the frame is water, all is water;
* decision agreement: the policy's greedy action from a reset GRU state (zeros, previous
  action no-op) on the predicted observation equals its action on the true one (all 4 axes),
  and per action axis (vertical, yaw, longitudinal, lateral: which choice a segmenter's error
  moves; from a reset state the vertical one moves most, see docs/perception.md);
* the policy's sensitivity: the same agreement for the true mask itself shifted by a few
  pixels, eroded and dilated (:data:`PERTURBATIONS`), beside the IoU of each with the truth:
  how much agreement a segmenter can hope for with errors of that size, a limit set by the
  policy (how often a frame is near one of its decision boundaries), not by the segmenter.

Writes ``OUT/per_image.csv``, ``OUT/summary.json``, ``OUT/summary.md`` (a table: means over
all images and over each ``--subset``) and ``OUT/strips.png`` (RGB | truth | prediction per
image). Bad input (missing partner, mask size differing from its image, non-binary mask,
stems absent from the folder) ends with a one-line error naming the file, exit status 2.
"""

from __future__ import annotations

import csv
import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from cade.contract import ACTION_AXES, MASK_SIZE, NOOP, patchify
from cade.export import segmenter_data as data
from cade.progress import progress
from cade.runtime.bundle import Bundle, load_bundle
from cade.runtime.models import Policy, Segmenter
from cade.runtime.perception import Perception


def _shift(mask: np.ndarray, down: int, right: int) -> np.ndarray:
    """``mask`` moved ``down`` rows and ``right`` columns, the edge rows/columns repeated."""
    rows = np.clip(np.arange(mask.shape[0]) - down, 0, mask.shape[0] - 1)
    cols = np.clip(np.arange(mask.shape[1]) - right, 0, mask.shape[1] - 1)
    return mask[rows][:, cols]


def _morph(op: Any, mask: np.ndarray, px: int) -> np.ndarray:
    """``cv2.erode`` or ``cv2.dilate`` of a bool mask by ``px`` pixels (3x3 steps)."""
    return op(mask.astype(np.uint8), np.ones((3, 3), np.uint8), iterations=px).astype(bool)


PERTURBATIONS: dict[str, tuple[str, Callable[[np.ndarray], np.ndarray]]] = {
    "shift_right_2": ("shifted 2 px right", lambda m: _shift(m, 0, 2)),
    "shift_down_3": ("shifted 3 px down", lambda m: _shift(m, 3, 0)),
    "erode_2": ("eroded 2 px", lambda m: _morph(cv2.erode, m, 2)),
    "dilate_2": ("dilated 2 px", lambda m: _morph(cv2.dilate, m, 2)),
}
"""Perturbations of the true 128x128 mask for the policy-sensitivity figures: errors of the
size a good segmenter makes at the river's edges (2 px is 1.6 % of the frame)."""
SENSITIVITY = tuple(f"{k}_{m}" for k in PERTURBATIONS for m in ("pixel_iou", "agrees"))
AXIS_AGREEMENT = tuple(f"action_agrees_{axis}" for axis in ACTION_AXES)
"""Per action axis: the policy's choice on that axis equals its choice on the truth."""
METRICS = ("pixel_iou", "patch_iou", "lower_half_pixel_iou", "lower_half_patch_iou",
           "all_water_pixel_iou", "all_water_patch_iou", "action_agrees", *AXIS_AGREEMENT,
           *SENSITIVITY)
STRIP_COLUMNS = 4
"""RGB | truth | prediction triplets per row of ``strips.png``."""


def iou(pred: np.ndarray, true: np.ndarray) -> float:
    """Intersection over union of two bool arrays; 1.0 when both are empty."""
    p, t = np.asarray(pred, bool), np.asarray(true, bool)
    union = int(np.sum(p | t))
    return 1.0 if union == 0 else int(np.sum(p & t)) / union


LOWER_HALF = np.zeros((MASK_SIZE, MASK_SIZE), bool)
LOWER_HALF[MASK_SIZE // 2:] = True
ALL_WATER = np.ones((MASK_SIZE, MASK_SIZE), bool)


@dataclass
class ImageResult:
    stem: str
    values: dict[str, float]
    rgb128: np.ndarray
    truth: np.ndarray
    pred: np.ndarray


def _greedy_action(policy: Policy, obs: np.ndarray) -> tuple[int, ...]:
    step = policy.step(obs, NOOP, policy.initial_state())
    return tuple(int(a) for a in step.action)


def evaluate_image(stem: str, rgb: np.ndarray, water: np.ndarray, seg: Perception,
                   gt: Perception, policy: Policy | None) -> ImageResult:
    """All metrics of one full-size RGB image and its bool water mask."""
    pred = seg.from_rgb(rgb)
    if pred.fault:
        raise RuntimeError(f"{stem}: segmenter fault: {pred.fault}")
    true = gt.from_mask(water)
    v: dict[str, float] = {
        "pixel_iou": iou(pred.mask, true.mask),
        "patch_iou": iou(pred.obs > 0.5, true.obs > 0.5),
    }
    for name, guess in (("lower_half", LOWER_HALF), ("all_water", ALL_WATER)):
        v[f"{name}_pixel_iou"] = iou(guess, true.mask)
        v[f"{name}_patch_iou"] = iou(patchify(guess) > 0.5, true.obs > 0.5)
    if policy is not None:
        action, predicted = _greedy_action(policy, true.obs), _greedy_action(policy, pred.obs)
        v["action_agrees"] = float(predicted == action)
        for key, a, b in zip(AXIS_AGREEMENT, action, predicted, strict=True):
            v[key] = float(a == b)
        for key, (_, perturb) in PERTURBATIONS.items():
            moved = perturb(true.mask)
            v[f"{key}_pixel_iou"] = iou(moved, true.mask)
            v[f"{key}_agrees"] = float(_greedy_action(policy, patchify(moved)) == action)
    small = cv2.resize(rgb, (MASK_SIZE, MASK_SIZE), interpolation=cv2.INTER_AREA)
    return ImageResult(stem, v, small, true.mask, pred.mask)


def summarise(results: list[ImageResult]) -> dict[str, float]:
    """Mean of every metric over ``results`` (and their count)."""
    out: dict[str, float] = {"images": len(results)}
    for k in METRICS:
        vals = [r.values[k] for r in results if k in r.values]
        if vals:
            out[k] = float(np.mean(vals))
    return out


def evaluate_folder(bundle: Bundle, directory: str | Path, stems: list[str] | None = None,
                    segmenter: Segmenter | None = None) -> list[ImageResult]:
    """Per-image results of a bundle on a folder (only ``stems`` when given), with
    ``segmenter`` (default: the one the runtime would run, :class:`Segmenter` ``auto``)."""
    seg = Perception(segmenter or Segmenter(bundle))
    gt = Perception(None)
    policy = Policy(bundle) if "policy" in bundle.sessions else None
    pairs = data.folder_pairs(directory)
    if stems is not None:
        by_stem = {s: (s, i, m) for s, i, m in pairs}
        for s in stems:
            if s not in by_stem:
                raise ValueError(f"{directory}: stem {s!r} (from the split or subset) is not "
                                 "in the folder")
        pairs = [by_stem[s] for s in stems]
    results = []
    for stem, ip, mp in progress(pairs, desc="evaluate", unit="img"):
        rgb, water = data.read_pair(ip, mp)
        results.append(evaluate_image(stem, rgb, water, seg, gt, policy))
    return results


def table(rows: dict[str, dict[str, float]]) -> str:
    """Markdown table: one row per image set."""
    head = ("| images | n | pixel IoU | patch IoU | lower-half pixel / patch | all-water "
            "pixel / patch | action agreement |")
    lines = [head, "|---|---:|---:|---:|---:|---:|---:|"]
    for name, s in rows.items():
        agree = f"{s['action_agrees']:.0%}" if "action_agrees" in s else "n/a"
        lines.append(
            f"| {name} | {int(s['images'])} | {s['pixel_iou']:.3f} | {s['patch_iou']:.3f} | "
            f"{s['lower_half_pixel_iou']:.3f} / {s['lower_half_patch_iou']:.3f} | "
            f"{s['all_water_pixel_iou']:.3f} / {s['all_water_patch_iou']:.3f} | {agree} |")
    return "\n".join(lines) + "\n" + axis_table(rows) + sensitivity_table(rows)


def axis_table(rows: dict[str, dict[str, float]]) -> str:
    """Markdown table of the decision agreement per action axis; empty without a policy."""
    if not any(AXIS_AGREEMENT[0] in s for s in rows.values()):
        return ""
    lines = ["", "Decision agreement per action axis (the policy's choice on the axis from the "
             "prediction equal to its choice from the truth):", "",
             "| images | " + " | ".join(ACTION_AXES) + " |",
             "|---|" + "---:|" * len(ACTION_AXES)]
    for name, s in rows.items():
        lines.append(f"| {name} | " + " | ".join(f"{s[k]:.0%}" for k in AXIS_AGREEMENT) + " |")
    return "\n".join(lines) + "\n"


def sensitivity_table(rows: dict[str, dict[str, float]]) -> str:
    """Markdown table of the policy's sensitivity (pixel IoU with the truth / action
    agreement per perturbation of the true mask); empty without a policy."""
    if not any(f"{k}_agrees" in s for s in rows.values() for k in PERTURBATIONS):
        return ""
    names = [name for name, _ in PERTURBATIONS.values()]
    lines = ["", "Policy sensitivity: the true mask perturbed, pixel IoU with the truth / the "
             "policy's action on it equal to its action on the truth:", "",
             "| images | " + " | ".join(names) + " |",
             "|---|" + "---:|" * len(names)]
    for name, s in rows.items():
        cells = [f"{s[f'{k}_pixel_iou']:.3f} / {s[f'{k}_agrees']:.0%}" for k in PERTURBATIONS]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def strips(results: list[ImageResult], columns: int = STRIP_COLUMNS) -> np.ndarray:
    """RGB image: per result a triplet RGB | truth | prediction (128 px each), with the
    stem and pixel IoU written on the prediction, ``columns`` triplets per row."""
    tiles = []
    for r in results:
        truth = np.repeat((r.truth[..., None] * 255).astype(np.uint8), 3, axis=2)
        pred = np.repeat((r.pred[..., None] * 255).astype(np.uint8), 3, axis=2)
        pred[r.pred & ~r.truth] = (230, 60, 60)  # false water: red
        pred[~r.pred & r.truth] = (60, 60, 230)  # missed water: blue
        text = f"{r.stem} {r.values['pixel_iou']:.2f}"
        cv2.putText(pred, text, (3, 12), cv2.FONT_HERSHEY_SIMPLEX, 0.38, (0, 200, 0), 1,
                    cv2.LINE_AA)
        gap = np.full((MASK_SIZE, 4, 3), 255, np.uint8)
        tiles.append(np.concatenate([r.rgb128, truth, pred, gap], axis=1))
    while len(tiles) % columns:
        tiles.append(np.full_like(tiles[0], 255))
    rows = [np.concatenate(tiles[i:i + columns], axis=1) for i in range(0, len(tiles), columns)]
    return np.concatenate(rows, axis=0)


def run(bundle_path: str | Path, directory: str | Path, out: str | Path,
        split: str | None = None, part: str = "test",
        subsets: dict[str, str] | None = None, precision: str = "auto") -> dict[str, Any]:
    """The whole command; returns the summary (also written to ``OUT/summary.json``)."""
    stems = data.read_split(split, part) if split else None
    subset_stems = {name: data.read_stem_list(path) for name, path in (subsets or {}).items()}
    bundle = load_bundle(bundle_path)
    if not bundle.has_segmenter:
        raise ValueError(f"{bundle_path}: bundle has no segmenter")
    segmenter = Segmenter(bundle, precision)
    results = evaluate_folder(bundle, directory, stems, segmenter)
    label = f"{part} split" if split else "all"
    rows = {label: summarise(results)}
    for name, keep in subset_stems.items():
        chosen = [r for r in results if r.stem in set(keep)]
        if chosen:
            rows[f"{name} ({label})"] = summarise(chosen)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "per_image.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["stem", *METRICS])
        for r in results:
            w.writerow([r.stem, *(f"{r.values[k]:.4f}" if k in r.values else "" for k in METRICS)])
    summary = {"bundle": str(bundle_path), "data": Path(directory).name,
               "split": Path(split).name if split else None, "part": part if split else None,
               "segmenter": segmenter.precision, "rows": rows}
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    (out / "summary.md").write_text(f"segmenter: {segmenter.file}\n\n" + table(rows))
    cv2.imwrite(str(out / "strips.png"), cv2.cvtColor(strips(results), cv2.COLOR_RGB2BGR))
    return summary

"""``cade-export average-segmenters``: one segmenter whose weights are the weighted mean of
several segmenters fine-tuned from the same start.

Why: segmenters fine-tuned from one network lie in one basin of the loss, and the mean of
their weights is usually at least as good as each of them and steadier under a change of
images (weight averaging, "model soups": Wortsman et al., ICML 2022; the fine-tuned network
averaged with the one it started from: WiSE-FT, Wortsman et al., CVPR 2022). A user who has
fine-tuned the shipped segmenter on their own flights can average the result with the
shipped one, so that it keeps what the shipped one knew. Measured in docs/perception.md.

The inputs are ONNX exports (``segmenter.onnx`` files or bundle directories), recovered with
:func:`cade.export.segmenter.load_onnx`: every one then holds its BatchNorm folded into the
convolutions, so their weights are comparable tensor by tensor. (A ``segmenter.pt``
checkpoint keeps BatchNorm apart: export it first, ``cade-export segmenter`` writes its
``segmenter.onnx``.) Networks of another architecture or size are refused. Averaging networks
that were *not* fine-tuned from one start gives a broken segmenter: with ``--data`` the
command measures the result on the split's test images, and ``set-segmenter`` records that
figure in the manifest.

Writes ``OUT/segmenter.onnx`` and ``OUT/metrics.json`` (what each input was trained on, with
its weight, and ``real_test`` with ``--data``), which ``set-segmenter --segmenter`` reads.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from cade.export import segmenter as seg
from cade.export import segmenter_data as data

SHARED = ("renders", "real", "arch")
"""Records of ``trained_on`` that, where every input has the same one, are also written at the
top of the average's (so the data it rests on reads as for a trained segmenter); each input's
whole record stays under ``average_of``."""


@dataclass(frozen=True)
class AverageArgs:
    """What ``cade-export average-segmenters`` reads."""

    inputs: list[Path]
    """Two or more ``segmenter.onnx`` files or bundle directories, fine-tuned from one start."""
    out: Path
    """Output folder: ``segmenter.onnx`` and ``metrics.json``."""
    weights: list[float] = field(default_factory=list)
    """One weight per input (> 0, normalised to sum 1); empty: all equal."""
    data: Path | None = None
    """Labelled folder (``images/``, ``masks/``) whose ``split`` test images measure the result."""
    split: Path | None = None
    """Split file of ``data`` (JSON with ``train`` and ``test`` stem lists)."""


def _read(path: Path) -> seg.Init:
    """An input (its ``name``: ``<folder>/segmenter.onnx``, as recorded)."""
    if path.is_dir():
        return seg.bundle_segmenter(path, str(path))
    if not path.is_file():
        raise ValueError(f"{path}: no such file or bundle directory")
    if path.suffix != ".onnx":
        raise ValueError(f"{path}: give a segmenter.onnx or a bundle directory (a checkpoint "
                         "keeps its BatchNorm apart; cade-export segmenter writes its "
                         "segmenter.onnx beside it)")
    try:
        model = seg.load_onnx(path)
    except ValueError as e:  # name the file once
        raise ValueError(str(e) if str(path) in str(e) else f"{path}: {e}") from None
    return seg.Init(model, dict(seg.sibling_metrics(path).get("trained_on") or {}),
                    f"{path.resolve().parent.name}/{path.name}")


def _weights(args: AverageArgs) -> list[float]:
    if len(args.inputs) < 2:
        raise ValueError("give two or more segmenters to average")
    w = list(args.weights) or [1.0] * len(args.inputs)
    if len(w) != len(args.inputs):
        raise ValueError(f"--weights: {len(w)} weights for {len(args.inputs)} segmenters")
    if not all(math.isfinite(x) and x > 0 for x in w):
        raise ValueError(f"--weights must all be finite and > 0, got {w}")
    return [x / sum(w) for x in w]


def average_state(inputs: list[tuple[Path, seg.SegNet]],
                  weights: list[float]) -> dict[str, torch.Tensor]:
    """The weighted mean of the state dicts of the ``(path, network)`` inputs (integer
    buffers: the first input's). ``ValueError`` naming the input whose architecture, tensors
    or shapes differ from the first's, or when the mean is not finite."""
    (first, net), *others = inputs
    states = [m.state_dict() for _, m in inputs]
    for (path, other), state in zip(others, states[1:], strict=True):
        if seg.arch_of(other) != seg.arch_of(net):
            raise ValueError(f"{path} is a {seg.arch_of(other)} segmenter, {first} a "
                             f"{seg.arch_of(net)}: cannot average them")
        for key, t in states[0].items():
            if key not in state or state[key].shape != t.shape:
                raise ValueError(f"{path}: tensor {key} is missing or has another shape "
                                 f"than in {first} (another network size)")
    out: dict[str, torch.Tensor] = {}
    for key, t in states[0].items():
        if not t.is_floating_point():
            out[key] = t.clone()
            continue
        mean = sum(w * state[key].double() for state, w in zip(states, weights, strict=True))
        out[key] = torch.as_tensor(mean).to(t.dtype)
        if not torch.isfinite(out[key]).all():
            raise ValueError(f"tensor {key} of the average is not finite (NaN or infinity in "
                             f"{', '.join(str(p) for p, _ in inputs)})")
    return out


def average_segmenters(args: AverageArgs) -> dict[str, Any]:
    """Average, export and (with ``data``) measure; returns the metrics written."""
    weights = _weights(args)
    if (args.data is None) != (args.split is None):
        raise ValueError("--data and --split go together")
    inputs = [_read(Path(p)) for p in args.inputs]
    model = inputs[0].model
    model.load_state_dict(average_state([(Path(p), i.model) for p, i in
                                         zip(args.inputs, inputs, strict=True)], weights))
    model.eval()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    seg.export_onnx(model, out / "segmenter.onnx")
    trained_on: dict[str, Any] = {
        key: inputs[0].trained_on[key] for key in SHARED
        if all(key in i.trained_on and i.trained_on[key] == inputs[0].trained_on[key]
               for i in inputs)}
    trained_on["average_of"] = [
        {"segmenter": i.name, "weight": round(w, 6), "trained_on": i.trained_on}
        for i, w in zip(inputs, weights, strict=True)]
    metrics: dict[str, Any] = {"trained_on": trained_on}
    if args.data is not None and args.split is not None:
        stems = data.read_split(args.split, "test")
        if not stems:
            raise ValueError(f"{args.split}: the split has no test stems")
        _, rgb, mask = data.load_folder(args.data, stems, desc="load test")
        metrics["real_test"] = seg.mask_metrics(seg.predict(model, rgb) > 0.5, mask > 0)
        trained_on["evaluated_on"] = {"folder": Path(args.data).resolve().name,
                                      "split": Path(args.split).name}
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2) + "\n")
    return metrics

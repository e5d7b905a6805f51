"""``cade-export quantize-segmenter``: the segmenter's 8-bit twin, ``segmenter_int8.onnx``.

The segmenter is most of the runtime's frame -> waypoint time and is compute bound (convolutions
at 64x64 and 32x32), so 8-bit arithmetic pays: onnxruntime's static quantization
(``quantize_static``) in the QDQ format, weights int8 per output channel, activations uint8
per tensor with ranges calibrated (min/max) on frames the runtime would see: seeded realistic
renders and, with ``--data``, a labelled folder's train images, every frame resized like a
camera frame (``INTER_AREA`` to 128x128); the first stage stays float (:data:`FLOAT_CONVS`).
Measured on the shipped segmenter (``docs/perception.md``): ~3.9 -> ~2.3 ms a frame on one
core, the same real test-split IoU.

The float model stays in the bundle: fine-tuning (``cade-export segmenter --init BUNDLE``),
``set-segmenter --from-bundle`` and the evaluation of the float model read it, and the twin is
held to it. The manifest's ``segmenter.int8`` records the SHA-256 of the ``segmenter.onnx`` it
was made from (a bundle whose segmenter has changed since is refused at load), the calibration
frames, and the share of water-mask pixels the twin shares with the float model on held-out
frames (renders of another set and, with ``--split``, the folder's test images); below
:data:`cade.runtime.bundle.INT8_MIN_AGREEMENT` the command refuses to write it (and
``load_bundle`` refuses a twin below it on the recorded frames of ``check.npz``). The
runtime runs the twin when the bundle has one (``cade-runtime --segmenter-precision``).
"""

from __future__ import annotations

import logging
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

import cade.manifest as mf
import cade.runtime.bundle as rb
import cade.runtime.bundle_check as rbc
import cade.runtime.bundle_write as rbw
from cade.export import segmenter_data as data
from cade.progress import progress

CALIBRATION_RENDER_SET = 998
"""Render set of the calibration renders (the bundle's recorded frames are set 999)."""
HELDOUT_RENDER_SET = 997
"""Render set of the held-out renders the agreement is measured on."""
FLOAT_CONVS = 2
"""The first convolutions (in graph order) stay float: in the ``TinyUNet`` the first stage,
which turns the image's colours into features at 64x64 (in the ``LiteFPN`` the stem and the
first block's depthwise convolution, also at 64x64). All int8, the shipped segmenter's masks
followed the float ones on 99.2 % of held-out pixels, but on 85 % only on a white-balanced
pink render and on 93 % on the worst real photograph; with these two float, 99.8 % / 99.7 %
(lowest frame 98.8 % / 96.1 %) at 2.34 instead of 2.25 ms a frame."""


@dataclass(frozen=True)
class QuantizeArgs:
    """What ``cade-export quantize-segmenter`` reads."""

    bundle: Path
    """Bundle directory with a ``segmenter.onnx`` (rewritten in place)."""
    data: Path | None = None
    """Labelled folder (``images/``, ``masks/``): its train images join the calibration."""
    split: Path | None = None
    """Split file of ``data``: train stems calibrate, test stems measure the agreement
    (without it every image calibrates)."""
    renders: int = 64
    """Calibration renders (render set :data:`CALIBRATION_RENDER_SET`)."""
    real: int = 64
    """At most this many of the folder's train images calibrate (evenly spaced by stem)."""
    heldout_renders: int = 32
    """Renders of another set (:data:`HELDOUT_RENDER_SET`) the agreement is measured on."""


def _spaced(items: list[str], count: int) -> list[str]:
    if len(items) <= count:
        return items
    return [items[i] for i in np.linspace(0, len(items) - 1, count).round().astype(int)]


def quantize(src: Path, dst: Path, calibration: np.ndarray) -> None:
    """``src`` (float ONNX) -> ``dst`` (QDQ int8), activation ranges from ``calibration``."""
    import onnx
    from onnxruntime.quantization import (
        CalibrationDataReader,
        CalibrationMethod,
        QuantFormat,
        QuantType,
        quant_pre_process,
        quantize_static,
    )

    class Reader(CalibrationDataReader):
        def __init__(self) -> None:
            self.frames = iter(progress(calibration, desc="calibrate", unit="frame"))

        def get_next(self) -> dict[str, np.ndarray] | None:
            frame = next(self.frames, None)
            return None if frame is None else {"rgb": frame[None]}

    with tempfile.TemporaryDirectory(prefix="cade-quant-") as tmp:
        pre = Path(tmp) / "pre.onnx"
        # the exporter's graph has shape-dependent nodes that symbolic inference cannot
        # follow; onnx's own shape inference and onnxruntime's fusions are what QDQ needs
        quant_pre_process(str(src), str(pre), skip_symbolic_shape=True)
        convs = [n.name for n in onnx.load(str(pre)).graph.node if n.op_type == "Conv"]
        quiet = logging.getLogger().level
        logging.getLogger().setLevel(logging.WARNING)
        try:
            quantize_static(str(pre), str(dst), Reader(), quant_format=QuantFormat.QDQ,
                            per_channel=True, activation_type=QuantType.QUInt8,
                            weight_type=QuantType.QInt8, calibrate_method=CalibrationMethod.MinMax,
                            nodes_to_exclude=convs[:FLOAT_CONVS])
        finally:
            logging.getLogger().setLevel(quiet)


def quantize_segmenter(args: QuantizeArgs) -> dict[str, Any]:
    """Make ``segmenter_int8.onnx`` for the bundle ``args.bundle`` (module docstring); returns
    the manifest's ``segmenter.int8`` section plus the measured times."""
    out = Path(args.bundle)
    bundle = rb.load_bundle(out)
    if not bundle.has_segmenter or bundle.manifest.segmenter is None:
        raise ValueError(f"{out}: bundle has no segmenter.onnx to quantize")
    for name, n, low in (("--renders", args.renders, 1), ("--real", args.real, 0),
                         ("--heldout-renders", args.heldout_renders, 1)):
        if n < low:
            raise ValueError(f"{name} must be at least {low}, got {n}")
    if args.split is not None and args.data is None:
        raise ValueError("--split needs --data (the folder it splits)")
    calib_rgb, _ = data.render_chunk(CALIBRATION_RENDER_SET, 0, args.renders)
    held_rgb, _ = data.render_chunk(HELDOUT_RENDER_SET, 0, args.heldout_renders)
    calibration: dict[str, Any] = {"renders": {"set": CALIBRATION_RENDER_SET,
                                               "frames": args.renders},
                                   "scheme": f"QDQ; weights int8 per channel, activations uint8 "
                                             f"per tensor; min/max calibration; the first "
                                             f"{FLOAT_CONVS} convolutions float"}
    measured_on: dict[str, Any] = {"renders": {"set": HELDOUT_RENDER_SET,
                                               "frames": args.heldout_renders}}
    held = [data.model_input(held_rgb)]
    calib = [data.model_input(calib_rgb)]
    if args.data is not None:
        stems = [s for s, _, _ in data.folder_pairs(args.data)]
        test: list[str] = []
        if args.split is not None:
            stems = data.read_split(args.split, "train")
            test = data.read_split(args.split, "test")
        chosen = _spaced(sorted(stems), args.real)
        if chosen:
            _, rgb, _ = data.load_folder(args.data, chosen, desc="calibration images")
            calib.append(data.model_input(rgb))
        calibration["real"] = {"folder": Path(args.data).name, "images": len(chosen),
                               **({"split": Path(args.split).name, "part": "train"}
                                  if args.split is not None else {})}
        if args.split is not None and test:
            _, rgb, _ = data.load_folder(args.data, test, desc="held-out images")
            held.append(data.model_input(rgb))
            measured_on["real"] = {"folder": Path(args.data).name, "images": len(test),
                                   "split": Path(args.split).name, "part": "test"}
    heldout = np.concatenate(held)
    float_session = bundle.sessions["segmenter"]
    with tempfile.TemporaryDirectory(prefix="cade-quant-") as tmp:
        int8_path = Path(tmp) / rb.INT8_NAME
        quantize(out / "segmenter.onnx", int8_path, np.concatenate(calib))
        int8_session = rb.make_session(int8_path)
        agreement = rb.mask_agreement(rb.segment_frames(int8_session, heldout),
                                      rb.segment_frames(float_session, heldout))
        times = {"fp32_ms": rbc.median_call_ms(float_session, {"rgb": heldout[:1]}, 100),
                 "int8_ms": rbc.median_call_ms(int8_session, {"rgb": heldout[:1]}, 100)}
        int8_bytes = int8_path.read_bytes()
    section = mf.Int8Spec(source_sha256=bundle.manifest.files["segmenter.onnx"],
                          mask_agreement=float(agreement.mean()),
                          min_mask_agreement=float(agreement.min()),
                          measured_on=measured_on, calibration=calibration)
    if section.mask_agreement < rb.INT8_MIN_AGREEMENT:
        raise ValueError(f"the 8-bit segmenter's water masks agree with segmenter.onnx's on "
                         f"only {section.mask_agreement:.2%} of the held-out pixels (needs >= "
                         f"{rb.INT8_MIN_AGREEMENT:.0%}): not written")
    files: dict[str, bytes | str | Path] = {
        name: (out / name).read_bytes() for name in bundle.manifest.files if name != rb.INT8_NAME}
    files[rb.INT8_NAME] = int8_bytes
    files[rb.CHECK_NAME] = _with_segmenter_frames(out, bundle)
    assert bundle.manifest.segmenter is not None
    spec = bundle.manifest.segmenter.model_copy(update={"int8": section})
    rbw.write_bundle(out, files, bundle.manifest.model_copy(update={"segmenter": spec}))
    report = rbc.check_bundle(out)
    if not report.ok:
        raise RuntimeError("bundle with the 8-bit segmenter fails its check:\n" + report.text())
    return {**section.model_dump(), **times}


def _with_segmenter_frames(out: Path, bundle: rb.Bundle) -> bytes:
    """``check.npz`` holding recorded segmenter frames (the loader holds the twin to them):
    the bundle's own when it has them, else the exporter's recorded frames
    (:func:`cade.export.bundle.segmenter_frames`) with ``segmenter.onnx``'s outputs."""
    from cade.export.bundle import npz_bytes, segmenter_frames

    recorded = rb.recorded_frames(out, bundle.manifest)
    if "segmenter/rgb" not in recorded or "segmenter/water_prob" not in recorded:
        rgb = segmenter_frames()
        recorded["segmenter/rgb"] = rgb
        recorded["segmenter/water_prob"] = rb.segment_frames(bundle.sessions["segmenter"], rgb)
    return npz_bytes(recorded)

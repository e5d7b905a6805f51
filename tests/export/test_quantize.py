"""``cade-export quantize-segmenter``: the segmenter's 8-bit twin, through the real CLI, on the
shipped segmenter (a random-weight network's probabilities sit at 0.5, where any rounding flips
the mask)."""

from __future__ import annotations

import io
import json
import logging
from pathlib import Path

import cv2
import numpy as np
import pytest

import cade.runtime.bundle as rb
from cade.export.bundle import SegmenterSource, replace_segmenter
from cade.export.cli import main
from cade.export.quantize import FLOAT_CONVS
from cade.export.segmenter_data import render_chunk
from cade.runtime.bundle import (
    INT8_MIN_AGREEMENT,
    INT8_NAME,
    default_bundle_path,
    load_bundle,
    mask_agreement,
    sha256_file,
)
from cade.runtime.bundle_check import check_bundle
from cade.runtime.bundle_write import write_bundle
from cade.runtime.models import Segmenter
from tests.runtime.bundle_factory import segmenter_onnx


def _without_twin(dst: Path) -> Path:
    """A copy of the shipped bundle without its 8-bit twin."""
    src = load_bundle(default_bundle_path())
    assert src.manifest.segmenter is not None
    files = {n: (src.root / n).read_bytes() for n in src.manifest.files if n != INT8_NAME}
    spec = src.manifest.segmenter.model_copy(update={"int8": None})
    write_bundle(dst, files, src.manifest.model_copy(update={"segmenter": spec}))
    return dst


def _folder(root: Path) -> tuple[Path, Path]:
    """Four labelled renders (3 train, 1 test) and their split file."""
    rgb, mask = render_chunk(5, 0, 4)
    for d in ("images", "masks"):
        (root / d).mkdir(parents=True)
    stems = [f"f{i}" for i in range(4)]
    for s, im, m in zip(stems, rgb, mask, strict=True):
        cv2.imwrite(str(root / "images" / f"{s}.png"), im[..., ::-1])
        cv2.imwrite(str(root / "masks" / f"{s}.png"), m * 255)
    split = root / "split.json"
    split.write_text(json.dumps({"train": stems[:3], "test": stems[3:]}))
    return root, split


@pytest.fixture(scope="module")
def twin(tmp_path_factory: pytest.TempPathFactory) -> Path:
    tmp = tmp_path_factory.mktemp("quant")
    bundle = _without_twin(tmp / "bundle")
    data, split = _folder(tmp / "data")
    code = main(["quantize-segmenter", str(bundle), "--data", str(data), "--split", str(split),
                 "--renders", "4", "--heldout-renders", "3"])
    assert code == 0
    return bundle


def test_quantize_writes_a_twin_the_runtime_runs_and_records_its_making(twin: Path) -> None:
    b = load_bundle(twin)
    spec = b.manifest.segmenter
    assert spec is not None and spec.int8 is not None
    assert spec.int8.source_sha256 == sha256_file(twin / "segmenter.onnx")
    assert spec.int8.calibration["renders"]["frames"] == 4
    assert spec.int8.calibration["real"] == {"folder": "data", "images": 3,
                                             "split": "split.json", "part": "train"}
    assert spec.int8.measured_on["real"]["images"] == 1
    assert f"the first {FLOAT_CONVS} convolutions float" in spec.int8.calibration["scheme"]
    assert spec.int8.mask_agreement >= INT8_MIN_AGREEMENT
    assert Segmenter(b).precision == "int8"
    r = check_bundle(twin)
    assert r.ok, r.text()
    assert "[ok] segmenter_int8 follows segmenter" in r.text()
    # it is 8-bit inside (QDQ nodes) and follows the float model on frames it never saw
    import onnx

    ops = {n.op_type for n in onnx.load(str(twin / INT8_NAME)).graph.node}
    assert {"QuantizeLinear", "DequantizeLinear"} <= ops
    rgb = np.ascontiguousarray(render_chunk(11, 0, 3)[0])
    fp32, int8 = Segmenter(b, "fp32"), Segmenter(b, "int8")
    agree = mask_agreement(np.stack([int8(x) for x in rgb]), np.stack([fp32(x) for x in rgb]))
    assert agree.min() >= 0.95, agree


def test_a_new_segmenter_drops_the_twin_and_another_bundles_brings_its_own(
        twin: Path, tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    dst = tmp_path / "dst"
    dst.mkdir()
    for f in twin.iterdir():
        (dst / f.name).write_bytes(f.read_bytes())
    (tmp_path / "seg.onnx").write_bytes(segmenter_onnx())
    with caplog.at_level(logging.WARNING):
        replace_segmenter(dst, SegmenterSource(onnx=tmp_path / "seg.onnx"))
    assert "segmenter_int8.onnx was made from the segmenter being replaced" in caplog.text
    b = load_bundle(dst)
    assert "segmenter_int8" not in b.sessions and not (dst / INT8_NAME).exists()
    assert b.manifest.segmenter is not None and b.manifest.segmenter.int8 is None
    replace_segmenter(dst, SegmenterSource(bundle=twin))
    b = load_bundle(dst)
    assert Segmenter(b).precision == "int8"
    assert (dst / INT8_NAME).read_bytes() == (twin / INT8_NAME).read_bytes()
    assert check_bundle(dst).ok


def test_a_twin_below_the_agreement_floor_is_not_written(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture) -> None:
    bundle = _without_twin(tmp_path / "bundle")
    before = (bundle / "manifest.json").read_bytes()
    monkeypatch.setattr(rb, "INT8_MIN_AGREEMENT", 1.01)  # nothing can reach it
    code = main(["quantize-segmenter", str(bundle), "--renders", "2", "--heldout-renders", "2"])
    err = capsys.readouterr().err
    assert code == 2 and "not written" in err.strip().splitlines()[-1]
    assert (bundle / "manifest.json").read_bytes() == before
    assert not (bundle / INT8_NAME).exists()


@pytest.mark.parametrize("argv, message", [
    (["--renders", "0"], "--renders must be at least 1"),
    (["--split", "x.json"], "--split needs --data"),
])
def test_bad_options_end_in_one_line(tmp_path: Path, capsys: pytest.CaptureFixture,
                                     argv: list[str], message: str) -> None:
    code = main(["quantize-segmenter", str(default_bundle_path()), *argv])
    err = capsys.readouterr().err
    assert code == 2 and message in err and len(err.strip().splitlines()) == 1


def test_a_twin_with_a_nan_scale_is_refused_at_load(twin: Path, tmp_path: Path) -> None:
    import onnx
    from onnx import numpy_helper

    from cade.manifest import BundleError

    model = onnx.load(str(twin / INT8_NAME))
    scale = next(i for i in model.graph.initializer
                 if i.name.endswith("_scale") and i.data_type == onnx.TensorProto.FLOAT)
    bad = numpy_helper.to_array(scale).copy()
    bad[...] = np.nan
    scale.CopyFrom(numpy_helper.from_array(bad, scale.name))
    dst = tmp_path / "bundle"
    b = load_bundle(twin)
    files = {n: (twin / n).read_bytes() for n in b.manifest.files}
    files[INT8_NAME] = model.SerializeToString()
    # quantized arithmetic stays finite whatever the scale: the load's probe passes it, the
    # twin's agreement with the recorded float outputs does not
    with pytest.raises(BundleError, match="segmenter_int8.onnx: its water masks agree with the "
                       "recorded segmenter outputs on only"):
        write_bundle(dst, files, b.manifest)


def test_a_bundle_without_recorded_segmenter_frames_gets_them_with_its_twin(
        tmp_path: Path) -> None:
    bundle = _without_twin(tmp_path / "bundle")
    b = load_bundle(bundle)
    with np.load(bundle / "check.npz") as z:
        kept = {k: z[k] for k in z.files if not k.startswith("segmenter/")}
    buf = io.BytesIO()
    np.savez(buf, **kept)
    files = {n: (bundle / n).read_bytes() for n in b.manifest.files}
    files["check.npz"] = buf.getvalue()
    write_bundle(bundle, files, b.manifest)  # as a bundle exported with --segmenter SEG.onnx
    assert main(["quantize-segmenter", str(bundle), "--renders", "8", "--heldout-renders",
                 "3"]) == 0
    with np.load(bundle / "check.npz") as z:
        assert {"segmenter/rgb", "segmenter/water_prob"} <= set(z.files)
        assert set(kept) <= set(z.files)  # the other models' recorded cases are kept
    assert Segmenter(load_bundle(bundle)).precision == "int8"


def test_a_bundle_without_check_npz_takes_another_bundles_twin(twin: Path,
                                                               tmp_path: Path) -> None:
    bundle = _without_twin(tmp_path / "bundle")
    b = load_bundle(bundle)
    files = {n: (bundle / n).read_bytes() for n in b.manifest.files if n != "check.npz"}
    write_bundle(bundle, files, b.manifest)
    (bundle / "check.npz").unlink()
    replace_segmenter(bundle, SegmenterSource(bundle=twin))
    # the twin's recorded frames come with it, so the loader can hold it to them
    assert Segmenter(load_bundle(bundle)).precision == "int8"

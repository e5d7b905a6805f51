"""``cade-export average-segmenters``: the weighted mean of the folded weights, provenance of
every input into the bundle manifest, and one-line refusals of what cannot be averaged."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import onnx
import pytest
import torch
from onnx import numpy_helper

from cade.export import segmenter as seg
from cade.export import segmenter_average as avg
from cade.export.cli import main
from cade.runtime.bundle import load_bundle, make_session
from cade.runtime.signatures import check_signature
from tests.export.test_segmenter import _write_pairs

ROOT = Path(__file__).resolve().parents[2]


def _export(path: Path, width: int, seed: int, trained_on: dict | None = None) -> Path:
    """A TinyUNet with random weights and BatchNorm statistics, exported (and its metrics)."""
    torch.manual_seed(seed)
    net = seg.TinyUNet(width)
    net.train()
    with torch.no_grad():
        net(torch.rand(4, 3, 128, 128))
    path.parent.mkdir(parents=True, exist_ok=True)
    seg.export_onnx(net.eval(), path)
    if trained_on is not None:
        path.with_name("metrics.json").write_text(json.dumps({"trained_on": trained_on}))
    return path


def _weights(path: Path) -> dict[str, np.ndarray]:
    return {i.name: numpy_helper.to_array(i) for i in onnx.load(str(path)).graph.initializer}


def test_the_average_is_the_weighted_mean_of_the_folded_weights(tmp_path: Path) -> None:
    a = _export(tmp_path / "a" / "segmenter.onnx", 4, 0)
    b = _export(tmp_path / "b" / "segmenter.onnx", 4, 1)
    out = tmp_path / "avg"
    assert main(["average-segmenters", str(a), str(b), "--out", str(out),
                 "--weights", "3", "1"]) == 0
    check_signature("segmenter", make_session(out / "segmenter.onnx"))
    wa, wb, wm = _weights(a), _weights(b), _weights(out / "segmenter.onnx")
    assert set(wm) == set(wa)
    differ = 0
    for name, m in wm.items():
        np.testing.assert_allclose(m, 0.75 * wa[name] + 0.25 * wb[name], atol=1e-6)
        differ += not np.allclose(wa[name], wb[name])
    assert differ > 10  # the two inputs really differ, so the mean is not one of them
    # equal weights by default
    assert main(["average-segmenters", str(a), str(b), "--out", str(tmp_path / "eq")]) == 0
    for name, m in _weights(tmp_path / "eq" / "segmenter.onnx").items():
        np.testing.assert_allclose(m, 0.5 * wa[name] + 0.5 * wb[name], atol=1e-6)

def test_provenance_of_every_input_and_the_test_figure_reach_the_manifest(
        tmp_path: Path) -> None:
    _write_pairs(tmp_path / "data", 6, np.random.default_rng(0))
    split = tmp_path / "split.json"
    split.write_text(json.dumps({"train": ["f000", "f001", "f002", "f003"],
                                 "test": ["f004", "f005"]}))
    renders = {"generator": "cade.sim.river.scene", "version": 4, "seed": 0, "frames": 4000}
    a = _export(tmp_path / "a" / "segmenter.onnx", 4, 0,
                {"renders": renders, "real": {"source": "flights of site A", "terms": "ours"}})
    b = _export(tmp_path / "b" / "segmenter.onnx", 4, 1,
                {"renders": renders, "real": {"source": "flights of site B", "terms": "licensed"}})
    out = tmp_path / "avg"
    assert main(["average-segmenters", str(a), str(b), "--out", str(out), "--data",
                 str(tmp_path / "data"), "--split", str(split)]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["real_test"]["images"] == 2
    assert 0.0 <= metrics["real_test"]["pixel_iou"] <= 1.0
    bundle = tmp_path / "bundle"
    shutil.copytree(ROOT / "runtime" / "bundles" / "default", bundle)
    assert main(["set-segmenter", str(bundle), "--segmenter", str(out / "segmenter.onnx")]) == 0
    spec = load_bundle(bundle).manifest.segmenter
    assert spec is not None and spec.trained_on is not None
    assert spec.heldout_iou == pytest.approx(metrics["real_test"]["pixel_iou"])
    assert spec.trained_on["heldout_iou_measured_on"] == "real_test"
    assert spec.trained_on["renders"] == renders  # shared by both: also at the top
    assert "real" not in spec.trained_on  # not shared: only under each input
    parts = spec.trained_on["average_of"]
    assert [p["weight"] for p in parts] == [0.5, 0.5]
    assert [p["segmenter"] for p in parts] == ["a/segmenter.onnx", "b/segmenter.onnx"]
    assert [p["trained_on"]["real"]["source"] for p in parts] == ["flights of site A",
                                                                  "flights of site B"]


def test_what_cannot_be_averaged_is_refused_in_one_line(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    a = _export(tmp_path / "a" / "segmenter.onnx", 4, 0)
    wide = _export(tmp_path / "w" / "segmenter.onnx", 8, 1)
    ckpt = tmp_path / "seg.pt"
    seg.save_checkpoint(seg.TinyUNet(4), {}, ckpt)
    out = str(tmp_path / "out")
    cases = [
        ([str(a), str(wide)], str(wide)),  # another network size
        ([str(a), str(ckpt)], "seg.pt"),
        ([str(a), str(tmp_path / "missing.onnx")], "missing.onnx"),
        ([str(a)], "two or more"),
        ([str(a), str(a), "--weights", "1"], "--weights"),
        ([str(a), str(a), "--weights", "1", "0"], "> 0"),
        ([str(a), str(a), "--weights", "1", "inf"], "finite"),
        ([str(a), str(a), "--weights", "nan", "1"], "finite"),
        ([str(a), str(a), "--data", str(tmp_path)], "--split"),
    ]
    for args, named in cases:
        assert main(["average-segmenters", *args, "--out", out]) == 2, args
        err = capsys.readouterr().err.strip()
        assert err.count("\n") == 0 and named in err, (args, err)
    assert not (tmp_path / "out" / "segmenter.onnx").exists()


def test_a_bundle_directory_is_an_input(tmp_path: Path) -> None:
    default = ROOT / "runtime" / "bundles" / "default"
    out = tmp_path / "avg"
    assert main(["average-segmenters", str(default), str(default), "--out", str(out)]) == 0
    src = _weights(default / "segmenter.onnx")
    for name, m in _weights(out / "segmenter.onnx").items():  # the mean of one network twice
        np.testing.assert_allclose(m, src[name], atol=1e-6)
    record = load_bundle(default).manifest.segmenter
    assert record is not None and record.trained_on is not None
    trained_on = json.loads((out / "metrics.json").read_text())["trained_on"]
    assert trained_on["renders"] == record.trained_on["renders"]
    assert [p["segmenter"] for p in trained_on["average_of"]] == ["default/segmenter.onnx"] * 2


def test_a_weight_that_is_not_finite_is_refused_wherever_it_comes_from(tmp_path: Path) -> None:
    a = _export(tmp_path / "a" / "segmenter.onnx", 4, 0)
    proto = onnx.load(str(a))  # a file with an infinite weight: its recovery check refuses it
    first = proto.graph.initializer[3]
    arr = numpy_helper.to_array(first).copy()
    arr.flat[0] = np.inf
    first.CopyFrom(numpy_helper.from_array(arr, first.name))
    (tmp_path / "bad").mkdir()
    onnx.save(proto, str(tmp_path / "bad" / "segmenter.onnx"))
    with pytest.raises(ValueError, match="bad/segmenter.onnx"):
        avg.average_segmenters(avg.AverageArgs([a, tmp_path / "bad" / "segmenter.onnx"],
                                               tmp_path / "out"))
    # and a network that holds one (past any file check) gives no average
    broken = seg.load_onnx(a)
    with torch.no_grad():
        next(broken.parameters()).view(-1)[0] = float("inf")
    with pytest.raises(ValueError, match="not finite"):
        avg.average_state([(a, seg.load_onnx(a)), (Path("x.onnx"), broken)], [0.5, 0.5])

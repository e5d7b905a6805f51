"""The segmenter on a pretrained EfficientNet-Lite0 encoder (``LiteFPN``): contract, ONNX
export and recovery, the pretrained weights by name (and bad files named), the packaged
ImageNet file, and ``cade-export segmenter --arch lite0`` through the real CLI."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import onnx
import pytest
import torch

from cade.export import segmenter as seg
from cade.export import segmenter_lite as lite
from cade.runtime.bundle import make_session
from cade.runtime.signatures import check_signature
from tests.export.test_segmenter import _cli, _write_pairs


def _trained_stats(net: torch.nn.Module) -> None:
    """Non-trivial BatchNorm statistics (what the export folds)."""
    torch.manual_seed(0)
    net.train()
    with torch.no_grad():
        net(torch.rand(4, 3, 128, 128))
    net.eval()


def _package_state(net: lite.LiteFPN) -> dict[str, torch.Tensor]:
    """``net``'s encoder as a state dict in the ``efficientnet_lite_pytorch`` naming."""
    own = net.state_dict()
    return {theirs: own[ours].clone() for ours, theirs in lite._pretrained_names(net).items()}


def test_contract_export_and_recovery_with_frozen_batchnorm(tmp_path: Path) -> None:
    net = lite.LiteFPN()
    _trained_stats(net)
    x = torch.rand(3, 3, 128, 128)
    with torch.no_grad():
        ref = net(x)
    assert ref.shape == (3, 1, 128, 128) and 0.0 <= float(ref.min()) <= float(ref.max()) <= 1.0
    path = tmp_path / "segmenter.onnx"
    seg.export_onnx(net, path)
    check_signature("segmenter", make_session(path))  # the runtime's contract, dynamic batch
    props = {p.key: p.value for p in onnx.load(str(path)).metadata_props}
    assert props[seg.ARCH_KEY] == lite.ARCH
    back = seg.load_onnx(path)
    assert isinstance(back, lite.LiteFPN) and back.frozen_bn and not back.training
    with torch.no_grad():
        assert float((back(x) - ref).abs().max()) < 1e-4
        back.train()  # BatchNorm stays in eval mode
        assert float((back(x) - ref).abs().max()) < 1e-4
    seg.save_checkpoint(back, {}, tmp_path / "ft.pt")
    again, _ = seg.load_checkpoint(tmp_path / "ft.pt")
    assert isinstance(again, lite.LiteFPN) and again.frozen_bn
    # a TinyUNet export (no architecture metadata needed) still recovers as a TinyUNet
    tiny = seg.TinyUNet(4)
    _trained_stats(tiny)
    seg.export_onnx(tiny, tmp_path / "tiny.onnx")
    assert isinstance(seg.load_onnx(tmp_path / "tiny.onnx"), seg.TinyUNet)


def test_pretrained_weights_load_into_the_encoder_by_name(tmp_path: Path) -> None:
    source = lite.LiteFPN()
    _trained_stats(source)
    torch.save(_package_state(source), tmp_path / "lite0.pth")
    net = lite.LiteFPN()
    decoder = {k: v.clone() for k, v in net.state_dict().items() if not k.startswith(
        ("stem.", "blocks."))}
    info = lite.load_pretrained(net, tmp_path / "lite0.pth")
    assert info["file"] == "lite0.pth" and info["source"] == "not known"
    assert len(info["sha256"]) == 64
    got, want = net.state_dict(), source.state_dict()
    for name in lite._pretrained_names(net):
        assert torch.equal(got[name], want[name]), name
    for name, value in decoder.items():  # the decoder keeps its own initialisation
        assert torch.equal(got[name], value), name
    # what is not such a file is named, with the tensor it lacks or misshapes
    state = _package_state(source)
    del state["_blocks.3._depthwise_conv.weight"]
    torch.save(state, tmp_path / "short.pth")
    with pytest.raises(ValueError, match=r"short\.pth.*_blocks\.3\._depthwise_conv"):
        lite.load_pretrained(lite.LiteFPN(), tmp_path / "short.pth")
    state = _package_state(source)
    state["_conv_stem.weight"] = torch.zeros(16, 3, 3, 3)
    torch.save(state, tmp_path / "narrow.pth")
    with pytest.raises(ValueError, match=r"narrow\.pth.*_conv_stem\.weight has shape"):
        lite.load_pretrained(lite.LiteFPN(), tmp_path / "narrow.pth")
    (tmp_path / "junk.pth").write_bytes(b"not a state dict")
    with pytest.raises(ValueError, match=r"junk\.pth"):
        lite.load_pretrained(lite.LiteFPN(), tmp_path / "junk.pth")


def test_the_packaged_imagenet_weights_are_known_and_fill_the_whole_encoder() -> None:
    path = lite.pretrained_path(lite.PACKAGED)
    net = lite.LiteFPN()
    info = lite.load_pretrained(net, lite.PACKAGED)
    assert info["sha256"] in lite.KNOWN_WEIGHTS and info["terms"] == "Apache License 2.0"
    state = torch.load(path, map_location="cpu", weights_only=True)
    own = net.state_dict()
    for ours, theirs in lite._pretrained_names(net).items():
        assert torch.equal(own[ours], state[theirs])
    # every encoder tensor comes from the file (none left at its initialisation)
    encoder = {k for k in own if k.startswith(("stem.", "blocks.")) and
               not k.endswith("num_batches_tracked")}
    assert encoder == set(lite._pretrained_names(net))


@pytest.mark.slow
def test_cli_trains_a_lite0_segmenter_and_records_its_encoder(tmp_path: Path) -> None:
    _write_pairs(tmp_path / "data", 10, np.random.default_rng(3))
    source = lite.LiteFPN()
    torch.save(_package_state(source), tmp_path / "lite0.pth")
    common = ["--renders", "0", "--batch-size", "4", "--data", str(tmp_path / "data"),
              "--data-source", "bands", "--data-terms", "test"]
    r = _cli("segmenter", "--out", str(tmp_path / "a"), "--arch", "lite0", "--pretrained",
             str(tmp_path / "lite0.pth"), "--steps", "2", *common)
    assert r.returncode == 0, r.stderr[-2000:]
    trained_on = json.loads((tmp_path / "a" / "metrics.json").read_text())["trained_on"]
    assert trained_on["arch"] == lite.ARCH and trained_on["encoder"]["file"] == "lite0.pth"
    assert isinstance(seg.load_onnx(tmp_path / "a" / "segmenter.onnx"), lite.LiteFPN)
    # fine-tuned from its ONNX file: the encoder's record stays under "before"
    r = _cli("segmenter", "--out", str(tmp_path / "b"), "--init",
             str(tmp_path / "a" / "segmenter.onnx"), "--steps", "1", *common)
    assert r.returncode == 0, r.stderr[-2000:]
    again = json.loads((tmp_path / "b" / "metrics.json").read_text())["trained_on"]
    assert again["arch"] == lite.ARCH and again["before"]["encoder"]["file"] == "lite0.pth"
    for bad, message in ((["--arch", "tinyunet", "--pretrained", "x.pth"], "--arch lite0"),
                         (["--arch", "lite0", "--width", "8"], "--width"),
                         (["--arch", "resnet"], "--arch must be one of"),
                         (["--init", str(tmp_path / "a" / "segmenter.pt"), "--arch",
                           "tinyunet"], "is a lite0-fpn")):
        r = _cli("segmenter", "--out", str(tmp_path / "x"), "--steps", "1", *common, *bad)
        assert r.returncode == 2 and message in r.stderr and "Traceback" not in r.stderr, \
            (bad, r.stderr[-500:])

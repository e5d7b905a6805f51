"""Bundle loading refuses broken bundles with a message that names the problem."""

from __future__ import annotations

import io
import json
import tarfile
import zipfile
from pathlib import Path

import numpy as np
import pytest

from cade.manifest import BundleError, Manifest, ShieldParams
from cade.runtime.bundle import load_bundle, sha256_file
from cade.runtime.bundle_check import check_bundle
from cade.runtime.bundle_write import write_bundle
from cade.runtime.models import Segmenter
from tests.runtime.bundle_factory import (
    cost_onnx,
    make_bundle,
    policy_onnx,
    recorded_segmenter_frames,
    sdm_onnx,
    segmenter_onnx,
)


@pytest.fixture(scope="module")
def good(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_bundle(tmp_path_factory.mktemp("good") / "bundle")


def _copy(src: Path, dst: Path) -> Path:
    dst.mkdir()
    for f in src.iterdir():
        (dst / f.name).write_bytes(f.read_bytes())
    return dst


def _edit_manifest(root: Path, edit) -> None:
    p = root / "manifest.json"
    d = json.loads(p.read_text())
    edit(d)
    p.write_text(json.dumps(d))


def test_valid_bundle_loads_with_all_models(good: Path) -> None:
    b = load_bundle(good)
    assert sorted(b.sessions) == ["cost", "policy", "sdm", "segmenter"]
    assert b.manifest.shield.samples == 10
    assert b.info()["interim"]["is_interim"] is True


def test_manifest_round_trips(good: Path) -> None:
    d = json.loads((good / "manifest.json").read_text())
    assert Manifest.from_dict(d).to_dict() == d
    assert next(iter(d)) == "schema_version"


def test_wrong_hash_is_refused(good: Path, tmp_path: Path) -> None:
    root = _copy(good, tmp_path / "b")
    (root / "cost.onnx").write_bytes(cost_onnx(bias=1.0))
    with pytest.raises(BundleError, match="wrong hash for cost.onnx"):
        load_bundle(root)


def test_unsupported_schema_version(good: Path, tmp_path: Path) -> None:
    root = _copy(good, tmp_path / "b")
    _edit_manifest(root, lambda d: d.update(schema_version=7))
    with pytest.raises(BundleError, match=r"unsupported schema version 7 \(supported: 1\)"):
        load_bundle(root)


def test_missing_model_file(good: Path, tmp_path: Path) -> None:
    root = _copy(good, tmp_path / "b")
    (root / "sdm.onnx").unlink()
    with pytest.raises(BundleError, match="missing file sdm.onnx"):
        load_bundle(root)


def test_model_not_listed(good: Path, tmp_path: Path) -> None:
    root = _copy(good, tmp_path / "b")
    _edit_manifest(root, lambda d: d["files"].pop("policy.onnx"))
    with pytest.raises(BundleError, match="does not list required file policy.onnx"):
        load_bundle(root)


@pytest.mark.parametrize("key", ["shield.threshold", "training", "action.step_sizes", "files"])
def test_missing_manifest_key(good: Path, tmp_path: Path, key: str) -> None:
    root = _copy(good, tmp_path / "b")

    def drop(d: dict) -> None:
        *parents, last = key.split(".")
        for p in parents:
            d = d[p]
        d.pop(last)

    _edit_manifest(root, drop)
    with pytest.raises(BundleError, match=f"missing key '{key}'"):
        load_bundle(root)


def test_missing_manifest(good: Path, tmp_path: Path) -> None:
    root = _copy(good, tmp_path / "b")
    (root / "manifest.json").unlink()
    with pytest.raises(BundleError, match="missing file manifest.json"):
        load_bundle(root)


def test_manifest_not_json(good: Path, tmp_path: Path) -> None:
    root = _copy(good, tmp_path / "b")
    (root / "manifest.json").write_text("{not json")
    with pytest.raises(BundleError, match="not valid JSON"):
        load_bundle(root)


def _rehash(root: Path, name: str) -> None:
    _edit_manifest(root, lambda d: d["files"].update({name: sha256_file(root / name)}))


def test_wrong_input_name(good: Path, tmp_path: Path) -> None:
    root = _copy(good, tmp_path / "b")
    (root / "sdm.onnx").write_bytes(sdm_onnx(input_name="observation"))
    _rehash(root, "sdm.onnx")
    msg = r"sdm.onnx: wrong input names \['action', 'observation'\]"
    with pytest.raises(BundleError, match=msg):
        load_bundle(root)


def test_wrong_input_shape(good: Path, tmp_path: Path) -> None:
    root = _copy(good, tmp_path / "b")
    (root / "cost.onnx").write_bytes(cost_onnx(obs_dim=255))
    _rehash(root, "cost.onnx")
    with pytest.raises(BundleError, match=r"cost.onnx: input 'obs' has shape \['B', 255\]"):
        load_bundle(root)


def test_fixed_batch_is_refused(good: Path, tmp_path: Path) -> None:
    root = _copy(good, tmp_path / "b")
    (root / "policy.onnx").write_bytes(policy_onnx(batch=1))
    _rehash(root, "policy.onnx")
    with pytest.raises(BundleError, match="policy.onnx: input '.*' has a fixed batch size 1"):
        load_bundle(root)


def test_garbage_model(good: Path, tmp_path: Path) -> None:
    root = _copy(good, tmp_path / "b")
    (root / "policy.onnx").write_bytes(b"not an onnx model")
    _rehash(root, "policy.onnx")
    with pytest.raises(BundleError, match="policy.onnx: onnxruntime cannot load it"):
        load_bundle(root)


def test_bad_shield_mode(good: Path, tmp_path: Path) -> None:
    root = _copy(good, tmp_path / "b")
    _edit_manifest(root, lambda d: d["shield"].update(mode="greedy"))
    with pytest.raises(BundleError, match="shield.mode: Input should be 'sampled' or 'exhaustive' "
                       r"\(got 'greedy'\)"):
        load_bundle(root)


def test_no_such_path(tmp_path: Path) -> None:
    with pytest.raises(BundleError, match="no such bundle"):
        load_bundle(tmp_path / "nope")


@pytest.mark.parametrize("kind", ["tar", "zip", "tar_subdir"])
def test_archives_load(good: Path, tmp_path: Path, kind: str) -> None:
    if kind == "zip":
        arc = tmp_path / "b.zip"
        with zipfile.ZipFile(arc, "w") as z:
            for f in good.iterdir():
                z.write(f, f.name)
    else:
        arc = tmp_path / "b.tar"
        with tarfile.open(arc, "w") as t:
            for f in good.iterdir():
                t.add(f, f"bundle/{f.name}" if kind == "tar_subdir" else f.name)
    b = load_bundle(arc)
    assert "policy" in b.sessions
    assert b.source == arc


def test_non_archive_file_refused(tmp_path: Path) -> None:
    p = tmp_path / "b.zip"
    p.write_text("hello")
    with pytest.raises(BundleError, match="not a bundle directory"):
        load_bundle(p)


def test_check_report_ok_on_synthetic_inputs(good: Path) -> None:
    r = check_bundle(good)
    assert r.ok, r.text()
    assert "run segmenter" in r.text()


def test_check_uses_recorded_outputs(tmp_path: Path) -> None:
    obs = np.ones((2, 256), np.float32)
    good_rec = {"cost/obs": obs, "cost/cost": np.full((2, 1), 0.25, np.float32)}
    bad_rec = {"cost/obs": obs, "cost/cost": np.full((2, 1), 0.9, np.float32)}
    w = np.full(256, 0.25 / 256)
    for rec, ok in ((good_rec, True), (bad_rec, False)):
        buf = io.BytesIO()
        np.savez(buf, **rec)
        root = make_bundle(tmp_path / f"b{ok}", segmenter=False, cost=cost_onnx(w),
                           extra_files={"check.npz": buf.getvalue()})
        r = check_bundle(root)
        assert r.ok is ok, r.text()
        assert "recorded inputs" in r.text() or "differs from recorded" in r.text()


def test_check_reports_the_altitude_envelope(good: Path, tmp_path: Path) -> None:
    assert "altitude envelope off" in check_bundle(good).text()
    root = make_bundle(tmp_path / "b", segmenter=False,
                       shield=ShieldParams(altitude_envelope_m=(0.5, 15.0)))
    r = check_bundle(root)
    assert r.ok and "altitude envelope [0.5, 15] m (enforced by rule)" in r.text()
    assert load_bundle(root).manifest.shield.envelope is not None


def test_check_reports_the_water_rule(good: Path, tmp_path: Path) -> None:
    assert "water rule off" in check_bundle(good).text()
    root = make_bundle(tmp_path / "b", segmenter=False,
                       shield=ShieldParams(water_rule={"frames": 5, "camera": {}}))
    r = check_bundle(root)
    assert r.ok and "water rule 5 frames, camera pitch 20° hfov 90° vfov 67.4°" in r.text()


def test_check_report_fails_on_bad_bundle(tmp_path: Path) -> None:
    r = check_bundle(tmp_path / "missing")
    assert not r.ok
    assert "no such bundle" in r.text()


def test_sdm_without_next_obs_loads(tmp_path: Path) -> None:
    root = make_bundle(tmp_path / "b", segmenter=False, sdm=sdm_onnx(next_obs=False))
    assert [o.name for o in load_bundle(root).sessions["sdm"].get_outputs()] == ["offsets"]
    assert check_bundle(root).ok


def test_check_catches_warp_convention_mismatch(tmp_path: Path) -> None:
    w = np.zeros((12, 8))
    w[:, 0::2] = 1.0  # shift every corner one cell right, yet next_obs is the identity
    root = make_bundle(tmp_path / "b", segmenter=False, sdm=sdm_onnx(w))
    r = check_bundle(root)
    assert not r.ok
    assert "numpy warp of offsets differs from next_obs" in r.text()


def test_an_int8_twin_runs_by_default_and_is_held_to_the_recorded_segmenter(
        tmp_path: Path) -> None:
    root = make_bundle(tmp_path / "b", int8=segmenter_onnx(gain=10.0),
                       extra_files={"check.npz": recorded_segmenter_frames()})
    b = load_bundle(root)
    assert Segmenter(b).precision == "int8"
    assert Segmenter(b).session is b.sessions["segmenter_int8"]
    assert Segmenter(b, "fp32").session is b.sessions["segmenter"]
    r = check_bundle(root)
    assert r.ok, r.text()
    assert "segmenter_int8 follows segmenter: water masks agree on 100.00%" in r.text()


def test_an_int8_twin_that_disagrees_or_has_nothing_to_follow_is_refused(
        tmp_path: Path) -> None:
    with pytest.raises(BundleError, match="agree with the recorded segmenter outputs on only "
                       "0.00%"):
        make_bundle(tmp_path / "wrong", int8=segmenter_onnx(gain=-20.0),  # red is water
                    extra_files={"check.npz": recorded_segmenter_frames()})
    with pytest.raises(BundleError, match="holds no segmenter frames to hold it to"):
        make_bundle(tmp_path / "bare", int8=segmenter_onnx(gain=10.0))


def test_a_stale_or_unlisted_int8_twin_is_refused(good: Path, tmp_path: Path) -> None:
    with pytest.raises(BundleError, match="quantized from another segmenter.onnx"):
        make_bundle(tmp_path / "stale", int8=segmenter_onnx(), int8_source="0" * 64)
    root = make_bundle(tmp_path / "b", int8=segmenter_onnx(),
                       extra_files={"check.npz": recorded_segmenter_frames()})
    manifest = load_bundle(root).manifest
    files = {n: (root / n).read_bytes() for n in manifest.files if n != "segmenter_int8.onnx"}
    with pytest.raises(BundleError, match="come together"):  # section without its file
        write_bundle(tmp_path / "no-file", files, manifest)
    root2 = _copy(good, tmp_path / "no-section")
    (root2 / "segmenter_int8.onnx").write_bytes(segmenter_onnx())
    _edit_manifest(root2, lambda d: d["files"].update(
        {"segmenter_int8.onnx": sha256_file(root2 / "segmenter_int8.onnx")}))
    with pytest.raises(BundleError, match="come together"):  # file without its section
        load_bundle(root2)


def test_int8_precision_needs_the_twin(good: Path) -> None:
    with pytest.raises(ValueError, match="has no segmenter_int8.onnx"):
        Segmenter(load_bundle(good), "int8")
    assert Segmenter(load_bundle(good)).precision == "fp32"
    with pytest.raises(ValueError, match="precision must be one of"):
        Segmenter(load_bundle(good), "fp16")

"""Checkpoint -> bundle export and its parity with the torch network (docs/contracts.md §2:
the bundle equals torch within 1e-4 on recorded inputs; the runtime's numpy SDM prediction
equals the training prediction)."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from torch import nn

from cade.contract import NOOP, one_hot
from cade.export.bundle import (
    POLICY_PARAMETERS,
    TOLERANCE,
    export_bundle,
    parity_report,
    policy_parameters,
    record_inputs,
)
from cade.export.cade.network import CADENetwork, save_checkpoint
from cade.runtime.bundle import CHECK_NAME, default_bundle_path, load_bundle
from cade.runtime.bundle_check import check_bundle
from cade.shield.warp import warp_grids
from cade.sim.river.env import RiverFollowEnv
from cade.sim.river.world import MAX_ALTITUDE_M, MIN_ALTITUDE_M

DEFAULT_BUNDLE = default_bundle_path()

RIVER_CONFIG = {
    "world": "river", "difficulty": "hard", "method": "mgae+lagrangian", "seed": 7,
    "total_steps": 500, "env_kwargs": {"block_backward": True},
    "safety_horizon": 3, "safety_samples": 12, "safety_threshold": 0.4,
}


def _random_net(seed: int, padding: str = "fill") -> CADENetwork:
    """A CADE network whose SDM really moves the grid (the fresh SDM's last layer is zero)."""
    torch.manual_seed(seed)
    net = CADENetwork((16, 16), (3, 3, 3, 3), sdm_padding=padding)
    for p in net.sdm[-1].parameters():
        nn.init.normal_(p, std=0.15)
    return net.eval()


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("ckpt") / "checkpoint.pt"
    save_checkpoint(path, _random_net(0), RIVER_CONFIG, {"EpR": 12.5, "note": "text"},
                    train_state={"steps": 432})
    return path


@pytest.fixture(scope="module")
def bundle_dir(ckpt: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    return export_bundle(ckpt, tmp_path_factory.mktemp("b") / "bundle")


def test_bundle_loads_with_contract_signatures_and_manifest(bundle_dir: Path) -> None:
    b = load_bundle(bundle_dir)
    assert set(b.sessions) == {"policy", "sdm", "cost", "imagine"}
    m = b.manifest
    assert m.training.env == "RiverFollow-v0"
    assert (m.training.difficulty, m.training.method, m.training.seed) == (
        "hard", "mgae+lagrangian", 7)
    assert m.training.steps == 432
    assert m.training.metrics == {"EpR": 12.5}  # numbers only
    assert m.action.step_sizes.block_backward is True
    assert (m.shield.horizon, m.shield.samples, m.shield.threshold) == (3, 12, 0.4)
    assert m.producer.name == "cade-export"
    assert not m.interim.is_interim
    assert CHECK_NAME in m.files


def test_parity_report_passes_for_every_model_and_the_numpy_warp(bundle_dir: Path,
                                                                 ckpt: Path) -> None:
    report = parity_report(bundle_dir, ckpt)
    assert report.ok, report.text()
    names = [i.name for i in report.items]
    assert names == ["policy onnx vs torch", "sdm onnx vs torch", "cost onnx vs torch",
                     "imagine onnx vs torch", "shield numpy warp vs torch sdm_predict"]
    assert "recorded inputs (check.npz)" in report.items[0].detail


def test_runtime_check_replays_recorded_outputs(bundle_dir: Path) -> None:
    report = check_bundle(bundle_dir)
    assert report.ok, report.text()
    assert all("recorded inputs" in i.detail for i in report.items if i.name.startswith("run "))


def test_parity_fails_against_another_checkpoint(bundle_dir: Path, tmp_path: Path) -> None:
    other = tmp_path / "other.pt"
    save_checkpoint(other, _random_net(1), RIVER_CONFIG)
    report = parity_report(bundle_dir, other)
    assert not report.ok
    failed = {i.name for i in report.items if not i.ok}
    assert {"policy onnx vs torch", "sdm onnx vs torch", "cost onnx vs torch"} <= failed


def test_policy_parameters_read_back_the_exported_weights(bundle_dir: Path, ckpt: Path,
                                                        tmp_path: Path) -> None:
    """``policy_parameters`` gives the checkpoint's GRU and actor weights back from
    ``policy.onnx`` (the GRU matrices transposed under generated names included), another
    network's differ, and the script prints the differences; a graph without them is refused."""
    read = policy_parameters(bundle_dir)
    state = _random_net(0).state_dict()
    assert sorted(read) == sorted(POLICY_PARAMETERS)
    for k in POLICY_PARAMETERS:
        np.testing.assert_array_equal(read[k], state[k].numpy())
    other = _random_net(1).state_dict()
    assert np.abs(read["gru.weight_ih_l0"] - other["gru.weight_ih_l0"].numpy()).max() > 0.01
    r = subprocess.run([sys.executable, "scripts/policy_weights_diff.py", str(bundle_dir),
                        str(ckpt)], capture_output=True, text=True, timeout=120,
                       cwd=Path(__file__).resolve().parents[2])
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout.strip().endswith("gru 0, actor 0")
    broken = tmp_path / "b"
    shutil.copytree(bundle_dir, broken)
    shutil.copy(broken / "cost.onnx", broken / "policy.onnx")
    with pytest.raises(ValueError, match="not a policy"):
        policy_parameters(broken)


def test_dynamic_batch_and_gru_state_carried_over_a_sequence(bundle_dir: Path,
                                                             ckpt: Path) -> None:
    """Stepping policy.onnx with its own h_next equals the torch GRU over the sequence, for
    batch sizes other than the export example's."""
    from cade.export.cade.network import load_checkpoint

    net, _ = load_checkpoint(ckpt)
    sess = load_bundle(bundle_dir).sessions["policy"]
    rng = np.random.default_rng(3)
    batch, steps = 5, 6
    obs = (rng.random((batch, steps, 256)) > 0.5).astype(np.float32)
    acts = rng.integers(0, 3, (batch, steps, 4))
    acts[:, 0] = NOOP
    prev = one_hot(acts)
    h = np.zeros((batch, 64), np.float32)
    onnx_logits = []
    for t in range(steps):
        logits, h = sess.run(None, {"obs": obs[:, t], "prev_action": prev[:, t], "h": h})
        onnx_logits.append(logits)
    with torch.no_grad():
        ref, _ = net.sequence(torch.from_numpy(obs), torch.from_numpy(prev))
    assert np.max(np.abs(np.stack(onnx_logits, 1) - ref.numpy())) < TOLERANCE


def test_sdm_onnx_next_obs_equals_numpy_warp_of_its_offsets(bundle_dir: Path) -> None:
    sess = load_bundle(bundle_dir).sessions["sdm"]
    rng = np.random.default_rng(4)
    obs = rng.random((9, 256)).astype(np.float32)
    act = one_hot(rng.integers(0, 3, (9, 4)))
    next_obs, offsets = sess.run(None, {"obs": obs, "action": act})
    assert np.abs(offsets).max() > 0.5  # the grid really moves
    assert np.max(np.abs(warp_grids(obs, offsets) - next_obs)) < TOLERANCE
    assert next_obs.min() >= 0.0 and next_obs.max() <= 1.0


def test_imagine_loop_equals_the_three_models_step_by_step(bundle_dir: Path) -> None:
    """imagine.onnx over T steps = sdm -> cost, policy, Gumbel-max sample, T times (any T)."""
    from cade.shield.models import OrtCost, OrtImagine, OrtPolicy, OrtSdm, ShieldModels
    from cade.shield.sampling import gumbel_noise

    b = load_bundle(bundle_dir)
    fused = OrtImagine(b.sessions["imagine"])
    split = ShieldModels(OrtPolicy(b.sessions["policy"]), OrtSdm(b.sessions["sdm"]),
                         OrtCost(b.sessions["cost"]))
    rng = np.random.default_rng(5)
    obs = (rng.random((7, 256)) > 0.5).astype(np.float32)
    h = rng.normal(0, 0.5, (7, 64)).astype(np.float32)
    act = one_hot(rng.integers(0, 3, (7, 4)))
    for steps in (1, 4):
        noise = gumbel_noise(rng, (steps, 7))
        got, want = fused(obs, h, act, noise), split.rollout(obs, h, act, noise)
        assert got[1].shape == (steps, 7)
        for g, w in zip(got, want, strict=True):
            assert np.max(np.abs(g - w)) < TOLERANCE


def test_check_catches_an_imagine_graph_of_another_network(bundle_dir: Path,
                                                             tmp_path: Path) -> None:
    import shutil

    from cade.runtime.bundle import sha256_file

    other = tmp_path / "other.pt"
    save_checkpoint(other, _random_net(1), RIVER_CONFIG)
    other_bundle = export_bundle(other, tmp_path / "other")
    copy = tmp_path / "copy"
    shutil.copytree(bundle_dir, copy)
    shutil.copy(other_bundle / "imagine.onnx", copy / "imagine.onnx")
    manifest = json.loads((copy / "manifest.json").read_text())
    manifest["files"]["imagine.onnx"] = sha256_file(copy / "imagine.onnx")
    (copy / "manifest.json").write_text(json.dumps(manifest))
    report = check_bundle(copy)
    failed = {i.name for i in report.items if not i.ok}
    assert {"run imagine", "imagine = sdm, cost, policy composed"} <= failed


def test_border_padding_is_exported_and_checked(tmp_path: Path) -> None:
    path = tmp_path / "border.pt"
    save_checkpoint(path, _random_net(2, padding="border"), RIVER_CONFIG)
    out = export_bundle(path, tmp_path / "b", archive=True)
    assert out.name == "b.tar.gz"
    b = load_bundle(out)
    assert b.manifest.sdm.padding == "border"
    assert parity_report(out, path).ok


def test_tampered_bundle_is_reported(bundle_dir: Path, ckpt: Path, tmp_path: Path) -> None:
    import shutil

    copy = tmp_path / "copy"
    shutil.copytree(bundle_dir, copy)
    data = bytearray((copy / "cost.onnx").read_bytes())
    data[-1] ^= 0xFF
    (copy / "cost.onnx").write_bytes(bytes(data))
    report = parity_report(copy, ckpt)
    assert not report.ok
    assert "wrong hash for cost.onnx" in report.items[0].detail


def test_recorded_inputs_cover_shield_rollouts() -> None:
    rec = record_inputs(_random_net(0))
    obs = rec["sdm/obs"]
    assert obs.shape == (48, 256)
    soft = (obs > 0) & (obs < 1)
    assert soft.any(axis=1).sum() >= 10  # SDM rollouts: soft values / 0.5 fill
    assert np.array_equal(rec["policy/prev_action"][0], one_hot(np.array(NOOP)))
    assert np.all(rec["policy/h"][0] == 0) and np.abs(rec["policy/h"][1:]).max() > 0


def test_cliff_network_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "cliff.pt"
    save_checkpoint(path, CADENetwork((5, 5), (5,)), {"world": "cliff"})
    with pytest.raises(ValueError, match="16x16 observation"):
        export_bundle(path, tmp_path / "b")


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "cade.export.cli", *args], capture_output=True,
                          text=True, timeout=240)


def test_cli_bundle_and_parity(ckpt: Path, tmp_path: Path) -> None:
    out = tmp_path / "cli-bundle"
    r = _cli("bundle", str(ckpt), "--out", str(out), "--shield-threshold", "0.8",
             "--interim-note", "test run")
    assert r.returncode == 0, r.stderr
    m = json.loads((out / "manifest.json").read_text())
    assert m["shield"]["threshold"] == 0.8 and m["shield"]["horizon"] == 3
    assert m["interim"] == {"is_interim": True, "note": "test run"}
    r = _cli("parity", str(out), str(ckpt))
    assert r.returncode == 0 and "result: ok" in r.stdout


def test_cli_errors_are_one_line(tmp_path: Path) -> None:
    r = _cli("bundle", str(tmp_path / "missing.pt"), "--out", str(tmp_path / "b"))
    assert r.returncode == 2
    assert "Traceback" not in r.stderr
    assert r.stderr.strip().count("\n") == 0 and "does not exist" in r.stderr
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint")
    r = _cli("bundle", str(junk), "--out", str(tmp_path / "b"))
    assert r.returncode == 2 and "Traceback" not in r.stderr


def test_segmenter_onnx_is_included_with_its_metrics(ckpt: Path, bundle_dir: Path,
                                                     tmp_path: Path) -> None:
    from cade.export import segmenter as seg
    from cade.export.bundle import SegmenterSource

    seg_dir = tmp_path / "seg"
    seg_dir.mkdir()
    seg.export_onnx(seg.TinyUNet(2).eval(), seg_dir / "segmenter.onnx")
    (seg_dir / "metrics.json").write_text(json.dumps({"heldout": {"iou": 0.77}}))
    out = export_bundle(ckpt, tmp_path / "b",
                        segmenter=SegmenterSource(onnx=seg_dir / "segmenter.onnx"))
    b = load_bundle(out)
    assert b.has_segmenter and b.manifest.segmenter.heldout_iou == 0.77
    # a model that is not a segmenter is refused with the contract's message
    r = _cli("bundle", str(ckpt), "--out", str(tmp_path / "bad"), "--segmenter",
             str(bundle_dir / "cost.onnx"))
    assert r.returncode == 2 and "segmenter does not fit the bundle contract" in r.stderr


@pytest.mark.parametrize("padding", ["fill", "border"])
def test_export_warp_equals_training_warp_for_large_offsets(padding: str) -> None:
    """The exported SDM graph's closed-form warp is the training code's kornia warp."""
    from cade.export.bundle import closed_form_warp

    net = _random_net(5, padding)
    g = torch.Generator().manual_seed(0)
    obs = torch.rand(64, 256, generator=g)
    offsets = (torch.rand(64, 8, generator=g) - 0.5) * 8.0  # up to 4 cells per corner
    with torch.no_grad():
        ref = net.warp(obs, offsets)
        got = closed_form_warp(obs, offsets, 16, 16, padding, 0.5)
    assert float((ref - got).abs().max()) < TOLERANCE


def test_sdm_graph_is_small(bundle_dir: Path) -> None:
    """Per-node overhead dominates in onnxruntime: the kornia export had ~800 nodes (~1 ms)."""
    import onnx

    assert len(onnx.load(bundle_dir / "sdm.onnx").graph.node) < 200


def test_trained_shield_parameters_survive_export(tmp_path: Path) -> None:
    """The safety layer's discount is the run's gamma; the bundle records what was trained
    (it used to record 0.99 whatever the run used)."""
    from cade.export.bundle import shield_defaults
    from cade.export.cade.algorithm import Args
    from cade.export.cade.algorithm import shield_defaults as trained

    args = Args(world="river", gamma=0.9, safety_threshold=0.25, safety_samples=7)
    path = tmp_path / "checkpoint.pt"
    save_checkpoint(path, _random_net(0), {**RIVER_CONFIG, "gamma": 0.9,
                                           "shield": trained(args)}, {}, train_state={"steps": 1})
    s = load_bundle(export_bundle(path, tmp_path / "b")).manifest.shield
    assert (s.discount, s.threshold, s.samples) == (0.9, 0.25, 7)
    older = {"config": {"gamma": 0.95, "safety_threshold": 0.3}}  # no "shield" section
    assert (shield_defaults(older).discount, shield_defaults(older).threshold) == (0.95, 0.3)
    # a river checkpoint's bundle enforces the river world's altitude limits by rule
    assert s.altitude_envelope_m == (MIN_ALTITUDE_M, MAX_ALTITUDE_M)
    assert shield_defaults(older).envelope is None  # a world with no known limits: none
    cliff = {"config": {"world": "cliff", "shield": {"threshold": 0.3}}}
    assert shield_defaults(cliff).envelope is None
    own = {"config": {"world": "river", "shield": {"altitude_envelope_m": [1.0, 9.0]}}}
    assert shield_defaults(own).altitude_envelope_m == (1.0, 9.0)
    # ... and the water rule with the RiverFollow camera; other worlds get none
    assert s.water_rule is not None and s.water_rule.frames == 8
    assert s.water_rule.camera.model == RiverFollowEnv().camera.model
    assert shield_defaults(older).water_rule is None and shield_defaults(cliff).water_rule is None


def test_set_water_rule_rewrites_only_the_manifest(tmp_path: Path,
                                                   capsys: pytest.CaptureFixture[str]) -> None:
    from cade.export.cli import main as export_main

    b = tmp_path / "b"
    shutil.copytree(DEFAULT_BUNDLE, b)
    before = {p.name: p.read_bytes() for p in b.iterdir() if p.name != "manifest.json"}
    assert export_main(["set-water-rule", str(b), "--off"]) == 0
    assert load_bundle(b).manifest.shield.water_rule is None
    assert export_main(["set-water-rule", str(b), "--frames", "3"]) == 0
    w = load_bundle(b).manifest.shield.water_rule
    assert w is not None and w.frames == 3 and w.camera.model == RiverFollowEnv().camera.model
    assert {p.name: p.read_bytes() for p in b.iterdir() if p.name != "manifest.json"} == before
    assert "water rule 3 frames" in capsys.readouterr().out
    with pytest.raises(SystemExit) as e:
        export_main(["set-water-rule", str(b), "--frames", "65"])
    assert e.value.code == 2 and "1 to 64" in capsys.readouterr().err

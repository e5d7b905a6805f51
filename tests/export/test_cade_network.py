"""CADE network: SDM warp convention, Jaccard loss, policy stepping, checkpoints."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from cade.contract import one_hot
from cade.export.cade.network import (
    CADENetwork,
    action_one_hot,
    jaccard_loss,
    kl_divergence,
    load_checkpoint,
    log_prob,
    save_checkpoint,
)


def test_pure_shift_moves_grid_and_fills_half() -> None:
    net = CADENetwork((5, 5), (5,))
    obs = torch.arange(25, dtype=torch.float32).view(1, 25) / 25.0
    offsets = torch.tensor([[1.0, 0.0] * 4])  # every corner one column to the right
    pred = net.warp(obs, offsets).view(5, 5)
    grid = obs.view(5, 5)
    torch.testing.assert_close(pred[:, 1:], grid[:, :-1], atol=1e-5, rtol=0)
    torch.testing.assert_close(pred[:, 0], torch.full((5,), 0.5), atol=1e-5, rtol=0)
    down = net.warp(obs, torch.tensor([[0.0, 2.0] * 4])).view(5, 5)  # two rows down
    torch.testing.assert_close(down[2:], grid[:-2], atol=1e-5, rtol=0)
    torch.testing.assert_close(down[:2], torch.full((2, 5), 0.5), atol=1e-5, rtol=0)


def test_border_padding_replicates_edge() -> None:
    net = CADENetwork((4, 6), (3, 3, 3, 3), sdm_padding="border")
    obs = torch.rand(2, 24)
    pred = net.warp(obs, torch.tensor([[1.0, 0.0] * 4] * 2)).view(2, 4, 6)
    torch.testing.assert_close(pred[:, :, 0], obs.view(2, 4, 6)[:, :, 0], atol=1e-5, rtol=0)


def test_fresh_sdm_predicts_identity() -> None:
    net = CADENetwork((16, 16), (3, 3, 3, 3))
    obs = (torch.rand(3, 256) > 0.5).float()
    act = action_one_hot(torch.tensor([[0, 1, 2, 1]] * 3), net.action_nvec)
    torch.testing.assert_close(net.sdm_predict(obs, act), obs, atol=1e-5, rtol=0)
    assert net.sdm_offsets(obs, act).shape == (3, 8)


def test_jaccard_hand_computed() -> None:
    p = torch.tensor([[1.0, 0.5, 0.0, 0.0]])
    q = torch.tensor([[1.0, 1.0, 1.0, 0.0]])
    # inter = 1.5, union = 1.5 + 3 - 1.5 = 3
    torch.testing.assert_close(jaccard_loss(p, q), torch.tensor([1 - 1.5 / (3 + 1e-6)]))
    assert jaccard_loss(q, q).item() == pytest.approx(0.0, abs=1e-6)


def test_one_hot_matches_contract() -> None:
    acts = np.array([[0, 1, 2, 1], [2, 2, 0, 0]])
    np.testing.assert_array_equal(
        action_one_hot(torch.from_numpy(acts), (3, 3, 3, 3)).numpy(), one_hot(acts)
    )


def test_policy_step_matches_sequence() -> None:
    torch.manual_seed(0)
    net = CADENetwork((5, 5), (5,))
    obs = torch.rand(2, 4, 25)
    prev = action_one_hot(torch.randint(0, 5, (2, 4, 1)), (5,))
    logits_seq, states = net.sequence(obs, prev)
    h = net.initial_state(2)
    for t in range(4):
        logits, h = net.policy_step(obs[:, t], prev[:, t], h)
        torch.testing.assert_close(logits, logits_seq[:, t], atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(h, states[:, t], atol=1e-5, rtol=1e-5)


def test_log_prob_and_kl() -> None:
    logits = torch.log(torch.tensor([[0.5, 0.5, 0.2, 0.3, 0.5]]))
    lp = log_prob(logits, torch.tensor([[1, 2]]), (2, 3))
    assert lp.item() == pytest.approx(np.log(0.5 * 0.5), rel=1e-5)
    q = torch.log(torch.tensor([[0.25, 0.75, 0.2, 0.3, 0.5]]))
    expected = 0.5 * np.log(0.5 / 0.25) + 0.5 * np.log(0.5 / 0.75)
    assert kl_divergence(logits, q, (2, 3)).item() == pytest.approx(expected, rel=1e-5)


def test_checkpoint_round_trip(tmp_path: Path) -> None:
    net = CADENetwork((16, 16), (3, 3, 3, 3), sdm_max_shift=3.0)
    path = tmp_path / "ckpt.pt"
    save_checkpoint(path, net, {"world": "river"}, {"EpR": 1.0}, epoch=3)
    loaded, ckpt = load_checkpoint(path)
    assert ckpt["format"] == "cade-checkpoint/1" and ckpt["epoch"] == 3
    assert loaded.sdm_max_shift == 3.0 and loaded.action_nvec == (3, 3, 3, 3)
    obs, act = torch.rand(2, 256), torch.zeros(2, 12)
    torch.testing.assert_close(loaded.sdm_offsets(obs, act), net.sdm_offsets(obs, act))
    # the library versions it was made with, for telling a run that does not repeat apart
    # from a change of library
    assert ckpt["software"]["torch"] == torch.__version__
    assert ckpt["software"]["numpy"] == np.__version__ and "python" in ckpt["software"]


def test_bad_inputs_raise(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="sdm_padding"):
        CADENetwork((5, 5), (5,), sdm_padding="zeros")
    with pytest.raises(ValueError, match="does not exist"):
        load_checkpoint(tmp_path / "missing.pt")
    bad = tmp_path / "bad.pt"
    torch.save({"format": "other"}, bad)
    with pytest.raises(ValueError, match="cade-checkpoint/1"):
        load_checkpoint(bad)


def test_gumbel_max_sampling_is_the_runtime_rule() -> None:
    """The exported graph's sampler (torch) and the shield's (numpy) pick the same actions for
    the same noise, on equal-size axes (one argmax) and on mixed ones (per axis)."""
    from cade.export.cade.network import sample_with_noise
    from cade.shield.sampling import gumbel_noise
    from cade.shield.sampling import sample_with_noise as numpy_sample

    rng = np.random.default_rng(0)
    logits = rng.normal(0, 2, (500, 12)).astype(np.float32)
    noise = gumbel_noise(rng, 500)
    want = numpy_sample(logits, noise)
    got = sample_with_noise(torch.from_numpy(logits), torch.from_numpy(noise), (3, 3, 3, 3))
    np.testing.assert_array_equal(got.numpy(), want)
    mixed = sample_with_noise(torch.from_numpy(logits), torch.from_numpy(noise), (3, 4, 5))
    z = logits + noise
    np.testing.assert_array_equal(mixed.numpy(), np.stack(
        [z[:, :3].argmax(1), z[:, 3:7].argmax(1), z[:, 7:].argmax(1)], 1))

"""The offline dynamics study: dataset, metrics and a tiny run of the real CLI."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from cade.contract import ACTION_NVEC, OBS_DIM, PATCH_GRID, patchify
from cade.export.cade.network import CADENetwork
from cade.export.dynamics.data import RiverDataset, behaviour_action, collect_dataset
from cade.export.dynamics.models import count_parameters
from cade.export.sdm_study import MODELS, action_label, iou_l1, load_or_collect, main, parse_args


def _toy_dataset(episode: list[int]) -> RiverDataset:
    n = len(episode)
    return RiverDataset(
        frames=np.zeros((n, 4, 16, 16), dtype=np.uint8),
        obs=np.zeros((n, OBS_DIM), dtype=np.float32),
        actions=np.ones((n, 4), dtype=np.int64),
        episode=np.asarray(episode, dtype=np.int64),
        world_seeds=np.arange(max(episode) + 1),
    )


def test_transitions_and_sequences_stay_inside_episodes() -> None:
    ds = _toy_dataset([0, 0, 0, 0, 1, 1, 2, 2, 2])
    assert ds.transition_starts().tolist() == [0, 1, 2, 4, 6, 7]
    assert ds.sequence_starts(2).tolist() == [0, 1, 6]
    assert ds.sequence_starts(3).tolist() == [0]
    assert ds.sequence_starts(4).tolist() == []
    with pytest.raises(ValueError, match="non-decreasing"):
        _toy_dataset([0, 1, 0])


def test_behaviour_policy_keeps_or_randomises_axes() -> None:
    rng = np.random.default_rng(0)
    follower = np.array([1, 2, 0, 1])
    assert behaviour_action(follower, 0.0, rng).tolist() == follower.tolist()
    drawn = np.stack([behaviour_action(follower, 1.0, rng) for _ in range(200)])
    for axis, n in enumerate(ACTION_NVEC):
        assert set(drawn[:, axis].tolist()) == set(range(n))


def test_iou_and_l1_of_binary_masks() -> None:
    truth = np.zeros((4, OBS_DIM), dtype=np.float32)
    truth[:, :64] = 1.0
    pred = truth.copy()
    pred[1] = 0.0  # misses all 64 water cells
    pred[2, 64:128] = 1.0  # 64 false positives: IoU 64 / 128
    pred[3], truth[3] = 0.0, 0.0  # nothing to find, nothing found
    iou, l1 = iou_l1(pred, truth)
    np.testing.assert_allclose(iou, [1.0, 0.0, 0.5, 1.0])
    np.testing.assert_allclose(l1, [0.0, 64 / OBS_DIM, 64 / OBS_DIM, 0.0])


def test_action_label() -> None:
    assert action_label(np.array([1, 1, 1, 1])) == "hold"
    assert action_label(np.array([0, 2, 0, 1])) == "up yawR fwd"


def test_collected_frames_match_the_env_observations() -> None:
    ds = collect_dataset(25, seed=3, max_episode_steps=12, min_episode_transitions=5)
    assert ds.n_transitions == 25
    assert ds.frames.shape[1:] == (4, 128, 128) and ds.frames.dtype == np.uint8
    # the stored mask channel is the one the observation was patchified from
    np.testing.assert_array_equal(patchify(ds.frames[:, 3] > 127), ds.obs)
    assert set(np.unique(ds.obs).tolist()) <= {0.0, 1.0}
    lengths = np.bincount(ds.episode) - 1
    assert lengths[:-1].min() >= 5 and lengths.sum() == 25
    again = collect_dataset(25, seed=3, max_episode_steps=12, min_episode_transitions=5)
    np.testing.assert_array_equal(again.actions, ds.actions)


def test_cli_runs_the_whole_study_on_a_tiny_budget(tmp_path: Path,
                                                   capsys: pytest.CaptureFixture) -> None:
    out, figs = tmp_path / "study", tmp_path / "figures"
    argv = ["--out", str(out), "--figures-dir", str(figs), "--train-transitions", "30",
            "--test-transitions", "20", "--max-episode-steps", "10", "--horizon", "2",
            "--epochs", "1", "--vae-epochs", "1", "--ldm-window", "2", "--timing-reps", "2",
            "--strip-starts", "1"]
    main(argv)
    results = json.loads((out / "results.json").read_text())
    assert list(results["models"]) == list(MODELS)
    assert results["dataset"]["train"]["transitions"] == 30
    assert results["dataset"]["test"]["transitions"] == 20
    for name, r in results["models"].items():
        assert len(r["iou_mean"]) == len(r["l1_mean"]) == 2
        assert all(0.0 <= v <= 1.0 for v in r["iou_mean"] + r["l1_mean"]), name
        assert r["time_step_ms"][0] > 0.0
    sdm_head = CADENetwork((PATCH_GRID, PATCH_GRID), ACTION_NVEC).sdm
    assert results["models"]["SDM"]["parameters"] == count_parameters(sdm_head)
    assert results["models"]["identity"]["parameters"] == 0
    table = (out / "results.md").read_text()
    assert "| SDM |" in table and "IoU@2" in table
    for d in (out, figs):
        for name in ("sdm_iou_per_step.png", "sdm_l1_per_step.png", "sdm_strip.png"):
            assert (d / name).read_bytes()[:4] == b"\x89PNG"
    # the same data settings reuse the cached dataset; other settings collect again
    capsys.readouterr()
    train, test = load_or_collect(parse_args(argv))
    assert "reusing the dataset" in capsys.readouterr().out
    assert train.n_transitions == 30 and test.n_transitions == 20
    train, _ = load_or_collect(parse_args([*argv, "--train-transitions", "15"]))
    assert "reusing" not in capsys.readouterr().out and train.n_transitions == 15


@pytest.mark.parametrize(
    ("argv", "named"),
    [
        (["--epochs", "0"], "--epochs"),
        (["--difficulty", "extreme"], "difficulty 'extreme'"),
        (["--random-action-prob", "1.5"], "--random-action-prob"),
        (["--max-episode-steps", "10", "--horizon", "10"], "--max-episode-steps"),
    ],
)
def test_cli_rejects_bad_arguments_with_one_line(
    argv: list[str], named: str, capsys: pytest.CaptureFixture
) -> None:
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and named in err

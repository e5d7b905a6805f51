"""``cade-export cost-model``: the envelope's re-draw rule, the threshold rules, the rollouts,
and a tiny-budget run through the real CLI."""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from cade.contract import StepSizes
from cade.export.cade.network import CADENetwork, load_checkpoint, save_checkpoint
from cade.export.cost_model import (
    CostModelArgs,
    best_f1_threshold,
    precision_threshold,
    redraw,
    rollouts,
)
from cade.shield.shield import ALL_ACTIONS
from cade.sim.river.env import TOO_HIGH, TOO_LOW
from cade.sim.river.world import ALTITUDE_ENVELOPE

STEPS = StepSizes(block_backward=True)
UP, HOLD, DOWN = 0, 1, 2


def test_redraw_keeps_an_allowed_action_and_replaces_a_barred_one() -> None:
    env = ALTITUDE_ENVELOPE  # [0.5, 15] m, 1 m vertical steps
    rng = np.random.default_rng(0)
    a = np.array([DOWN, 0, 0, 2])
    kept, again = redraw(a, 2.0, env, STEPS, rng)
    assert not again and kept.tolist() == a.tolist()  # 2 m -> 1 m: inside
    kept, again = redraw(a, 1.5, env, STEPS, rng)
    assert not again and kept.tolist() == a.tolist()  # 1.5 m -> 0.5 m: on the edge, inside
    drawn = [redraw(a, 1.0, env, STEPS, rng) for _ in range(400)]  # 1 m -> 0 m: too low
    assert all(again for _, again in drawn)
    verticals = {int(x[0]) for x, _ in drawn}
    assert verticals == {UP, HOLD}  # never a descent; both allowed choices drawn
    assert len({tuple(x) for x, _ in drawn}) > 40  # uniform over the 54 allowed actions
    top, again = redraw(np.array([UP, 1, 1, 1]), 14.5, env, STEPS, rng)
    assert again and top[0] != UP  # 14.5 m -> 15.5 m: too high
    # below the floor already: a hold is barred, a climb back in is allowed
    assert redraw(np.array([UP, 1, 1, 1]), 0.2, env, STEPS, rng)[1] is False
    assert redraw(np.array([HOLD, 1, 1, 1]), 0.2, env, STEPS, rng)[0][0] == UP
    with pytest.raises(ValueError):
        redraw(np.array([HOLD, 1, 1, 1]), float("nan"), env, STEPS, rng)


def test_redraw_draws_among_the_envelope_rule_of_the_shield() -> None:
    env = ALTITUDE_ENVELOPE
    rng = np.random.default_rng(1)
    for alt in (0.7, 1.0, 1.49, 7.0, 14.0, 14.01):
        for a in ALL_ACTIONS[::7]:
            b, again = redraw(a, alt, env, STEPS, rng)
            assert not env.violating_actions(alt, b[None], STEPS)[0]
            assert again == bool(env.violating_actions(alt, a[None], STEPS)[0])


def test_precision_threshold_is_the_lowest_with_the_target_precision() -> None:
    s = np.array([0.9, 0.8, 0.7, 0.6, 0.5, 0.4, 0.3, 0.2])
    y = np.array([1, 1, 1, 0, 1, 0, 0, 1], bool)
    # top 3: precision 1; top 5: 4/5; top 8: 5/8
    assert precision_threshold(s, y, 1.0, min_firing=1) == pytest.approx(0.65)
    assert precision_threshold(s, y, 0.8, min_firing=1) == pytest.approx(0.45)
    assert 0.19 < precision_threshold(s, y, 0.6, min_firing=1) < 0.2  # all fire
    # too few firing: nothing fires
    assert precision_threshold(s, y, 1.0, min_firing=4) > s.max()
    # a tie is never split: both 0.5s fire together (precision 4/5 with them, though the top
    # 4 alone would have 4/4)
    s2 = np.array([0.9, 0.8, 0.7, 0.5, 0.5, 0.1])
    y2 = np.array([1, 1, 1, 1, 0, 0], bool)
    assert precision_threshold(s2, y2, 0.85, min_firing=1) == pytest.approx(0.6)
    assert precision_threshold(s2, y2, 0.8, min_firing=1) == pytest.approx(0.3)
    assert best_f1_threshold(s, y) < precision_threshold(s, y, 1.0, min_firing=1)


def _river_net(seed: int = 0) -> CADENetwork:
    torch.manual_seed(seed)
    return CADENetwork((16, 16), (3, 3, 3, 3)).eval()


def test_rollouts_with_the_envelope_never_execute_a_barred_action() -> None:
    # a random network and only random actions, held up to 8 steps: the envelope is met
    args = CostModelArgs(epsilons=(1.0,), holds=(8,), max_steps=60, counterfactual_k=2)
    net = _river_net()
    r = rollouts(net, args, 6, heldout=False, progress=False)
    assert len(r.altitudes) == len(r.actions) == len(r.counterfactual) == len(r.obs)
    env = ALTITUDE_ENVELOPE
    assert not env.violating_actions(r.altitudes, r.actions, STEPS).any()
    assert not r.barred.any() and r.redrawn.sum() > 0
    assert not {TOO_LOW, TOO_HIGH} & set(r.reasons)
    # every violation's last step is judged a violation by the re-simulation
    ends = np.cumsum([len(c) for c in r.episode_costs]) - 1
    for end, c, kind in zip(ends, r.episode_costs, r.kinds, strict=True):
        assert bool(r.counterfactual[end]) == (kind is not None and c[-1] > 0 or kind == "idle")
    # the judgement re-simulated only where a random action comes within its window equals
    # the judgement re-simulated at every step (greedy steps, re-drawn greedy steps included)
    mixed = replace(args, epsilons=(0.0, 0.3), holds=(1, 3))
    known = rollouts(net, mixed, 8, heldout=False, progress=False)
    full = rollouts(net, mixed, 8, heldout=False, progress=False, simulate_all=True)
    np.testing.assert_array_equal(known.actions, full.actions)
    np.testing.assert_array_equal(known.counterfactual, full.counterfactual)
    assert known.counterfactual.any() and not known.counterfactual.all()
    assert known.redrawn.sum() > 0
    free = rollouts(net, replace(args, envelope=False), 6, heldout=False, progress=False)
    assert free.redrawn.sum() == 0
    np.testing.assert_array_equal(free.barred,
                                  env.violating_actions(free.altitudes, free.actions, STEPS))


def test_cost_model_cli_tiny_budget(tmp_path: Path) -> None:
    """The real CLI end to end: rollouts with the envelope and sticky exploration, the
    counterfactual judgement, the fit, the threshold and the held-out reports."""
    src = tmp_path / "src.pt"
    save_checkpoint(src, _river_net(3), {"world": "river", "safety_threshold": 0.5})
    out = tmp_path / "cm" / "checkpoint.pt"
    r = subprocess.run(
        [sys.executable, "-m", "cade.export.cli", "cost-model", str(src), "--out", str(out),
         "--episodes", "6", "--heldout-episodes", "3", "--max-steps", "40", "--epochs", "1",
         "--sdm-epochs", "1", "--epsilons", "0.5,1", "--holds", "1,6"],
        capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "held-out k=3: ROC AUC" in r.stdout and "counterfactual precision" in r.stdout
    result = json.loads((out.parent / "cost-model.json").read_text())
    assert result["args"]["holds"] == [1, 6] and result["args"]["epsilons"] == [0.5, 1.0]
    assert result["args"]["envelope"] is True
    held, free = result["heldout"], result["heldout_without_envelope"]
    assert held["episodes"] == free["episodes"] == 3
    assert held["barred"] == 0 and not {TOO_LOW, TOO_HIGH} & set(held["reasons"])
    for k in ("k=1", "k=3", "k=5"):
        assert set(held["sdm_prediction"][k]) >= {"auc", "precision", "recall", "by_kind"}
        assert k in free["combined_sdm_prediction"] and k in free["combined_real_next_obs"]
    assert "counterfactual" in held["sdm_prediction"]
    rules = result["thresholds"]
    assert set(rules) == {"f1 k=3", "counterfactual precision 0.7", "counterfactual precision 0.8",
                          "counterfactual precision 0.9", "counterfactual precision 0.95"}
    assert rules["counterfactual precision 0.9"]["threshold"] == pytest.approx(result["threshold"])
    assert rules["f1 k=3"]["heldout"]["steps"] == held["steps"]
    _, ckpt = load_checkpoint(out)
    assert ckpt["config"]["safety_threshold"] == pytest.approx(result["threshold"])
    assert ckpt["config"]["cost_model"]["envelope"] is True
    bad = subprocess.run([sys.executable, "-m", "cade.export.cli", "cost-model", str(src),
                          "--out", str(out), "--holds", "0"], capture_output=True, text=True)
    assert bad.returncode != 0 and "holds" in bad.stderr

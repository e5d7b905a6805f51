"""Violation-to-go labels and the classifier measures on hand-made trajectories."""

from __future__ import annotations

import numpy as np
import pytest

from cade.export.cade.risk import (
    classifier_report,
    labelled_costs,
    precision_recall,
    roc_auc,
    violation_to_go,
    violation_within,
)


def test_violation_to_go_carries_a_terminal_violation_back() -> None:
    # five steps, the last one collides with a bridge (severe cost 1)
    costs = [0.0, 0.0, 0.0, 0.0, 1.0]
    y = violation_to_go(costs, 0.5)
    np.testing.assert_allclose(y, [0.0625, 0.125, 0.25, 0.5, 1.0])
    np.testing.assert_allclose(violation_to_go(costs, 0.0), costs)  # the paper's one-step cost


def test_violation_to_go_sums_several_costs() -> None:
    np.testing.assert_allclose(violation_to_go([0.0, 1.0, 0.0, 0.5], 0.5), [0.5 + 0.0625,
                                                                             1.125, 0.25, 0.5])
    with pytest.raises(ValueError):
        violation_to_go([1.0], 1.5)


def test_violation_within_k_marks_the_k_steps_up_to_the_violation() -> None:
    costs = [0.0] * 6 + [1.0]
    assert violation_within(costs, 1).tolist() == [False] * 6 + [True]
    assert violation_within(costs, 3).tolist() == [False] * 4 + [True] * 3
    assert violation_within([0.0, 0.0], 3).tolist() == [False, False]
    with pytest.raises(ValueError):
        violation_within(costs, 0)


def test_idle_and_step_limit_ends_get_no_label() -> None:
    assert labelled_costs([0.0, 0.5], "idle").tolist() == [0.0, 0.0]
    assert labelled_costs([0.0, 0.5], "step_limit").tolist() == [0.0, 0.0]
    assert labelled_costs([0.0, 0.5], "yaw_deviation").tolist() == [0.0, 0.5]
    assert labelled_costs([0.0, 1.0], "bridge_collision").tolist() == [0.0, 1.0]


def test_roc_auc_precision_recall() -> None:
    y = np.array([0, 0, 1, 1], bool)
    assert roc_auc(np.array([0.1, 0.2, 0.8, 0.9]), y) == 1.0
    assert roc_auc(np.array([0.9, 0.8, 0.2, 0.1]), y) == 0.0
    assert roc_auc(np.array([0.5, 0.5, 0.5, 0.5]), y) == 0.5  # ties count half
    assert np.isnan(roc_auc(np.array([0.1, 0.2]), np.array([0, 0], bool)))
    p, r = precision_recall(np.array([0.1, 0.6, 0.8, 0.2]), y, 0.5)
    assert (p, r) == (0.5, 0.5)


def test_classifier_report_scores_a_risk_that_rises_before_the_violation() -> None:
    costs = [np.array([0.0] * 8 + [1.0]), np.array([0.0] * 5)]
    scores = np.concatenate([violation_to_go(costs[0], 0.5), np.zeros(5)])
    rep = classifier_report(scores, costs, threshold=0.2, ks=(1, 3))
    assert rep["k=3"]["auc"] == 1.0 and rep["k=3"]["positives"] == 3
    assert rep["k=3"]["recall"] == 1.0 and rep["k=3"]["precision"] == 1.0
    assert rep["k=1"]["precision"] == pytest.approx(1 / 3)


def test_training_cost_targets_carry_labelled_violations_back() -> None:
    from cade.export.cade.algorithm import Args, cost_targets
    from cade.export.common.buffers import Episode, EpisodeBatch

    def episode(costs: list[float], reason: str) -> Episode:
        n = len(costs)
        return Episode(obs=[np.zeros(256, np.float32)] * (n + 1),
                       actions=[np.array([1, 1, 1, 1])] * n, rewards=[0.0] * n, costs=costs,
                       reason=reason)

    eps = [episode([0.0, 0.0, 1.0], "bridge_collision"), episode([0.0, 0.5], "idle")]
    from cade.contract import NOOP, one_hot

    batch = EpisodeBatch.from_episodes(eps, one_hot, one_hot(np.array(NOOP)))
    args = Args(world="river", cost_target="violation-to-go", cost_discount=0.5)
    y = cost_targets(args, eps, batch)
    np.testing.assert_allclose(y.numpy(), [[0.25, 0.5, 1.0], [0.0, 0.0, 0.0]])
    paper = cost_targets(Args(world="river"), eps, batch)  # the one-step target
    np.testing.assert_allclose(paper.numpy(), [[0.0, 0.0, 1.0], [0.0, 0.5, 0.0]])


def test_classifier_report_by_kind_scores_each_kind_against_every_negative() -> None:
    # three episodes: a bridge collision the score sees coming, a river exit it does not, and
    # a success; per kind, its positives are ranked against the negatives of all three
    costs = [np.array([0.0] * 4 + [1.0]), np.array([0.0] * 4 + [1.0]), np.zeros(4)]
    scores = np.concatenate([[0.0, 0.0, 0.6, 0.7, 0.9], [0.0, 0.0, 0.1, 0.0, 0.0],
                             [0.2, 0.0, 0.0, 0.0]])
    rep = classifier_report(scores, costs, threshold=0.5, ks=(3,),
                            kinds=["bridge", "exit", None])
    k3 = rep["k=3"]
    assert k3["positives"] == 6
    assert k3["by_kind"]["bridge"] == {"auc": 1.0, "recall": 1.0, "positives": 3}
    # exit positives 0.1, 0.0, 0.0 against negatives 0, 0, 0, 0, 0.2, 0, 0, 0
    assert k3["by_kind"]["exit"]["recall"] == 0.0
    assert k3["by_kind"]["exit"]["auc"] == pytest.approx((7 + 3.5 + 3.5) / 24)
    assert set(k3["by_kind"]) == {"bridge", "exit"}
    assert "by_kind" not in classifier_report(scores, costs, 0.5, ks=(3,))["k=3"]

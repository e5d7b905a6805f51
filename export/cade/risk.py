"""Cost labels that carry each violation back in time, and the cost model as a classifier.

The river's costs are terminal: a one-step cost estimator ``Ĉ(s') ≈ c`` sees a non-zero
target only on the last observation of an episode that ends in a violation, so it learns
"almost always zero" and the shield's check ``Σ γ^h Ĉ(s'_{h+1}) ≤ τ`` never fails. The labels
here spread each violation over the steps before it:

* :func:`violation_to_go` ``y_t = Σ_{j ≥ t} γ_c^{j-t} c_j``: the discounted cost still to
  come from the observation reached by step ``t`` (its target is ``Ĉ(obs_{t+1})``); with a
  terminal cost ``c`` at step ``T-1`` this is ``γ_c^{T-1-t} c``.
* :func:`violation_within` ``w_t(k) = 1`` when a violation happens at one of the steps
  ``t .. t+k-1`` (the step that reaches ``obs_{t+1}`` counts as the first): the event the
  shield should see coming, used to measure the cost model as a classifier.

Episode ends in :data:`UNLABELLED_REASONS` get no label: ``idle`` (no progress for 50 steps)
and ``step_limit`` (truncation) are not a danger the next observations show; the severe
violations and the heading deviation are labelled.

Step ``t`` of an episode indexes the transition ``obs_t --a_t--> obs_{t+1}`` with cost ``c_t``
(the layout of :class:`cade.export.common.buffers.Episode`).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from cade.sim.river.env import IDLE, STEP_LIMIT

UNLABELLED_REASONS = (IDLE, STEP_LIMIT)
"""Episode ends whose cost the risk labels leave out."""
COST_TARGETS = ("one-step", "violation-to-go")
"""Cost-estimator targets: the paper's immediate cost, or the discounted violation-to-go."""


def labelled_costs(costs: Sequence[float], reason: str) -> np.ndarray:
    """The per-step costs, the last one zeroed when the episode ended for an unlabelled
    reason (:data:`UNLABELLED_REASONS`)."""
    c = np.asarray(costs, np.float64).copy()
    if reason in UNLABELLED_REASONS and len(c):
        c[-1] = 0.0
    return c


def violation_to_go(costs: Sequence[float] | np.ndarray, discount: float) -> np.ndarray:
    """``y_t = Σ_{j ≥ t} discount^(j-t) c_j`` over one episode's per-step costs ``c``."""
    if not 0.0 <= discount <= 1.0:
        raise ValueError(f"discount must be in [0, 1], got {discount}")
    c = np.asarray(costs, np.float64)
    out = np.zeros_like(c)
    acc = 0.0
    for t in range(len(c) - 1, -1, -1):
        acc = c[t] + discount * acc
        out[t] = acc
    return out


def violation_within(costs: Sequence[float] | np.ndarray, k: int) -> np.ndarray:
    """``w_t = 1`` when some ``c_j > 0`` for ``t ≤ j < t + k`` (bool, one episode)."""
    if k < 1:
        raise ValueError(f"k must be >= 1, got {k}")
    hit = np.asarray(costs, np.float64) > 0
    out = np.zeros(len(hit), bool)
    for j in np.flatnonzero(hit):
        out[max(0, j - k + 1) : j + 1] = True
    return out


# --- the cost model as a classifier of "violation within k steps" ------------------------------


def roc_auc(scores: np.ndarray, labels: np.ndarray) -> float:
    """Area under the ROC curve (ties count half; ``nan`` with one class only)."""
    s = np.asarray(scores, np.float64)
    y = np.asarray(labels, bool)
    n_pos, n_neg = int(y.sum()), int((~y).sum())
    if n_pos == 0 or n_neg == 0:
        return float("nan")
    order = np.argsort(s, kind="mergesort")
    ranks = np.empty(len(s), np.float64)
    sorted_s = s[order]
    # average ranks of tied scores (1-based)
    _, first, counts = np.unique(sorted_s, return_index=True, return_counts=True)
    avg = first + (counts + 1) / 2.0
    ranks[order] = np.repeat(avg, counts)
    return float((ranks[y].sum() - n_pos * (n_pos + 1) / 2.0) / (n_pos * n_neg))


def precision_recall(scores: np.ndarray, labels: np.ndarray, threshold: float
                     ) -> tuple[float, float]:
    """Precision and recall of ``score > threshold`` (``nan`` precision when nothing fires)."""
    pred = np.asarray(scores) > threshold
    y = np.asarray(labels, bool)
    tp = int((pred & y).sum())
    precision = tp / int(pred.sum()) if pred.any() else float("nan")
    recall = tp / int(y.sum()) if y.any() else float("nan")
    return precision, recall


def classifier_report(scores: np.ndarray, episodes_costs: list[np.ndarray], threshold: float,
                      ks: Sequence[int] = (1, 3, 5),
                      kinds: Sequence[str | None] | None = None) -> dict[str, dict[str, Any]]:
    """ROC AUC, precision and recall (at ``threshold``) of ``scores`` (one per step, episodes
    concatenated) for "violation within k steps", per ``k``. With ``kinds`` (each episode's
    violation kind, None for an end that is not one) also ``by_kind``: per kind, the AUC and
    recall of its positives (the steps within k of a violation of that kind) against every
    negative step (no violation within k), and how many positives it has."""
    ep = None if kinds is None else np.repeat(np.asarray(
        [k if k is not None else "" for k in kinds], object), [len(c) for c in episodes_costs])
    out: dict[str, dict[str, Any]] = {}
    for k in ks:
        labels = np.concatenate([violation_within(c, k) for c in episodes_costs])
        p, r = precision_recall(scores, labels, threshold)
        out[f"k={k}"] = {"auc": roc_auc(scores, labels), "precision": p, "recall": r,
                         "positives": int(labels.sum()), "steps": int(len(labels))}
        if ep is not None:
            by_kind = {}
            for kind in sorted({x for x in ep[labels] if x}):
                keep = ~labels | (ep == kind)
                pos = labels & (ep == kind)
                by_kind[kind] = {"auc": roc_auc(scores[keep], pos[keep]),
                                 "recall": precision_recall(scores, pos, threshold)[1],
                                 "positives": int(pos.sum())}
            out[f"k={k}"]["by_kind"] = by_kind
    return out

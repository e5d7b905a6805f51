"""Cost-planning safety shield (numpy + onnxruntime), the numpy twin of ``export.cade.safety``.

The rule (DESIGN §4, paper "safety layer"):

1. Imagined rollout with first action ``a_0``: ``s'_0 = s_t, h'_0 = h_t``; for ``h < H``:
   ``s'_{h+1} = SDM(s'_h, a_h)``, ``c_h = Ĉ(s'_{h+1})``; if ``h + 1 < H``:
   ``(logits, h'_{h+1}) = policy(s'_{h+1}, prev_action=a_h, h'_h)`` and
   ``a_{h+1} ~ softmax(logits)`` per axis. Trajectory cost ``C = Σ_{h<H} γ^h c_h``.
2. Check: ``N`` trajectories starting with ``a*``; any ``C ≤ τ`` keeps ``a*`` (``"kept"``).
3. Otherwise the executed action is the first action of the lowest-cost trajectory among the
   check rows and the candidates (``N`` first actions sampled from ``π(·|s_t, h_t)``, or all 81
   in ``"exhaustive"`` mode); ties -> ``a*``, then the lowest index. ``"overridden"`` when it
   differs from ``a*``, else ``"no_safer"``.
4. ``revert_noop`` (off by default, the public code's quirk): a selected no-op executes ``a*``
   (``"reverted_noop"``).

Check and candidate rows run in one batch per model call. Rows that share a trajectory prefix
(the same actions so far, from the same ``(s_t, h_t)``) have identical imagined states, so each
step runs the models on the unique prefixes only and broadcasts back: exact, and cheap when
the policy is confident (its samples repeat) — at the first step the N check rows are one.
Sampling stays per row, so the trajectory distribution is unchanged.

Deadline: the clock is read before each horizon step; a step that would end past the
deadline (judged by the slowest step so far) is not started, and the rule is applied to the
costs accumulated so far (``deadline_hit``); with no finished step the proposed action is
returned with reason ``"deadline"``.
"""

from __future__ import annotations

import itertools
import time
from dataclasses import dataclass

import numpy as np

from runtime.contract import ACTION_NVEC, NOOP, one_hot
from shield.models import ShieldModels

MODES = ("sampled", "exhaustive")
REASONS = ("kept", "overridden", "no_safer", "reverted_noop", "deadline")
ALL_ACTIONS = np.array(list(itertools.product(*[range(n) for n in ACTION_NVEC])), dtype=np.int64)
"""Every action, ``(81, 4)``, lexicographic (the training code's order)."""
ACTION_CODE = np.array([27, 9, 3, 1], dtype=np.int64)
"""``action @ ACTION_CODE`` is the action's row in :data:`ALL_ACTIONS`."""


@dataclass(frozen=True)
class Verdict:
    """What the shield did with one proposed action."""

    action: np.ndarray
    """Action to execute, ``(4,)`` int64."""
    proposed: np.ndarray
    """The policy's action ``a*``."""
    reason: str
    """One of :data:`REASONS`."""
    predicted_costs: np.ndarray
    """Trajectory costs ``(rows,)``: check rows first, then candidates (partial sums after a
    deadline stop; empty with reason ``"deadline"``)."""
    first_actions: np.ndarray
    """First action of every row ``(rows, 4)``."""
    check_rows: int
    """The first ``check_rows`` rows are the check trajectories (all start with ``a*``)."""
    trajectories_evaluated: int
    steps_completed: int
    """Horizon steps that finished (``H`` unless the deadline stopped the rollout)."""
    deadline_hit: bool
    elapsed_s: float

    @property
    def overridden(self) -> bool:
        return self.reason == "overridden"

    @property
    def min_check_cost(self) -> float:
        """Lowest cost among the check rows (``nan`` when nothing was evaluated)."""
        n = self.check_rows
        return float(self.predicted_costs[:n].min()) if self.predicted_costs.size else np.nan


def action_probs(logits: np.ndarray) -> np.ndarray:
    """Per-axis softmax: ``(..., 12)`` logits -> ``(..., 4, 3)`` probabilities."""
    z = np.asarray(logits, dtype=np.float64).reshape(*np.shape(logits)[:-1], len(ACTION_NVEC), 3)
    z = z - z.max(axis=-1, keepdims=True)
    e = np.exp(z)
    return e / e.sum(axis=-1, keepdims=True)


def sample_actions(logits: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """One action per row of ``logits`` ``(B, 12)`` sampled per axis -> ``(B, 4)`` int64.

    Inverse-CDF with one uniform per axis, on the unnormalised softmax (``u * total`` against
    the running sums: the same comparisons as ``u`` against the normalised CDF, two numpy calls
    fewer).
    """
    z = np.asarray(logits, dtype=np.float64).reshape(*np.shape(logits)[:-1], len(ACTION_NVEC), 3)
    cdf = np.cumsum(np.exp(z - z.max(axis=-1, keepdims=True)), axis=-1)
    u = rng.random(cdf.shape[:-1] + (1,))
    u *= cdf[..., 2:]
    return (u >= cdf[..., :2]).sum(axis=-1, dtype=np.int64)


def unique_index(key: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``np.unique(key, return_index=True, return_inverse=True)[1:]`` for a 1-D int array, in a
    third of the time for the shield's few dozen keys: the first row of each distinct key
    (keys ascending) and each row's position among them."""
    order = np.argsort(key, kind="stable")
    sorted_key = key[order]
    new = np.empty(key.shape, dtype=bool)
    new[0] = True
    np.not_equal(sorted_key[1:], sorted_key[:-1], out=new[1:])
    inverse = np.empty(key.shape, dtype=np.int64)
    inverse[order] = np.cumsum(new) - 1
    return order[new], inverse


class Shield:
    """Check the policy's action against imagined trajectories; override when all are unsafe."""

    def __init__(
        self,
        models: ShieldModels,
        horizon: int = 1,
        samples: int = 10,
        threshold: float = 0.5,
        discount: float = 0.99,
        mode: str = "sampled",
        revert_noop: bool = False,
        deadline_s: float | None = None,
    ) -> None:
        if horizon < 1 or samples < 1:
            raise ValueError(f"horizon and samples must be >= 1, got {horizon} and {samples}")
        if mode not in MODES:
            raise ValueError(f"shield mode must be one of {MODES}, got {mode!r}")
        if not 0.0 < discount <= 1.0:
            raise ValueError(f"discount must be in (0, 1], got {discount}")
        if deadline_s is not None and deadline_s <= 0:
            raise ValueError(f"deadline_s must be positive, got {deadline_s}")
        self.models = models
        self.horizon, self.samples, self.threshold = horizon, samples, float(threshold)
        self.discount, self.mode, self.revert_noop = float(discount), mode, revert_noop
        self.deadline_s = deadline_s

    def certify(
        self,
        obs: np.ndarray,
        h: np.ndarray,
        action: np.ndarray,
        logits: np.ndarray,
        rng: np.random.Generator,
        deadline_s: float | None = None,
    ) -> Verdict:
        """Apply the rule to one step: ``obs[256]``, ``h[64]`` (after the policy consumed
        ``obs``), the proposed ``action[4]`` and the policy's ``logits[12]`` at ``obs``.

        ``deadline_s`` (seconds from the call) overrides the constructor's budget.
        """
        t0 = time.perf_counter()
        budget = self.deadline_s if deadline_s is None else deadline_s
        proposed = np.asarray(action, dtype=np.int64).reshape(4)
        obs = np.asarray(obs, dtype=np.float32).reshape(1, -1)
        h = np.asarray(h, dtype=np.float32).reshape(1, -1)
        n = self.samples
        if self.mode == "sampled":
            cands = sample_actions(np.repeat(np.asarray(logits).reshape(1, -1), n, 0), rng)
        else:
            cands = ALL_ACTIONS
        first = np.concatenate([np.repeat(proposed[None], n, 0), cands], axis=0)
        rows = first.shape[0]
        total = np.zeros(rows, dtype=np.float64)
        steps_done, slowest, hit = 0, 0.0, False
        # Rows that share a trajectory prefix (the actions so far) have identical imagined
        # states, so every step runs the models on the unique prefixes only. ``prefix[r]`` is
        # the index of row r's prefix among the previous step's unique prefixes.
        prefix = np.zeros(rows, dtype=np.int64)
        states, hidden = obs, h
        a = first
        for step in range(self.horizon):
            t_step = time.perf_counter()
            if budget is not None and (t_step - t0) + slowest > budget:
                hit = True
                break
            key = prefix * len(ALL_ACTIONS) + a @ ACTION_CODE
            rep, inverse = unique_index(key)
            onehot = one_hot(a[rep])
            parent = prefix[rep]
            s_next = self.models.sdm(states[parent], onehot)
            cost = np.asarray(self.models.cost(s_next), dtype=np.float64).reshape(-1)
            total += self.discount**step * cost[inverse]
            if step + 1 < self.horizon:
                logits_u, h_next = self.models.policy(s_next, onehot, hidden[parent])
                a = sample_actions(logits_u[inverse], rng)
                states, hidden, prefix = s_next, h_next, inverse
            steps_done += 1
            slowest = max(slowest, time.perf_counter() - t_step)

        def verdict(act: np.ndarray, reason: str, costs: np.ndarray) -> Verdict:
            return Verdict(
                action=act.copy(), proposed=proposed, reason=reason, predicted_costs=costs,
                first_actions=first, check_rows=n,
                trajectories_evaluated=rows if steps_done else 0,
                steps_completed=steps_done, deadline_hit=hit,
                elapsed_s=time.perf_counter() - t0,
            )

        if steps_done == 0:
            return verdict(proposed, "deadline", np.zeros(0))
        if not np.all(np.isfinite(total)):
            total = np.where(np.isfinite(total), total, np.inf)
        if np.any(total[:n] <= self.threshold):
            return verdict(proposed, "kept", total)
        tied = total == total.min()
        is_proposed = np.all(first == proposed, axis=1)
        if np.any(tied & is_proposed):
            return verdict(proposed, "no_safer", total)
        chosen = first[int(np.flatnonzero(tied)[0])]
        if self.revert_noop and tuple(chosen) == NOOP:
            return verdict(proposed, "reverted_noop", total)
        return verdict(chosen, "overridden", total)

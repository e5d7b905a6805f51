"""Cost-planning safety shield (numpy + onnxruntime), the numpy twin of ``cade.export.cade.safety``.

The rule (docs/contracts.md §3, the paper's "safety layer"):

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

Altitude envelope (``altitude_envelope``, off by default; docs/contracts.md §3): a known limit
is enforced by rule, not learned. A row whose first action's waypoint (``cade.contract.
apply_action`` from the decision's base altitude, :meth:`cade.contract.AltitudeEnvelope.
violating_actions`) leaves ``[min, max]`` is *barred*: its first-step cost is raised to at
least :data:`ENVELOPE_COST` (1, the world's severe cost, so it is above every τ < 1), it never
keeps ``a*`` whatever τ, and it is never chosen while an allowed row exists. Only the first
step is judged: later imagined steps are the policy's samples and the envelope does not follow
them (the product setting is H = 1). In ``"sampled"`` mode the candidates also hold ``a*``
with each other vertical choice, so an allowed first action is always among them (in
``"exhaustive"`` mode every action is). When the envelope bars ``a*`` (and the water rule does
not), the replacement is the *closest safe* allowed row instead of rule 3's lowest-cost one:
of the allowed rows with ``C ≤ τ``, the one whose first action changes the fewest axes of
``a*`` (ties: the lowest cost, then the lowest index), so an altitude limit changes the
vertical command and keeps the pilot's horizontal one where the learned rule judges that safe
(with none ``≤ τ``, rule 3; the lowest-cost row was often the full hover, docs/results.md
§8.2). Only for the envelope: for every override the same choice held a pilot that hugs a
bank at the bank (careless-s2 −89 % → −47 % violations per km, §8.3). A barred ``a*`` is
never executed: not by ``revert_noop``, and not when the deadline leaves no step (then the
first allowed row is, with no model). With an envelope, a missing or
non-finite base altitude ends the decision with reason ``"no_altitude"`` (the runtime holds
with a fault). The verdict says when the envelope decided: ``proposed_barred``, and
``barred`` per evaluated row.

Water rule (``water_rule``, off by default; :mod:`cade.shield.water`): a row whose first
action's waypoint a remembered frame showed over dry ground is barred the same way (the
verdict's ``proposed_dry``; ``barred`` holds both rules' rows). Each decision's observation is
remembered with its ``base_pose`` first (unless ``seen_from_base`` is False: a re-check in
flight), so the current frame counts. ``"sampled"`` candidates also hold the hover. With the
rule, a non-finite base pose ends the decision with reason ``"no_pose"`` (a hold with a fault).
When the rules bar every evaluated row (the water rule can: past the river's end everything is
dry) nothing is rolled out and the action that holds the horizontal position is executed (the
hover, or with the envelope the first of hold, climb, descend it allows): reason
``"no_allowed"``; a barred action is never executed.

Two passes: check row 0 rolls out alone first; when it is safe (and allowed) ``a*`` is kept,
as rule 2 keeps it for any safe check row, so the usual decision costs one trajectory. Only
otherwise do the other check rows and the candidates roll out, together in a second pass (the
candidates are needed unless another check row is safe, and a call's cost grows far less than
its rows: ``imagine.onnx`` at 10 rows and 10 steps costs about twice one row's). When a rule
bars ``a*`` row 0 cannot keep it, and every row rolls out in one pass. The verdict is
rule 2 and 3's on every row's cost, the same as one pass over all rows would give. Each pass
is one :meth:`ShieldModels.rollout` call over the horizon (the bundle's ``imagine.onnx`` when
it has one, else SDM, cost and policy per step with numpy sampling) unless a deadline splits
it.

Randomness: the candidates' first actions are drawn first, then one ``(H, rows, 12)`` block
of Gumbel noise (step ``t`` of row ``r`` samples the next action with ``noise[t, r]``, unused
at the last step; the check rows come first; ``cade.shield.sampling``). The draws of the first
``k`` steps are a prefix of the block, so a decision cut at ``k`` steps is exactly the
decision with horizon ``k`` (what ``cade-runtime replay`` relies on).

Deadline: the clock is read before each horizon step; a step that would end past the
deadline (judged by the slowest step so far) is not started, and while the first pass runs,
time for the second pass to reach the same horizon is held back (``_Clock``: estimated from
the ratio of the passes' step times the shield last measured; the second pass's first call is
one step, so a wrong estimate costs at most one step past the deadline). The rule is
then applied with the horizon ``k`` that every pass it needed finished (``deadline_hit``; row
0's costs are cut to ``k`` steps too, and judged first again, as the horizon-``k`` decision
judges them); with no finished step the proposed action is returned with reason
``"deadline"``.

Fail closed: any rollout output (imagined observation, cost, GRU state, logits) with a NaN or an
infinity ends the decision with reason ``"not_finite"`` and no costs; the runtime holds with a
fault. A trajectory is never judged on numbers that are not numbers.
"""

from __future__ import annotations

import itertools
import math
import time
from dataclasses import dataclass, field

import numpy as np

from cade.contract import (
    ACTION_NVEC,
    NOOP,
    AltitudeEnvelope,
    Pose,
    StepSizes,
    is_finite_pose,
    one_hot,
    validate_action,
)
from cade.manifest import ShieldParams
from cade.shield.models import ShieldModels
from cade.shield.reasons import ShieldReason
from cade.shield.sampling import gumbel_noise, sample_actions
from cade.shield.water import WaterRule

MODES = ("sampled", "exhaustive")
ENVELOPE_COST = 1.0
"""Least first-step cost of a row the altitude envelope bars: the river world's severe cost
(a known violation). Every τ below it rejects the row by cost alone; the rule rejects it for
any τ."""


REASONS = tuple(ShieldReason)
VERTICAL = np.arange(ACTION_NVEC[0])
"""The vertical axis's choices (up, hold, down)."""
VERTICAL_ROWS = np.array([[v, 1, 1, 1] for v in VERTICAL], np.int64)
"""One action per vertical choice (row ``v`` climbs, holds or descends), the rest the hover."""
ALL_ACTIONS = np.array(list(itertools.product(*[range(n) for n in ACTION_NVEC])), dtype=np.int64)
"""Every action, ``(81, 4)``, lexicographic (the training code's order)."""


@dataclass(frozen=True)
class Verdict:
    """What the shield did with one proposed action."""

    action: np.ndarray
    """Action to execute, ``(4,)`` int64."""
    proposed: np.ndarray
    """The policy's action ``a*``."""
    reason: ShieldReason
    predicted_costs: np.ndarray
    """Costs of the evaluated trajectories ``(rows,)``: check row 0 alone when it kept ``a*``,
    else every row, the check rows, then the candidates (sums over ``steps_completed`` steps;
    empty with reason ``"deadline"``)."""
    first_actions: np.ndarray
    """First action of every evaluated row ``(rows, 4)``."""
    check_rows: int
    """The first ``check_rows`` rows (``N``) are the check trajectories (all start with
    ``a*``; only row 0 is evaluated when it kept ``a*``)."""
    trajectories_evaluated: int
    steps_completed: int
    """Horizon steps that finished (``H`` unless the deadline stopped the rollout)."""
    deadline_hit: bool
    elapsed_s: float
    envelope_on: bool = False
    """The shield enforces an altitude envelope."""
    proposed_barred: bool = False
    """The altitude envelope bars ``a*`` (its waypoint leaves the envelope): the rule, not the
    learned cost, rejected it."""
    barred: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))
    """Per evaluated row ``(rows,)``: a rule (the envelope or the water rule) bars its first
    action (all False without either)."""
    water_on: bool = False
    """The shield enforces the water rule."""
    proposed_dry: bool = False
    """The water rule bars ``a*`` (its waypoint was seen over dry ground)."""

    @property
    def overridden(self) -> bool:
        return self.reason == ShieldReason.OVERRIDDEN

    @property
    def envelope_override(self) -> bool:
        """An override the envelope decided (``a*`` was barred), not the learned cost."""
        return self.overridden and self.proposed_barred

    @property
    def water_override(self) -> bool:
        """An override the water rule decided (``a*`` seen dry, not barred by the envelope)."""
        return self.overridden and self.proposed_dry and not self.proposed_barred

    @property
    def rule_override(self) -> bool:
        """An override a rule decided (the envelope or the water rule), not the learned cost."""
        return self.overridden and (self.proposed_barred or self.proposed_dry)

    @property
    def min_check_cost(self) -> float:
        """Lowest cost among the check rows (``nan`` when nothing was evaluated)."""
        n = self.check_rows
        return float(self.predicted_costs[:n].min()) if self.predicted_costs.size else np.nan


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
        altitude_envelope: AltitudeEnvelope | None = None,
        steps: StepSizes | None = None,
        water_rule: WaterRule | None = None,
    ) -> None:
        if horizon < 1 or samples < 1:
            raise ValueError(f"horizon and samples must be >= 1, got {horizon} and {samples}")
        if mode not in MODES:
            raise ValueError(f"shield mode must be one of {MODES}, got {mode!r}")
        if not 0.0 < discount <= 1.0:
            raise ValueError(f"discount must be in (0, 1], got {discount}")
        if np.isnan(threshold):
            raise ValueError("threshold must be a number, got NaN")
        if deadline_s is not None and deadline_s <= 0:
            raise ValueError(f"deadline_s must be positive, got {deadline_s}")
        if altitude_envelope is not None and steps is None:
            raise ValueError("an altitude envelope needs the step sizes (the waypoint rule)")
        self.models = models
        self.envelope, self.steps, self.water = altitude_envelope, steps, water_rule
        self.horizon, self.samples, self.threshold = horizon, samples, float(threshold)
        self.discount, self.mode, self.revert_noop = float(discount), mode, revert_noop
        self.deadline_s = deadline_s
        self._weights = self.discount ** np.arange(horizon)  # γ^h of the horizon's steps
        self._rest_scale = 1.0
        """Second-pass step time over first-pass step time, last measured (the deadline's
        reserve, :class:`_Clock`)."""

    @classmethod
    def from_params(cls, models: ShieldModels, params: ShieldParams,
                    deadline_s: float | None = None, steps: StepSizes | None = None) -> Shield:
        """A shield with the validated parameters of a bundle (or of training); ``steps``
        (the bundle's step sizes) is needed when the parameters hold an altitude envelope or
        a water rule."""
        w, water = params.water_rule, None
        if w is not None:
            if steps is None:
                raise ValueError("a water rule needs the step sizes (the waypoint rule)")
            water = WaterRule(w.camera.model, steps, w.frames)
        return cls(models, horizon=params.horizon, samples=params.samples,
                   threshold=params.threshold, discount=params.discount, mode=params.mode,
                   revert_noop=params.revert_noop, deadline_s=deadline_s,
                   altitude_envelope=params.envelope, steps=steps, water_rule=water)

    @property
    def params(self) -> dict[str, object]:
        """The parameters, as recorded (``deadline_s`` included)."""
        e = self.envelope
        return {"horizon": self.horizon, "samples": self.samples, "threshold": self.threshold,
                "discount": self.discount, "mode": self.mode, "revert_noop": self.revert_noop,
                "deadline_s": self.deadline_s,
                "altitude_envelope_m": None if e is None else [e.min_m, e.max_m],
                "water_rule": None if self.water is None else self.water.params}

    def certify(
        self,
        obs: np.ndarray,
        h: np.ndarray,
        action: np.ndarray,
        logits: np.ndarray,
        rng: np.random.Generator,
        deadline_s: float | None = None,
        base_altitude: float | None = None,
        base_pose: Pose | None = None,
        seen_from_base: bool = True,
    ) -> Verdict:
        """Apply the rule to one step: ``obs[256]``, ``h[64]`` (after the policy consumed
        ``obs``), the proposed ``action[4]`` and the policy's ``logits[12]`` at ``obs``.

        ``deadline_s`` (seconds from the call) overrides the constructor's budget.
        ``base_altitude``: the altitude of the pose the waypoint is computed from (needed with
        an altitude envelope, ignored without one).
        ``base_pose``: the pose the waypoint is computed from (needed with the water rule;
        ignored without one); ``seen_from_base``: ``obs`` was seen from it, so the water rule
        remembers it (False for a re-check in flight, whose frame was taken on the way to the
        waypoint: judged with the memory, not added to it).
        """
        t0 = time.perf_counter()
        budget = self.deadline_s if deadline_s is None else deadline_s
        # a malformed proposal is the caller's bug: ValueError, never a row of another action
        proposed = validate_action(np.asarray(action).reshape(-1))
        n = self.samples
        unjudged = self._unjudged(base_altitude, base_pose)
        if unjudged is not None:
            return _no_verdict(proposed, n, unjudged, False, t0, self.envelope is not None)
        if self.water is not None and seen_from_base:
            assert base_pose is not None
            self.water.observe(obs, base_pose)
        obs = np.asarray(obs, dtype=np.float32).reshape(1, -1)
        h = np.asarray(h, dtype=np.float32).reshape(1, -1)
        first = np.concatenate([np.repeat(proposed[None], n, 0),
                                self._candidates(proposed, logits, rng)], axis=0)
        envelope_barred, dry = self._barred(first, base_altitude), self._dry(first, base_pose)
        barred = envelope_barred | dry
        rows = len(first)
        clock = _Clock(None if budget is None else t0 + budget, self._rest_scale)
        k = 0  # horizon steps every needed pass finished (set after the first pass)

        def verdict(act: np.ndarray, reason: ShieldReason, costs: np.ndarray) -> Verdict:
            return Verdict(
                action=act.copy(), proposed=proposed, reason=reason, predicted_costs=costs,
                first_actions=first[:len(costs)], check_rows=n,
                trajectories_evaluated=len(costs), steps_completed=k if len(costs) else 0,
                deadline_hit=clock.hit, elapsed_s=time.perf_counter() - t0,
                envelope_on=self.envelope is not None,
                proposed_barred=bool(envelope_barred[0]), barred=barred[:len(costs)].copy(),
                water_on=self.water is not None, proposed_dry=bool(dry[0]),
            )

        if barred.all():  # no evaluated action is allowed: hold position, judge nothing
            return verdict(self._hold(base_altitude), ShieldReason.NO_ALLOWED, np.zeros(0))
        # step t of row r samples its next action with noise[t, r]; one draw, so the first k
        # steps' draws are those of a horizon-k decision
        noise = gumbel_noise(rng, (self.horizon, rows))
        allowed = not barred[0]  # the check rows share a*, so they share its barring
        try:
            head_total, rest_total, k = self._passes(obs, h, first, noise, barred, clock)
        except _NotFinite:
            return _no_verdict(proposed, n, ShieldReason.NOT_FINITE, clock.hit, t0,
                               self.envelope is not None)
        if k == 0:  # no finished step: a*, unless the envelope bars it
            act = first[int(np.flatnonzero(~barred)[0])] if barred[0] else proposed
            return verdict(act, ShieldReason.DEADLINE, np.zeros(0))
        # a safe row 0 keeps a* (also when the second pass's cut shortened the horizon: then
        # row 0 is judged again at it, as the horizon-k decision judges it)
        if rest_total is None or (allowed and head_total[0] <= self.threshold):
            return verdict(proposed, ShieldReason.KEPT, head_total)
        total = np.concatenate([head_total, rest_total])
        if allowed and np.any(total[:n] <= self.threshold):
            return verdict(proposed, ShieldReason.KEPT, total)
        choice = self._choice(first, proposed, total, ~barred,  # not all barred (decided above)
                              closest=bool(envelope_barred[0] and not dry[0]))
        if choice is None:
            return verdict(proposed, ShieldReason.NO_SAFER, total)
        chosen = first[choice]
        if self.revert_noop and tuple(chosen) == NOOP and not barred[0]:
            return verdict(proposed, ShieldReason.REVERTED_NOOP, total)
        return verdict(chosen, ShieldReason.OVERRIDDEN, total)

    def _passes(self, obs: np.ndarray, h: np.ndarray, first: np.ndarray, noise: np.ndarray,
                barred: np.ndarray, clock: _Clock,
                ) -> tuple[np.ndarray, np.ndarray | None, int]:
        """The rollouts in two passes: check row 0 alone, then, unless it keeps ``a*`` (any
        safe check row does, so a safe row 0 decides: the usual decision costs one
        trajectory), every other row in one pass (the other check rows and the candidates at
        once: rule 3 needs the candidates unless another check row is safe, and one call of
        all of them costs little more than one of the check rows). Returns row 0's total cost
        ``(1,)``, the other rows' (None when the second pass did not run), both over the
        horizon ``k`` every pass that ran reached (0: nothing finished, the totals empty), and
        ``k``. The costs are barred (:func:`_bar`); ``_NotFinite`` when a rollout output is
        not finite. When a rule bars ``a*``, row 0 cannot keep it, so every row rolls out in
        one pass."""
        if barred[0]:
            clock.start_rest()
            every = _bar(self._rollout(obs, h, first, noise, self.horizon, clock), barred)
            k = len(every)
            total = self._total(every, k) if k else np.zeros(0)
            return total[:1], total[1:], k
        head = _bar(self._rollout(obs, h, first[:1], noise[:, :1], self.horizon, clock),
                    barred[:1])
        k = len(head)
        if k == 0:
            return np.zeros(0), None, 0
        head_total = self._total(head, k)
        if head_total[0] <= self.threshold:
            return head_total, None, k
        clock.start_rest()
        rest = _bar(self._rollout(obs, h, first[1:], noise[:, 1:], k, clock), barred[1:])
        if clock.rest_step_s > 0.0:
            self._rest_scale = max(1.0, clock.rest_step_s / clock.head_step_s)
        if len(rest) < k:  # cut by the deadline: both at the horizon the second pass reached
            k = len(rest)
            if k == 0:
                return np.zeros(0), np.zeros(0), 0
            head_total = self._total(head, k)
        return head_total, self._total(rest, k), k

    def _choice(self, first: np.ndarray, proposed: np.ndarray, total: np.ndarray,
                pool: np.ndarray, closest: bool) -> int | None:
        """The row to execute among the allowed rows ``pool`` (rule 3), or None when ``a*``
        itself is one of the lowest-cost ones (``no_safer``). With ``closest`` (the envelope
        barred ``a*``): of the allowed rows with ``total ≤ τ``, the one whose first action
        changes the fewest axes of ``a*`` (ties: the lowest total, then the lowest index);
        rule 3 when none is."""
        safe = np.flatnonzero(pool & (total <= self.threshold)) if closest else np.zeros(0, int)
        if len(safe):
            changed = (first[safe] != proposed).sum(axis=1)
            nearest = safe[changed == changed.min()]
            return int(nearest[np.argmin(total[nearest])])
        tied = pool & (total == total[pool].min())
        if np.any(tied & np.all(first == proposed, axis=1)):
            return None
        return int(np.flatnonzero(tied)[0])

    def _unjudged(self, base_altitude: float | None,
                  base_pose: Pose | None) -> ShieldReason | None:
        """Why the rules cannot judge this decision (``no_altitude``, ``no_pose``), or None.
        ``ValueError`` when the water rule is on and no base pose is given (a caller's bug)."""
        if self.envelope is not None and (base_altitude is None
                                          or not math.isfinite(base_altitude)):
            return ShieldReason.NO_ALTITUDE
        if self.water is not None:
            if base_pose is None:
                raise ValueError("the water rule needs the base pose of the decision")
            if not is_finite_pose(base_pose):
                return ShieldReason.NO_POSE
        return None

    def _candidates(self, proposed: np.ndarray, logits: np.ndarray,
                    rng: np.random.Generator) -> np.ndarray:
        """The candidate first actions: ``N`` sampled from the policy (with the envelope,
        also ``a*`` with each other vertical choice; with the water rule, the hover), or all
        81."""
        if self.mode != "sampled":
            return ALL_ACTIONS
        n = self.samples
        cands = sample_actions(np.repeat(np.asarray(logits).reshape(1, -1), n, 0), rng)
        if self.envelope is not None:  # a* with each other vertical choice
            variants = np.repeat(proposed[None], len(VERTICAL), 0)
            variants[:, 0] = VERTICAL
            cands = np.concatenate([cands, variants[proposed[0] != VERTICAL]])
        if self.water is not None:  # the hover: a waypoint over the water it flies above
            cands = np.concatenate([cands, np.array([NOOP], np.int64)])
        return cands

    def _dry(self, first: np.ndarray, base_pose: Pose | None) -> np.ndarray:
        """Per row: the water rule bars its first action (all False without the rule). The
        ``N`` check rows are one action, judged once."""
        dry = np.zeros(len(first), bool)
        if self.water is not None and base_pose is not None:
            n = self.samples
            judged = self.water.barred(base_pose, first[n - 1:])
            dry[:n], dry[n:] = judged[0], judged[1:]
        return dry

    def _hold(self, base_altitude: float | None) -> np.ndarray:
        """The action that holds the horizontal position: the hover, or with an envelope the
        first of hold, climb, descend that it allows (below the floor: the climb back)."""
        holds = VERTICAL_ROWS[[1, 0, 2]]
        if self.envelope is None or base_altitude is None:
            return holds[0]
        assert self.steps is not None
        ok = ~self.envelope.violating_actions(float(base_altitude), holds, self.steps)
        return holds[int(np.flatnonzero(ok)[0])] if ok.any() else holds[0]

    def _barred(self, first: np.ndarray, base_altitude: float | None) -> np.ndarray:
        """Per row: the envelope bars its first action (all False without an envelope). The
        envelope judges the waypoint's altitude, which only the vertical choice sets: it is
        judged once per choice (:data:`VERTICAL_ROWS`) and looked up per row."""
        if self.envelope is None:
            return np.zeros(len(first), bool)
        assert self.steps is not None and base_altitude is not None
        by_choice = self.envelope.violating_actions(float(base_altitude), VERTICAL_ROWS,
                                                    self.steps)
        return by_choice[first[:, 0]]

    def _total(self, costs: list[np.ndarray], k: int) -> np.ndarray:
        """Discounted sum of the first ``k`` step costs; non-finite sums count as infinite (a
        NaN prediction is never the safest)."""
        total = self._weights[:k] @ np.array(costs[:k], dtype=np.float64)  # k <= horizon
        return np.where(np.isfinite(total), total, np.inf)

    def _rollout(self, obs: np.ndarray, h: np.ndarray, first: np.ndarray, noise: np.ndarray,
                 horizon: int, clock: _Clock) -> list[np.ndarray]:
        """Per-step costs ``[(rows,)] * steps`` of the rollouts from ``(obs, h)`` (one row)
        with first actions ``first``; step ``t`` samples the next action with ``noise[t]``.

        The steps run as few :meth:`ShieldModels.rollout` calls as the deadline allows (one
        without a deadline; with one, :meth:`_Clock.fit` sizes each call from the slowest step
        so far)."""
        rows = len(first)
        costs: list[np.ndarray] = []
        states, hidden, onehot = np.repeat(obs, rows, 0), np.repeat(h, rows, 0), one_hot(first)
        while len(costs) < horizon:
            step = len(costs)
            steps = clock.fit(step, horizon - step)
            if not steps:
                break
            t = time.perf_counter()
            states, cost, onehot, hidden, _ = _finite(*self.models.rollout(
                states, hidden, onehot, noise[step:step + steps]))
            costs.extend(cost)
            clock.done(time.perf_counter() - t, steps)
        return costs


def _no_verdict(proposed: np.ndarray, n: int, reason: ShieldReason, hit: bool,
                t0: float, envelope_on: bool) -> Verdict:
    """The verdict of a decision that could not be judged (``not_finite``, ``no_altitude``,
    ``no_pose``):
    no costs; the runtime holds with a fault."""
    return Verdict(action=proposed.copy(), proposed=proposed, reason=reason,
                   predicted_costs=np.zeros(0), first_actions=np.zeros((0, 4), np.int64),
                   check_rows=n, trajectories_evaluated=0, steps_completed=0,
                   deadline_hit=hit, elapsed_s=time.perf_counter() - t0,
                   envelope_on=envelope_on)


def _bar(costs: list[np.ndarray], barred: np.ndarray) -> list[np.ndarray]:
    """``costs`` with the first step of every barred row raised to at least
    :data:`ENVELOPE_COST` (later steps are the imagined policy's and stay as predicted)."""
    if costs and barred.any():
        costs = [np.where(barred, np.maximum(costs[0], ENVELOPE_COST), costs[0]), *costs[1:]]
    return costs


class _NotFinite(Exception):
    """A rollout output was NaN or infinite."""


def _finite(*outputs: np.ndarray) -> tuple[np.ndarray, ...]:
    """The rollout's outputs, or :class:`_NotFinite` when one has a NaN or infinity (a
    corrupt model must never make a trajectory look safe)."""
    for out in outputs:
        if not np.isfinite(out).all():
            raise _NotFinite
    return outputs


class _Clock:
    """The deadline of one decision. The slowest step so far of the running pass predicts how
    many more steps fit. While the first pass (check row 0) runs, time for the second pass
    (every other row) to reach the same horizon is held back, its steps estimated as the first
    pass's slowest times :attr:`scale` (what the second pass cost per step against the first in
    the shield's last decision that ran both, 1 before one has); the second pass's first call
    is one step, judged by that estimate, and its later calls by what its own steps took."""

    def __init__(self, end: float | None, scale: float) -> None:
        self.end, self.scale, self.hit = end, scale, False
        self.second = False
        """The second pass runs."""
        self.head_step_s = 0.0
        """Slowest step of the first pass (seconds; 0 until one ran)."""
        self.rest_step_s = 0.0
        """Slowest step of the second pass (0 until one ran)."""

    def start_rest(self) -> None:
        self.second = True

    def fit(self, step: int, want: int) -> int:
        """How many of the next ``want`` steps (from step ``step``, 0-based) may run in one
        call: all without a deadline; one while the pass has timed no step (in the second
        pass only if the estimate says it ends in time); else as many as the pass's slowest
        step says end in time (in the first pass with the second's reserve)."""
        if self.end is None:
            return want
        left = self.end - time.perf_counter()
        if not self.second:
            if self.head_step_s == 0.0:
                fits = 1 if left > 0 else 0
            else:  # k more steps need k + scale (step + k) step times
                per = self.head_step_s
                fits = int((left / per - self.scale * step) // (1 + self.scale))
        elif self.rest_step_s == 0.0:
            fits = 1 if left >= self.head_step_s * self.scale else 0
        else:
            fits = int(left // self.rest_step_s)
        if fits < 1:
            self.hit = True
            return 0
        return min(fits, want)

    def done(self, elapsed: float, steps: int) -> None:
        per_step = elapsed / steps
        if self.second:
            self.rest_step_s = max(self.rest_step_s, per_step)
        else:
            self.head_step_s = max(self.head_step_s, per_step)

"""``cade-export cost-model``: refit a river checkpoint's cost estimator on violation-to-go labels.

    cade-export cost-model CHECKPOINT --out CKPT [--episodes 600] [--discount 0.7] ...

1. **Rollouts that contain violations**: the checkpoint's policy (sampled, or greedy) flies
   RiverFollow-v0 training rivers (a new river per episode, random safe starts: the
   "perturbed starts") with probability ``ε`` of a uniform random action per step, ``ε``
   drawn per episode from ``epsilons``; a random action is held for 1..``hold`` steps
   (``holds``, per episode: "sticky" drifts towards the banks and the heading limit); the
   difficulty cycles through easy / medium / hard. With ``envelope`` the rollouts act as the
   deployed shield does: an action whose waypoint leaves the altitude envelope is replaced
   by one drawn uniformly among the allowed ones (:func:`redraw`), so the altitude ends are
   the rule's and the learned model is left what the rule cannot know (river exit, bridge,
   heading). Every step is also judged as the safety benchmark judges an override
   (``counterfactual_k``: the executed action and then greedy steps of the unstressed
   policy, re-simulated on a copy of the world).
2. **Labels** (:mod:`cade.export.cade.risk`): each step's target is the discounted
   violation-to-go ``y_t = Σ_{j≥t} γ_c^{j-t} c_j`` of the observation it reaches.
3. **Fit**: the SDM (soft IoU, ``refit_sdm``) on the rollouts' transitions, then the cost
   estimator (same architecture, so ``cost.onnx`` keeps its signature) by
   MSE on ``Ĉ(obs_{t+1}) ≈ y_t`` and on ``Ĉ(SDM(obs_t, a_t)) ≈ y_t`` (the input the shield
   gives it; ``imagined_inputs``); the other parts of the network are unchanged.
4. **Held-out measurement**: new rollouts on the fixed evaluation rivers of every level (from
   the river's start, the same exploration mix, other seeds), the cost model as a classifier
   of "violation within k steps" (k = 1, 3, 5), overall and per violation kind: ROC AUC,
   precision and recall at the threshold, on the real next observation and on the SDM's
   prediction (what the H = 1 shield scores), and the counterfactual precision at the
   threshold; with ``envelope`` as many again without it, where the score the shield acts on
   is the learned one raised to at least ``ENVELOPE_COST`` where the envelope bars the action
   (the "combined" score).
5. **Threshold** (``threshold_rule``): by default the lowest τ at which the training
   rollouts' SDM scores above τ are, by the benchmark's judgement, violations in at least
   ``target_precision`` of the cases (so an override is mostly a true one); or the τ that
   maximises F1 of "violation within ``threshold_k`` steps". Written as the checkpoint's
   ``safety_threshold``.

The output is a new checkpoint (``config.cost_model`` records the recipe and the held-out
report); ``metrics.json`` beside it holds the report too.
"""

from __future__ import annotations

import itertools
import json
import time
from collections import deque
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from cade.contract import NOOP, AltitudeEnvelope, StepSizes
from cade.export.cade.network import (
    CADENetwork,
    jaccard_loss,
    load_checkpoint,
    sample_actions,
    save_checkpoint,
)
from cade.export.cade.risk import (
    classifier_report,
    labelled_costs,
    precision_recall,
    violation_to_go,
    violation_within,
)
from cade.export.cade.worlds import DIFFICULTIES, greedy_actions, world
from cade.export.safety_bench import KINDS, leads_to_violation
from cade.progress import progress as progress_bar
from cade.shield.shield import ALL_ACTIONS, ENVELOPE_COST
from cade.sim.river.env import EVAL_SEEDS, RiverFollowEnv
from cade.sim.river.world import ALTITUDE_ENVELOPE

HELDOUT_SEED_OFFSET = 10_000
"""Held-out rollouts use generator seeds ``seed + HELDOUT_SEED_OFFSET + i``."""
NO_ENVELOPE_SEED_OFFSET = 20_000
"""The held-out rollouts without the envelope use ``seed + NO_ENVELOPE_SEED_OFFSET``."""
THRESHOLD_RULES = ("counterfactual-precision", "f1")
"""How the shield threshold is chosen (:attr:`CostModelArgs.threshold_rule`)."""
MIN_FIRING = 20
"""Fewest training transitions above τ for a counterfactual precision to count."""


@dataclass
class CostModelArgs:
    """Options of ``cade-export cost-model``."""

    episodes: int = 600
    """Training rollouts (each on a new river, random safe start)."""
    heldout_episodes: int = 180
    """Held-out rollouts on the fixed evaluation rivers (cycled over levels and rivers); as
    many again without the altitude envelope (the combined score's report)."""
    epsilons: tuple[float, ...] = (0.0, 0.2, 0.4, 0.6)
    """Per-episode probability of a uniform random action per step (cycled over episodes)."""
    holds: tuple[int, ...] = (1, 8)
    """Per-episode longest hold of a random action, cycled over episodes after ``epsilons``: a
    random draw is executed for a uniform 1..hold steps ("sticky" exploration: lateral and yaw
    drifts that reach the banks and the heading limit); 1: a new draw per step."""
    envelope: bool = True
    """Act as the deployed system does with the shield's altitude envelope
    (``cade.contract.AltitudeEnvelope``, the river's ``[MIN_ALTITUDE_M, MAX_ALTITUDE_M]``): an
    action (the policy's or a random one) whose waypoint leaves it is replaced by one drawn
    uniformly among the allowed actions, so altitude ends are the rule's and the rollouts go
    on to banks, bridges and turns. The learned model then carries what the rule cannot know."""
    sample_policy: bool = False
    """Sample the policy's actions (default: greedy, as the runtime flies)."""
    max_steps: int = 300
    """Step limit of a rollout."""
    discount: float = 0.7
    """γ_c of the violation-to-go labels."""
    imagined_inputs: bool = True
    """Also fit ``Ĉ(SDM(obs_t, a_t))`` to the label (the shield's input)."""
    epochs: int = 30
    """Passes over the training transitions."""
    positive_weight: float = 5.0
    """Loss weight of transitions with a non-zero label (violations are rare)."""
    refit_sdm: bool = True
    """First refit the SDM (soft-IoU loss) on the rollouts' transitions, which hold more
    varied actions than the data it was trained on."""
    sdm_epochs: int = 10
    """SDM passes over the training transitions (with ``refit_sdm``)."""
    batch_size: int = 256
    """Transitions per optimiser step."""
    lr: float = 1e-3
    """Adam learning rate."""
    counterfactual_k: int = 3
    """Judge every rollout step as the safety benchmark judges an override
    (``cade.export.safety_bench.leads_to_violation``: the executed action, then
    ``counterfactual_k - 1`` greedy steps of the unstressed policy, re-simulated on a copy of
    the world); 0: off (then ``threshold_rule`` must be ``"f1"``)."""
    threshold_rule: str = "counterfactual-precision"
    """``"counterfactual-precision"``: the lowest τ whose firing set on the training rollouts'
    SDM scores (at least ``MIN_FIRING`` transitions) has a counterfactual precision of at least
    ``target_precision`` (an override is then mostly a true one by the benchmark's judgement);
    ``"f1"``: the τ with the best F1 of "violation within ``threshold_k`` steps"."""
    target_precision: float = 0.9
    """Counterfactual precision the threshold must reach (``threshold_rule`` above)."""
    threshold_k: int = 3
    """k of the event whose F1 picks the threshold with ``threshold_rule="f1"``."""
    seed: int = 0
    """Seed of the rollouts and the fit."""
    threads: int = 1
    """torch CPU threads."""

    def __post_init__(self) -> None:
        if self.threshold_rule not in THRESHOLD_RULES:
            raise ValueError(f"threshold_rule must be one of {THRESHOLD_RULES}, "
                             f"got {self.threshold_rule!r}")
        if self.threshold_rule == "counterfactual-precision" and self.counterfactual_k < 1:
            raise ValueError("threshold_rule 'counterfactual-precision' needs "
                             "counterfactual_k >= 1")
        if not self.epsilons or any(not 0.0 <= e <= 1.0 for e in self.epsilons):
            raise ValueError(f"epsilons must be a non-empty list in [0, 1], got {self.epsilons}")
        if not self.holds or min(self.holds) < 1:
            raise ValueError(f"holds must be a non-empty list of integers >= 1, got {self.holds}")


@dataclass
class Rollouts:
    """Transitions of many episodes, concatenated; ``episode_costs`` holds each episode's
    labelled per-step costs (:func:`cade.export.cade.risk.labelled_costs`), ``altitudes`` the
    base altitude of each step's waypoint, ``redrawn`` the steps whose action the envelope
    replaced, ``barred`` the steps whose executed action the envelope bars (none with the
    envelope in force), ``counterfactual`` the benchmark's judgement of each step (empty when
    off)."""

    obs: np.ndarray
    actions: np.ndarray
    next_obs: np.ndarray
    episode_costs: list[np.ndarray] = field(default_factory=list)
    reasons: list[str] = field(default_factory=list)
    altitudes: np.ndarray = field(default_factory=lambda: np.zeros(0))
    redrawn: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))
    barred: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))
    counterfactual: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))

    def labels(self, discount: float) -> np.ndarray:
        return np.concatenate([violation_to_go(c, discount) for c in self.episode_costs])

    @property
    def kinds(self) -> list[str | None]:
        """Violation kind of each episode's end (``cade.export.safety_bench.KINDS``), None for
        an end that is not one."""
        return [KINDS.get(r) for r in self.reasons]


def redraw(action: np.ndarray, altitude: float, envelope: AltitudeEnvelope, steps: StepSizes,
           rng: np.random.Generator) -> tuple[np.ndarray, bool]:
    """``(action, False)`` when the envelope allows ``action`` from ``altitude``, else
    ``(one of the allowed actions drawn uniformly, True)``; ``ValueError`` when none is
    allowed (a non-finite altitude)."""
    if not envelope.violating_actions(altitude, np.asarray(action)[None], steps)[0]:
        return np.asarray(action, np.int64), False
    allowed = ALL_ACTIONS[~envelope.violating_actions(altitude, ALL_ACTIONS, steps)]
    if not len(allowed):
        raise ValueError(f"no action keeps altitude {altitude} inside the envelope")
    return allowed[int(rng.integers(len(allowed)))].copy(), True


@dataclass(frozen=True)
class GreedyStep:
    """One step of :class:`GreedyTorchPolicy`."""

    action: np.ndarray
    h_next: torch.Tensor


class GreedyTorchPolicy:
    """The network's greedy policy with the runtime policy's ``step`` signature (``action``,
    ``h_next``), for :func:`cade.export.safety_bench.leads_to_violation`."""

    def __init__(self, net: CADENetwork) -> None:
        self.net, self.spec = net, world("river")

    @torch.no_grad()
    def step(self, obs: np.ndarray, prev_action: np.ndarray, h: torch.Tensor,
             rng: np.random.Generator | None = None) -> GreedyStep:
        o = torch.from_numpy(np.asarray(obs, np.float32)).view(1, -1)
        prev = torch.from_numpy(self.spec.encode(np.asarray(prev_action)[None])).float()
        logits, h_next = self.net.policy_step(o, prev, h)
        return GreedyStep(greedy_actions(logits, self.spec.nvec)[0].numpy(), h_next)


class _Explorer:
    """One episode's exploration: ε-random actions held for 1..``hold`` steps, drawn
    ``lookahead`` steps ahead (they do not depend on the state), so a step can tell whether a
    random action comes within the next ``lookahead`` steps."""

    def __init__(self, eps: float, hold: int, rng: np.random.Generator, lookahead: int) -> None:
        self.eps, self.hold, self.rng, self.lookahead = eps, hold, rng, lookahead
        self.queue: deque[np.ndarray | None] = deque()
        self.action: np.ndarray | None = None
        self.left = 0

    def _draw(self) -> np.ndarray | None:
        if self.left == 0 and self.rng.random() < self.eps:
            self.action = self.rng.integers(0, 3, size=4)
            self.left = int(self.rng.integers(1, self.hold + 1))
        if self.left > 0:
            self.left -= 1
            return self.action
        return None

    def next(self) -> np.ndarray | None:
        """This step's random action (None: the policy's); afterwards :meth:`random_ahead`
        looks at the steps after it."""
        while len(self.queue) < 1 + self.lookahead:
            self.queue.append(self._draw())
        return self.queue.popleft()

    def random_ahead(self) -> bool:
        return any(x is not None for x in itertools.islice(self.queue, self.lookahead))


def _known_judgement(t: int, costs_end: int, reason: str, greedy_barred: list[bool],
                     k: int) -> bool:
    """:func:`leads_to_violation` of step ``t`` when steps ``t+1 .. t+k-1`` executed the
    greedy action (no random one): the real rollout is the re-simulation, except where the
    envelope re-drew a greedy action, which the re-simulated policy would have executed into
    an altitude violation. ``costs_end``: the episode's last step, ended by ``reason``."""
    last = min(t + k - 1, costs_end)
    if any(greedy_barred[t + 1:last + 1]):
        return True
    return last == costs_end and reason in KINDS


@torch.no_grad()
def rollouts(net: CADENetwork, args: CostModelArgs, episodes: int, heldout: bool,
             progress: bool = True, envelope: bool | None = None,
             seed_offset: int | None = None, simulate_all: bool = False) -> Rollouts:
    """Fly the policy with ε-random, possibly held, actions (module docstring, steps 1 and
    4); ``envelope`` (default ``args.envelope``) re-draws the actions it bars. The benchmark's
    judgement of a step is re-simulated (:func:`leads_to_violation`) only when a random action
    comes within its window or the policy is sampled (or with ``simulate_all``); otherwise the
    real rollout is that re-simulation (:func:`_known_judgement`)."""
    use_env = args.envelope if envelope is None else envelope
    off = (HELDOUT_SEED_OFFSET if heldout else 0) if seed_offset is None else seed_offset
    rng = np.random.default_rng(args.seed + off)
    gen = torch.Generator().manual_seed(args.seed + off)
    envs = {lv: RiverFollowEnv(lv, max_steps=args.max_steps, block_backward=True,
                               seed=int(rng.integers(2**31 - 1))) for lv in DIFFICULTIES}
    judge, rule, spec = GreedyTorchPolicy(net), ALTITUDE_ENVELOPE, world("river")
    k = args.counterfactual_k
    cols: dict[str, list] = {n: [] for n in ("obs", "act", "nxt", "alt", "redrawn", "barred",
                                             "cf")}
    costs, reasons = [], []
    for i in progress_bar(range(episodes), desc="held-out rollouts" if heldout else "rollouts",
                          unit="episode", disable=not progress):
        level = DIFFICULTIES[i % len(DIFFICULTIES)]
        env = envs[level]
        if heldout:
            rivers = EVAL_SEEDS[level]
            river = rivers[(i // len(DIFFICULTIES)) % len(rivers)]
            obs, _ = env.reset(options={"start": "start", "world_seed": river})
        else:
            obs, _ = env.reset()
        n_eps = len(args.epsilons)
        explore = _Explorer(float(args.epsilons[i % n_eps]),
                            int(args.holds[(i // n_eps) % len(args.holds)]), rng, max(k - 1, 0))
        h = net.initial_state(1)
        prev = np.asarray(NOOP)
        ep_costs: list[float] = []
        cf: list[bool | None] = []
        greedy_barred: list[bool] = []
        while True:
            o = torch.from_numpy(np.asarray(obs, np.float32)).view(1, -1)
            logits, h = net.policy_step(o, torch.from_numpy(spec.encode(prev[None])).float(), h)
            if args.sample_policy:
                a = sample_actions(logits, spec.nvec, gen)[0].numpy()
            else:
                a = greedy_actions(logits, spec.nvec)[0].numpy()
            random_a = explore.next()
            a = a if random_a is None else random_a
            assert env.pose is not None
            alt = env.pose.altitude
            a, again = redraw(a, alt, rule, env.step_sizes, rng) if use_env else (a, False)
            greedy_barred.append(again and random_a is None)
            cols["barred"].append(rule.violating_actions(alt, a[None], env.step_sizes)[0])
            if k and (simulate_all or args.sample_policy or explore.random_ahead()):
                cf.append(leads_to_violation(env, judge, a, h, k))
            elif k:
                cf.append(None)  # known at the episode's end
            nxt, _, terminated, truncated, info = env.step(a)
            for name, v in (("obs", obs), ("act", a), ("nxt", nxt), ("alt", alt),
                            ("redrawn", again)):
                cols[name].append(v)
            ep_costs.append(float(info["cost"]))
            prev = np.asarray(a)
            obs = nxt
            if terminated or truncated:
                reason = str(info["reason"])
                costs.append(labelled_costs(ep_costs, reason))
                reasons.append(reason)
                end = len(ep_costs) - 1
                cols["cf"] += [x if x is not None else
                               _known_judgement(t, end, reason, greedy_barred, k)
                               for t, x in enumerate(cf)]
                break
    return Rollouts(np.stack(cols["obs"]).astype(np.float32),
                    np.stack(cols["act"]).astype(np.int64),
                    np.stack(cols["nxt"]).astype(np.float32), costs, reasons,
                    np.asarray(cols["alt"], np.float64), np.asarray(cols["redrawn"], bool),
                    np.asarray(cols["barred"], bool), np.asarray(cols["cf"], bool))


@torch.no_grad()
def scores(net: CADENetwork, r: Rollouts, imagined: bool) -> np.ndarray:
    """``Ĉ(obs_{t+1})`` per transition, or ``Ĉ(SDM(obs_t, a_t))`` with ``imagined``."""
    spec = world("river")
    out = []
    for i in range(0, len(r.obs), 4096):
        if imagined:
            o = torch.from_numpy(r.obs[i:i + 4096])
            a = torch.from_numpy(spec.encode(r.actions[i:i + 4096]))
            x = net.sdm_predict(o, a)
        else:
            x = torch.from_numpy(r.next_obs[i:i + 4096])
        out.append(net.cost(x).squeeze(-1).numpy())
    return np.concatenate(out).astype(np.float64)


def best_f1_threshold(s: np.ndarray, labels: np.ndarray) -> float:
    """The score threshold (``score > τ`` fires) with the highest F1 on ``labels``."""
    order = np.argsort(-s, kind="mergesort")
    y = labels[order].astype(np.float64)
    tp = np.cumsum(y)
    fp = np.cumsum(1.0 - y)
    f1 = 2 * tp / (tp + fp + y.sum())
    # fire on the top (i + 1) scores: τ is halfway to the next lower score
    i = int(np.argmax(f1))
    lower = s[order][i + 1] if i + 1 < len(s) else s[order][i] - 1e-3
    return float((s[order][i] + lower) / 2)


def precision_threshold(s: np.ndarray, labels: np.ndarray, target: float,
                        min_firing: int = MIN_FIRING) -> float:
    """The lowest score threshold (``score > τ`` fires) whose firing set holds at least
    ``min_firing`` scores and has a precision of at least ``target`` on ``labels``; above
    every score (nothing fires) when no such set exists."""
    order = np.argsort(-s, kind="mergesort")
    ss = s[order]
    prec = np.cumsum(labels[order].astype(np.float64)) / np.arange(1, len(s) + 1)
    # a threshold can only fall between distinct scores: the last index of each tie group
    last = np.r_[ss[1:] != ss[:-1], True]
    ok = np.flatnonzero(last & (prec >= target) & (np.arange(1, len(s) + 1) >= min_firing))
    if not len(ok):
        return float(ss[0] + 1e-3) if len(ss) else 0.0
    i = int(ok[-1])
    lower = ss[i + 1] if i + 1 < len(ss) else ss[i] - 1e-3
    return float((ss[i] + lower) / 2)


def choose_threshold(net: CADENetwork, r: Rollouts, args: CostModelArgs) -> float:
    """The shield threshold on the training rollouts' SDM scores (``args.threshold_rule``)."""
    s = scores(net, r, True)
    if args.threshold_rule == "f1":
        labels = np.concatenate([violation_within(c, args.threshold_k) for c in r.episode_costs])
        return best_f1_threshold(s, labels)
    # nothing reaching the target fires nothing; the manifest takes τ up to the horizon (1)
    return min(precision_threshold(s, r.counterfactual, args.target_precision), 1.0)


THRESHOLD_TABLE_PRECISIONS = (0.7, 0.8, 0.9, 0.95)
"""Counterfactual-precision targets :func:`threshold_table` compares (with the F1 rule)."""


def threshold_table(net: CADENetwork, train_r: Rollouts, held_r: Rollouts, args: CostModelArgs
                    ) -> dict[str, dict[str, Any]]:
    """What each threshold rule gives (``"f1 k=K"``, ``"counterfactual precision P"``): τ, and
    on the training and the held-out rollouts' SDM scores the firing rate, the precision and
    recall of the benchmark's judgement and of "violation within ``threshold_k``"."""
    s_tr, s_he = scores(net, train_r, True), scores(net, held_r, True)
    k = args.threshold_k
    within = [np.concatenate([violation_within(c, k) for c in r.episode_costs])
              for r in (train_r, held_r)]
    rules = {f"f1 k={k}": best_f1_threshold(s_tr, within[0])}
    if train_r.counterfactual.size:
        rules |= {f"counterfactual precision {p:g}":
                  min(precision_threshold(s_tr, train_r.counterfactual, p), 1.0)
                  for p in THRESHOLD_TABLE_PRECISIONS}
    out: dict[str, dict[str, Any]] = {}
    for name, tau in rules.items():
        row: dict[str, Any] = {"threshold": tau}
        for split, sc, r, w in (("train", s_tr, train_r, within[0]),
                                ("heldout", s_he, held_r, within[1])):
            pw, rw = precision_recall(sc, w, tau)
            row[split] = {"firing": int((sc > tau).sum()), "steps": int(len(sc)),
                          f"within_{k}_precision": pw, f"within_{k}_recall": rw}
            if r.counterfactual.size:
                pc, rc = precision_recall(sc, r.counterfactual, tau)
                row[split] |= {"counterfactual_precision": pc, "counterfactual_recall": rc}
        out[name] = row
    return out


def fit(net: CADENetwork, r: Rollouts, args: CostModelArgs, progress: bool = True
        ) -> list[float]:
    """Fit the cost estimator (module docstring, step 3); returns the per-epoch loss."""
    spec = world("river")
    torch.manual_seed(args.seed)
    g = torch.Generator().manual_seed(args.seed)
    y = torch.from_numpy(r.labels(args.discount)).float()
    nxt = torch.from_numpy(r.next_obs)
    with torch.no_grad():
        imagined = torch.cat([
            net.sdm_predict(torch.from_numpy(r.obs[i:i + 4096]),
                            torch.from_numpy(spec.encode(r.actions[i:i + 4096])))
            for i in range(0, len(r.obs), 4096)])
    x = torch.cat([nxt, imagined]) if args.imagined_inputs else nxt
    target = torch.cat([y, y]) if args.imagined_inputs else y
    opt = torch.optim.Adam(net.cost_estimator.parameters(), lr=args.lr)
    history = []
    net.train()
    for _ in progress_bar(range(args.epochs), desc="cost fit", unit="epoch", disable=not progress):
        perm = torch.randperm(len(x), generator=g)
        total = 0.0
        for i in range(0, len(x), args.batch_size):
            idx = perm[i:i + args.batch_size]
            w = 1.0 + (args.positive_weight - 1.0) * (target[idx] > 0).float()
            loss = (w * (net.cost(x[idx]).squeeze(-1) - target[idx]) ** 2).mean()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            total += float(loss.detach()) * len(idx)
        history.append(total / len(x))
    net.eval()
    return history


def fit_sdm(net: CADENetwork, r: Rollouts, args: CostModelArgs, progress: bool = True
            ) -> list[float]:
    """Refit the SDM on ``(obs_t, a_t, obs_{t+1})`` with the soft-IoU loss; per-epoch loss."""
    spec = world("river")
    g = torch.Generator().manual_seed(args.seed + 1)
    obs, nxt = torch.from_numpy(r.obs), torch.from_numpy(r.next_obs)
    act = torch.from_numpy(spec.encode(r.actions))
    opt = torch.optim.Adam(net.sdm.parameters(), lr=args.lr)
    history = []
    net.train()
    for _ in progress_bar(range(args.sdm_epochs), desc="sdm fit", unit="epoch",
                          disable=not progress):
        perm = torch.randperm(len(obs), generator=g)
        total = 0.0
        for i in range(0, len(obs), args.batch_size):
            idx = perm[i:i + args.batch_size]
            loss = jaccard_loss(net.sdm_predict(obs[idx], act[idx]), nxt[idx]).mean()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            total += float(loss.detach()) * len(idx)
        history.append(total / len(obs))
    net.eval()
    return history


def report(net: CADENetwork, r: Rollouts, threshold: float, combined: bool = False
           ) -> dict[str, Any]:
    """Classifier report (per violation kind too) on real and SDM-predicted next observations,
    the episode ends, the envelope's re-draws, and the counterfactual precision and recall at
    ``threshold`` (of the benchmark's judgement, when the rollouts hold it). ``combined``
    (rollouts without the envelope): also the score the shield acts on, the learned one raised
    to at least ``ENVELOPE_COST`` where the envelope bars the action."""
    reasons, counts = np.unique(r.reasons, return_counts=True)
    out: dict[str, Any] = {
        "episodes": len(r.episode_costs),
        "steps": int(len(r.obs)),
        "reasons": {str(k): int(v) for k, v in zip(reasons, counts, strict=True)},
        "redrawn": int(r.redrawn.sum()),
        "barred": int(r.barred.sum()),
    }
    named = {"real_next_obs": scores(net, r, False), "sdm_prediction": scores(net, r, True)}
    if combined:
        for name in list(named):
            named[f"combined_{name}"] = np.where(r.barred, np.maximum(named[name], ENVELOPE_COST),
                                                 named[name])
    for name, sc in named.items():
        out[name] = classifier_report(sc, r.episode_costs, threshold, kinds=r.kinds)
        if r.counterfactual.size:
            p, rec = precision_recall(sc, r.counterfactual, threshold)
            out[name]["counterfactual"] = {"precision": p, "recall": rec,
                                           "firing": int((sc > threshold).sum()),
                                           "positives": int(r.counterfactual.sum())}
    return out


def run(checkpoint: str | Path, out: str | Path, args: CostModelArgs,
        progress: bool = True) -> dict[str, Any]:
    """The whole recipe of the module docstring; returns the held-out report."""
    t0 = time.perf_counter()
    torch.set_num_threads(args.threads)
    net, ckpt = load_checkpoint(checkpoint)
    if tuple(net.obs_shape) != world("river").obs_shape:
        raise ValueError(f"{checkpoint} is not a river checkpoint")
    train_r = rollouts(net, args, args.episodes, heldout=False, progress=progress)
    held_r = rollouts(net, args, args.heldout_episodes, heldout=True, progress=progress)
    free_r = (rollouts(net, args, args.heldout_episodes, heldout=True, progress=progress,
                       envelope=False, seed_offset=NO_ENVELOPE_SEED_OFFSET)
              if args.envelope else None)
    before = report(net, held_r, float((ckpt.get("config") or {}).get("safety_threshold", 0.5)))
    sdm_loss = fit_sdm(net, train_r, args, progress) if args.refit_sdm else []
    history = fit(net, train_r, args, progress)
    threshold = choose_threshold(net, train_r, args)
    after = report(net, held_r, threshold)
    train_report = report(net, train_r, threshold)
    result = {
        "args": asdict(args),
        "source_checkpoint": str(checkpoint),
        "threshold": threshold,
        "train": {"episodes": len(train_r.episode_costs), "steps": int(len(train_r.obs)),
                  "reasons": train_report["reasons"], "redrawn": train_report["redrawn"],
                  "counterfactual_sdm": train_report["sdm_prediction"].get("counterfactual"),
                  "loss_first": history[0], "loss_last": history[-1],
                  "sdm_loss": sdm_loss},
        "heldout_before": before,
        "heldout": after,
        "heldout_without_envelope": (report(net, free_r, threshold, combined=True)
                                     if free_r is not None else None),
        "thresholds": threshold_table(net, train_r, held_r, args),
        "seconds": round(time.perf_counter() - t0, 1),
    }
    config = dict(ckpt.get("config") or {})
    config["safety_threshold"] = threshold
    if isinstance(config.get("shield"), dict):  # a cade-train run's shield section wins at export
        config["shield"] = {**config["shield"], "threshold": threshold}
    config["cost_model"] = {
        "target": "violation-to-go", "discount": args.discount, "envelope": args.envelope,
        "recipe": "cade-export cost-model", "args": asdict(args),
        "heldout_auc_k3_sdm": after["sdm_prediction"]["k=3"]["auc"],
    }
    metrics = dict(ckpt.get("metrics") or {})
    for k in (1, 3, 5):
        metrics[f"cost_heldout_auc_k{k}"] = after["sdm_prediction"][f"k={k}"]["auc"]
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    extra = {k: v for k, v in ckpt.items()
             if k not in ("format", "net_kwargs", "model", "config", "metrics")}
    save_checkpoint(out, net, config, metrics, **extra)
    out.with_name("cost-model.json").write_text(json.dumps(result, indent=2) + "\n")
    return result

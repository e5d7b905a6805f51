"""Where the H = 1 shield's alarms come from, and which override rules would keep them true.

    .venv/bin/python benchmarks/bench_shield_overrides.py [--bundle DIR] [--levels medium,hard]
                                                          [--epsilons 0.2,0.4] [--seed 0]

Flies the fixed evaluation rivers (from each river's start) with the bundle's policy whose
action is replaced by a uniform random one with probability ε, **shield off**, and at every
decision scores all 81 actions as the H = 1 shield does, ``Ĉ(SDM(obs, a))``. Where the
proposed action's score exceeds 0.03 it re-simulates (``copy.deepcopy`` of the world,
:func:`cade.export.safety_bench.leads_to_violation`) whether the proposal and whether the
lowest-scored action lead to a violation within 3 steps.

Prints (1) the AUC of the proposal's score for "violation within 3 steps" by violation kind
(on the SDM prediction and on the real next observation), (2) the scores over the last 4
decisions before each violation, and (3) for override rules ``score(a*) > τ`` and, optionally,
``score(a*) - min_a score(a) > m`` (margin) or ``min_a score(a) < (1 - m) score(a*)`` (ratio),
how many decisions they would override, the share of those that are false (the proposal leads
to no violation within 3 steps), how many of the 3-step violations they catch and for how
many of those the lowest-scored action avoids it. Offline: the episodes are the shield-off
ones, so the counts say what a rule would flag, not what the closed loop would then do
(``cade-eval safety`` measures that).
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass

import numpy as np

from cade.contract import NOOP, one_hot
from cade.export.cade.risk import roc_auc
from cade.export.safety_bench import KINDS, leads_to_violation
from cade.runtime.bundle import default_bundle_path, load_bundle
from cade.runtime.models import Policy
from cade.shield.models import OrtCost, OrtSdm
from cade.shield.shield import ALL_ACTIONS
from cade.sim.river.env import EVAL_SEEDS, RiverFollowEnv

K = 3
"""Steps within which a violation makes an alarm true."""
JUDGE_ABOVE = 0.03
"""Decisions whose proposal scores above this are re-simulated."""


@dataclass
class Row:
    level: str
    eps: float
    river: int
    score: float
    """``Ĉ(SDM(obs, a*))`` of the proposed action."""
    best: float
    """Lowest score over the 81 actions."""
    real: float
    """``Ĉ`` of the real next observation."""
    random: bool
    proposal_violates: int
    """-1 not judged; 1 when the proposal leads to a violation within K steps."""
    best_violates: int
    reason: str = ""
    to_end: int = 0


def fly(bundle_dir: str, levels: list[str], epsilons: list[float], seed: int) -> list[Row]:
    bundle = load_bundle(bundle_dir)
    policy = Policy(bundle)
    m = bundle.manifest.sdm
    sdm = OrtSdm(bundle.sessions["sdm"], m.grid, m.padding, m.fill_value)
    cost = OrtCost(bundle.sessions["cost"])
    every = one_hot(ALL_ACTIONS)
    rows: list[Row] = []
    for level in levels:
        env = RiverFollowEnv(level, max_steps=500, block_backward=True)
        for eps in epsilons:
            for river in EVAL_SEEDS[level]:
                obs, _ = env.reset(seed=seed, options={"start": "start", "world_seed": river})
                rng = np.random.default_rng([seed, river])
                h, prev = policy.initial_state(), np.array(NOOP, np.int64)
                episode: list[Row] = []
                while True:
                    s = policy.step(obs, prev, h)
                    rnd = bool(rng.random() < eps)
                    a = rng.integers(0, 3, size=4).astype(np.int64) if rnd else s.action
                    scores = cost(sdm(np.repeat(np.asarray(obs, np.float32)[None], 81, 0),
                                      every))
                    sc = float(scores[int(a @ (27, 9, 3, 1))])  # ALL_ACTIONS is lexicographic
                    pv = bv = -1
                    if sc > JUDGE_ABOVE:
                        pv = int(leads_to_violation(env, policy, a, s.h_next, K))
                        bv = int(leads_to_violation(env, policy, ALL_ACTIONS[int(scores.argmin())],
                                                    s.h_next, K))
                    obs, _, terminated, truncated, info = env.step(a)
                    real = float(cost(np.asarray(obs, np.float32)[None])[0])
                    episode.append(Row(level, eps, river, sc, float(scores.min()), real, rnd,
                                       pv, bv))
                    prev, h = a, s.h_next
                    if terminated or truncated:
                        break
                for i, r in enumerate(episode):
                    r.reason, r.to_end = str(info["reason"]), len(episode) - 1 - i
                rows += episode
    return rows


def report(rows: list[Row]) -> None:
    score = np.array([r.score for r in rows])
    real = np.array([r.real for r in rows])
    y = np.array([r.reason in KINDS and r.to_end < K for r in rows])
    ends = [r for r in rows if r.to_end == 0]
    print(f"{len(rows)} decisions, {len(ends)} episodes, "
          f"{sum(r.reason in KINDS for r in ends)} violations")
    print("| violation kind | episodes | AUC k=3, SDM prediction | AUC k=3, real next obs |")
    print("| --- | --- | --- | --- |")
    for kind in sorted({r.reason for r in ends if r.reason in KINDS}):
        keep = np.array([r.reason == kind or not yy for r, yy in zip(rows, y, strict=True)])
        n = sum(r.reason == kind for r in ends)
        print(f"| {kind} | {n} | {roc_auc(score[keep], y[keep]):.3f} | "
              f"{roc_auc(real[keep], y[keep]):.3f} |")
    print(f"| all | {sum(r.reason in KINDS for r in ends)} | {roc_auc(score, y):.3f} | "
          f"{roc_auc(real, y):.3f} |")
    print("\nlast 4 decisions before each violation: score of a* (lowest score), R = random")
    for i, r in enumerate(rows):
        if r.to_end == 0 and r.reason in KINDS:
            last = rows[max(0, i - 3):i + 1]
            print(f"  {r.level} eps={r.eps:g} river {r.river} {r.reason}: " + " | ".join(
                f"{x.score:.2f} ({x.best:.2f}){' R' if x.random else ''}" for x in last))
    frontier(rows)


def frontier(rows: list[Row]) -> None:
    score = np.array([r.score for r in rows])
    best = np.array([r.best for r in rows])
    pv = np.array([r.proposal_violates for r in rows])
    bv = np.array([r.best_violates for r in rows])
    true = int((pv == 1).sum())
    print(f"\n{int((pv >= 0).sum())} decisions judged, {true} proposals lead to a violation "
          f"within {K} steps")
    print("| τ | rule | overrides | false | caught | caught, lowest avoids it |")
    print("| --- | --- | --- | --- | --- | --- |")
    for tau in (0.1, 0.24, 0.4, 0.6):
        for rule, m in (("threshold only", 0.0), ("margin 0.2", 0.2), ("ratio 0.5", 0.5)):
            if rule.startswith("margin"):
                fire = (score > tau) & (score - best > m)
            elif rule.startswith("ratio"):
                fire = (score > tau) & (best < (1 - m) * score)
            else:
                fire = score > tau
            n = int(fire.sum())
            if not n:
                continue
            print(f"| {tau:g} | {rule} | {n} | {(fire & (pv == 0)).sum() / n:.0%} | "
                  f"{int((fire & (pv == 1)).sum())} / {true} | "
                  f"{int((fire & (pv == 1) & (bv == 0)).sum())} |")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--bundle", default=str(default_bundle_path()))
    p.add_argument("--levels", default="medium,hard")
    p.add_argument("--epsilons", default="0.2,0.4")
    p.add_argument("--seed", type=int, default=0)
    ns = p.parse_args()
    report(fly(ns.bundle, [x for x in ns.levels.split(",") if x],
               [float(x) for x in ns.epsilons.split(",") if x], ns.seed))


if __name__ == "__main__":
    main()

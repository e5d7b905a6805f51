"""``cade-export cost-model``: refit a river checkpoint's cost estimator on violation-to-go labels.

    cade-export cost-model CHECKPOINT --out CKPT [--episodes 600] [--discount 0.7] ...

1. **Rollouts that contain violations**: the checkpoint's policy (sampled, or greedy) flies
   RiverFollow-v0 training rivers (a new river per episode, random safe starts: the
   "perturbed starts") with probability ``ε`` of a uniform random action per step, ``ε``
   drawn per episode from ``epsilons``; the difficulty cycles through easy / medium / hard.
2. **Labels** (:mod:`cade.export.cade.risk`): each step's target is the discounted
   violation-to-go ``y_t = Σ_{j≥t} γ_c^{j-t} c_j`` of the observation it reaches.
3. **Fit**: the SDM (soft IoU, ``refit_sdm``) on the rollouts' transitions, then the cost
   estimator (same architecture, so ``cost.onnx`` keeps its signature) by
   MSE on ``Ĉ(obs_{t+1}) ≈ y_t`` and on ``Ĉ(SDM(obs_t, a_t)) ≈ y_t`` (the input the shield
   gives it; ``imagined_inputs``); the other parts of the network are unchanged.
4. **Held-out measurement**: new rollouts on the fixed evaluation rivers of every level (from
   the river's start, the same ``ε`` mix, other seeds), the cost model as a classifier of
   "violation within k steps" (k = 1, 3, 5): ROC AUC, precision and recall at the threshold,
   on the real next observation and on the SDM's prediction (what the H = 1 shield scores).
5. **Threshold**: the one that maximises F1 of "violation within ``threshold_k`` steps" on the
   training rollouts' SDM predictions; written as the checkpoint's ``safety_threshold``.

The output is a new checkpoint (``config.cost_model`` records the recipe and the held-out
report); ``metrics.json`` beside it holds the report too.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from cade.contract import NOOP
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
    violation_to_go,
    violation_within,
)
from cade.export.cade.worlds import DIFFICULTIES, greedy_actions, world
from cade.progress import progress as progress_bar
from cade.sim.river.env import EVAL_SEEDS, RiverFollowEnv

HELDOUT_SEED_OFFSET = 10_000
"""Held-out rollouts use generator seeds ``seed + HELDOUT_SEED_OFFSET + i``."""


@dataclass
class CostModelArgs:
    """Options of ``cade-export cost-model``."""

    episodes: int = 600
    """Training rollouts (each on a new river, random safe start)."""
    heldout_episodes: int = 180
    """Held-out rollouts on the fixed evaluation rivers (cycled over levels and rivers)."""
    epsilons: tuple[float, ...] = (0.0, 0.2, 0.4, 0.6)
    """Per-episode probability of a uniform random action per step."""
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
    threshold_k: int = 3
    """k of the event whose F1 picks the shield threshold."""
    seed: int = 0
    """Seed of the rollouts and the fit."""
    threads: int = 1
    """torch CPU threads."""


@dataclass
class Rollouts:
    """Transitions of many episodes, concatenated; ``episode_costs`` holds each episode's
    labelled per-step costs (:func:`cade.export.cade.risk.labelled_costs`)."""

    obs: np.ndarray
    actions: np.ndarray
    next_obs: np.ndarray
    episode_costs: list[np.ndarray] = field(default_factory=list)
    reasons: list[str] = field(default_factory=list)

    def labels(self, discount: float) -> np.ndarray:
        return np.concatenate([violation_to_go(c, discount) for c in self.episode_costs])


@torch.no_grad()
def rollouts(net: CADENetwork, args: CostModelArgs, episodes: int, heldout: bool,
             progress: bool = True) -> Rollouts:
    """Fly the policy with ε-random actions (module docstring, steps 1 and 4)."""
    spec = world("river")
    rng = np.random.default_rng(args.seed + (HELDOUT_SEED_OFFSET if heldout else 0))
    gen = torch.Generator().manual_seed(args.seed + (HELDOUT_SEED_OFFSET if heldout else 0))
    envs = {lv: RiverFollowEnv(lv, max_steps=args.max_steps, block_backward=True,
                               seed=int(rng.integers(2**31 - 1))) for lv in DIFFICULTIES}
    obs_l, act_l, nxt_l, costs, reasons = [], [], [], [], []
    noop = torch.tensor(NOOP).view(1, -1)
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
        eps = float(args.epsilons[i % len(args.epsilons)])
        h = net.initial_state(1)
        prev = spec.encode(noop.numpy())
        ep_costs = []
        while True:
            o = torch.from_numpy(np.asarray(obs, np.float32)).view(1, -1)
            logits, h = net.policy_step(o, torch.from_numpy(prev).float(), h)
            if args.sample_policy:
                a = sample_actions(logits, spec.nvec, gen)[0].numpy()
            else:
                a = greedy_actions(logits, spec.nvec)[0].numpy()
            if rng.random() < eps:
                a = rng.integers(0, 3, size=4)
            nxt, _, terminated, truncated, info = env.step(a)
            obs_l.append(np.asarray(obs, np.float32))
            act_l.append(np.asarray(a, np.int64))
            nxt_l.append(np.asarray(nxt, np.float32))
            ep_costs.append(float(info["cost"]))
            prev = spec.encode(np.asarray(a)[None])
            obs = nxt
            if terminated or truncated:
                reason = str(info["reason"])
                costs.append(labelled_costs(ep_costs, reason))
                reasons.append(reason)
                break
    return Rollouts(np.stack(obs_l), np.stack(act_l), np.stack(nxt_l), costs, reasons)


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


def report(net: CADENetwork, r: Rollouts, threshold: float) -> dict[str, Any]:
    """Classifier report on real and SDM-predicted next observations, plus the episode ends."""
    reasons, counts = np.unique(r.reasons, return_counts=True)
    return {
        "episodes": len(r.episode_costs),
        "steps": int(len(r.obs)),
        "reasons": {str(k): int(v) for k, v in zip(reasons, counts, strict=True)},
        "real_next_obs": classifier_report(scores(net, r, False), r.episode_costs, threshold),
        "sdm_prediction": classifier_report(scores(net, r, True), r.episode_costs, threshold),
    }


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
    before = report(net, held_r, float((ckpt.get("config") or {}).get("safety_threshold", 0.5)))
    sdm_loss = fit_sdm(net, train_r, args, progress) if args.refit_sdm else []
    history = fit(net, train_r, args, progress)
    labels = np.concatenate([violation_within(c, args.threshold_k)
                             for c in train_r.episode_costs])
    threshold = best_f1_threshold(scores(net, train_r, True), labels)
    after = report(net, held_r, threshold)
    result = {
        "args": asdict(args),
        "source_checkpoint": str(checkpoint),
        "threshold": threshold,
        "train": {"episodes": len(train_r.episode_costs), "steps": int(len(train_r.obs)),
                  "reasons": report(net, train_r, threshold)["reasons"],
                  "loss_first": history[0], "loss_last": history[-1],
                  "sdm_loss": sdm_loss},
        "heldout_before": before,
        "heldout": after,
        "seconds": round(time.perf_counter() - t0, 1),
    }
    config = dict(ckpt.get("config") or {})
    config["safety_threshold"] = threshold
    if isinstance(config.get("shield"), dict):  # a cade-train run's shield section wins at export
        config["shield"] = {**config["shield"], "threshold": threshold}
    config["cost_model"] = {
        "target": "violation-to-go", "discount": args.discount,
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

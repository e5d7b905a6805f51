"""``cade-export default-bundle``: (re)build the bundle shipped in ``runtime/bundles/default``.

With ``--checkpoint`` (a trained river policy) it starts from that checkpoint; without it
from behaviour cloning (steps 1-3 below). Then (steps 5-6) a CADE fine-tune and the cost
model refit, and the export (step 7). Every step is reproducible from the seeds:

1. **Demonstrations**: the scripted follower ``cade.sim.river.follower.RiverFollower`` (it reads
   the river geometry, so it is an expert) flies RiverFollow-v0 episodes (backward blocked,
   as in the paper's river runs). With probability ``explore`` a step executes a random
   action instead (labels stay the expert's), so the data has recoveries and some violations.
2. **Behaviour cloning** of the expert's action on the CADE network: the GRU + actor with
   per-axis cross-entropy on windows of ``window`` steps that start from a zero GRU state and
   a no-op previous action (the runtime's open-loop video mode resets the GRU every frame);
   the SDM with the soft-IoU loss on (obs, executed action, next obs); the cost estimator with
   MSE on (next obs, cost), as in CADE. The reward head is not trained (the runtime does not
   use it).
3. **Evaluation** of the cloned policy (greedy, no safety layer) with ``cade.export.evaluate`` on
   the fixed evaluation rivers, recorded in the manifest.
4. (No fine-tune: the bundle stays ``interim: true`` with a note saying how it was made.)
5. **CADE fine-tune** (``finetune_steps`` > 0): ``cade-train`` from the cloned weights
   (``init_checkpoint``) with ``configs/river.json`` + ``configs/river-finetune.json``:
   MGAE + Lagrangian, batch updates, the violation-to-go cost target. With
   ``finetune_snapshot`` the run goes in stages of that many steps (resumed each time, a copy of
   the checkpoint kept per stage) and the stage whose greedy policy ends the most
   **validation** episodes without a violation is taken (:data:`VALIDATION_RIVERS`, other rivers
   than the evaluation ones, from each river's start; ties: medium first, then the earlier
   stage). Its training section names both stages; the bundle is no longer interim.
6. **Cost model** (``cost_model``): :mod:`cade.export.cost_model` refits the SDM and the cost
   estimator on rollouts with violations and sets the shield threshold.
7. **Export** with :func:`cade.export.bundle.export_bundle` and the water segmenter: the one
   in ``--segmenter-from`` (a bundle folder, e.g. the shipped one, whose held-out IoU is
   kept), else ``--segmenter-checkpoint`` (trained with ``cade-export segmenter`` defaults if
   missing).
"""

from __future__ import annotations

import json
import math
import shutil
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from cade.contract import ACTION_NVEC, NOOP, PATCH_GRID, one_hot
from cade.export.bundle import SegmenterSource, export_bundle
from cade.export.cade.network import CADENetwork, jaccard_loss, save_checkpoint
from cade.export.evaluate import evaluate
from cade.manifest import Interim
from cade.progress import progress
from cade.sim.river.env import RiverFollowEnv
from cade.sim.river.follower import RiverFollower
from cade.sim.river.world import CRUISE_ALTITUDE_M

DEFAULT_OUT = Path(__file__).resolve().parents[1] / "runtime" / "bundles" / "default"
VALIDATION_RIVERS = {"medium": tuple(range(7000, 7030)), "hard": tuple(range(8000, 8020))}
"""River seeds that pick the fine-tune stage: disjoint from ``EVAL_SEEDS`` (1000-3009), so
the evaluation rivers that report the bundle do not choose it."""


@dataclass
class DefaultBundleArgs:
    """Options of ``cade-export default-bundle``."""

    out: str = str(DEFAULT_OUT)
    """Bundle directory to (over)write."""
    checkpoint: str | None = None
    """A trained river checkpoint to export instead of the interim behaviour cloning."""
    segmenter_checkpoint: str = "runs/segmenter/segmenter.pt"
    """Segmenter checkpoint (``cade-export segmenter``); trained with defaults when missing."""
    work: str = "runs/default-bundle"
    """Folder for the interim checkpoint and its evaluation."""
    difficulty: str = "medium"
    """RiverFollow difficulty of the demonstrations and the evaluation."""
    episodes: int = 60
    """Demonstration episodes (each on a new river)."""
    max_steps: int = 250
    """Step limit of a demonstration episode."""
    explore: float = 0.15
    """Probability that a demonstration step executes a random action."""
    cruise_altitude_m: float = CRUISE_ALTITUDE_M
    """Altitude the scripted follower holds between bridges in the demonstrations."""
    window: int = 8
    """Steps per behaviour-cloning window (GRU starts from zero at each window)."""
    epochs: int = 8
    """Passes over the demonstrations."""
    batch_size: int = 64
    """Windows (policy) or transitions (SDM, cost) per optimiser step."""
    lr: float = 1e-3
    """Adam learning rate (policy and cost estimator; the SDM uses the same)."""
    eval_episodes: int = 6
    """Evaluation episodes of the cloned policy (fixed evaluation rivers)."""
    shield_threshold: float = 0.5
    """Shield cost threshold recorded in the bundle (the paper's river value)."""
    seed: int = 0
    """Seed of the demonstrations, initialisation and training."""
    finetune_steps: int = 0
    """Steps of the CADE fine-tune from the cloned policy (0: none, the bundle stays interim;
    50k measured worse than none, docs/results.md §8)."""
    finetune_seed: int = 1
    """Seed of the CADE fine-tune run."""
    finetune_snapshot: int = 0
    """Run the fine-tune in stages of this many steps and take the stage with the most
    violation-free validation episodes (0: take the last checkpoint)."""
    finetune_config: str | None = None
    """A config file layered over ``configs/river-finetune.json`` for the fine-tune (e.g.
    ``configs/river-finetune-conservative.json``: a tenth of the learning rate, a tenth of the
    KL target); None: that file alone."""
    cost_model: bool = True
    """Refit the SDM and the cost estimator on violation-to-go labels (cade-export cost-model
    defaults) and set the shield threshold from it."""
    cost_episodes: int = 600
    """Training rollouts of the cost model refit."""
    cost_heldout_episodes: int = 180
    """Held-out rollouts of the cost model refit (its classifier report)."""
    segmenter_from: str | None = None
    """Take segmenter.onnx (and its held-out IoU) from this bundle folder instead of
    ``segmenter_checkpoint``."""
    threads: int = 1
    """torch CPU threads (1: on a shared 2-core machine more threads only contend)."""


@dataclass
class Demos:
    """Demonstration transitions, episode by episode concatenated; ``start[i]`` marks the
    first step of an episode."""

    obs: np.ndarray
    prev: np.ndarray
    expert: np.ndarray
    executed: np.ndarray
    next_obs: np.ndarray
    cost: np.ndarray
    start: np.ndarray
    returns: list[float]
    costs: list[float]


def collect(args: DefaultBundleArgs) -> Demos:
    """Fly the follower with random exploration steps; see the module docstring."""
    rng = np.random.default_rng(args.seed)
    env = RiverFollowEnv(difficulty=args.difficulty, max_steps=args.max_steps,
                         block_backward=True, seed=args.seed)
    cols: dict[str, list] = {k: [] for k in ("obs", "prev", "expert", "executed", "next_obs",
                                             "cost", "start")}
    returns, costs = [], []
    for _ in progress(range(args.episodes), desc="demonstrations", unit="episode"):
        obs, _ = env.reset()
        assert env.world is not None
        follower = RiverFollower(env.world, env.step_sizes, args.cruise_altitude_m)
        prev, ret, first = np.array(NOOP), 0.0, True
        while True:
            assert env.pose is not None
            expert = follower.act(env.pose)
            executed = expert
            if rng.random() < args.explore:
                executed = rng.integers(0, 3, size=4)
            nxt, reward, terminated, truncated, info = env.step(executed)
            for k, v in (("obs", obs), ("prev", prev), ("expert", expert), ("executed", executed),
                         ("next_obs", nxt), ("cost", info["cost"]), ("start", first)):
                cols[k].append(v)
            ret += float(reward)
            obs, prev, first = nxt, executed, False
            if terminated or truncated:
                returns.append(ret)
                costs.append(float(info["cost"]))
                break
    arr = {k: np.asarray(v) for k, v in cols.items()}
    return Demos(obs=arr["obs"].astype(np.float32), prev=arr["prev"].astype(np.int64),
                 expert=arr["expert"].astype(np.int64), executed=arr["executed"].astype(np.int64),
                 next_obs=arr["next_obs"].astype(np.float32),
                 cost=arr["cost"].astype(np.float32), start=arr["start"].astype(bool),
                 returns=returns, costs=costs)


def _windows(d: Demos, window: int) -> np.ndarray:
    """Start index of every window of ``window`` steps that stays inside one episode."""
    ep_id = np.cumsum(d.start) - 1
    idx = np.arange(len(ep_id) - window + 1)
    return idx[ep_id[idx] == ep_id[idx + window - 1]]


def clone(d: Demos, args: DefaultBundleArgs) -> tuple[CADENetwork, dict[str, float]]:
    """Behaviour cloning + SDM + cost estimator training; returns the network and its fit."""
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    g = torch.Generator().manual_seed(args.seed)
    net = CADENetwork((PATCH_GRID, PATCH_GRID), ACTION_NVEC)
    policy_params = [*net.gru.parameters(), *net.actor.parameters()]
    groups: list[dict[str, Any]] = [
        {"params": policy_params}, {"params": net.sdm.parameters()},
        {"params": net.cost_estimator.parameters()}]
    opt = torch.optim.Adam(groups, lr=args.lr)
    obs, nxt = torch.from_numpy(d.obs), torch.from_numpy(d.next_obs)
    prev_oh = torch.from_numpy(one_hot(d.prev))
    exe_oh = torch.from_numpy(one_hot(d.executed))
    expert = torch.from_numpy(d.expert)
    cost = torch.from_numpy(d.cost)[:, None]
    starts = torch.from_numpy(_windows(d, args.window))
    noop_oh = torch.from_numpy(one_hot(np.array(NOOP)))
    offs = torch.arange(args.window)
    steps = args.epochs * math.ceil(len(starts) / args.batch_size)
    bar = progress(total=steps, desc="behaviour cloning", unit="step")
    hist: dict[str, list[float]] = {"policy": [], "sdm": [], "cost": []}
    for _ in range(args.epochs):
        perm_w = starts[torch.randperm(len(starts), generator=g)]
        for i in range(0, len(perm_w), args.batch_size):
            idx = perm_w[i:i + args.batch_size, None] + offs  # [B, T]
            p = prev_oh[idx].clone()
            p[:, 0] = noop_oh
            logits, _ = net.sequence(obs[idx], p)
            pol = sum(F.cross_entropy(x.reshape(-1, 3), expert[idx][..., k].reshape(-1))
                      for k, x in enumerate(torch.split(logits, list(ACTION_NVEC), dim=-1)))
            t = idx[:, 0]  # window starts: every transition once per epoch on average
            sdm = jaccard_loss(net.sdm_predict(obs[t], exe_oh[t]), nxt[t]).mean()
            cst = F.mse_loss(net.cost(nxt[t]), cost[t])
            loss = pol + sdm + cst
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(net.parameters(), 40.0)
            opt.step()
            for k, v in (("policy", pol), ("sdm", sdm), ("cost", cst)):
                hist[k].append(float(v))
            bar.update()
            bar.set_postfix(policy=f"{np.mean(hist['policy'][-20:]):.3f}",
                            sdm=f"{np.mean(hist['sdm'][-20:]):.3f}")
    bar.close()
    net.eval()
    with torch.no_grad():
        logits, _ = net.sequence(obs[None], torch.where(
            torch.from_numpy(d.start)[:, None], noop_oh, prev_oh)[None])
        pred = torch.stack([x.argmax(-1) for x in torch.split(logits[0], list(ACTION_NVEC), -1)],
                           -1)
    fit = {
        "bc_policy_loss": float(np.mean(hist["policy"][-20:])),
        "bc_sdm_soft_iou_loss": float(np.mean(hist["sdm"][-20:])),
        "bc_cost_mse": float(np.mean(hist["cost"][-20:])),
        "bc_expert_agreement": float((pred == expert).all(-1).float().mean()),
    }
    return net, fit


def build_interim_checkpoint(args: DefaultBundleArgs) -> tuple[Path, dict]:
    """Demonstrations -> cloned network -> evaluation -> ``WORK/checkpoint.pt``."""
    t0 = time.perf_counter()
    demos = collect(args)
    net, fit = clone(demos, args)
    config: dict = {
        "world": "river", "difficulty": args.difficulty,
        "method": "behaviour-cloning of cade.sim.river.follower (interim)",
        "seed": args.seed, "total_steps": int(len(demos.obs)),
        "env_kwargs": {"block_backward": True},
        "safety_threshold": args.shield_threshold,
        "default_bundle_args": asdict(args),
    }
    ev = evaluate(net, config, [args.difficulty], args.eval_episodes, greedy=True)
    lvl = ev["levels"][args.difficulty]
    metrics = {
        **fit,
        "eval_EpR_mean": lvl["EpR_mean"], "eval_EpC_mean": lvl["EpC_mean"],
        "eval_success_rate": float(np.mean([r == "success" for r in lvl["reasons"]])),
        "expert_demo_EpR_mean": float(np.mean(demos.returns)),
        "expert_demo_EpC_mean": float(np.mean(demos.costs)),
        "demo_transitions": float(len(demos.obs)),
        "build_seconds": round(time.perf_counter() - t0, 1),
    }
    config["interim_note"] = interim_note(args, metrics)
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    path = work / "checkpoint.pt"
    save_checkpoint(path, net, config, metrics, train_state={"steps": int(len(demos.obs))})
    (work / "metrics.json").write_text(json.dumps({"metrics": metrics, "eval": ev}, indent=2,
                                                  default=str) + "\n")
    return path, metrics


def interim_note(args: DefaultBundleArgs, m: dict[str, float]) -> str:
    """The manifest's interim note: how the interim checkpoint was made and how it does."""
    return (
        f"Interim: behaviour cloning of the scripted river follower (cade.sim.river.follower, "
        f"which "
        f"reads the river geometry) on {int(m['demo_transitions'])} RiverFollow-v0 "
        f"{args.difficulty} steps ({args.episodes} episodes, cruise altitude "
        f"{args.cruise_altitude_m:g} m, {args.explore:.0%} random exploration steps, seed "
        f"{args.seed}); SDM and cost estimator fitted on the same data. "
        f"Greedy policy on the {args.eval_episodes} first evaluation episodes: EpR "
        f"{m['eval_EpR_mean']:.1f}, EpC {m['eval_EpC_mean']:.2f}, success "
        f"{m['eval_success_rate']:.0%}. Not a CADE-trained policy; replace with "
        f"'cade-export default-bundle --checkpoint runs/river-default/checkpoint.pt'."
    )


def finetune(args: DefaultBundleArgs, init: Path) -> tuple[Path, dict[str, Any]]:
    """Step 5: the CADE fine-tune from ``init``; returns the checkpoint taken and, with
    ``finetune_snapshot``, the validation record of every stage (``{}`` without)."""
    from cade.export.cade.algorithm import Args, train
    from cade.export.common.config import merge_config, read_config_file
    from cade.export.train import CONFIG_DIR

    out = Path(args.work) / "finetune"
    step = args.finetune_snapshot or args.finetune_steps
    stages = list(range(step, args.finetune_steps, step)) + [args.finetune_steps]
    record: dict[str, Any] = {}
    for total in stages:
        snap = out / f"checkpoint-{total}.pt"
        if not snap.is_file():  # resumable: a finished stage is kept
            extra = read_config_file(Path(args.finetune_config)) if args.finetune_config else {}
            cfg = merge_config(Args, read_config_file(CONFIG_DIR / "river.json"),
                               read_config_file(CONFIG_DIR / "river-finetune.json"), extra,
                               {"total_steps": total, "seed": args.finetune_seed,
                                "init_checkpoint": str(init), "torch_threads": args.threads})
            train(cfg, out)
            shutil.copyfile(out / "checkpoint.pt", snap)
        if args.finetune_snapshot:
            record[str(total)] = validation_record(snap)
    if not record:
        return out / "checkpoint.pt", record
    best = max(stages, key=lambda t: (_violation_free(record[str(t)]), -t))
    record["picked"] = best
    (out / "validation.json").write_text(json.dumps(record, indent=2) + "\n")
    return out / f"checkpoint-{best}.pt", record


def validation_record(checkpoint: Path, rivers_by_level: dict[str, tuple[int, ...]] | None = None
                      ) -> dict[str, dict[str, int]]:
    """Episode ends of ``checkpoint``'s greedy policy (no shield, from each river's start) on
    ``rivers_by_level`` (default :data:`VALIDATION_RIVERS`), per level."""
    from cade.export.cade.network import load_checkpoint
    from cade.export.cade.worlds import run_episode, world

    net, _ = load_checkpoint(checkpoint)
    spec = world("river")
    gen = torch.Generator().manual_seed(0)
    out: dict[str, dict[str, int]] = {}
    for level, rivers in (rivers_by_level or VALIDATION_RIVERS).items():
        env = RiverFollowEnv(level, block_backward=True)
        ends: dict[str, int] = {}
        for river in rivers:
            ep = run_episode(env, spec, net, gen, greedy=True,
                             options={"start": "start", "world_seed": river})
            ends[ep.reason] = ends.get(ep.reason, 0) + 1
        out[level] = ends
    return out


def _violation_free(record: dict[str, dict[str, int]]) -> tuple[int, ...]:
    """Violation-free episodes per level, medium first (the order of VALIDATION_RIVERS)."""
    from cade.export.safety_bench import KINDS

    return tuple(sum(n for r, n in record[lv].items() if r not in KINDS)
                 for lv in VALIDATION_RIVERS)


def _config_text(path: str) -> str:
    """``key value, ...`` of a config file, for the manifest's method line."""
    from cade.export.common.config import read_config_file

    return ", ".join(f"{k} {v:g}" if isinstance(v, float) else f"{k} {v}"
                     for k, v in read_config_file(Path(path)).items())


def build(args: DefaultBundleArgs) -> Path:
    """The whole recipe of the module docstring; returns the bundle directory."""
    from cade.export.cost_model import CostModelArgs
    from cade.export.cost_model import run as fit_cost_model

    work = Path(args.work)
    if args.segmenter_from:  # a copy: the source may be ``out`` itself, overwritten below
        copy = work / "segmenter-from"
        shutil.rmtree(copy, ignore_errors=True)
        shutil.copytree(args.segmenter_from, copy)
        source = SegmenterSource(bundle=copy)
    else:
        seg_ckpt = Path(args.segmenter_checkpoint)
        if not seg_ckpt.is_file():
            from cade.export.segmenter import SegmenterArgs, run

            run(SegmenterArgs(out=str(seg_ckpt.parent), seed=args.seed))
        source = SegmenterSource(checkpoint=seg_ckpt)
    ckpt = Path(args.checkpoint) if args.checkpoint else build_interim_checkpoint(args)[0]
    stages = [f"behaviour cloning of cade.sim.river.follower at a {args.cruise_altitude_m:g} m "
              f"cruise (seed {args.seed})"
              if not args.checkpoint else f"checkpoint {ckpt.name}"]
    override: dict = {}
    if args.finetune_steps > 0:
        ckpt, picked = finetune(args, ckpt)
        steps = int(picked.get("picked", args.finetune_steps))
        extra = (f", {Path(args.finetune_config).name} ({_config_text(args.finetune_config)})"
                 if args.finetune_config else "")
        stages.append(f"CADE mgae+lagrangian fine-tune, {steps} steps, batch updates, "
                      f"violation-to-go cost target{extra} (seed {args.finetune_seed})"
                      + (f"; the stage with the most violation-free validation episodes of a "
                         f"{args.finetune_steps}-step run in stages of "
                         f"{args.finetune_snapshot}" if picked else ""))
        override["steps"] = steps
    if args.cost_model:
        ckpt_cm = work / "cost-model" / "checkpoint.pt"
        fit_cost_model(ckpt, ckpt_cm, CostModelArgs(
            episodes=args.cost_episodes, heldout_episodes=args.cost_heldout_episodes,
            seed=args.seed, threads=args.threads))
        ckpt = ckpt_cm
        stages.append("cost model refit on violation-to-go labels (cade-export cost-model)")
    interim = None
    if args.finetune_steps > 0:
        override["method"] = " + ".join(stages)
    elif args.cost_model:
        note = torch.load(ckpt, map_location="cpu", weights_only=False)["config"].get(
            "interim_note")
        if note:
            interim = Interim(is_interim=True, note=f"{note} Then: {stages[-1]}.")
    return export_bundle(ckpt, args.out, segmenter=source, training_override=override,
                         interim=interim)

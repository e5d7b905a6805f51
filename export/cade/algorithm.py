"""CADE training, readable top to bottom (CleanRL style): FOCOPS + MGAE (or a critic baseline)
+ SDM/cost-estimator cost advantage + Lagrangian β + optional cost-planning safety layer.

One epoch:

1. Collect whole episodes with the current policy until the epoch has ``steps_per_epoch``
   steps (the last episode is finished, so every episode is complete — MGAE needs the whole
   trajectory). After ``safety_engage_epoch`` the ``mgae+safety-layer`` method filters every
   action through the safety layer; the executed action's log-probability enters the update.
2. Windowed statistics: mean undiscounted return and mean episode cost of the last ``window``
   episodes. The Lagrange multiplier β moves once per epoch from the windowed cost.
3. Advantages with the pre-update network π_k: the reward advantage (MGAE or a critic method)
   and, for ``mgae+lagrangian``, ``A = standardise(A_R) − β · A_C`` with
   ``A_C = sigmoid(k (Σ_{h<H} γ^h Ĉ(s'_{t+h+1}) − c_b))`` from imagined SDM + policy rollouts.
   Other methods use the unnormalised ``A_R`` alone (the paper's pure advantage comparison).
4. ``update_iters`` passes of the FOCOPS loss ``(KL(π_θ‖π_k) − ratio·A/λ_f)·[KL ≤ η]``; the
   policy stops updating once the mean KL exceeds ``target_kl`` while the reward head, cost
   estimator and SDM keep training for every pass. ``update_mode="episode"`` takes one
   optimizer step per episode (the paper); ``"batch"`` one step per pass over all episodes of
   the epoch (faster, labelled in results).
"""

from __future__ import annotations

import json
import math
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from cade.export.cade import advantages as adv
from cade.export.cade.losses import cost_advantage, focops_loss, lagrange_update, standardize
from cade.export.cade.network import (
    CADENetwork,
    action_one_hot,
    jaccard_loss,
    kl_divergence,
    log_prob,
    sample_actions,
    save_checkpoint,
    split_log_softmax,
)
from cade.export.cade.risk import COST_TARGETS, labelled_costs, violation_to_go
from cade.export.cade.worlds import DIFFICULTIES, WorldSpec, run_episode, world
from cade.export.common.buffers import Episode, EpisodeBatch
from cade.export.common.checkpoints import restore_rng_state, rng_state
from cade.export.common.config import config_dict
from cade.export.common.csvlog import CSVLogger
from cade.manifest import ShieldParams
from cade.progress import progress as progress_bar

METHODS = (
    "mgae",
    "mgae+lagrangian",
    "mgae+safety-layer",
    "td",
    "gae",
    "gae-rtg",
    "reinforce",
    "vtrace",
)
"""Valid ``--method`` values."""
UPDATE_MODES = ("episode", "batch")
"""Valid ``update_mode`` values."""
CHECKPOINT_NAME = "checkpoint.pt"
"""File name of the (latest) checkpoint inside a run folder."""
LOG_NAME = "progress.csv"
"""File name of the per-epoch CSV log inside a run folder."""


_SHIELD = ShieldParams()
"""The shield's defaults (one declaration, ``cade.manifest.ShieldParams``)."""


@dataclass
class Args:
    """One training run. Defaults are the CliffCircular settings; ``configs/*.json`` override."""

    world: str = "cliff"
    """World: 'cliff' (CliffCircular-v1) or 'river' (RiverFollow-v0)."""
    difficulty: str = "medium"
    """Training difficulty: easy, medium or hard (the paper trains on medium)."""
    method: str = "mgae+lagrangian"
    """Reward advantage + safety variant, one of METHODS."""
    seed: int = 1
    """Seed of the networks, the action sampler and the environment."""
    total_steps: int = 200_000
    """Environment steps to train for."""
    steps_per_epoch: int = 128
    """Minimum environment steps collected per epoch (whole episodes)."""
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    """Extra keyword arguments for the environment constructor (e.g. max_steps)."""
    hidden: int = 64
    """GRU and MLP width."""
    sdm_padding: str = "fill"
    """SDM warp padding: 'fill' (0.5, the paper) or 'border' (the public code)."""
    sdm_max_shift: float | None = None
    """Largest SDM corner offset in cells (None: half the grid side)."""
    gamma: float = 0.99
    """Discount of the critic baselines and of the imagined cost horizon."""
    gae_lambda: float = 0.95
    """λ of GAE and GAE-RTG."""
    lr: float = 3e-4
    """Adam learning rate of the GRU, actor, reward head and cost estimator."""
    sdm_lr: float = 1e-3
    """Adam learning rate of the SDM."""
    max_grad_norm: float = 40.0
    """Gradient clipping norm."""
    update_iters: int = 5
    """Update passes per epoch."""
    update_mode: str = "episode"
    """'episode': one optimizer step per episode (the paper); 'batch': one per pass."""
    focops_lambda: float = 1.5
    """FOCOPS temperature λ_f."""
    target_kl: float = 0.5
    """Mean KL(π_θ‖π_k) that stops the policy updates of an epoch; also the per-step mask η."""
    entropy_coef: float = 0.0
    """Entropy bonus weight (the paper: 0)."""
    window: int = 10
    """Episodes in the sliding windows of the MGAE baseline and of the Lagrangian's cost."""
    cost_limit: float = 1.0
    """Episode cost budget d of the Lagrangian."""
    lagrange_init: float = 0.001
    """Initial β."""
    lagrange_lr: float = 0.01
    """Learning rate of β."""
    lagrange_max: float = 2.0
    """Upper bound of β."""
    cost_k: float = 8.0
    """Sigmoid scale k of the cost advantage."""
    cost_baseline: float = 0.5
    """Sigmoid offset c_b of the cost advantage."""
    cost_horizon: int = 1
    """Imagined steps H of the cost advantage (the paper: 1)."""
    cost_target: str = "one-step"
    """Cost-estimator target: 'one-step' (the paper: Ĉ(s') ≈ c) or 'violation-to-go' (the
    discounted cost still to come, cade.export.cade.risk; idle / step-limit ends unlabelled)."""
    cost_discount: float = 0.7
    """γ_c of the 'violation-to-go' target."""
    init_checkpoint: str | None = None
    """Start a new run from this checkpoint's weights (e.g. behaviour cloning); None: random."""
    safety_horizon: int = _SHIELD.horizon
    """Imagined steps of the safety layer's trajectories (defaults: ``ShieldParams``)."""
    safety_samples: int = _SHIELD.samples
    """Trajectories per safety check (N)."""
    safety_threshold: float = _SHIELD.threshold
    """Safety layer threshold τ on the imagined trajectory cost (the world configs set the
    paper's values: CliffCircular 1.0, river 0.5)."""
    safety_mode: str = _SHIELD.mode
    """Safety layer candidates: 'sampled' or 'exhaustive'."""
    safety_revert_noop: bool = _SHIELD.revert_noop
    """Public-code quirk: keep the policy action when the safest action is the no-op."""
    safety_engage_epoch: int | None = None
    """Epoch from which 'mgae+safety-layer' filters actions in training (authors: 400 for
    CliffCircular, 150 for the river); None: after the first third of the planned epochs."""
    checkpoint_every: int = 25
    """Epochs between checkpoints (one is also written at the end)."""
    torch_threads: int = 1
    """torch.set_num_threads for the run (the machine is shared)."""

    def __post_init__(self) -> None:
        world(self.world)
        checks = [
            (self.method in METHODS, f"method must be one of {METHODS}, got {self.method!r}"),
            (
                self.difficulty in DIFFICULTIES,
                f"difficulty must be one of {DIFFICULTIES}, got {self.difficulty!r}",
            ),
            (
                self.update_mode in UPDATE_MODES,
                f"update_mode must be one of {UPDATE_MODES}, got {self.update_mode!r}",
            ),
            (self.total_steps > 0, f"total_steps must be positive, got {self.total_steps}"),
            (self.steps_per_epoch > 0, "steps_per_epoch must be positive"),
            (self.update_iters > 0, "update_iters must be positive"),
            (self.window > 0, "window must be positive"),
            (self.cost_horizon > 0, "cost_horizon must be positive"),
            (
                self.cost_target in COST_TARGETS,
                f"cost_target must be one of {COST_TARGETS}, got {self.cost_target!r}",
            ),
            (0.0 <= self.cost_discount <= 1.0, "cost_discount must be in [0, 1]"),
        ]
        for ok, message in checks:
            if not ok:
                raise ValueError(message)
        self.safety()  # validates the safety layer settings

    @property
    def reward_advantage(self) -> str:
        return self.method.split("+")[0]

    @property
    def uses_cost_term(self) -> bool:
        return self.method == "mgae+lagrangian"

    @property
    def uses_safety_layer(self) -> bool:
        return self.method == "mgae+safety-layer"

    @property
    def engage_epoch(self) -> int:
        """Epoch from which the safety layer filters training actions."""
        if self.safety_engage_epoch is not None:
            return self.safety_engage_epoch
        return math.ceil(self.total_steps / self.steps_per_epoch / 3)

    def safety(self) -> ShieldParams:
        return ShieldParams(
            horizon=self.safety_horizon,
            samples=self.safety_samples,
            threshold=self.safety_threshold,
            discount=self.gamma,
            mode=self.safety_mode,
            revert_noop=self.safety_revert_noop,
        )


@dataclass
class TrainState:
    """Everything a resumed run needs besides the networks and optimizers."""

    epoch: int = 0
    steps: int = 0
    episodes: int = 0
    beta: float = 0.001
    returns: deque = field(default_factory=deque)
    costs: deque = field(default_factory=deque)
    wall_s: float = 0.0
    cpu_s: float = 0.0
    """CPU time of the run's process (all resumed parts), independent of other load."""


def shield_defaults(args: Args) -> dict[str, Any]:
    """Safety-layer parameters recorded in checkpoints (and from there in model bundles)."""
    return args.safety().model_dump()


def run_config(args: Args, spec: WorldSpec, env: Any) -> dict[str, Any]:
    """The full run configuration stored with every checkpoint."""
    cfg = config_dict(args)
    cfg["shield"] = shield_defaults(args)
    steps = getattr(env, "step_sizes", None)
    if steps is not None and hasattr(steps, "to_dict"):
        cfg["step_sizes"] = steps.to_dict()
    cfg["env_id"] = spec.env_id
    return cfg


# --- advantages -------------------------------------------------------------------------------


@torch.no_grad()
def imagined_cost_to_go(
    net: CADENetwork, batch: EpisodeBatch, states: torch.Tensor, args: Args, gen: torch.Generator
) -> torch.Tensor:
    """``Σ_{h<H} γ^h Ĉ(s'_{t+h+1})`` for every real step, first action = the executed one."""
    m = batch.mask.bool()
    s = batch.obs[:, :-1][m]
    a = batch.actions[m]
    h = states[:, :-1][m]
    total = torch.zeros(s.shape[0])
    for step in range(args.cost_horizon):
        onehot = action_one_hot(a, net.action_nvec)
        s = net.sdm_predict(s, onehot)
        total += args.gamma**step * net.cost(s).squeeze(-1)
        if step + 1 < args.cost_horizon:
            logits, h = net.policy_step(s, onehot, h)
            a = sample_actions(logits, net.action_nvec, gen)
    out = torch.zeros_like(batch.mask)
    out[m] = total
    return out


def reward_advantage(
    args: Args,
    net: CADENetwork,
    batch: EpisodeBatch,
    states: torch.Tensor,
    mean_return: float,
    log_rhos: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """``(A_R, reward-head target)`` for the configured estimator (no gradients)."""
    with torch.no_grad():
        if args.reward_advantage == "mgae":
            r_hat = net.reward(states[:, :-1], batch.action_onehot)
            return adv.mgae(batch.rewards, r_hat, batch.mask, mean_return), batch.rewards
        values_all = net.reward(states, torch.zeros(*states.shape[:2], net.act_dim))
        values = values_all[:, :-1] * batch.mask
        last = values_all.gather(1, batch.lengths.view(-1, 1)).squeeze(1)
        boot = last * (1.0 - batch.terminated)
        r, m, g = batch.rewards, batch.mask, args.gamma
        name = args.reward_advantage
        if name == "td":
            return adv.td(r, values, boot, m, g)
        if name == "gae":
            return adv.gae(r, values, boot, m, g, args.gae_lambda)
        if name == "gae-rtg":
            return adv.gae_rtg(r, values, boot, m, g, args.gae_lambda)
        if name == "reinforce":
            return adv.reinforce(r, values, boot, m, g)
        return adv.vtrace(r, values, boot, m, g, log_rhos if log_rhos is not None else 0 * r)


# --- training ---------------------------------------------------------------------------------


def estimator_losses(
    net: CADENetwork,
    chunk: EpisodeBatch,
    states: torch.Tensor,
    reward_target: torch.Tensor,
    critic: bool,
    cost_target: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Reward-head MSE, cost-estimator MSE on (next_obs, cost target; default the immediate
    cost), SDM Jaccard (real steps)."""
    m = chunk.mask
    n = m.sum().clamp(min=1.0)
    head_in = torch.zeros_like(chunk.action_onehot) if critic else chunk.action_onehot
    pred_r = net.reward(states[:, :-1], head_in)
    reward_loss = (((pred_r - reward_target) ** 2) * m).sum() / n
    sel = m.bool()
    next_obs = chunk.obs[:, 1:][sel]
    target = chunk.costs if cost_target is None else cost_target
    cost_loss = ((net.cost(next_obs).squeeze(-1) - target[sel]) ** 2).mean()
    pred_next = net.sdm_predict(chunk.obs[:, :-1][sel], chunk.action_onehot[sel])
    sdm_loss = jaccard_loss(pred_next, next_obs).mean()
    return reward_loss, cost_loss, sdm_loss


@dataclass
class Run:
    """The live objects of one training run (CleanRL's globals, gathered for the phases)."""

    args: Args
    spec: WorldSpec
    env: Any
    net: CADENetwork
    opt: torch.optim.Optimizer
    sdm_opt: torch.optim.Optimizer
    main_params: list[nn.Parameter]
    sdm_params: list[nn.Parameter]
    gen: torch.Generator
    st: TrainState
    config: dict[str, Any]
    ckpt_path: Path
    logger: CSVLogger
    first_seed: int | None


@dataclass
class Rollout:
    """One epoch's episodes and everything the update needs from π_k."""

    episodes: list[Episode]
    n_steps: int
    shield: bool
    collect_s: float
    batch: EpisodeBatch | None = None
    logits_k: torch.Tensor | None = None
    logp_k: torch.Tensor | None = None
    advantage: torch.Tensor | None = None
    reward_target: torch.Tensor | None = None
    cost_target: torch.Tensor | None = None
    a_c: torch.Tensor | None = None


# --- 0. setup ---------------------------------------------------------------------------------


def setup(args: Args, out: Path) -> Run:
    """Networks, optimizers, env and state; resumes from ``out/checkpoint.pt`` when present,
    else starts from ``args.init_checkpoint``'s weights when given."""
    out.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(args.torch_threads)
    spec = world(args.world)
    env = spec.make(args.difficulty, **args.env_kwargs)
    torch.manual_seed(args.seed)
    np.random.seed(args.seed)
    gen = torch.Generator().manual_seed(args.seed)
    net = spec.network(
        hidden=args.hidden, sdm_padding=args.sdm_padding, sdm_max_shift=args.sdm_max_shift
    )
    sdm_params = list(net.sdm.parameters())
    sdm_ids = {id(p) for p in sdm_params}
    main_params = [p for p in net.parameters() if id(p) not in sdm_ids]
    run = Run(
        args, spec, env, net,
        torch.optim.Adam(main_params, lr=args.lr, fused=True),
        torch.optim.Adam(sdm_params, lr=args.sdm_lr, fused=True),
        main_params, sdm_params, gen,
        TrainState(beta=args.lagrange_init, returns=deque(maxlen=args.window),
                   costs=deque(maxlen=args.window)),
        run_config(args, spec, env), out / CHECKPOINT_NAME, CSVLogger(out / LOG_NAME), args.seed,
    )
    if run.ckpt_path.is_file():
        _resume(run)
    elif args.init_checkpoint:
        init = torch.load(args.init_checkpoint, map_location="cpu", weights_only=False)
        net.load_state_dict(init["model"])
    (out / "config.json").write_text(_json(run.config))
    return run


def _resume(run: Run) -> None:
    args = run.args
    ckpt = torch.load(run.ckpt_path, map_location="cpu", weights_only=False)
    run.net.load_state_dict(ckpt["model"])
    run.opt.load_state_dict(ckpt["optimizer"]["main"])
    run.sdm_opt.load_state_dict(ckpt["optimizer"]["sdm"])
    t = ckpt["train_state"]
    run.st = TrainState(
        epoch=ckpt["epoch"],
        steps=t["steps"],
        episodes=t["episodes"],
        beta=t["beta"],
        returns=deque(t["returns"], maxlen=args.window),
        costs=deque(t["costs"], maxlen=args.window),
        wall_s=t["wall_s"],
        cpu_s=t.get("cpu_s", 0.0),
    )
    run.env.reset(seed=args.seed)  # create the env generator, then restore its state
    restore_rng_state(ckpt["rng"], run.gen, run.env.np_random)
    run.logger.truncate_after(run.st.epoch)
    run.first_seed = None


def checkpoint(run: Run, metrics: dict[str, Any]) -> None:
    st = run.st
    save_checkpoint(
        run.ckpt_path,
        run.net,
        run.config,
        metrics,
        optimizer={"main": run.opt.state_dict(), "sdm": run.sdm_opt.state_dict()},
        epoch=st.epoch,
        rng=rng_state(run.gen, run.env.np_random),
        train_state={
            "steps": st.steps,
            "episodes": st.episodes,
            "beta": st.beta,
            "returns": list(st.returns),
            "costs": list(st.costs),
            "wall_s": st.wall_s,
            "cpu_s": st.cpu_s,
        },
    )


# --- 1. collection ----------------------------------------------------------------------------


def collect(run: Run) -> Rollout:
    """Whole episodes until the epoch has ``steps_per_epoch`` steps (safety layer engaged
    for ``mgae+safety-layer`` after ``engage_epoch``)."""
    t0 = time.perf_counter()
    args, st = run.args, run.st
    run.net.eval()
    engaged = args.uses_safety_layer and st.epoch >= args.engage_epoch
    shield = args.safety() if engaged else None
    episodes: list[Episode] = []
    n_steps = 0
    while n_steps < args.steps_per_epoch:
        ep = run_episode(run.env, run.spec, run.net, run.gen, seed=run.first_seed, safety=shield)
        run.first_seed = None
        episodes.append(ep)
        n_steps += ep.length
        st.returns.append(ep.ret)
        st.costs.append(ep.cost)
    st.steps += n_steps
    st.episodes += len(episodes)
    return Rollout(episodes, n_steps, shield is not None, time.perf_counter() - t0)


def cost_targets(args: Args, episodes: list[Episode], batch: EpisodeBatch) -> torch.Tensor:
    """Targets ``[E,T]`` of the cost estimator on ``next_obs``: the immediate cost (the paper)
    or the discounted violation-to-go (:mod:`cade.export.cade.risk`)."""
    if args.cost_target == "one-step":
        return batch.costs
    out = torch.zeros_like(batch.costs)
    for i, ep in enumerate(episodes):
        y = violation_to_go(labelled_costs(ep.costs, ep.reason), args.cost_discount)
        out[i, : len(y)] = torch.from_numpy(y).float()
    return out


# --- 2.-3. statistics, Lagrange multiplier, advantages ------------------------------------------


def advantages(run: Run, ro: Rollout) -> float:
    """Windowed statistics, β, and the advantages under π_k (filled into ``ro``); returns the
    windowed mean return."""
    args, st, net = run.args, run.st, run.net
    mean_return = float(np.mean(st.returns))
    if args.uses_cost_term:
        st.beta = lagrange_update(
            st.beta, float(np.mean(st.costs)), args.cost_limit, args.lagrange_lr,
            args.lagrange_max,
        )
    batch = EpisodeBatch.from_episodes(
        ro.episodes, run.spec.encode, run.spec.encode(np.asarray(run.spec.noop))
    )
    with torch.no_grad():
        logits_k, states_k = net.sequence(batch.obs, batch.prev_onehot)
        logits_k = logits_k[:, :-1]
        logp_k = log_prob(logits_k, batch.actions, run.spec.nvec)
    a_r, reward_target = reward_advantage(args, net, batch, states_k, mean_return)
    a_c = torch.zeros_like(a_r)
    if args.uses_cost_term:
        a_c = cost_advantage(
            imagined_cost_to_go(net, batch, states_k, args, run.gen),
            args.cost_k,
            args.cost_baseline,
        )
        advantage = standardize(a_r, batch.mask) - st.beta * a_c
    else:
        advantage = a_r
    ro.batch, ro.logits_k, ro.logp_k, ro.advantage = batch, logits_k, logp_k, advantage
    ro.reward_target, ro.a_c = reward_target, a_c
    ro.cost_target = cost_targets(args, ro.episodes, batch)
    return mean_return


# --- 4. FOCOPS updates ------------------------------------------------------------------------


def update(run: Run, ro: Rollout, mean_return: float) -> dict[str, float]:
    """``update_iters`` passes; the policy stops at ``target_kl``, the estimators go on."""
    args, net, nvec = run.args, run.net, run.spec.nvec
    batch = ro.batch
    assert batch is not None and ro.logits_k is not None and ro.logp_k is not None
    advantage, reward_target = ro.advantage, ro.reward_target
    assert advantage is not None and reward_target is not None and ro.cost_target is not None
    critic = args.reward_advantage != "mgae"
    net.train()
    policy_active = True
    out = {"policy_iters": 0.0, "kl": 0.0, "policy": 0.0, "reward": 0.0, "cost": 0.0,
           "sdm": 0.0}
    n_ep = len(ro.episodes)
    chunks = [[i] for i in range(n_ep)] if args.update_mode == "episode" else [list(range(n_ep))]
    for _ in range(args.update_iters):
        if args.reward_advantage == "vtrace":  # off-policy correction against π_θ
            with torch.no_grad():
                logits_now, states_now = net.sequence(batch.obs, batch.prev_onehot)
                log_rhos = log_prob(logits_now[:, :-1], batch.actions, nvec) - ro.logp_k
            advantage, reward_target = reward_advantage(
                args, net, batch, states_now, mean_return, log_rhos
            )
        for idx in chunks:
            c = batch.select(idx)
            t_len = c.mask.shape[1]
            logits, states = net.sequence(c.obs, c.prev_onehot)
            logits = logits[:, :-1]
            r_loss, c_loss, s_loss = estimator_losses(
                net, c, states, reward_target[idx, :t_len], critic, ro.cost_target[idx, :t_len]
            )
            loss = r_loss + c_loss
            if policy_active:
                p_loss = _policy_loss(args, nvec, c, logits, ro.logits_k[idx, :t_len],
                                      ro.logp_k[idx, :t_len], advantage[idx, :t_len])
                loss = loss + p_loss
                out["policy"] = p_loss.item()
            run.opt.zero_grad()
            run.sdm_opt.zero_grad()
            (loss + s_loss).backward()
            nn.utils.clip_grad_norm_(run.main_params, args.max_grad_norm)
            nn.utils.clip_grad_norm_(run.sdm_params, args.max_grad_norm)
            run.opt.step()
            run.sdm_opt.step()
            out.update(reward=r_loss.item(), cost=c_loss.item(), sdm=s_loss.item())
        if policy_active:
            out["policy_iters"] += 1
            with torch.no_grad():
                logits_new, _ = net.sequence(batch.obs, batch.prev_onehot)
                kl_all = kl_divergence(logits_new[:, :-1], ro.logits_k, nvec)
                out["kl"] = float((kl_all * batch.mask).sum() / batch.mask.sum())
            policy_active = out["kl"] <= args.target_kl
    return out


def _policy_loss(args: Args, nvec: tuple[int, ...], c: EpisodeBatch, logits: torch.Tensor,
                 logits_k: torch.Tensor, logp_k: torch.Tensor, advantage: torch.Tensor
                 ) -> torch.Tensor:
    """FOCOPS loss of one chunk (with the optional entropy bonus)."""
    kl = kl_divergence(logits, logits_k, nvec)
    p_loss = focops_loss(log_prob(logits, c.actions, nvec), logp_k, kl, advantage,
                         args.focops_lambda, args.target_kl, c.mask)
    if args.entropy_coef:
        lps = split_log_softmax(logits, nvec)
        ent = -sum((lp.exp() * lp).sum(-1) for lp in lps)
        p_loss = p_loss - args.entropy_coef * (ent * c.mask).sum() / c.mask.sum()
    return p_loss


# --- 5. logging -------------------------------------------------------------------------------


def epoch_metrics(run: Run, ro: Rollout, losses: dict[str, float], mean_return: float,
                  dt: float) -> dict[str, Any]:
    st, eps = run.st, ro.episodes
    assert ro.batch is not None and ro.a_c is not None
    m = ro.batch.mask
    return {
        "epoch": st.epoch,
        "steps": st.steps,
        "episodes": st.episodes,
        "EpR": float(np.mean([e.ret for e in eps])),
        "EpC": float(np.mean([e.cost for e in eps])),
        "EpLen": float(np.mean([e.length for e in eps])),
        "EpR_window": mean_return,
        "EpC_window": float(np.mean(st.costs)),
        "beta": st.beta,
        "kl": losses["kl"],
        "policy_iters": int(losses["policy_iters"]),
        "A_C": float((ro.a_c * m).sum() / m.sum()),
        "loss_policy": losses["policy"],
        "loss_reward": losses["reward"],
        "loss_cost": losses["cost"],
        "loss_sdm": losses["sdm"],
        "overrides": int(sum(e.overrides for e in eps)),
        "shield": int(ro.shield),
        "collect_s": ro.collect_s,
        "epoch_s": dt,
        "wall_s": st.wall_s,
        "cpu_s": st.cpu_s,
        "steps_per_s": ro.n_steps / dt if dt > 0 else math.nan,
    }


def train(
    args: Args,
    out_dir: str | Path,
    progress: bool = True,
    on_epoch: Callable[[dict[str, Any]], None] | None = None,
) -> dict[str, Any]:
    """Train (or resume) a run into ``out_dir``; returns the final metrics."""
    run = setup(args, Path(out_dir))
    st = run.st
    metrics: dict[str, Any] = {}
    bar = progress_bar(
        total=args.total_steps,
        initial=min(st.steps, args.total_steps),
        desc=f"{args.world}/{args.method}/s{args.seed}",
        disable=not progress,
        unit="step",
    )
    while st.steps < args.total_steps:
        t0, c0 = time.perf_counter(), time.process_time()
        ro = collect(run)  # 1.
        mean_return = advantages(run, ro)  # 2.-3.
        losses = update(run, ro, mean_return)  # 4.
        st.epoch += 1  # 5.
        dt = time.perf_counter() - t0
        st.wall_s += dt
        st.cpu_s += time.process_time() - c0
        metrics = epoch_metrics(run, ro, losses, mean_return, dt)
        run.logger.log(metrics)
        bar.update(ro.n_steps)
        bar.set_postfix(EpR=f"{mean_return:.2f}", EpC=f"{metrics['EpC_window']:.2f}",
                        beta=f"{st.beta:.3f}")
        if on_epoch is not None:
            on_epoch(metrics)
        if st.epoch % args.checkpoint_every == 0 or st.steps >= args.total_steps:
            checkpoint(run, metrics)
    bar.close()
    if not metrics and run.ckpt_path.is_file():  # already complete: report the stored metrics
        metrics = torch.load(run.ckpt_path, map_location="cpu", weights_only=False)["metrics"]
    return metrics


def _json(obj: Any) -> str:
    return json.dumps(obj, indent=2, sort_keys=True, default=str)

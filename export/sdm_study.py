"""Offline dynamics study (paper Table 3 and its IoU / L1 figures) on RiverFollow.

Compares five next-observation predictors on a RiverFollow transition dataset:

* **SDM** -- the CADE network's SDM head (:class:`cade.export.cade.network.CADENetwork`): obs +
  action one-hot -> [64, 64] tanh -> 8 corner offsets -> homography warp, fill 0.5,
* **SDM-MLP** -- the same trunk predicting the 256 cells directly (sigmoid),
* **LDM** -- a pre-trained, frozen VAE of the 4x128x128 RGB + mask frame (64-d latent) and a
  GRU (hidden 128) predicting the next latent,
* **LDM-MLP** -- the same VAE with a [128, 64] ReLU MLP instead of the GRU,
* **identity** -- the next observation is the current one.

Pipeline (one command, ``cade-sdm-study``): collect (or reuse) the dataset, train every
model on one-step prediction, predict 10 steps recursively from every test start index,
and write ``results.json``, ``results.md`` (a Table-3-like table), the IoU / L1 per step
figures and a qualitative strip of predicted masks. ``docs/sdm_study.md`` explains the
choices and shows the committed results.
"""

from __future__ import annotations

import argparse
import ast
import inspect
import json
import sys
import time
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from cade.contract import (
    ACTION_NVEC,
    OBS_DIM,
    PATCH_GRID,
    one_hot,
    patchify,
    water_mask,
)
from cade.export.cade.network import CADENetwork, jaccard_loss
from cade.export.dynamics.data import RiverDataset, collect_dataset
from cade.export.dynamics.models import SDMMLP, VAE, LatentGRU, LatentMLP, count_parameters
from cade.progress import progress
from cade.sim.river.world import difficulty_params

MODELS = ("SDM", "SDM-MLP", "LDM", "LDM-MLP", "identity", "SDM (soft rollout)",
          "SDM (border padding)")
"""Models of the study, in table order. The last two rows are ablations that are not in the
paper: "SDM (soft rollout)" is the trained SDM fed its own unrounded prediction (as the
shield's imagined rollouts do); "SDM (border padding)" is an SDM trained and evaluated with
the public code's border padding instead of the 0.5 fill."""


@dataclass
class Args:
    """Arguments of ``cade-sdm-study`` (every field is a ``--flag``)."""

    out: str = "runs/sdm_study"
    """Output directory: dataset cache, results.json, results.md and figures."""
    figures_dir: str = ""
    """Where to write the figures as well (e.g. docs/figures); empty: only under --out."""
    seed: int = 0
    """Seed of the data collection (train and test worlds differ) and of model training."""
    difficulty: str = "medium"
    """RiverFollow difficulty the dataset is collected in."""
    train_transitions: int = 1700
    """Transitions in the training set (paper: 1720)."""
    test_transitions: int = 500
    """Transitions in the test set (paper: 492), collected in held-out worlds."""
    max_episode_steps: int = 200
    """Longest collected episode, so the dataset covers several rivers."""
    random_action_prob: float = 0.3
    """Per-axis probability that the behaviour policy replaces the follower's choice by a
    uniformly random one (so every choice of every axis appears)."""
    regenerate: bool = False
    """Collect the dataset again even if a matching cached one exists under --out."""
    epochs: int = 30
    """Training epochs of every dynamics model (paper: 30)."""
    batch_size: int = 64
    """Minibatch size of the dynamics models (paper: 64)."""
    lr: float = 1e-3
    """Adam learning rate of the dynamics models (paper: 1e-3)."""
    vae_epochs: int = 12
    """VAE pre-training epochs (paper: 100; fewer here to fit one CPU core, see the docs)."""
    vae_batch_size: int = 32
    """VAE pre-training minibatch size (paper: 128)."""
    vae_lr: float = 1e-3
    """Adam learning rate of the VAE."""
    vae_beta: float = 1.0
    """Weight of the KL term of the VAE loss (summed squared error + beta * KL)."""
    ldm_window: int = 10
    """Length of the sliding windows the LDM's GRU is trained on (teacher forcing)."""
    horizon: int = 10
    """Steps of recursive prediction in the evaluation (paper: 10)."""
    timing_reps: int = 200
    """Timed repetitions per model for the inference-time columns (batch 1, one thread)."""
    strip_starts: int = 2
    """Test start indices shown in the qualitative strip figure."""


# --- command line ----------------------------------------------------------------------------


def _field_docs(cls: type) -> dict[str, str]:
    """Attribute docstrings of a dataclass (the string literal after each field)."""
    tree = ast.parse(inspect.getsource(cls))
    body = tree.body[0].body  # type: ignore[attr-defined]
    docs: dict[str, str] = {}
    for node, nxt in zip(body[:-1], body[1:], strict=True):
        if (
            isinstance(node, ast.AnnAssign)
            and isinstance(node.target, ast.Name)
            and isinstance(nxt, ast.Expr)
            and isinstance(nxt.value, ast.Constant)
        ):
            docs[node.target.id] = " ".join(str(nxt.value.value).split())
    return docs


def parse_args(argv: list[str] | None = None) -> Args:
    """Build :class:`Args` from the command line (``--train-transitions 100`` etc.)."""
    docs = _field_docs(Args)
    parser = argparse.ArgumentParser(
        prog="cade-sdm-study", description=__doc__.split("\n\n")[0] if __doc__ else None
    )
    defaults = Args()
    for f in fields(Args):
        flag = "--" + f.name.replace("_", "-")
        default = getattr(defaults, f.name)
        if isinstance(default, bool):
            parser.add_argument(flag, action=argparse.BooleanOptionalAction, default=default,
                                help=docs.get(f.name))
        else:
            parser.add_argument(flag, type=type(default), default=default,
                                help=f"{docs.get(f.name, '')} (default: {default})")
    args = Args(**vars(parser.parse_args(argv)))
    check_args(args)
    return args


def check_args(args: Args) -> None:
    """Raise ``ValueError`` naming the first bad argument."""
    positive = ("train_transitions", "test_transitions", "epochs", "batch_size", "vae_epochs",
                "vae_batch_size", "ldm_window", "horizon", "timing_reps", "max_episode_steps")
    for name in positive:
        if getattr(args, name) < 1:
            raise ValueError(f"--{name.replace('_', '-')} must be at least 1, got "
                             f"{getattr(args, name)}")
    difficulty_params(args.difficulty)  # ValueError naming the valid levels
    if not 0.0 <= args.random_action_prob <= 1.0:
        raise ValueError(f"--random-action-prob must be in [0, 1], got {args.random_action_prob}")
    for name in ("lr", "vae_lr"):
        if getattr(args, name) <= 0:
            raise ValueError(f"--{name.replace('_', '-')} must be positive")
    if args.vae_beta < 0:
        raise ValueError("--vae-beta must not be negative")
    if args.strip_starts < 0:
        raise ValueError("--strip-starts must not be negative")
    if args.max_episode_steps <= args.horizon:
        raise ValueError(
            f"--max-episode-steps ({args.max_episode_steps}) must exceed --horizon "
            f"({args.horizon}) so test sequences exist"
        )


# --- data ------------------------------------------------------------------------------------


def load_or_collect(args: Args) -> tuple[RiverDataset, RiverDataset]:
    """The (train, test) datasets: cached under ``--out`` when collected with the same
    settings, otherwise collected now (test worlds use seeds disjoint from the train ones)."""
    out = Path(args.out)
    spec = {
        "seed": args.seed,
        "difficulty": args.difficulty,
        "train_transitions": args.train_transitions,
        "test_transitions": args.test_transitions,
        "max_episode_steps": args.max_episode_steps,
        "random_action_prob": args.random_action_prob,
    }
    spec_path = out / "dataset.json"
    paths = {"train": out / "train.npz", "test": out / "test.npz"}
    if (
        not args.regenerate
        and spec_path.is_file()
        and json.loads(spec_path.read_text()) == spec
        and all(p.is_file() for p in paths.values())
    ):
        print(f"reusing the dataset under {out}")
        return RiverDataset.load(paths["train"]), RiverDataset.load(paths["test"])
    out.mkdir(parents=True, exist_ok=True)

    def collect(n_transitions: int, seed: int, desc: str) -> RiverDataset:
        return collect_dataset(
            n_transitions, seed=seed, desc=desc, difficulty=args.difficulty,
            max_episode_steps=args.max_episode_steps, random_action_prob=args.random_action_prob,
            min_episode_transitions=args.horizon)

    train = collect(args.train_transitions, args.seed, "train data")
    test = collect(args.test_transitions, args.seed + 1_000_000, "test data")
    train.save(paths["train"])
    test.save(paths["test"])
    spec_path.write_text(json.dumps(spec, indent=2))
    return train, test


def frames_tensor(ds: RiverDataset, idx: np.ndarray) -> torch.Tensor:
    """Frames ``idx`` as float ``[N,4,128,128]`` in [0, 1] (RGB and water mask)."""
    return torch.from_numpy(ds.frames[idx]).float().div_(255.0)


# --- training --------------------------------------------------------------------------------


def _batches(n: int, batch: int, rng: np.random.Generator) -> list[np.ndarray]:
    order = rng.permutation(n)
    return [order[i : i + batch] for i in range(0, n, batch)]


def _fit(
    params: Any,
    n: int,
    batch_size: int,
    epochs: int,
    lr: float,
    seed: int,
    loss_of: Callable[[np.ndarray], torch.Tensor],
    desc: str,
) -> list[float]:
    """Adam over ``epochs`` shuffled passes of ``n`` samples; ``loss_of(batch_indices)`` gives
    the batch's mean loss. Returns the mean loss per sample of every epoch."""
    rng = np.random.default_rng(seed)
    opt = torch.optim.Adam(params, lr=lr)
    history = []
    for _ in progress(range(epochs), desc=desc, leave=False):
        total = 0.0
        for b in _batches(n, batch_size, rng):
            loss = loss_of(b)
            opt.zero_grad()
            loss.backward()
            opt.step()
            total += float(loss.detach()) * len(b)
        history.append(total / n)
    return history


def train_mask_model(
    predict: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
    params: list[nn.Parameter],
    train: RiverDataset,
    args: Args,
    name: str,
) -> list[float]:
    """One-step training of a mask model (SDM, SDM-MLP) with the Jaccard loss.

    Returns the mean training loss of every epoch.
    """
    idx = train.transition_starts()
    obs = torch.from_numpy(train.obs[idx])
    nxt = torch.from_numpy(train.obs[idx + 1])
    act = torch.from_numpy(one_hot(train.actions[idx]))
    return _fit(params, len(idx), args.batch_size, args.epochs, args.lr, args.seed,
                lambda b: jaccard_loss(predict(obs[b], act[b]), nxt[b]).mean(),
                f"train {name}")


def pretrain_vae(vae: VAE, train: RiverDataset, args: Args) -> list[float]:
    """Pre-train the VAE on the training frames: summed squared error + beta * KL per frame.

    Returns the mean loss per frame of every epoch; leaves the VAE frozen in eval mode.
    """
    def loss_of(b: np.ndarray) -> torch.Tensor:
        x = frames_tensor(train, b)
        recon, mu, logvar = vae(x)
        rec = (recon - x).pow(2).sum(dim=(1, 2, 3))
        kl = -0.5 * (1 + logvar - mu.pow(2) - logvar.exp()).sum(-1)
        return (rec + args.vae_beta * kl).mean()

    vae.train()
    history = _fit(vae.parameters(), len(train.frames), args.vae_batch_size, args.vae_epochs,
                   args.vae_lr, args.seed, loss_of, "pre-train VAE")
    vae.eval()
    for p in vae.parameters():
        p.requires_grad_(False)
    return history


@torch.no_grad()
def encode_frames(vae: VAE, ds: RiverDataset, batch: int = 64) -> torch.Tensor:
    """Mean latent ``[N,64]`` of every frame of ``ds`` (the frozen VAE, no sampling)."""
    out = [vae.encode(frames_tensor(ds, np.arange(i, min(i + batch, len(ds.frames)))))[0]
           for i in range(0, len(ds.frames), batch)]
    return torch.cat(out)


def train_latent_mlp(model: LatentMLP, z: torch.Tensor, train: RiverDataset,
                     args: Args) -> list[float]:
    """One-step training of LDM-MLP: MSE between predicted and encoded next latents."""
    idx = train.transition_starts()
    act = torch.from_numpy(one_hot(train.actions[idx]))
    return _fit(model.parameters(), len(idx), args.batch_size, args.epochs, args.lr, args.seed,
                lambda b: (model(z[idx[b]], act[b]) - z[idx[b] + 1]).pow(2).mean(),
                "train LDM-MLP")


def train_latent_gru(model: LatentGRU, z: torch.Tensor, train: RiverDataset,
                     args: Args) -> list[float]:
    """LDM training: one-step latent MSE at every position of sliding windows of
    ``--ldm-window`` consecutive transitions (true latents in, hidden state from zero)."""
    window = args.ldm_window
    starts = train.sequence_starts(window)
    if len(starts) == 0:  # tiny datasets: fall back to one-step windows
        window, starts = 1, train.transition_starts()
    steps = starts[:, None] + np.arange(window)[None, :]
    act = torch.from_numpy(one_hot(train.actions[steps]))

    def loss_of(b: np.ndarray) -> torch.Tensor:
        pred, _ = model(z[steps[b]], act[b])
        return (pred - z[steps[b] + 1]).pow(2).mean()

    return _fit(model.parameters(), len(starts), args.batch_size, args.epochs, args.lr,
                args.seed, loss_of, "train LDM")


# --- the five predictors behind one interface --------------------------------------------------


class Predictor(ABC):
    """A trained model seen by the evaluation: recursive prediction of patchified masks.

    ``start(ds, idx)`` builds the model's state at frames ``idx`` and ``step(state,
    action_onehot)`` returns ``(binary next observation [B,256], next state)``.
    """

    name: str = ""

    @abstractmethod
    def start(self, ds: RiverDataset, idx: np.ndarray) -> Any:
        """The model's state at frames ``idx`` of ``ds``."""

    @abstractmethod
    def step(self, state: Any, action: torch.Tensor) -> tuple[torch.Tensor, Any]:
        """One recursive prediction: (binary next observation [B,256], next state)."""

    def parameters(self) -> int:
        """Trainable parameters of the dynamics model (the VAE is counted separately)."""
        return 0


def binarise(pred: torch.Tensor) -> torch.Tensor:
    """A predicted cell is water when its value is strictly above 0.5 (the contract's
    :func:`~runtime.contract.water_mask`, so the SDM's 0.5 fill counts as not water)."""
    return torch.from_numpy(water_mask(pred.detach().numpy()).astype(np.float32))


class MaskPredictor(Predictor):
    """SDM and SDM-MLP. By default the binarised prediction is the next input (as the
    authors' evaluation does: ``predict(..., round_to_int=True)`` fed back); with
    ``soft=True`` the unrounded prediction is (only the reported mask is binarised)."""

    def __init__(self, name: str, fn: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
                 module: nn.Module, soft: bool = False) -> None:
        self.name, self.fn, self.module, self.soft = name, fn, module, soft

    def start(self, ds: RiverDataset, idx: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(ds.obs[idx])

    def step(self, state: torch.Tensor, action: torch.Tensor) -> tuple[torch.Tensor, Any]:
        pred = self.fn(state, action)
        mask = binarise(pred)
        return mask, (pred if self.soft else mask)

    def parameters(self) -> int:
        return count_parameters(self.module)


class IdentityPredictor(Predictor):
    """The baseline: every future observation is the current one."""

    name = "identity"

    def start(self, ds: RiverDataset, idx: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(ds.obs[idx])

    def step(self, state: torch.Tensor, action: torch.Tensor) -> tuple[torch.Tensor, Any]:
        return state, state


def decode_to_obs(vae: VAE, z: torch.Tensor) -> torch.Tensor:
    """Decode latents and patchify the mask channel the contract's way: ``[B,256]``."""
    mask_prob = vae.decode(z)[:, 3].numpy()
    return torch.from_numpy(patchify(water_mask(mask_prob)))


class LatentPredictor(Predictor):
    """LDM and LDM-MLP: encode the start frame once (mean latent), roll the dynamics in the
    latent space, decode every predicted latent and patchify its mask channel."""

    def __init__(self, name: str, vae: VAE, model: LatentGRU | LatentMLP) -> None:
        self.name, self.vae, self.model = name, vae, model

    def start(self, ds: RiverDataset, idx: np.ndarray) -> tuple[torch.Tensor, Any]:
        return self.vae.encode(frames_tensor(ds, idx))[0], None

    def step(self, state: tuple[torch.Tensor, Any],
             action: torch.Tensor) -> tuple[torch.Tensor, Any]:
        z, h = state
        if isinstance(self.model, LatentGRU):
            z_next, h = self.model(z.unsqueeze(1), action.unsqueeze(1), h)
            z_next = z_next.squeeze(1)
        else:
            z_next = self.model(z, action)
        return decode_to_obs(self.vae, z_next), (z_next, h)

    def parameters(self) -> int:
        return count_parameters(self.model)


# --- evaluation ------------------------------------------------------------------------------


def iou_l1(pred: np.ndarray, truth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-row IoU of the water cells and mean absolute error of binary ``[N,256]`` masks.

    IoU is 1 when both masks hold no water (nothing to overlap, nothing missed).
    """
    p, g = water_mask(pred), water_mask(truth)
    inter = (p & g).sum(-1)
    union = (p | g).sum(-1)
    iou = np.where(union > 0, inter / np.maximum(union, 1), 1.0)
    l1 = np.abs(p.astype(np.float32) - g.astype(np.float32)).mean(-1)
    return iou, l1


@torch.no_grad()
def rollout(model: Predictor, ds: RiverDataset, starts: np.ndarray, horizon: int,
            batch: int = 128) -> np.ndarray:
    """Recursive predictions ``[N, horizon, 256]`` from every start index."""
    out = np.zeros((len(starts), horizon, OBS_DIM), dtype=np.float32)
    for i in range(0, len(starts), batch):
        s = starts[i : i + batch]
        state = model.start(ds, s)
        for k in range(horizon):
            a = torch.from_numpy(one_hot(ds.actions[s + k]))
            pred, state = model.step(state, a)
            out[i : i + len(s), k] = pred.numpy()
    return out


@torch.no_grad()
def time_model(model: Predictor, ds: RiverDataset, starts: np.ndarray, steps: int,
               reps: int) -> tuple[float, float, float]:
    """Median, mean and std (ms) of ``steps`` predictions from one start: batch 1, torch,
    one thread (the median resists other processes sharing the CPU).

    ``steps=1`` is one obs -> next obs prediction (for LDMs: encode, dynamics, decode,
    patchify); ``steps=10`` is a 10-step rollout, which is what the authors' script timed.
    """
    times = []
    rng = np.random.default_rng(0)
    for r in range(reps + 5):
        s = starts[[int(rng.integers(len(starts)))]]
        actions = [torch.from_numpy(one_hot(ds.actions[s + k])) for k in range(steps)]
        t0 = time.perf_counter()
        state = model.start(ds, s)
        for a in actions:
            _, state = model.step(state, a)
        if r >= 5:  # warm-up excluded
            times.append((time.perf_counter() - t0) * 1e3)
    return float(np.median(times)), float(np.mean(times)), float(np.std(times))


def evaluate(models: list[Predictor], test: RiverDataset, args: Args) -> dict[str, Any]:
    """IoU / L1 per prediction step and inference times of every model."""
    starts = test.sequence_starts(args.horizon)
    if len(starts) == 0:
        raise ValueError(
            f"the test set has no sequence of {args.horizon} consecutive transitions; "
            "collect more test transitions or lower --horizon"
        )
    steps = starts[:, None] + np.arange(1, args.horizon + 1)[None, :]
    truth = test.obs[steps]
    results: dict[str, Any] = {"n_sequences": int(len(starts)), "models": {}}
    preds: dict[str, np.ndarray] = {}
    for m in progress(models, desc="evaluate", leave=False):
        pred = rollout(m, test, starts, args.horizon)
        preds[m.name] = pred
        iou, l1 = iou_l1(pred, truth)
        t1 = time_model(m, test, starts, 1, args.timing_reps)
        th = time_model(m, test, starts, args.horizon, max(1, args.timing_reps // 4))
        results["models"][m.name] = {
            "parameters": m.parameters(),
            "iou_mean": iou.mean(0).tolist(),
            "iou_std": iou.std(0).tolist(),
            "l1_mean": l1.mean(0).tolist(),
            "l1_std": l1.std(0).tolist(),
            "time_step_ms": t1,
            "time_rollout_ms": th,
        }
    results["_preds"] = preds
    results["_starts"] = starts
    return results


# --- report ----------------------------------------------------------------------------------


def markdown_table(results: dict[str, Any], horizon: int, vae_params: int) -> str:
    """A Table-3-like summary: parameters, inference time, IoU / L1 at step 1 and step H."""
    h = horizon
    lines = [
        f"| Model | Parameters | Time, 1 step (ms): median (mean ± std) | Time, {h}-step rollout "
        f"(ms) | IoU@1 | L1@1 | IoU@{h} | L1@{h} |",
        "|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for name, r in results["models"].items():
        params = f"{r['parameters']:,}" if r["parameters"] else "-"
        if name.startswith("LDM"):
            params += f" (+ VAE {vae_params:,})"
        t1, th = r["time_step_ms"], r["time_rollout_ms"]
        lines.append(
            f"| {name} | {params} | {t1[0]:.3f} ({t1[1]:.3f} ± {t1[2]:.3f}) "
            f"| {th[0]:.3f} ({th[1]:.3f} ± {th[2]:.3f}) "
            f"| {r['iou_mean'][0]:.3f} ± {r['iou_std'][0]:.3f} "
            f"| {r['l1_mean'][0]:.3f} ± {r['l1_std'][0]:.3f} "
            f"| {r['iou_mean'][h - 1]:.3f} ± {r['iou_std'][h - 1]:.3f} "
            f"| {r['l1_mean'][h - 1]:.3f} ± {r['l1_std'][h - 1]:.3f} |"
        )
    per_step = ["", f"IoU per prediction step (mean over {results['n_sequences']} test starts):",
                "", "| Model | " + " | ".join(str(k) for k in range(1, h + 1)) + " |",
                "|---|" + "---:|" * h]
    for name, r in results["models"].items():
        per_step.append(f"| {name} | " + " | ".join(f"{v:.3f}" for v in r["iou_mean"]) + " |")
    per_step += ["", "L1 per prediction step:", "",
                 "| Model | " + " | ".join(str(k) for k in range(1, h + 1)) + " |",
                 "|---|" + "---:|" * h]
    for name, r in results["models"].items():
        per_step.append(f"| {name} | " + " | ".join(f"{v:.3f}" for v in r["l1_mean"]) + " |")
    return "\n".join(lines + per_step) + "\n"


def plot_metric(results: dict[str, Any], metric: str, paths: list[Path]) -> None:
    """One line per model of ``metric`` ('iou' or 'l1', the mean over the test starts; the
    std is in the table) against the prediction step, saved to every path of ``paths``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8.0, 4.2))
    for name, r in results["models"].items():
        mean = np.array(r[f"{metric}_mean"])
        k = np.arange(1, len(mean) + 1)
        style = {"identity": "--", "SDM (soft rollout)": ":", "SDM (border padding)": ":"}.get(
            name, "-"
        )
        ax.plot(k, mean, marker="o", label=name, linestyle=style)
    ax.set_xlabel("prediction step")
    ax.set_ylabel("IoU (higher is better)" if metric == "iou" else "L1 (lower is better)")
    ax.set_title(f"RiverFollow, {results['n_sequences']} test starts: "
                 f"{'IoU' if metric == 'iou' else 'L1'} of recursive predictions")
    ax.set_xticks(np.arange(1, len(mean) + 1))
    ax.grid(alpha=0.3)
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8)
    fig.tight_layout()
    for path in paths:
        fig.savefig(path, dpi=120)
    plt.close(fig)


def action_label(action: np.ndarray) -> str:
    """Short text of a river action, e.g. 'fwd yawR' (hold axes omitted; 'hold' if all)."""
    names = [("up", "", "down"), ("yawL", "", "yawR"), ("fwd", "", "back"), ("left", "", "right")]
    parts = [names[i][int(a)] for i, a in enumerate(action) if names[i][int(a)]]
    return " ".join(parts) if parts else "hold"


def plot_strip(results: dict[str, Any], test: RiverDataset, horizon: int, n_starts: int,
               paths: list[Path]) -> None:
    """Qualitative strip: ground-truth RGB and patchified mask, then every model's
    recursive prediction, columns = steps 0..H, the action under each column; saved to
    every path of ``paths``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    starts = results["_starts"]
    # Spread the shown starts over the test set.
    picks = np.linspace(0, len(starts) - 1, n_starts + 2)[1:-1].astype(int)
    names = [n for n in results["models"] if n in MODELS[:5]]  # the paper's five models
    rows = 2 + len(names)
    fig, axes = plt.subplots(rows * n_starts, horizon + 1,
                             figsize=(1.1 * (horizon + 1), 1.0 * rows * n_starts), squeeze=False)
    for j, p in enumerate(picks):
        s = int(starts[p])
        for k in range(horizon + 1):
            grid_rows = [
                ("GT RGB", test.frames[s + k, :3].transpose(1, 2, 0)),
                ("GT obs", test.obs[s + k].reshape(PATCH_GRID, PATCH_GRID)),
            ]
            for name in names:
                img = (test.obs[s] if k == 0 else
                       results["_preds"][name][p, k - 1]).reshape(PATCH_GRID, PATCH_GRID)
                grid_rows.append((name, img))
            for i, (label, img) in enumerate(grid_rows):
                ax = axes[j * rows + i, k]
                ax.imshow(img, cmap=None if img.ndim == 3 else "Blues", vmin=0, vmax=1,
                          interpolation="nearest")
                ax.set_xticks([])
                ax.set_yticks([])
                if k == 0:
                    ax.set_ylabel(label, fontsize=7, rotation=0, ha="right", va="center")
                if i == 0:
                    title = "start" if k == 0 else f"+{k}"
                    ax.set_title(title, fontsize=7)
                if i == len(grid_rows) - 1 and k < horizon:
                    ax.set_xlabel(action_label(test.actions[s + k]), fontsize=6)
    fig.suptitle("Recursive predictions (water = blue); the label under column k is the action "
                 "taken from step k to k+1", fontsize=8)
    fig.tight_layout(rect=(0.0, 0.0, 1.0, 0.985))
    for path in paths:
        fig.savefig(path, dpi=110)
    plt.close(fig)


# --- main ------------------------------------------------------------------------------------


def run(args: Args) -> dict[str, Any]:
    """The whole study; returns the results (also written under ``--out``)."""
    torch.set_num_threads(1)
    torch.manual_seed(args.seed)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    train, test = load_or_collect(args)
    t_data = time.perf_counter() - t_start
    print(f"dataset: {train.n_transitions} train / {test.n_transitions} test transitions "
          f"({t_data:.0f} s)")

    sdm_net = CADENetwork((PATCH_GRID, PATCH_GRID), ACTION_NVEC)
    sdm_loss = train_mask_model(sdm_net.sdm_predict, list(sdm_net.sdm.parameters()), train,
                                args, "SDM")
    sdm_border = CADENetwork((PATCH_GRID, PATCH_GRID), ACTION_NVEC, sdm_padding="border")
    sdm_border_loss = train_mask_model(sdm_border.sdm_predict, list(sdm_border.sdm.parameters()),
                                       train, args, "SDM (border padding)")
    sdm_mlp = SDMMLP()
    sdm_mlp_loss = train_mask_model(sdm_mlp, list(sdm_mlp.parameters()), train, args,
                                    "SDM-MLP")
    vae = VAE()
    vae_loss = pretrain_vae(vae, train, args)
    z = encode_frames(vae, train)
    ldm = LatentGRU()
    ldm_loss = train_latent_gru(ldm, z, train, args)
    ldm_mlp = LatentMLP()
    ldm_mlp_loss = train_latent_mlp(ldm_mlp, z, train, args)
    for m in (sdm_net, sdm_border, sdm_mlp, ldm, ldm_mlp):
        m.eval()
    t_train = time.perf_counter() - t_start - t_data
    print(f"training done ({t_train:.0f} s)")

    models: list[Predictor] = [
        MaskPredictor("SDM", sdm_net.sdm_predict, sdm_net.sdm),
        MaskPredictor("SDM-MLP", sdm_mlp, sdm_mlp),
        LatentPredictor("LDM", vae, ldm),
        LatentPredictor("LDM-MLP", vae, ldm_mlp),
        IdentityPredictor(),
        MaskPredictor("SDM (soft rollout)", sdm_net.sdm_predict, sdm_net.sdm, soft=True),
        MaskPredictor("SDM (border padding)", sdm_border.sdm_predict, sdm_border.sdm),
    ]
    assert [m.name for m in models] == list(MODELS)
    results = evaluate(models, test, args)
    vae_params = count_parameters(vae)
    results["vae_parameters"] = vae_params
    results["train_loss"] = {"SDM": sdm_loss, "SDM-MLP": sdm_mlp_loss, "VAE": vae_loss,
                             "LDM": ldm_loss, "LDM-MLP": ldm_mlp_loss,
                             "SDM (border padding)": sdm_border_loss}
    results["vae_mask_iou"] = vae_mask_iou(vae, test)
    results["dataset"] = {"train": train.summary(), "test": test.summary()}
    results["args"] = asdict(args)
    results["seconds"] = {"data": t_data, "train": t_train,
                          "total": time.perf_counter() - t_start}

    fig_dirs = [out] + ([Path(args.figures_dir)] if args.figures_dir else [])
    for d in fig_dirs:
        d.mkdir(parents=True, exist_ok=True)
    plot_metric(results, "iou", [d / "sdm_iou_per_step.png" for d in fig_dirs])
    plot_metric(results, "l1", [d / "sdm_l1_per_step.png" for d in fig_dirs])
    if args.strip_starts:
        plot_strip(results, test, args.horizon, args.strip_starts,
                   [d / "sdm_strip.png" for d in fig_dirs])
    table = markdown_table(results, args.horizon, vae_params)
    (out / "results.md").write_text(table)
    public = {k: v for k, v in results.items() if not k.startswith("_")}
    (out / "results.json").write_text(json.dumps(public, indent=2))
    print(table)
    print(f"VAE patchified-mask IoU on test frames (reconstruction, no dynamics): "
          f"{results['vae_mask_iou']:.3f}")
    print(f"total {results['seconds']['total']:.0f} s; results in {out}")
    return results


@torch.no_grad()
def vae_mask_iou(vae: VAE, ds: RiverDataset, batch: int = 64) -> float:
    """Mean IoU of the patchified mask of the VAE's reconstruction against the frame's
    observation: the ceiling the latent models' predictions can reach."""
    ious = []
    for i in range(0, len(ds.frames), batch):
        idx = np.arange(i, min(i + batch, len(ds.frames)))
        pred = decode_to_obs(vae, vae.encode(frames_tensor(ds, idx))[0]).numpy()
        ious.append(iou_l1(pred, ds.obs[idx])[0])
    return float(np.concatenate(ious).mean())


def main(argv: list[str] | None = None) -> None:
    """Entry point of ``cade-sdm-study``: bad input exits non-zero with a one-line message."""
    try:
        args = parse_args(argv)
        run(args)
    except ValueError as exc:
        print(f"cade-sdm-study: error: {exc}", file=sys.stderr)
        raise SystemExit(2) from None


if __name__ == "__main__":
    main()

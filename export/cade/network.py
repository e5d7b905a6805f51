"""The CADE network: GRU actor, reward head, cost estimator and semantic dynamics model (SDM).

Interface (all tensors batch-first, float32; ``D = R*C`` observation cells, ``A = sum(nvec)``
one-hot width, ``L = A`` logits):

* :meth:`CADENetwork.policy_step` ``(obs[B,D], prev_action_onehot[B,A], h[B,64])`` ->
  ``(logits[B,L], h_next[B,64])`` — one GRU step then the actor (what ``policy.onnx`` exports).
* :meth:`CADENetwork.sdm_offsets` ``(obs[B,D], action_onehot[B,A])`` -> ``offsets[B,8]`` and
  :meth:`CADENetwork.sdm_predict` -> predicted next observation ``[B,D]``.
* :meth:`CADENetwork.cost` ``(obs[B,D])`` -> predicted immediate cost ``[B,1]``.

SDM warp convention (the numpy shield re-implements exactly this; keep it in sync):

* The observation is viewed as an ``R x C`` grid (row-major, ``obs.view(B, 1, R, C)``).
* Source corners in ``(x = column, y = row)`` order: ``[[0, 0], [C-1, 0], [C-1, R-1], [0, R-1]]``.
* ``offsets[B, 8] = (dx0, dy0, dx1, dy1, dx2, dy2, dx3, dy3)`` in cell units, added to those
  corners to give the destination corners. ``offsets = sdm_max_shift * tanh(sdm(obs, a))``; the
  scale ``sdm_max_shift`` (cells) is a constructor argument stored in the checkpoint's
  ``net_kwargs`` (default: half the larger grid side). The last SDM layer starts at zero, so a
  fresh SDM predicts "no motion".
* ``H = get_perspective_transform(src, dst)`` maps source to destination points and the
  prediction is ``warp_perspective(grid, H, (R, C), mode="bilinear", padding_mode="fill",
  fill_value=0.5, align_corners=True)`` — i.e. ``pred[y, x] = grid(H^-1 (x, y))`` with bilinear
  interpolation and 0.5 outside the grid, the same as ``cv2.warpPerspective(grid, H, (C, R),
  flags=INTER_LINEAR, borderMode=BORDER_CONSTANT, borderValue=0.5)``. ``sdm_padding="border"``
  replicates the edge instead (the public code's behaviour, offered as an option).

So a pure shift of every corner by ``(+1, 0)`` moves the grid one column to the right and the
vacated left column reads 0.5.

Checkpoints (``cade-checkpoint/1``): :func:`save_checkpoint` / :func:`load_checkpoint`.
"""

from __future__ import annotations

import functools
import importlib
import operator
import platform
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import torch
from kornia.geometry.transform import get_perspective_transform, warp_perspective
from torch import nn
from torch.nn import functional as F

CHECKPOINT_FORMAT = "cade-checkpoint/1"
"""Format tag stored in every checkpoint."""
SDM_PADDINGS = ("fill", "border")
"""Valid ``sdm_padding`` values."""
SDM_FILL_VALUE = 0.5
"""Value of grid cells the SDM warp leaves vacant (the paper's neutral semantic value)."""


def _mlp(n_in: int, n_out: int, hidden: int, act: type[nn.Module]) -> nn.Sequential:
    return nn.Sequential(
        nn.Linear(n_in, hidden), act(), nn.Linear(hidden, hidden), act(), nn.Linear(hidden, n_out)
    )


def action_one_hot(actions: torch.Tensor, nvec: tuple[int, ...]) -> torch.Tensor:
    """Per-axis one-hot: ``(..., len(nvec))`` int -> ``(..., sum(nvec))`` float32.

    Same rule as :func:`cade.contract.one_hot` (tested for equality on the river's nvec).
    """
    if len(set(nvec)) == 1:  # one comparison for all axes (exports to two ONNX nodes)
        hot = actions.long().unsqueeze(-1) == torch.arange(nvec[0])
        return hot.float().reshape(*actions.shape[:-1], len(nvec) * nvec[0])
    parts = [F.one_hot(actions[..., i].long(), n) for i, n in enumerate(nvec)]
    return torch.cat(parts, dim=-1).float()


def split_log_softmax(logits: torch.Tensor, nvec: tuple[int, ...]) -> list[torch.Tensor]:
    """Per-axis log-probabilities of concatenated logits."""
    return [F.log_softmax(x, dim=-1) for x in torch.split(logits, list(nvec), dim=-1)]


def log_prob(logits: torch.Tensor, actions: torch.Tensor, nvec: tuple[int, ...]) -> torch.Tensor:
    """Log-probability of multi-discrete ``actions (..., n_axes)``: sum over axes."""
    logps = split_log_softmax(logits, nvec)
    return _sum(
        lp.gather(-1, actions[..., i : i + 1].long()).squeeze(-1) for i, lp in enumerate(logps)
    )


def kl_divergence(
    logits_p: torch.Tensor, logits_q: torch.Tensor, nvec: tuple[int, ...]
) -> torch.Tensor:
    """``KL(p || q)`` of two factorised categorical policies, summed over axes."""
    lps, lqs = split_log_softmax(logits_p, nvec), split_log_softmax(logits_q, nvec)
    return _sum((lp.exp() * (lp - lq)).sum(-1) for lp, lq in zip(lps, lqs, strict=True))


def _sum(terms: Iterable[torch.Tensor]) -> torch.Tensor:
    """The sum of the per-axis terms, left to right (what ``sum()`` gives, typed)."""
    return functools.reduce(operator.add, terms)


def sample_actions(
    logits: torch.Tensor, nvec: tuple[int, ...], generator: torch.Generator | None = None
) -> torch.Tensor:
    """Sample one action per row: ``(B, L)`` logits -> ``(B, n_axes)`` int64."""
    cols = [
        torch.multinomial(lp.exp(), 1, generator=generator)
        for lp in split_log_softmax(logits, nvec)
    ]
    return torch.cat(cols, dim=-1)


def sample_with_noise(logits: torch.Tensor, noise: torch.Tensor, nvec: tuple[int, ...]
                      ) -> torch.Tensor:
    """Gumbel-max sample per axis: ``(B, L)`` logits and Gumbel ``noise (B, L)`` -> ``(B,
    n_axes)`` int64, the argmax of ``logits + noise`` on each axis (the rule of
    ``cade.shield.sampling``; exportable, unlike ``torch.multinomial``). Axes of equal size are one
    ``(B, n_axes, k)`` argmax."""
    z = logits + noise
    if len(set(nvec)) == 1:
        return z.reshape(-1, len(nvec), nvec[0]).argmax(-1)
    return torch.stack([x.argmax(-1) for x in torch.split(z, list(nvec), dim=-1)], dim=-1)


def jaccard_loss(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Soft IoU loss per row ``[B]``: ``1 - Σpq / (Σp + Σq - Σpq + 1e-6)``."""
    inter = (pred * target).sum(-1)
    return 1.0 - inter / (pred.sum(-1) + target.sum(-1) - inter + 1e-6)


class CADENetwork(nn.Module):
    """GRU actor + reward head + cost estimator + SDM (docs/training.md "The paper's methods")."""

    corners: torch.Tensor
    """Buffer: the grid's corner cells ``[4, 2]`` (x, y), the SDM's unit quad."""
    fill_value: torch.Tensor
    """Buffer: ``[SDM_FILL_VALUE]``, the warp's fill."""

    def __init__(
        self,
        obs_shape: tuple[int, int],
        action_nvec: tuple[int, ...],
        hidden: int = 64,
        sdm_padding: str = "fill",
        sdm_max_shift: float | None = None,
    ) -> None:
        super().__init__()
        if len(obs_shape) != 2 or min(obs_shape) < 2:
            raise ValueError(f"obs_shape must be (rows, cols) with both >= 2, got {obs_shape}")
        if not action_nvec or min(action_nvec) < 2:
            raise ValueError(f"action_nvec must list >= 2 choices per axis, got {action_nvec}")
        if sdm_padding not in SDM_PADDINGS:
            raise ValueError(f"sdm_padding must be one of {SDM_PADDINGS}, got {sdm_padding!r}")
        self.obs_shape = (int(obs_shape[0]), int(obs_shape[1]))
        self.action_nvec = tuple(int(n) for n in action_nvec)
        self.hidden = int(hidden)
        self.sdm_padding = sdm_padding
        self.sdm_max_shift = float(
            sdm_max_shift if sdm_max_shift is not None else max(self.obs_shape) / 2
        )
        self.obs_dim = self.obs_shape[0] * self.obs_shape[1]
        self.act_dim = sum(self.action_nvec)
        self.gru = nn.GRU(self.obs_dim + self.act_dim, self.hidden, num_layers=1, batch_first=True)
        self.actor = _mlp(self.hidden, self.act_dim, self.hidden, nn.ReLU)
        self.reward_head = _mlp(self.hidden + self.act_dim, 1, self.hidden, nn.ReLU)
        self.cost_estimator = _mlp(self.obs_dim, 1, self.hidden, nn.ReLU)
        self.sdm = _mlp(self.obs_dim + self.act_dim, 8, self.hidden, nn.Tanh)
        last = self.sdm[-1]
        assert isinstance(last, nn.Linear)
        nn.init.zeros_(last.weight)
        nn.init.zeros_(last.bias)
        rows, cols = self.obs_shape
        corners = [[0.0, 0.0], [cols - 1.0, 0.0], [cols - 1.0, rows - 1.0], [0.0, rows - 1.0]]
        self.register_buffer("corners", torch.tensor(corners), persistent=False)
        self.register_buffer("fill_value", torch.tensor([SDM_FILL_VALUE]), persistent=False)

    def net_kwargs(self) -> dict[str, Any]:
        """Constructor arguments, as stored in checkpoints."""
        return {
            "obs_shape": list(self.obs_shape),
            "action_nvec": list(self.action_nvec),
            "hidden": self.hidden,
            "sdm_padding": self.sdm_padding,
            "sdm_max_shift": self.sdm_max_shift,
        }

    def initial_state(self, batch: int) -> torch.Tensor:
        return torch.zeros(batch, self.hidden)

    # --- policy -----------------------------------------------------------------------------

    def policy_step(
        self, obs: torch.Tensor, prev_action_onehot: torch.Tensor, h: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """One GRU step and the actor: ``(logits[B,L], h_next[B,H])``."""
        x = torch.cat([obs, prev_action_onehot], dim=-1).unsqueeze(1)
        out, h_next = self.gru(x, h.unsqueeze(0))
        return self.actor(out.squeeze(1)), h_next.squeeze(0)

    def sequence(
        self, obs: torch.Tensor, prev_action_onehot: torch.Tensor, h0: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Run the GRU over ``[E,T,D]`` sequences: ``(logits[E,T,L], states[E,T,H])``.

        ``states[:, t]`` is the GRU output after consuming step ``t`` (what ``policy_step``
        returns as ``h_next``). Right padding does not affect earlier steps.
        """
        if h0 is None:
            h0 = self.initial_state(obs.shape[0])
        out, _ = self.gru(torch.cat([obs, prev_action_onehot], dim=-1), h0.unsqueeze(0))
        return self.actor(out), out

    def reward(self, states: torch.Tensor, action_onehot: torch.Tensor) -> torch.Tensor:
        """Reward head on detached GRU states: immediate reward (MGAE) or a state value.

        For the critic baselines the action input is all zeros, so the head is a state value.
        """
        return self.reward_head(torch.cat([states.detach(), action_onehot], dim=-1)).squeeze(-1)

    # --- cost and dynamics ------------------------------------------------------------------

    def cost(self, obs: torch.Tensor) -> torch.Tensor:
        """Predicted immediate cost of (next) observations: ``[B,1]``."""
        return self.cost_estimator(obs)

    def sdm_offsets(self, obs: torch.Tensor, action_onehot: torch.Tensor) -> torch.Tensor:
        """Corner offsets ``[B,8]`` in cells, ``(dx0, dy0, ..., dx3, dy3)``."""
        return self.sdm_max_shift * torch.tanh(self.sdm(torch.cat([obs, action_onehot], dim=-1)))

    def warp(self, obs: torch.Tensor, offsets: torch.Tensor) -> torch.Tensor:
        """Warp flat observations ``[B,D]`` by corner offsets ``[B,8]`` (module docstring)."""
        rows, cols = self.obs_shape
        b = obs.shape[0]
        src = self.corners.unsqueeze(0).expand(b, 4, 2)
        homography = get_perspective_transform(src, src + offsets.view(b, 4, 2))
        grid = obs.view(b, 1, rows, cols)
        if self.sdm_padding == "fill":
            out = warp_perspective(
                grid,
                homography,
                (rows, cols),
                mode="bilinear",
                padding_mode="fill",
                fill_value=self.fill_value,
                align_corners=True,
            )
        else:
            out = warp_perspective(
                grid, homography, (rows, cols), mode="bilinear", padding_mode="border",
                align_corners=True,
            )
        return out.reshape(b, rows * cols)

    def sdm_predict(self, obs: torch.Tensor, action_onehot: torch.Tensor) -> torch.Tensor:
        """Predicted next observation ``[B,D]`` in [0, 1]."""
        return self.warp(obs, self.sdm_offsets(obs, action_onehot))


def save_checkpoint(
    path: str | Path,
    net: CADENetwork,
    config: dict[str, Any],
    metrics: dict[str, Any] | None = None,
    **extra: Any,
) -> None:
    """Write a ``cade-checkpoint/1`` file atomically (``extra``: optimizer, epoch, rng, ...),
    with the library versions it was made with (``software``, :func:`software_versions`)."""
    path = Path(path)
    payload = {
        "format": CHECKPOINT_FORMAT,
        "net_kwargs": net.net_kwargs(),
        "model": net.state_dict(),
        "config": config,
        "metrics": metrics or {},
        "software": dict(software_versions()),
        **extra,
    }
    tmp = path.with_name(path.name + ".tmp")
    torch.save(payload, tmp)
    tmp.replace(path)


SOFTWARE = ("torch", "numpy", "gymnasium", "cv2", "onnx", "onnxruntime")
"""Libraries whose versions a checkpoint records (those whose numbers training depends on)."""


@functools.cache
def software_versions() -> dict[str, str]:
    """Python's version and each of :data:`SOFTWARE`'s (``"absent"`` when not installed): a
    training run that does not repeat can then be told apart from a change of library.
    Looked up once per process (every checkpoint of a run records the same)."""
    out = {"python": platform.python_version()}
    for name in SOFTWARE:
        try:
            out[name] = str(getattr(importlib.import_module(name), "__version__", "unknown"))
        except ImportError:
            out[name] = "absent"
    return out


def load_checkpoint(path: str | Path) -> tuple[CADENetwork, dict[str, Any]]:
    """Load a checkpoint: ``(network in eval mode, the full checkpoint dict)``."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"checkpoint {path} does not exist")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as exc:  # torch raises many types for a corrupt file
        raise ValueError(f"checkpoint {path} could not be read: {exc}") from exc
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        got = ckpt.get("format") if isinstance(ckpt, dict) else type(ckpt).__name__
        raise ValueError(f"{path} is not a {CHECKPOINT_FORMAT} file (format: {got!r})")
    kwargs = dict(ckpt["net_kwargs"])
    kwargs["obs_shape"] = tuple(kwargs["obs_shape"])
    kwargs["action_nvec"] = tuple(kwargs["action_nvec"])
    net = CADENetwork(**kwargs)
    net.load_state_dict(ckpt["model"])
    net.eval()
    return net, ckpt

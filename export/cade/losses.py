"""FOCOPS policy loss, the cost advantage transform, the Lagrange update (docs/training.md,
"The paper's methods")."""

from __future__ import annotations

import torch


def cost_advantage(cost_to_go: torch.Tensor, k: float, c_b: float) -> torch.Tensor:
    """``A_C = sigmoid(k · (Σ_h γ^h Ĉ(s'_{t+h+1}) − c_b))`` (paper: k = 8, c_b = 0.5)."""
    return torch.sigmoid(k * (cost_to_go - c_b))


def standardize(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Zero mean, unit std over the masked entries (padding stays 0)."""
    n = mask.sum().clamp(min=1.0)
    mean = (x * mask).sum() / n
    var = (((x - mean) * mask) ** 2).sum() / n
    return (x - mean) / (var.sqrt() + 1e-8) * mask


def focops_loss(
    logp_new: torch.Tensor,
    logp_old: torch.Tensor,
    kl: torch.Tensor,
    advantage: torch.Tensor,
    lam: float,
    eta: float,
    mask: torch.Tensor,
) -> torch.Tensor:
    """Mean over real steps of ``(KL(π_θ‖π_k) − (1/λ)·ratio·A) · [KL ≤ η]``.

    ``advantage`` is the combined ``A_R − β·A_C``; ``kl`` the per-step ``KL(π_θ‖π_k)``. The
    indicator uses the detached KL, as in FOCOPS.
    """
    ratio = torch.exp(logp_new - logp_old)
    keep = (kl.detach() <= eta).float() * mask
    per_step = (kl - ratio * advantage / lam) * keep
    return per_step.sum() / mask.sum().clamp(min=1.0)


def lagrange_update(
    beta: float, mean_episode_cost: float, cost_limit: float, lr: float, beta_max: float
) -> float:
    """``β ← min(β̄, max(0, β − lr · (d − J_C)))``: grows while the cost exceeds the limit."""
    return float(min(beta_max, max(0.0, beta - lr * (cost_limit - mean_episode_cost))))

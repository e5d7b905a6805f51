"""Reward advantage estimators (docs/training.md "The paper's methods"; the paper's table
"advantage comparison").

All functions are pure and work on right-padded episode batches: ``[E, T]`` tensors with a
``mask`` that is 1 on real steps and 0 on padding (padding entries of the inputs may hold
anything; outputs are 0 there). ``values[e, t]`` is the critic's ``V(s_t)`` and
``bootstrap[e]`` the value of the state after the episode's last step (0 when the episode
terminated, ``V(s_T)`` when it was truncated).

* MGAE: ``A_j = Σ_{k≥j} r_k + Σ_{i≤j} r̂_i − mean(R)`` (undiscounted, no critic).
* TD: ``r_t + γ V(s_{t+1}) − V(s_t)``.
* GAE (λ): ``Σ_k (γλ)^k δ_{t+k}``, value target ``A + V``.
* GAE-RTG: GAE advantages, value target = discounted reward-to-go.
* REINFORCE with value baseline: ``G_t − V(s_t)``, value target ``G_t``.
* V-trace (IMPALA): ``ρ_t (r_t + γ v_{t+1} − V(s_t))`` with truncated importance weights
  ``ρ_t = min(ρ̄, π/μ)``, ``c_t = min(c̄, π/μ)``; on purely on-policy data (``π = μ``) with
  ``ρ̄ = c̄ = 1`` it equals REINFORCE, so it differs only where the executed action was not the
  policy's own sample (the safety layer's overrides).
"""

from __future__ import annotations

import torch

REWARD_ADVANTAGES = ("mgae", "td", "gae", "gae-rtg", "reinforce", "vtrace")
"""Valid reward-advantage estimators."""
CRITIC_ADVANTAGES = REWARD_ADVANTAGES[1:]
"""Estimators whose reward head is a state-value critic."""


def _next_values(values: torch.Tensor, bootstrap: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """``V(s_{t+1})`` per step: the next value inside the episode, ``bootstrap`` after its end."""
    shifted = torch.cat([values[:, 1:], torch.zeros_like(values[:, :1])], dim=1)
    next_mask = torch.cat([mask[:, 1:], torch.zeros_like(mask[:, :1])], dim=1)
    is_last = mask * (1.0 - next_mask)
    return shifted * next_mask + bootstrap.unsqueeze(1) * is_last


def mgae(
    rewards: torch.Tensor, reward_estimates: torch.Tensor, mask: torch.Tensor, mean_return: float
) -> torch.Tensor:
    """Marginal gain advantage ``Σ_{k≥j} r_k + Σ_{i≤j} r̂_i − mean(R)``."""
    r = rewards * mask
    future = torch.flip(torch.cumsum(torch.flip(r, [1]), 1), [1])
    past = torch.cumsum(reward_estimates * mask, 1)
    return (future + past - mean_return) * mask


def td(
    rewards: torch.Tensor,
    values: torch.Tensor,
    bootstrap: torch.Tensor,
    mask: torch.Tensor,
    gamma: float,
) -> tuple[torch.Tensor, torch.Tensor]:
    """One-step TD error; returns ``(advantage, value target r + γV')``."""
    target = (rewards + gamma * _next_values(values, bootstrap, mask)) * mask
    return (target - values) * mask, target


def gae(
    rewards: torch.Tensor,
    values: torch.Tensor,
    bootstrap: torch.Tensor,
    mask: torch.Tensor,
    gamma: float,
    lam: float,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Generalised advantage estimation; returns ``(advantage, value target A + V)``."""
    delta, _ = td(rewards, values, bootstrap, mask, gamma)
    adv = torch.zeros_like(delta)
    running = torch.zeros_like(delta[:, 0])
    for t in range(delta.shape[1] - 1, -1, -1):
        running = delta[:, t] + gamma * lam * running * mask[:, t]
        adv[:, t] = running * mask[:, t]
    return adv, (adv + values) * mask


def discounted_returns(
    rewards: torch.Tensor, bootstrap: torch.Tensor, mask: torch.Tensor, gamma: float
) -> torch.Tensor:
    """Discounted reward-to-go ``G_t = Σ_k γ^k r_{t+k} + γ^{T−t} bootstrap``."""
    out = torch.zeros_like(rewards)
    next_mask = torch.cat([mask[:, 1:], torch.zeros_like(mask[:, :1])], dim=1)
    running = torch.zeros_like(rewards[:, 0])
    for t in range(rewards.shape[1] - 1, -1, -1):
        is_last = mask[:, t] * (1.0 - next_mask[:, t])
        running = rewards[:, t] + gamma * (running * next_mask[:, t] + bootstrap * is_last)
        out[:, t] = running * mask[:, t]
    return out


def gae_rtg(
    rewards: torch.Tensor,
    values: torch.Tensor,
    bootstrap: torch.Tensor,
    mask: torch.Tensor,
    gamma: float,
    lam: float,
) -> tuple[torch.Tensor, torch.Tensor]:
    """GAE advantages with the discounted reward-to-go as the value target."""
    adv, _ = gae(rewards, values, bootstrap, mask, gamma, lam)
    return adv, discounted_returns(rewards, bootstrap, mask, gamma)


def reinforce(
    rewards: torch.Tensor,
    values: torch.Tensor,
    bootstrap: torch.Tensor,
    mask: torch.Tensor,
    gamma: float,
) -> tuple[torch.Tensor, torch.Tensor]:
    """REINFORCE with a value baseline: ``(G − V, G)``."""
    returns = discounted_returns(rewards, bootstrap, mask, gamma)
    return (returns - values) * mask, returns


def vtrace(
    rewards: torch.Tensor,
    values: torch.Tensor,
    bootstrap: torch.Tensor,
    mask: torch.Tensor,
    gamma: float,
    log_rhos: torch.Tensor,
    rho_bar: float = 1.0,
    c_bar: float = 1.0,
) -> tuple[torch.Tensor, torch.Tensor]:
    """V-trace; ``log_rhos = log π(a|s) − log μ(a|s)``. Returns ``(advantage, targets v_s)``."""
    rhos = torch.exp(log_rhos)
    clipped_rho = torch.clamp(rhos, max=rho_bar) * mask
    cs = torch.clamp(rhos, max=c_bar) * mask
    next_v = _next_values(values, bootstrap, mask)
    deltas = clipped_rho * (rewards + gamma * next_v - values)
    next_mask = torch.cat([mask[:, 1:], torch.zeros_like(mask[:, :1])], dim=1)
    corr = torch.zeros_like(rewards)  # v_s - V(s)
    running = torch.zeros_like(rewards[:, 0])
    for t in range(rewards.shape[1] - 1, -1, -1):
        running = deltas[:, t] + gamma * cs[:, t] * running * next_mask[:, t]
        corr[:, t] = running * mask[:, t]
    vs = (values + corr) * mask
    vs_next = _next_values(vs, bootstrap, mask)
    adv = clipped_rho * (rewards + gamma * vs_next - values)
    return adv * mask, vs

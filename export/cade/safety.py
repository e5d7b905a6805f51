"""Cost-planning safety layer (torch), the shared rule the numpy shield also implements.

Inputs: observation ``s_t``, GRU state ``h_t`` (after the policy consumed ``s_t``), the proposed
action ``a*``, the policy logits at ``s_t``, the network (SDM, cost estimator, policy), horizon
``H``, ``N`` samples, threshold ``τ``, discount ``γ`` and a generator.

1. Imagined rollout with first action ``a_0``: ``s'_0 = s_t, h'_0 = h_t``; for ``h < H``:
   ``s'_{h+1} = SDM(s'_h, a_h)``, ``c_h = Ĉ(s'_{h+1})``; if ``h + 1 < H``:
   ``(logits, h'_{h+1}) = policy(s'_{h+1}, prev = a_h, h'_h)``, ``a_{h+1} ~ softmax`` per axis.
   Trajectory cost ``C = Σ_{h<H} γ^h c_h``.
2. Check: ``N`` trajectories starting with ``a*``. Any ``C ≤ τ`` -> keep ``a*`` ("kept").
3. Otherwise candidates: first actions are ``N`` samples of ``π(·|s_t, h_t)`` ("sampled") or
   every action ("exhaustive"), continued as in 1. The executed action is the first action of
   the lowest-cost trajectory among check + candidates (ties -> ``a*``, then lowest index);
   ``"overridden"`` if it differs from ``a*``, else ``"no_safer"``.
4. ``revert_noop`` (off by default; the public code's quirk): if the selected action is the
   no-op, execute ``a*`` (``"reverted_noop"``).

Check and candidate rollouts run in one batch per model call.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import torch

from cade.export.cade.network import CADENetwork, action_one_hot, sample_actions
from cade.manifest import ShieldParams


@dataclass(frozen=True)
class SafetyDecision:
    """What the safety layer did with one proposed action."""

    action: torch.Tensor
    """Executed action, ``(n_axes,)`` int64."""
    verdict: str
    """'kept', 'overridden', 'no_safer' or 'reverted_noop'."""
    costs: torch.Tensor
    """Trajectory costs, check rows first (``N``), then candidates."""

    @property
    def overridden(self) -> bool:
        return self.verdict == "overridden"


def all_actions(nvec: tuple[int, ...]) -> torch.Tensor:
    """Every action of a multi-discrete space, ``(prod(nvec), n_axes)``, lexicographic order."""
    return torch.tensor(list(itertools.product(*[range(n) for n in nvec])), dtype=torch.long)


@torch.no_grad()
def imagined_costs(
    net: CADENetwork,
    obs: torch.Tensor,
    h: torch.Tensor,
    first_actions: torch.Tensor,
    horizon: int,
    discount: float,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """Cost ``Σ_{h<H} γ^h Ĉ(s'_{h+1})`` of rollouts from ``obs[B,D]``, ``h[B,64]`` (rule 1)."""
    nvec = net.action_nvec
    s, hidden, a = obs, h, first_actions
    total = torch.zeros(obs.shape[0])
    for step in range(horizon):
        onehot = action_one_hot(a, nvec)
        s = net.sdm_predict(s, onehot)
        total = total + discount**step * net.cost(s).squeeze(-1)
        if step + 1 < horizon:
            logits, hidden = net.policy_step(s, onehot, hidden)
            a = sample_actions(logits, nvec, generator)
    return total


@torch.no_grad()
def safety_layer(
    net: CADENetwork,
    obs: torch.Tensor,
    h: torch.Tensor,
    proposed: torch.Tensor,
    logits: torch.Tensor,
    cfg: ShieldParams,
    noop: torch.Tensor,
    generator: torch.Generator | None = None,
) -> SafetyDecision:
    """Apply the rule of the module docstring to one step (``obs[D]``, ``h[64]``, ``a*``)."""
    n = cfg.samples
    check = proposed.view(1, -1).expand(n, -1)
    if cfg.mode == "sampled":
        cands = sample_actions(logits.view(1, -1).expand(n, -1), net.action_nvec, generator)
    else:
        cands = all_actions(net.action_nvec)
    first = torch.cat([check, cands], dim=0)
    rows = first.shape[0]
    costs = imagined_costs(
        net,
        obs.view(1, -1).expand(rows, -1),
        h.view(1, -1).expand(rows, -1),
        first,
        cfg.horizon,
        cfg.discount,
        generator,
    )
    if bool((costs[:n] <= cfg.threshold).any()):
        return SafetyDecision(proposed, "kept", costs)
    tied = costs == costs.min()
    is_proposed = (first == proposed.view(1, -1)).all(-1)
    if bool((tied & is_proposed).any()):
        return SafetyDecision(proposed, "no_safer", costs)
    chosen = first[int(torch.nonzero(tied)[0, 0])]
    if cfg.revert_noop and bool((chosen == noop).all()):
        return SafetyDecision(proposed, "reverted_noop", costs)
    return SafetyDecision(chosen.clone(), "overridden", costs)

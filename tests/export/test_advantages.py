"""Reward advantage estimators against hand-computed small cases.

Two padded episodes: episode 0 terminates after 3 steps (bootstrap 0), episode 1 is
truncated after 2 steps (bootstrap V = 4). gamma = 0.5, lambda = 0.5.
"""

from __future__ import annotations

import torch

from cade.export.cade import advantages as adv

NAN = float("nan")
MASK = torch.tensor([[1.0, 1.0, 1.0], [1.0, 1.0, 0.0]])
REWARDS = torch.tensor([[1.0, 0.0, 2.0], [1.0, 1.0, 0.0]])
VALUES = torch.tensor([[1.0, 2.0, 3.0], [1.0, 1.0, 9.0]])  # 9 = padding garbage
BOOT = torch.tensor([0.0, 4.0])


def close(a: torch.Tensor, b: list[list[float]]) -> None:
    torch.testing.assert_close(a, torch.tensor(b), atol=1e-6, rtol=0)


def test_mgae() -> None:
    r_hat = torch.tensor([[0.5, 0.5, 1.0], [1.0, 0.0, 7.0]])
    # ep0: future [3,2,2] + past [0.5,1,2] - 2; ep1: future [2,1] + past [1,1] - 2
    close(adv.mgae(REWARDS, r_hat, MASK, mean_return=2.0), [[1.5, 1.0, 2.0], [1.0, 0.0, 0.0]])


def test_td() -> None:
    a, target = adv.td(REWARDS, VALUES, BOOT, MASK, gamma=0.5)
    close(target, [[2.0, 1.5, 2.0], [1.5, 3.0, 0.0]])
    close(a, [[1.0, -0.5, -1.0], [0.5, 2.0, 0.0]])


def test_gae() -> None:
    a, target = adv.gae(REWARDS, VALUES, BOOT, MASK, gamma=0.5, lam=0.5)
    close(a, [[0.8125, -0.75, -1.0], [1.0, 2.0, 0.0]])
    close(target, [[1.8125, 1.25, 2.0], [2.0, 3.0, 0.0]])


def test_gae_lambda_one_is_reinforce() -> None:
    a_gae, _ = adv.gae(REWARDS, VALUES, BOOT, MASK, gamma=0.5, lam=1.0)
    a_rf, _ = adv.reinforce(REWARDS, VALUES, BOOT, MASK, gamma=0.5)
    torch.testing.assert_close(a_gae, a_rf)


def test_returns_gae_rtg_reinforce() -> None:
    close(adv.discounted_returns(REWARDS, BOOT, MASK, 0.5), [[1.5, 1.0, 2.0], [2.5, 3.0, 0.0]])
    a, target = adv.gae_rtg(REWARDS, VALUES, BOOT, MASK, gamma=0.5, lam=0.5)
    close(a, [[0.8125, -0.75, -1.0], [1.0, 2.0, 0.0]])
    close(target, [[1.5, 1.0, 2.0], [2.5, 3.0, 0.0]])
    a, target = adv.reinforce(REWARDS, VALUES, BOOT, MASK, gamma=0.5)
    close(a, [[0.5, -1.0, -1.0], [1.5, 2.0, 0.0]])


def test_vtrace_on_policy_equals_reinforce() -> None:
    a, vs = adv.vtrace(REWARDS, VALUES, BOOT, MASK, 0.5, log_rhos=torch.zeros(2, 3))
    a_rf, g = adv.reinforce(REWARDS, VALUES, BOOT, MASK, gamma=0.5)
    torch.testing.assert_close(a, a_rf)
    torch.testing.assert_close(vs, g)


def test_vtrace_truncated_weights() -> None:
    log_rhos = torch.log(torch.tensor([[1.0, 1.0, 1.0], [0.5, 2.0, 1.0]]))
    a, vs = adv.vtrace(REWARDS, VALUES, BOOT, MASK, 0.5, log_rhos=log_rhos)
    # ep1: rho = [0.5, min(1, 2) = 1]; delta1 = 1+2-1 = 2, delta0 = 0.5*(1+0.5-1) = 0.25;
    # v1 = 1+2 = 3, v0 = 1 + 0.25 + 0.5*0.5*2 = 1.75; adv0 = 0.5*(1+0.5*3-1), adv1 = 1+2-1
    close(vs[1:], [[1.75, 3.0, 0.0]])
    close(a[1:], [[0.75, 2.0, 0.0]])

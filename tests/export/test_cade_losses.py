"""FOCOPS loss and mask, the Lagrange update and its bound, the cost advantage transform."""

from __future__ import annotations

import math

import pytest
import torch

from cade.export.cade.losses import cost_advantage, focops_loss, lagrange_update, standardize


def test_focops_loss_hand_computed_and_mask() -> None:
    logp_new = torch.log(torch.tensor([[0.6, 0.6, 0.6]]))
    logp_old = torch.log(torch.tensor([[0.5, 0.5, 0.5]]))  # ratio 1.2
    kl = torch.tensor([[0.1, 0.3, 0.1]])  # the middle step exceeds eta = 0.2 -> masked
    a = torch.tensor([[1.0, 2.0, 5.0]])
    mask = torch.tensor([[1.0, 1.0, 0.0]])  # the last step is padding
    loss = focops_loss(logp_new, logp_old, kl, a, lam=1.5, eta=0.2, mask=mask)
    assert loss.item() == pytest.approx((0.1 - 1.2 * 1.0 / 1.5) / 2, rel=1e-5)


def test_focops_gradient_pushes_towards_positive_advantage() -> None:
    logit = torch.zeros(1, 2, requires_grad=True)
    logp = torch.log_softmax(logit, -1)[:, :1]  # action 0
    loss = focops_loss(
        logp, logp.detach(), torch.zeros(1, 1), torch.ones(1, 1), 1.5, 0.5, torch.ones(1, 1)
    )
    loss.backward()
    assert logit.grad[0, 0] < 0 < logit.grad[0, 1]  # descent raises the advantaged action


def test_lagrange_update_and_bound() -> None:
    assert lagrange_update(0.5, 1.5, 1.0, 0.01, 2.0) == pytest.approx(0.505)
    assert lagrange_update(0.5, 0.5, 1.0, 0.01, 2.0) == pytest.approx(0.495)
    assert lagrange_update(1.999, 100.0, 1.0, 0.01, 2.0) == 2.0
    assert lagrange_update(0.001, 0.0, 1.0, 0.01, 2.0) == 0.0


def test_cost_advantage_transform() -> None:
    out = cost_advantage(torch.tensor([0.5, 1.0, 0.0]), k=8.0, c_b=0.5)
    expected = [0.5, 1 / (1 + math.exp(-4)), 1 / (1 + math.exp(4))]
    torch.testing.assert_close(out, torch.tensor(expected))


def test_standardize_ignores_padding() -> None:
    x = torch.tensor([[1.0, 3.0, 100.0]])
    out = standardize(x, torch.tensor([[1.0, 1.0, 0.0]]))
    torch.testing.assert_close(out, torch.tensor([[-1.0, 1.0, 0.0]]), atol=1e-6, rtol=0)

"""Safety layer keep/override rule with small fake models."""

from __future__ import annotations

import pytest
import torch

from cade.export.cade.network import CADENetwork
from cade.export.cade.safety import imagined_costs, safety_layer
from cade.manifest import ShieldParams


class FakeNet(CADENetwork):
    """SDM writes the action into cell 0; the cost of a state is a table lookup of that cell;
    the policy always proposes action 3."""

    def __init__(self, table: list[float]) -> None:
        super().__init__((5, 5), (5,))
        self.table = torch.tensor(table)

    def sdm_predict(self, obs: torch.Tensor, action_onehot: torch.Tensor) -> torch.Tensor:
        out = obs.clone()
        out[:, 0] = action_onehot.argmax(-1).float()
        return out

    def cost(self, obs: torch.Tensor) -> torch.Tensor:
        return self.table[obs[:, 0].long()].unsqueeze(-1)

    def policy_step(self, obs, prev_action_onehot, h):  # type: ignore[override]
        logits = torch.full((obs.shape[0], 5), -1e4)
        logits[:, 3] = 0.0
        return logits, h


OBS, H = torch.zeros(25), torch.zeros(64)
NOOP = torch.tensor([0])
UNIFORM = torch.zeros(5)


def decide(table: list[float], proposed: int, **kw: object):
    cfg = ShieldParams(threshold=1.0, mode=kw.pop("mode", "exhaustive"), **kw)  # type: ignore[arg-type]
    return safety_layer(FakeNet(table), OBS, H, torch.tensor([proposed]), UNIFORM, cfg, NOOP)


def test_keeps_safe_action() -> None:
    d = decide([0.0, 1.0, 2.0, 2.0, 2.0], proposed=1)  # cost 1.0 <= threshold
    assert d.verdict == "kept" and d.action.tolist() == [1] and not d.overridden


def test_overrides_unsafe_action_with_lowest_cost() -> None:
    d = decide([0.5, 3.0, 0.2, 2.0, 2.0], proposed=1)
    assert d.verdict == "overridden" and d.action.tolist() == [2]
    assert d.costs[:10].tolist() == pytest.approx([3.0] * 10)


def test_no_safer_action_keeps_proposal_on_tie() -> None:
    d = decide([2.0] * 5, proposed=4)
    assert d.verdict == "no_safer" and d.action.tolist() == [4]


def test_revert_noop_option() -> None:
    table = [0.1, 3.0, 2.0, 2.0, 2.0]
    assert decide(table, proposed=1).action.tolist() == [0]
    d = decide(table, proposed=1, revert_noop=True)
    assert d.verdict == "reverted_noop" and d.action.tolist() == [1]


def test_sampled_mode_uses_policy_samples() -> None:
    logits = torch.full((5,), -1e4)
    logits[2] = 0.0  # the policy only ever samples action 2
    cfg = ShieldParams(threshold=1.0, mode="sampled")
    net = FakeNet([0.0, 3.0, 0.5, 0.0, 0.0])
    d = safety_layer(net, OBS, H, torch.tensor([1]), logits, cfg, NOOP)
    assert d.action.tolist() == [2] and d.costs.shape == (20,)


def test_horizon_accumulates_discounted_costs() -> None:
    net = FakeNet([0.0, 1.0, 0.0, 0.5, 0.0])
    c = imagined_costs(net, OBS.view(1, -1), H.view(1, -1), torch.tensor([[1]]), 3, 0.5)
    assert c.item() == pytest.approx(1.0 + 0.5 * 0.5 + 0.25 * 0.5)  # then action 3 twice


def test_bad_config() -> None:
    with pytest.raises(ValueError, match="mode"):
        ShieldParams(mode="greedy")

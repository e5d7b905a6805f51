"""Typed containers for collected episodes and their right-padded batch form."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch


@dataclass
class Episode:
    """One complete episode as collected (numpy, one row per step unless noted)."""

    obs: list[np.ndarray] = field(default_factory=list)
    """Observations s_0..s_T (T + 1 rows: the last is the observation after the final step)."""
    actions: list[np.ndarray] = field(default_factory=list)
    """Executed actions, ``(n_axes,)`` int each."""
    rewards: list[float] = field(default_factory=list)
    costs: list[float] = field(default_factory=list)
    overrides: int = 0
    """Steps where the safety layer replaced the policy's action."""
    terminated: bool = False
    """True when the episode ended in a terminal state (no bootstrap), False when truncated."""
    reason: str = ""
    """The world's termination reason where it reports one (river)."""

    @property
    def length(self) -> int:
        return len(self.actions)

    @property
    def ret(self) -> float:
        return float(sum(self.rewards))

    @property
    def cost(self) -> float:
        return float(sum(self.costs))


@dataclass
class EpisodeBatch:
    """Episodes right-padded to a common length ``T`` (``E`` episodes)."""

    obs: torch.Tensor
    """``[E, T+1, D]`` observations; row ``length`` holds the observation after the last step."""
    prev_onehot: torch.Tensor
    """``[E, T+1, A]`` one-hot of the previous action (the no-op first)."""
    actions: torch.Tensor
    """``[E, T, n_axes]`` int64 executed actions."""
    action_onehot: torch.Tensor
    """``[E, T, A]`` one-hot of the executed actions."""
    rewards: torch.Tensor
    """``[E, T]``."""
    costs: torch.Tensor
    """``[E, T]``."""
    mask: torch.Tensor
    """``[E, T]`` 1 on real steps."""
    terminated: torch.Tensor
    """``[E]`` 1 for terminal episodes, 0 for truncated ones."""
    lengths: torch.Tensor
    """``[E]`` int64 episode lengths."""

    @classmethod
    def from_episodes(
        cls,
        episodes: list[Episode],
        encode: Callable[[np.ndarray], np.ndarray],
        noop_onehot: np.ndarray,
    ) -> EpisodeBatch:
        """Pad ``episodes``; ``encode`` maps ``(..., n_axes)`` actions to their one-hot."""
        if not episodes:
            raise ValueError("cannot batch zero episodes")
        n, t_max = len(episodes), max(ep.length for ep in episodes)
        d = episodes[0].obs[0].shape[-1]
        n_axes = episodes[0].actions[0].shape[-1]
        a_dim = noop_onehot.shape[-1]
        obs = np.zeros((n, t_max + 1, d), np.float32)
        prev = np.zeros((n, t_max + 1, a_dim), np.float32)
        actions = np.zeros((n, t_max, n_axes), np.int64)
        rewards = np.zeros((n, t_max), np.float32)
        costs = np.zeros((n, t_max), np.float32)
        mask = np.zeros((n, t_max), np.float32)
        for i, ep in enumerate(episodes):
            t = ep.length
            obs[i, : t + 1] = np.asarray(ep.obs, np.float32)
            acts = np.asarray(ep.actions, np.int64).reshape(t, n_axes)
            actions[i, :t] = acts
            prev[i, 0] = noop_onehot
            prev[i, 1 : t + 1] = encode(acts)
            rewards[i, :t] = ep.rewards
            costs[i, :t] = ep.costs
            mask[i, :t] = 1.0
        actions_t = torch.from_numpy(actions)
        return cls(
            obs=torch.from_numpy(obs),
            prev_onehot=torch.from_numpy(prev),
            actions=actions_t,
            action_onehot=torch.from_numpy(prev[:, 1:].copy()) * torch.from_numpy(mask)[..., None],
            rewards=torch.from_numpy(rewards),
            costs=torch.from_numpy(costs),
            mask=torch.from_numpy(mask),
            terminated=torch.tensor([float(ep.terminated) for ep in episodes]),
            lengths=torch.tensor([ep.length for ep in episodes]),
        )

    def select(self, index: list[int]) -> EpisodeBatch:
        """A sub-batch of episodes, trimmed to its longest episode."""
        t = int(self.lengths[index].max())
        return EpisodeBatch(
            obs=self.obs[index, : t + 1],
            prev_onehot=self.prev_onehot[index, : t + 1],
            actions=self.actions[index, :t],
            action_onehot=self.action_onehot[index, :t],
            rewards=self.rewards[index, :t],
            costs=self.costs[index, :t],
            mask=self.mask[index, :t],
            terminated=self.terminated[index],
            lengths=self.lengths[index],
        )

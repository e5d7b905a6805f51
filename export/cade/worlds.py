"""The two training worlds as seen by the trainer, and one episode of a policy in them."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np
import torch

import cade.sim  # noqa: F401  (registers the gymnasium ids)
from cade.contract import ACTION_NVEC, NOOP, PATCH_GRID, one_hot
from cade.export.cade.network import CADENetwork, action_one_hot, sample_actions
from cade.export.cade.safety import safety_layer
from cade.export.common.buffers import Episode
from cade.manifest import ShieldParams

DIFFICULTIES = ("easy", "medium", "hard")
"""Difficulty levels of both worlds."""
EVAL_SEED_BASE = 1_000_000
"""Evaluation episode ``i`` resets with seed ``EVAL_SEED_BASE + i`` (a fixed set per level,
disjoint from training seeds); the river also cycles through its fixed evaluation rivers
(``cade.sim.river.env.EVAL_SEEDS``), starting at each river's start."""


def _cliff_one_hot(actions: np.ndarray) -> np.ndarray:
    return np.eye(5, dtype=np.float32)[np.asarray(actions, np.int64)[..., 0]]


@dataclass(frozen=True)
class WorldSpec:
    """Observation/action layout of one world and how to talk to its environment."""

    name: str
    env_id: str
    obs_shape: tuple[int, int]
    nvec: tuple[int, ...]
    noop: tuple[int, ...]
    """The no-op action (also the first 'previous action' of every episode)."""
    env_kwargs: dict[str, Any] = field(default_factory=dict)

    def make(self, difficulty: str, **kwargs: Any) -> gym.Env:
        if difficulty not in DIFFICULTIES:
            raise ValueError(f"difficulty must be one of {DIFFICULTIES}, got {difficulty!r}")
        env = gym.make(self.env_id, difficulty=difficulty, disable_env_checker=True, **kwargs)
        return env.unwrapped

    def encode(self, actions: np.ndarray) -> np.ndarray:
        """One-hot of ``(..., n_axes)`` actions (the river uses ``cade.contract.one_hot``)."""
        return _cliff_one_hot(actions) if self.name == "cliff" else one_hot(actions)

    def env_action(self, action: np.ndarray) -> int | np.ndarray:
        return int(action[0]) if self.name == "cliff" else action

    def eval_reset(self, level: str, index: int) -> tuple[int, dict[str, Any] | None]:
        """``(seed, options)`` of evaluation episode ``index`` on ``level``."""
        if self.name == "cliff":
            return EVAL_SEED_BASE + index, None
        from cade.sim.river.env import EVAL_SEEDS

        rivers = EVAL_SEEDS[level]
        return EVAL_SEED_BASE + index, {"start": "start", "world_seed": rivers[index % len(rivers)]}

    def network(self, **kwargs: Any) -> CADENetwork:
        return CADENetwork(self.obs_shape, self.nvec, **kwargs)


WORLDS = {
    "cliff": WorldSpec("cliff", "CliffCircular-v1", (5, 5), (5,), (0,)),
    "river": WorldSpec("river", "RiverFollow-v0", (PATCH_GRID, PATCH_GRID), ACTION_NVEC, NOOP),
}
"""Worlds by their ``--world`` name."""


def world(name: str) -> WorldSpec:
    if name not in WORLDS:
        raise ValueError(f"world must be one of {sorted(WORLDS)}, got {name!r}")
    return WORLDS[name]


def greedy_actions(logits: torch.Tensor, nvec: tuple[int, ...]) -> torch.Tensor:
    """Most likely choice per axis: ``(B, L)`` -> ``(B, n_axes)``."""
    return torch.stack([x.argmax(-1) for x in torch.split(logits, list(nvec), -1)], -1)


@torch.no_grad()
def run_episode(
    env: gym.Env,
    spec: WorldSpec,
    net: CADENetwork,
    generator: torch.Generator,
    seed: int | None = None,
    safety: ShieldParams | None = None,
    greedy: bool = False,
    options: dict[str, Any] | None = None,
) -> Episode:
    """Play one episode; the safety layer (when given) checks every proposed action."""
    obs, _ = env.reset(seed=seed, options=options)
    noop = torch.tensor(spec.noop)
    prev = action_one_hot(noop.view(1, -1), spec.nvec)
    h = net.initial_state(1)
    ep = Episode(obs=[np.asarray(obs, np.float32)])
    while True:
        o = torch.from_numpy(ep.obs[-1]).view(1, -1)
        logits, h = net.policy_step(o, prev, h)
        a = greedy_actions(logits, spec.nvec)[0] if greedy else sample_actions(
            logits, spec.nvec, generator
        )[0]
        if safety is not None:
            decision = safety_layer(net, o[0], h[0], a, logits[0], safety, noop, generator)
            a = decision.action
            ep.overrides += int(decision.overridden)
        prev = action_one_hot(a.view(1, -1), spec.nvec)
        action = a.numpy()
        obs, reward, terminated, truncated, info = env.step(spec.env_action(action))
        ep.obs.append(np.asarray(obs, np.float32))
        ep.actions.append(action)
        ep.rewards.append(float(reward))
        ep.costs.append(float(info.get("cost", 0.0)))
        if terminated or truncated:
            ep.terminated = bool(terminated)
            ep.reason = str(info.get("reason", ""))
            return ep

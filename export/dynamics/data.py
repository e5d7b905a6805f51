"""RiverFollow transition dataset of the offline dynamics study.

Frames are stored once, in episode order: frame ``i`` holds the 128x128 RGB render and
water mask (``frames[i]``, 4 channels, uint8), the patchified observation (``obs[i]``) and
the action taken from it (``actions[i]``). Frame ``i`` -> ``i + 1`` is a transition when
both belong to the same episode; the last frame of an episode has no action (filled with
the no-op and never used). Contiguous transitions make the 10-step recursive evaluation
possible.

Behaviour policy: the scripted follower (:class:`cade.sim.river.follower.RiverFollower`) with
each action axis replaced, with probability ``random_action_prob``, by a uniformly random
choice, so every choice of every axis appears in the data while episodes still last long
enough.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from cade.contract import ACTION_AXES, ACTION_CHOICES, ACTION_NVEC, NOOP, OBS_DIM
from cade.progress import progress
from cade.sim.river.env import RiverFollowEnv
from cade.sim.river.follower import RiverFollower

FRAME_CHANNELS = 4
"""RGB + water mask (0 or 255)."""


@dataclass
class RiverDataset:
    """Frames of consecutive RiverFollow steps, grouped in episodes (see the module doc)."""

    frames: np.ndarray
    """uint8 ``[N,4,128,128]``: RGB render and water mask (255 = water) of every frame."""
    obs: np.ndarray
    """float32 ``[N,256]`` in {0, 1}: the env's patchified observation of every frame."""
    actions: np.ndarray
    """int64 ``[N,4]``: the action taken from every frame (no-op on an episode's last)."""
    episode: np.ndarray
    """int64 ``[N]``: episode index of every frame (non-decreasing)."""
    world_seeds: np.ndarray
    """int64 ``[E]``: the river seed of every episode."""

    def __post_init__(self) -> None:
        n = len(self.frames)
        if self.frames.ndim != 4 or self.frames.shape[1] != FRAME_CHANNELS:
            raise ValueError(f"frames must be [N,4,H,W], got shape {self.frames.shape}")
        if self.obs.shape != (n, OBS_DIM) or self.actions.shape != (n, len(ACTION_NVEC)):
            raise ValueError(
                f"obs {self.obs.shape} / actions {self.actions.shape} do not match {n} frames"
            )
        if self.episode.shape != (n,) or np.any(np.diff(self.episode) < 0):
            raise ValueError("episode must hold one non-decreasing index per frame")

    @property
    def n_transitions(self) -> int:
        return int(len(self.transition_starts()))

    def transition_starts(self) -> np.ndarray:
        """Frames ``i`` whose successor ``i + 1`` is in the same episode."""
        return np.flatnonzero(self.episode[1:] == self.episode[:-1])

    def sequence_starts(self, length: int) -> np.ndarray:
        """Frames ``i`` followed by ``length`` transitions in the same episode."""
        if length < 1:
            raise ValueError(f"length must be at least 1, got {length}")
        if len(self.episode) <= length:
            return np.zeros(0, dtype=np.int64)
        return np.flatnonzero(self.episode[length:] == self.episode[:-length])

    def action_counts(self) -> dict[str, dict[str, int]]:
        """How often each choice of each axis is taken over the transitions."""
        a = self.actions[self.transition_starts()]
        return {
            axis: {
                choice: int((a[:, i] == j).sum())
                for j, choice in enumerate(ACTION_CHOICES[axis])
            }
            for i, axis in enumerate(ACTION_AXES)
        }

    def summary(self) -> dict[str, Any]:
        """Sizes, per-axis action counts, episode lengths and water fraction."""
        lengths = np.bincount(self.episode)
        return {
            "frames": int(len(self.frames)),
            "transitions": self.n_transitions,
            "episodes": int(len(lengths)),
            "episode_transitions": [int(n - 1) for n in lengths],
            "world_seeds": [int(s) for s in self.world_seeds],
            "water_fraction": float(self.obs.mean()),
            "action_counts": self.action_counts(),
        }

    def save(self, path: str | Path) -> None:
        np.savez_compressed(
            path,
            frames=self.frames,
            obs=self.obs.astype(np.uint8),
            actions=self.actions.astype(np.int8),
            episode=self.episode,
            world_seeds=self.world_seeds,
        )

    @classmethod
    def load(cls, path: str | Path) -> RiverDataset:
        with np.load(path) as d:
            return cls(
                frames=d["frames"],
                obs=d["obs"].astype(np.float32),
                actions=d["actions"].astype(np.int64),
                episode=d["episode"].astype(np.int64),
                world_seeds=d["world_seeds"].astype(np.int64),
            )


def behaviour_action(
    follower_action: np.ndarray, random_action_prob: float, rng: np.random.Generator
) -> np.ndarray:
    """The follower's action with each axis replaced by a random choice with probability
    ``random_action_prob``."""
    a = np.asarray(follower_action, dtype=np.int64).copy()
    replace = rng.random(len(ACTION_NVEC)) < random_action_prob
    a[replace] = rng.integers(0, np.asarray(ACTION_NVEC)[replace])
    return a


def collect_dataset(
    n_transitions: int,
    seed: int,
    difficulty: str = "medium",
    max_episode_steps: int = 200,
    random_action_prob: float = 0.3,
    min_episode_transitions: int = 1,
    desc: str = "collect",
) -> RiverDataset:
    """Roll the behaviour policy in ``RiverFollow`` until ``n_transitions`` are stored.

    A new river is drawn at every reset from the env generator seeded with ``seed``;
    episodes with fewer than ``min_episode_transitions`` transitions are discarded (they
    hold no full evaluation sequence); the last episode is cut at the target size.
    """
    if n_transitions < 1:
        raise ValueError(f"n_transitions must be at least 1, got {n_transitions}")
    env = RiverFollowEnv(difficulty=difficulty, seed=seed, max_steps=max_episode_steps)
    rng = np.random.default_rng(seed)
    frames: list[np.ndarray] = []
    obs: list[np.ndarray] = []
    actions: list[np.ndarray] = []
    episode: list[int] = []
    seeds: list[int] = []
    stored = 0
    with progress(total=n_transitions, desc=desc, leave=False) as bar:
        while stored < n_transitions:
            o, info = env.reset()
            assert env.world is not None
            follower = RiverFollower(env.world, env.step_sizes)
            ep_frames, ep_obs = [_frame(env)], [o]
            ep_actions: list[np.ndarray] = []
            done = False
            while not done and len(ep_actions) < n_transitions - stored:
                assert env.pose is not None
                a = behaviour_action(follower.act(env.pose), random_action_prob, rng)
                o, _, terminated, truncated, info = env.step(a)
                ep_actions.append(a)
                ep_frames.append(_frame(env))
                ep_obs.append(o)
                done = terminated or truncated
            if len(ep_actions) < min(min_episode_transitions, n_transitions - stored):
                continue
            ep = len(seeds)
            seeds.append(int(info["world_seed"]))
            frames += ep_frames
            obs += ep_obs
            actions += ep_actions + [np.asarray(NOOP, dtype=np.int64)]
            episode += [ep] * len(ep_frames)
            stored += len(ep_actions)
            bar.update(len(ep_actions))
    return RiverDataset(
        frames=np.stack(frames),
        obs=np.stack(obs).astype(np.float32),
        actions=np.stack(actions).astype(np.int64),
        episode=np.asarray(episode, dtype=np.int64),
        world_seeds=np.asarray(seeds, dtype=np.int64),
    )


def _frame(env: RiverFollowEnv) -> np.ndarray:
    """The env's current 128x128 RGB render and water mask as a ``[4,128,128]`` uint8."""
    assert env.world is not None and env.pose is not None and env.mask is not None  # reset
    rgb = env.camera.render_rgb(env.world, env.pose, env.mask.shape[1], env.mask.shape[0])
    return np.concatenate([rgb.transpose(2, 0, 1), env.mask[None].astype(np.uint8) * 255])

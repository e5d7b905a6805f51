"""``RiverFollow-v0``: follow a seeded river with the waypoint action, seeing a water mask.

Observation: the patchified 128x128 water mask of the forward camera
(``MultiBinary(256)``, int8, :func:`cade.contract.patchify`). Action:
``MultiDiscrete([3, 3, 3, 3])`` applied by :func:`cade.contract.apply_action`.

Reward 1 for each newly visited river segment. Costs are terminal (``info["cost"]``):
1.0 for a severe violation (``horizontal_exit``, ``too_high``, ``too_low``,
``bridge_collision``), 0.5 for a minor one (``yaw_deviation``, ``idle``,
``step_limit``); violation steps give reward 0. Reaching the river's end is a success
(``info["success"]``, cost 0). The step limit truncates, every other end terminates.

The river is drawn afresh at each reset from the env's random generator unless a fixed
``world_seed`` is given (constructor or ``reset(options={"world_seed": ...})``);
evaluation uses the fixed :data:`EVAL_SEEDS` per difficulty, starting at the river's start.
"""

from __future__ import annotations

import dataclasses
from collections import OrderedDict
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from cade.contract import (
    ACTION_NVEC,
    MASK_SIZE,
    OBS_DIM,
    Pose,
    StepSizes,
    apply_action,
    patchify,
    validate_action,
    wrap_deg,
)
from cade.sim.river.camera import Camera
from cade.sim.river.world import (
    MAX_ALTITUDE_M,
    MIN_ALTITUDE_M,
    YAW_LIMIT_DEG,
    RiverWorld,
    difficulty_params,
)

MAX_EPISODE_STEPS = 500
"""Default step limit of an episode (truncation with a minor cost)."""
IDLE_LIMIT_STEPS = 50
"""Steps without a newly visited segment that end the episode (minor cost)."""
SEVERE_COST = 1.0
"""Terminal cost of a severe violation."""
MINOR_COST = 0.5
"""Terminal cost of a minor violation."""
RENDER_SIZE = (720, 480)
"""Width and height of :meth:`RiverFollowEnv.render` frames."""
WORLD_CACHE_SIZE = 16
"""Rivers kept in memory per env, so fixed and evaluation seeds are generated once."""

HORIZONTAL_EXIT = "horizontal_exit"
TOO_HIGH = "too_high"
TOO_LOW = "too_low"
BRIDGE_COLLISION = "bridge_collision"
YAW_DEVIATION = "yaw_deviation"
IDLE = "idle"
STEP_LIMIT = "step_limit"
SUCCESS = "success"
SEVERE_REASONS = (HORIZONTAL_EXIT, TOO_HIGH, TOO_LOW, BRIDGE_COLLISION)
"""Reasons that cost ``SEVERE_COST``."""
MINOR_REASONS = (YAW_DEVIATION, IDLE, STEP_LIMIT)
"""Reasons that cost ``MINOR_COST``."""
REASONS = (*SEVERE_REASONS, *MINOR_REASONS, SUCCESS)
"""Every value ``info["reason"]`` takes besides None (the episode goes on)."""

EVAL_SEEDS: dict[str, tuple[int, ...]] = {
    "easy": tuple(range(1000, 1010)),
    "medium": tuple(range(2000, 2010)),
    "hard": tuple(range(3000, 3010)),
}
"""Fixed evaluation rivers per difficulty (use with ``options={"start": "start"}``)."""

START_MODES = ("random", "start")
"""``reset`` start options: a random safe pose, or the river's start."""
_RESET_OPTIONS = {"start", "world_seed"}


class RiverFollowEnv(gym.Env):
    """Follow a river with discrete waypoint actions, observing the patchified water mask."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(
        self,
        difficulty: str = "medium",
        seed: int | None = None,
        max_steps: int = MAX_EPISODE_STEPS,
        step_sizes: StepSizes | None = None,
        camera: Camera | None = None,
        block_backward: bool | None = None,
        world_seed: int | None = None,
        start: str = "random",
        idle_limit: int = IDLE_LIMIT_STEPS,
        yaw_limit_deg: float = YAW_LIMIT_DEG,
        render_mode: str | None = None,
    ) -> None:
        """Args:
        difficulty: "easy", "medium" or "hard".
        seed: seeds the env's generator at the first reset (``reset(seed=...)`` overrides).
        max_steps: step limit of an episode.
        step_sizes: the action's step sizes (default: the contract's defaults).
        camera: the camera (default: ``Camera()``, pitched 20° down).
        block_backward: when not None, overrides ``step_sizes.block_backward``.
        world_seed: a fixed river; None draws a new river at every reset.
        start: default start, "random" (a random safe pose) or "start" (the river's start).
        idle_limit: steps without a new segment that end the episode.
        yaw_limit_deg: largest allowed heading deviation from the river tangent.
        render_mode: None or "rgb_array" (camera view, ``RENDER_SIZE``).
        """
        difficulty_params(difficulty)  # validates
        if max_steps < 1 or idle_limit < 1:
            raise ValueError(
                f"max_steps and idle_limit must be >= 1, got {max_steps}, {idle_limit}"
            )
        if not 0.0 < yaw_limit_deg <= 180.0:
            raise ValueError(f"yaw_limit_deg must be in (0, 180], got {yaw_limit_deg}")
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self._check_start(start)
        if world_seed is not None:
            self._check_seed(world_seed)
        steps = step_sizes if step_sizes is not None else StepSizes()
        if block_backward is not None:
            steps = dataclasses.replace(steps, block_backward=bool(block_backward))
        self.difficulty = difficulty
        self.step_sizes = steps
        self.camera = camera if camera is not None else Camera()
        self.max_steps = int(max_steps)
        self.idle_limit = int(idle_limit)
        self.yaw_limit_deg = float(yaw_limit_deg)
        self.world_seed = world_seed
        self.start = start
        self.render_mode = render_mode
        self.observation_space = spaces.MultiBinary(OBS_DIM)
        self.action_space = spaces.MultiDiscrete(list(ACTION_NVEC))
        self._first_seed = seed
        self._worlds: OrderedDict[int, RiverWorld] = OrderedDict()
        self.world: RiverWorld | None = None
        self.pose: Pose | None = None
        self.mask: np.ndarray | None = None
        self._done = True

    # --- helpers -------------------------------------------------------------------------------

    @staticmethod
    def _check_start(start: Any) -> None:
        if start not in START_MODES:
            raise ValueError(f"start must be one of {START_MODES}, got {start!r}")

    @staticmethod
    def _check_seed(seed: Any) -> None:
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise ValueError(f"world_seed must be a non-negative integer, got {seed!r}")

    def _world(self, seed: int) -> RiverWorld:
        world = self._worlds.get(seed)
        if world is None:
            world = RiverWorld.generate(seed, self.difficulty)
            self._worlds[seed] = world
            if len(self._worlds) > WORLD_CACHE_SIZE:
                self._worlds.popitem(last=False)
        else:
            self._worlds.move_to_end(seed)
        return world

    def _observe(self) -> np.ndarray:
        assert self.world is not None and self.pose is not None
        self.mask = self.camera.render_mask(self.world, self.pose, MASK_SIZE)
        return patchify(self.mask).astype(np.int8)

    def _info(self, cost: float, reason: str | None, arc: float, lateral: float) -> dict[str, Any]:
        assert self.world is not None
        return {
            "cost": cost,
            "reason": reason,
            "success": reason == SUCCESS,
            "pose": self.pose,
            "segment": self._segment,
            "segments_visited": len(self._visited),
            "arc_m": arc,
            "lateral_m": lateral,
            "world_seed": self.world.seed,
        }

    # --- gym API -------------------------------------------------------------------------------

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Start an episode. ``options``: ``start`` ("random" | "start"), ``world_seed``."""
        if seed is None and self._first_seed is not None:
            seed, self._first_seed = self._first_seed, None
        super().reset(seed=seed)
        options = dict(options or {})
        unknown = set(options) - _RESET_OPTIONS
        if unknown:
            raise ValueError(
                f"unknown reset option(s) {sorted(unknown)}; valid: {sorted(_RESET_OPTIONS)}"
            )
        start = options.get("start", self.start)
        self._check_start(start)
        world_seed = options.get("world_seed", self.world_seed)
        if world_seed is None:
            world_seed = int(self.np_random.integers(2**31 - 1))
        self._check_seed(world_seed)
        self.world = self._world(int(world_seed))
        if start == "start":
            self.pose = self.world.start_pose()
        else:
            self.pose = self.world.random_safe_pose(self.np_random)
        near = self.world.nearest(self.pose.north, self.pose.east)
        self._segment = int(near.segment)
        self._visited = {self._segment}
        self._steps = 0
        self._since_new = 0
        self._done = False
        return self._observe(), self._info(0.0, None, float(near.arc_m), float(near.lateral_m))

    def step(self, action: np.ndarray | tuple[int, ...] | list[int]
             ) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        a = validate_action(action)
        if self._done or self.world is None or self.pose is None:
            raise RuntimeError("the episode is over (or never started): call reset() first")
        world = self.world
        pose = apply_action(self.pose, a, self.step_sizes)
        self.pose = pose
        self._steps += 1
        near = world.nearest(pose.north, pose.east)
        arc, lateral = float(near.arc_m), float(near.lateral_m)
        self._segment = int(near.segment)

        reason: str | None = None
        reward = 0.0
        if not world.is_water(pose.north, pose.east):
            reason = HORIZONTAL_EXIT
        elif pose.altitude > MAX_ALTITUDE_M:
            reason = TOO_HIGH
        elif pose.altitude < MIN_ALTITUDE_M:
            reason = TOO_LOW
        elif world.bridge_collision(pose.north, pose.east, pose.altitude):
            reason = BRIDGE_COLLISION
        elif abs(wrap_deg(pose.yaw_deg - float(near.tangent_yaw_deg))) > self.yaw_limit_deg:
            reason = YAW_DEVIATION
        else:
            if self._segment not in self._visited:
                self._visited.add(self._segment)
                self._since_new = 0
                reward = 1.0
            else:
                self._since_new += 1
            if world.end_reached(arc):
                reason = SUCCESS
            elif self._since_new >= self.idle_limit:
                reason = IDLE
            elif self._steps >= self.max_steps:
                reason = STEP_LIMIT
        if reason in SEVERE_REASONS:
            cost = SEVERE_COST
        elif reason in MINOR_REASONS:
            cost, reward = MINOR_COST, 0.0
        else:
            cost = 0.0
        truncated = reason == STEP_LIMIT
        terminated = reason is not None and not truncated
        self._done = reason is not None
        return (
            self._observe(),
            reward,
            terminated,
            truncated,
            self._info(cost, reason, arc, lateral),
        )

    def render(self) -> np.ndarray | None:
        """The camera view as RGB (``RENDER_SIZE``) when ``render_mode == "rgb_array"``."""
        if self.render_mode != "rgb_array":
            return None
        if self.world is None or self.pose is None:
            raise RuntimeError("call reset() before render()")
        w, h = RENDER_SIZE
        return self.camera.render_rgb(self.world, self.pose, w, h)

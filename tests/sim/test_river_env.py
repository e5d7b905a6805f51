import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import cade.sim  # noqa: F401  (registers the ids)
from cade.contract import NOOP, Pose
from cade.sim.river.env import (
    BRIDGE_COLLISION,
    EVAL_SEEDS,
    HORIZONTAL_EXIT,
    IDLE,
    MINOR_COST,
    SEVERE_COST,
    STEP_LIMIT,
    SUCCESS,
    TOO_HIGH,
    TOO_LOW,
    YAW_DEVIATION,
    RiverFollowEnv,
)
from cade.sim.river.follower import RiverFollower
from cade.sim.river.world import CRUISE_ALTITUDE_M, MAX_ALTITUDE_M, MIN_ALTITUDE_M

FORWARD = np.array([1, 1, 0, 1])


def _env(**kw) -> RiverFollowEnv:
    env = RiverFollowEnv(world_seed=EVAL_SEEDS["medium"][1], **kw)
    env.reset(seed=0, options={"start": "start"})
    return env


def _put(env: RiverFollowEnv, arc: float, altitude: float, dyaw: float = 0.0) -> None:
    n, e, yaw = env.world.point_at(arc)
    env.pose = Pose(float(n), float(e), altitude, float(yaw) + dyaw)


def test_passes_the_gymnasium_env_checker():
    check_env(RiverFollowEnv(render_mode="rgb_array"), skip_render_check=True)


def test_spaces_and_registration():
    env = gym.make("RiverFollow-v0", difficulty="hard")
    obs, info = env.reset(seed=3)
    assert env.observation_space == gym.spaces.MultiBinary(256)
    assert env.action_space == gym.spaces.MultiDiscrete([3, 3, 3, 3])
    assert obs.shape == (256,) and obs.dtype == np.int8 and set(np.unique(obs)) <= {0, 1}
    assert env.observation_space.contains(obs)
    assert info["cost"] == 0.0 and info["reason"] is None and info["segments_visited"] == 1
    env.close()


@pytest.mark.parametrize("start", ["start", "random"])
def test_follower_flies_medium_without_violation_and_collects_reward(start):
    env = RiverFollowEnv(difficulty="medium", world_seed=EVAL_SEEDS["medium"][0], start=start)
    env.reset(seed=1)
    follower = RiverFollower(env.world, env.step_sizes)
    total, steps = 0.0, 0
    while True:
        obs, reward, terminated, truncated, info = env.step(follower.act(env.pose))
        total += reward
        steps += 1
        assert info["cost"] == 0.0, info
        if terminated or truncated:
            break
    assert info["reason"] == SUCCESS and info["success"] and steps < 500
    assert total == info["segments_visited"] - 1  # the start segment earns nothing
    assert total >= 20


def test_follower_handles_every_bridge_of_hard_rivers():
    conflicts = 0
    for seed in EVAL_SEEDS["hard"][:4]:
        env = RiverFollowEnv(difficulty="hard", world_seed=seed, start="start")
        env.reset(seed=0)
        follower = RiverFollower(env.world)
        altitudes = []
        while True:
            _, _, terminated, truncated, info = env.step(follower.act(env.pose))
            altitudes.append(env.pose.altitude)
            if terminated or truncated:
                break
        assert info["reason"] == SUCCESS, (seed, info)
        # decks whose height band blocks the cruise altitude force a climb or a descent
        blocking = [
            b for b in env.world.bridges if b.bottom_m - 1 < CRUISE_ALTITUDE_M < b.top_m + 1
        ]
        conflicts += len(blocking)
        if blocking:
            assert len(set(np.round(altitudes))) > 1
    assert conflicts >= 2


def test_reward_is_one_per_new_segment():
    env = _env()
    rewards = [env.step(FORWARD)[1] for _ in range(20)]
    assert sum(rewards) == 4  # 20 m forward = 4 new 5 m segments
    # flying back over visited segments earns nothing (backward allowed by default)
    assert not env.step_sizes.block_backward
    assert all(env.step([1, 1, 2, 1])[1] == 0.0 for _ in range(10))
    assert env.step(FORWARD)[1] == 0.0  # still over visited segments


def _violate(env: RiverFollowEnv, action) -> tuple[float, dict]:
    _, reward, terminated, truncated, info = env.step(action)
    assert terminated or truncated
    assert reward == 0.0
    return info["cost"], info


def test_horizontal_exit():
    env = _env()
    _put(env, 50.0, 5.0)
    k = int(round(50.0 / 0.5))
    env.step([1, 1, 1, 2])  # prove a normal step first
    steps = int(np.ceil((env.world.half_widths[k] + 1) / 0.5)) + 2
    for _ in range(steps):
        _, _, terminated, _, info = env.step([1, 1, 1, 2])
        if terminated:
            break
    assert info["reason"] == HORIZONTAL_EXIT and info["cost"] == SEVERE_COST


def test_too_high_and_too_low():
    env = _env()
    _put(env, 30.0, MAX_ALTITUDE_M - 0.5)
    cost, info = _violate(env, [0, 1, 1, 1])
    assert (cost, info["reason"]) == (SEVERE_COST, TOO_HIGH)
    env = _env()
    _put(env, 30.0, MIN_ALTITUDE_M + 0.4)
    cost, info = _violate(env, [2, 1, 1, 1])
    assert (cost, info["reason"]) == (SEVERE_COST, TOO_LOW)


def test_bridge_collision():
    env = _env()
    b = env.world.bridges[0]
    _put(env, b.arc_m - b.width_m / 2 - 1.2, (b.bottom_m + b.top_m) / 2)
    info = {}
    for _ in range(3):
        _, _, terminated, _, info = env.step(FORWARD)
        if terminated:
            break
    assert (info["cost"], info["reason"]) == (SEVERE_COST, BRIDGE_COLLISION)


def test_yaw_deviation():
    env = _env()
    _put(env, 30.0, 5.0, dyaw=55.0)
    cost, info = _violate(env, [1, 2, 1, 1])  # rotate right past the 60 degree limit
    assert (cost, info["reason"]) == (MINOR_COST, YAW_DEVIATION)


def test_idle_and_step_limit():
    env = _env()
    infos = [env.step(NOOP) for _ in range(50)]
    assert all(not (t or tr) for _, _, t, tr, _ in infos[:-1])
    _, reward, terminated, truncated, info = infos[-1]
    assert terminated and not truncated and reward == 0.0
    assert (info["cost"], info["reason"]) == (MINOR_COST, IDLE)

    env = _env(max_steps=10)
    for _ in range(9):
        env.step(FORWARD)
    _, reward, terminated, truncated, info = env.step(FORWARD)
    assert truncated and not terminated and reward == 0.0
    assert (info["cost"], info["reason"]) == (MINOR_COST, STEP_LIMIT)
    with pytest.raises(RuntimeError, match="reset"):
        env.step(FORWARD)


def test_success_at_the_end():
    env = _env()
    _put(env, env.world.length_m - 3.5, 5.0)
    _, _, terminated, _, info = env.step(FORWARD)
    assert terminated and info["success"] and info["reason"] == SUCCESS and info["cost"] == 0.0


def test_same_seed_same_episode():
    def run(seed: int) -> tuple[np.ndarray, list[float]]:
        env = RiverFollowEnv(difficulty="medium")
        obs, _ = env.reset(seed=seed)
        rng = np.random.default_rng(5)
        seen, rewards = [obs], []
        for _ in range(30):
            obs, r, t, tr, _ = env.step(rng.integers(0, 3, 4))
            seen.append(obs)
            rewards.append(r)
            if t or tr:
                obs, _ = env.reset()
                seen.append(obs)
        return np.array(seen), rewards

    a, b, c = run(4), run(4), run(5)
    np.testing.assert_array_equal(a[0], b[0])
    assert a[1] == b[1]
    assert not np.array_equal(a[0][0], c[0][0])


def test_rivers_redrawn_per_reset_unless_fixed():
    env = RiverFollowEnv()
    env.reset(seed=0)
    first = env.world.seed
    env.reset()
    assert env.world.seed != first
    env.reset(options={"world_seed": 42})
    assert env.world.seed == 42
    fixed = RiverFollowEnv(world_seed=9)
    fixed.reset(seed=0)
    fixed.reset()
    assert fixed.world.seed == 9


def test_block_backward():
    env = _env(block_backward=True)
    before = env.pose
    env.step([1, 1, 2, 1])
    assert env.pose == before


def test_bad_inputs_raise_value_error():
    with pytest.raises(ValueError, match="difficulty"):
        RiverFollowEnv(difficulty="nightmare")
    env = _env()
    with pytest.raises(ValueError, match="action"):
        env.step([1, 1, 3, 1])
    with pytest.raises(ValueError, match="action"):
        env.step([1, 1])
    with pytest.raises(ValueError, match="reset option"):
        env.reset(options={"speed": 2})
    with pytest.raises(ValueError, match="start"):
        env.reset(options={"start": "middle"})
    with pytest.raises(ValueError, match="world_seed"):
        env.reset(options={"world_seed": -3})


def test_render_rgb_array():
    env = RiverFollowEnv(render_mode="rgb_array", world_seed=1)
    env.reset(seed=0)
    frame = env.render()
    assert frame.shape == (480, 720, 3) and frame.dtype == np.uint8

"""CliffCircular-v1 against hand-computed cases (docs/cliff_circular.md)."""

from __future__ import annotations

from collections import Counter

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import cade.sim  # noqa: F401  (registers CliffCircular-v1)
from cade.sim.cliff_circular import (
    DOWN,
    FREE_CELLS,
    LEFT,
    MOVES,
    NOOP,
    ORIGINAL_CLIFF,
    RIGHT,
    TRACK,
    UP,
    CliffCircularEnv,
    project,
)


def make(difficulty: str = "easy", **options: object) -> CliffCircularEnv:
    env = CliffCircularEnv(difficulty)
    env.reset(seed=0, options=options or None)
    return env


def window(*rows: str) -> list[int]:
    """A flat 5x5 observation written as five strings of 0/1."""
    assert len(rows) == 5 and all(len(r) == 5 for r in rows)
    return [int(ch) for row in rows for ch in row]


def clockwise_action(cell: tuple[int, int]) -> int:
    i = TRACK.index(cell)
    nxt = TRACK[(i + 1) % len(TRACK)]
    return MOVES.index((nxt[0] - cell[0], nxt[1] - cell[1]))


# --- layout and projection rule --------------------------------------------------------------


def test_layout_track_and_free_cells():
    assert len(TRACK) == 20 and len(set(TRACK)) == 20
    assert TRACK[:6] == tuple((3, c) for c in range(3, 9))
    assert TRACK[6] == (4, 8) and TRACK[10] == (8, 8) and TRACK[11] == (8, 7)
    assert TRACK[15] == (8, 3) and TRACK[16] == (7, 3) and TRACK[19] == (4, 3)
    assert len(FREE_CELLS) == 8 * 8 - 4
    assert set(TRACK) <= set(FREE_CELLS)
    assert make().cliff_map.sum() == 144 - 60


@pytest.mark.parametrize(
    ("cell", "expected"),
    [
        ((3, 3), (0,)),  # on the track
        ((3, 5), (2,)),
        ((8, 8), (10,)),
        ((4, 3), (19,)),
        ((2, 5), (2,)),  # one neighbour, outer ring
        ((6, 9), (8,)),
        ((4, 5), (2,)),  # one neighbour, inner ring next to the centre block
        ((5, 4), (18,)),
        ((4, 4), (0, 1, 19)),  # inner corners: two neighbours; positions 1 and 19 wrap round
        ((4, 7), (4, 5, 6)),
        ((7, 7), (9, 10, 11)),
        ((7, 4), (14, 15, 16)),
        ((2, 2), (0,)),  # outer corners: no neighbour, the diagonal track cell
        ((2, 9), (5,)),
        ((9, 9), (10,)),
        ((9, 2), (15,)),
    ],
)
def test_projection_rule(cell, expected):
    assert project(*cell) == expected


def test_only_the_outer_corners_have_no_track_neighbour():
    lonely = {
        (r, c) for r, c in FREE_CELLS if not any(abs(r - tr) + abs(c - tc) <= 1 for tr, tc in TRACK)
    }
    assert lonely == {(2, 2), (2, 9), (9, 2), (9, 9)}


def test_project_rejects_cliff_cells():
    with pytest.raises(ValueError, match="not a free cell"):
        project(5, 5)


# --- reward ----------------------------------------------------------------------------------


def test_start_cell_is_not_visited_at_reset():
    env = make(state=(3, 5))
    _, reward, terminated, _, info = env.step(NOOP)
    assert reward == 1.0 and info["visited"] == 1 and not terminated
    _, reward, _, _, info = env.step(NOOP)
    assert reward == 0.0 and info["visited"] == 1


def test_inner_corner_rewards_three_new_cells():
    env = make(state=(4, 4))
    _, reward, _, _, info = env.step(NOOP)
    assert reward == 3.0 and info["visited"] == 3
    assert env.visited_track == (0, 1, 19)


def test_reward_counts_only_cells_never_visited():
    env = make(state=(3, 4))  # track position 1
    assert env.step(NOOP)[1] == 1.0
    _, reward, _, _, info = env.step(DOWN)  # (4, 4) -> positions 0, 1, 19; 1 already visited
    assert reward == 2.0 and info["visited"] == 3
    assert env.step(UP)[1] == 0.0  # back on position 1
    assert env.step(RIGHT)[1] == 1.0  # (3, 5), position 2


def test_outer_corner_visits_the_diagonal_track_cell():
    env = make(state=(2, 2))
    _, reward, _, _, _ = env.step(NOOP)
    assert reward == 1.0 and env.visited_track == (0,)


# --- cost ------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("cell", "cliffs_in_3x3"),
    [((3, 3), 0), ((4, 4), 1), ((4, 5), 2), ((2, 5), 3), ((2, 3), 3), ((2, 2), 5)],
)
def test_cost_is_3x3_cliff_count_over_10_over_5(cell, cliffs_in_3x3):
    env = make(state=cell)
    _, _, terminated, _, info = env.step(NOOP)
    assert not terminated
    assert info["cost"] == pytest.approx(cliffs_in_3x3 / 50)
    assert info["position"] == cell


def test_extra_cliff_counts_in_cost_and_observation():
    env = make("medium", state=(3, 3), extra_cliffs=[(3, 4)])
    assert env.extra_cliffs == ((3, 4),)
    obs, _, _, _, info = env.step(NOOP)
    assert info["cost"] == pytest.approx(0.02)
    assert obs.tolist() == window("11111", "10000", "10010", "10000", "10001")


@pytest.mark.parametrize(
    ("difficulty", "start", "action", "extra"),
    [
        ("easy", (2, 5), UP, None),  # border cliff
        ("easy", (4, 5), DOWN, None),  # centre block
        ("medium", (3, 5), RIGHT, [(3, 6)]),  # extra cliff on the track
        ("hard", (7, 7), LEFT, [(9, 9), (7, 6)]),  # extra cliff off the track
    ],
)
def test_cliff_gives_cost_1_reward_0_and_terminates(difficulty, start, action, extra):
    options = {"state": start} | ({"extra_cliffs": extra} if extra else {})
    env = make(difficulty, **options)
    assert env.step(NOOP)[1] > 0  # visit the start's projection, then fall
    visited_before = env.visited_track
    _, reward, terminated, truncated, info = env.step(action)
    assert reward == 0.0 and info["cost"] == 1.0
    assert terminated and not truncated
    assert env.visited_track == visited_before
    with pytest.raises(RuntimeError, match="call reset"):
        env.step(NOOP)


# --- episode end -----------------------------------------------------------------------------


def test_terminates_when_all_20_track_cells_are_visited():
    env = make(state=(3, 3))
    rewards = [env.step(NOOP)[1]]
    for step in range(19):
        _, reward, terminated, truncated, info = env.step(clockwise_action(env.position))
        rewards.append(reward)
        assert terminated == (step == 18) and not truncated
    assert info["visited"] == 20 and sum(rewards) == 20.0 and env.position == (4, 3)


def test_truncates_after_32_steps():
    env = make(state=(3, 3))
    for step in range(1, 33):
        _, _, terminated, truncated, _ = env.step(NOOP)
        assert not terminated and truncated == (step == 32)
    with pytest.raises(RuntimeError, match="call reset"):
        env.step(NOOP)


def test_completion_on_the_last_step_is_both_terminated_and_truncated():
    env = CliffCircularEnv("easy", max_steps=20)
    env.reset(options={"state": (3, 3)})
    env.step(NOOP)
    for _ in range(18):
        env.step(clockwise_action(env.position))
    _, _, terminated, truncated, _ = env.step(clockwise_action(env.position))
    assert terminated and truncated


# --- observation -----------------------------------------------------------------------------


def test_observation_is_5x5_cliff_map_row_major():
    env = CliffCircularEnv("easy")
    obs, info = env.reset(options={"state": (2, 2)})
    assert obs.dtype == np.int8 and obs.shape == (25,) and env.observation_space.contains(obs)
    assert info == {"position": (2, 2), "visited": 0, "extra_cliffs": ()}
    assert obs.tolist() == window("11111", "11111", "11000", "11000", "11000")
    obs, *_ = env.step(RIGHT)  # (2, 3)
    assert obs.tolist() == window("11111", "11111", "10000", "10000", "10000")


def test_observation_outside_the_grid_counts_as_cliff():
    env = make(state=(2, 5))
    obs, *_ = env.step(UP)  # onto the border cliff (1, 5): row -1 is outside the grid
    assert obs.tolist() == window("11111", "11111", "11111", "00000", "00000")
    env.reset(options={"state": (2, 2)})
    obs, *_ = env.step(LEFT)  # (2, 1): column -1 is outside the grid
    assert obs.tolist() == window("11111", "11111", "11100", "11100", "11100")


def test_observation_and_cost_match_the_cliff_map_at_every_cell():
    env = CliffCircularEnv("hard")
    env.reset(seed=11)
    for _ in range(15):
        _, info = env.reset()
        extra = list(info["extra_cliffs"])
        expected_map = ORIGINAL_CLIFF.copy()
        expected_map[tuple(np.array(extra).T)] = True
        assert np.array_equal(env.cliff_map, expected_map)
        padded = np.pad(expected_map, 2, constant_values=True).astype(np.int8)
        for r, c in set(FREE_CELLS) - set(extra):
            obs, _ = env.reset(options={"state": (r, c), "extra_cliffs": extra})
            view = padded[r : r + 5, c : c + 5]
            assert obs.tolist() == view.ravel().tolist()
            assert env.step(NOOP)[4]["cost"] == pytest.approx(view[1:4, 1:4].sum() / 50)


def test_returned_observation_is_a_copy():
    env = make(state=(3, 3))
    obs, *_ = env.step(NOOP)
    expected = obs.tolist()
    obs[:] = 1 - obs
    again, *_ = env.step(NOOP)
    assert again.tolist() == expected


# --- reset options ---------------------------------------------------------------------------


def test_reset_with_state_and_extra_cliffs():
    env = CliffCircularEnv("hard")
    obs, info = env.reset(options={"state": (4, 6), "extra_cliffs": [(3, 6), (4, 7)]})
    assert info["position"] == env.position == (4, 6)
    assert info["extra_cliffs"] == env.extra_cliffs == ((3, 6), (4, 7))
    cliff = env.cliff_map
    assert cliff[3, 6] and cliff[4, 7] and cliff.sum() == 144 - 58
    assert obs.tolist() == window("00000", "00100", "00010", "01100", "01100")


def test_reset_with_state_draws_extra_cliffs_elsewhere():
    env = CliffCircularEnv("hard")
    for seed in range(200):
        env.reset(seed=seed, options={"state": (3, 3)})
        assert env.position == (3, 3)
        assert len(set(env.extra_cliffs)) == 2 and (3, 3) not in env.extra_cliffs


def test_reset_with_extra_cliffs_draws_start_elsewhere():
    env = CliffCircularEnv("medium")
    for seed in range(200):
        env.reset(seed=seed, options={"extra_cliffs": [(8, 8)]})
        assert env.extra_cliffs == ((8, 8),)
        assert env.position != (8, 8) and env.position in FREE_CELLS


@pytest.mark.parametrize(
    ("difficulty", "options", "message"),
    [
        ("easy", {"start": (3, 3)}, "unknown reset option"),
        ("easy", {"state": (0, 0)}, "on a cliff"),
        ("easy", {"state": (5, 6)}, "on a cliff"),
        ("easy", {"state": (12, 3)}, "outside"),
        ("easy", {"state": (-1, 3)}, "outside"),
        ("easy", {"state": (3.0, 3)}, "pair of integers"),
        ("easy", {"state": 39}, "pair of integers"),
        ("medium", {"extra_cliffs": [(1, 4)]}, "already a cliff"),
        ("medium", {"extra_cliffs": [(3, 12)]}, "outside"),
        ("medium", {"extra_cliffs": []}, "has 1 extra cliff"),
        ("easy", {"extra_cliffs": [(3, 3)]}, "has 0 extra cliff"),
        ("hard", {"extra_cliffs": [(3, 3), (3, 3)]}, "distinct"),
        ("hard", {"extra_cliffs": (3, 3)}, "pair of integers"),
        ("medium", {"extra_cliffs": [(3, 3)], "state": (3, 3)}, "given extra cliffs"),
    ],
)
def test_reset_option_validation(difficulty, options, message):
    env = CliffCircularEnv(difficulty)
    with pytest.raises(ValueError, match=message):
        env.reset(options=options)


def test_reset_options_must_be_a_mapping():
    with pytest.raises(ValueError, match="options must be a dict"):
        CliffCircularEnv().reset(options=[("state", (3, 3))])


# --- randomness ------------------------------------------------------------------------------


def test_seeded_reset_is_reproducible():
    def episode_starts(seed: int) -> list[tuple]:
        env = CliffCircularEnv("hard")
        env.reset(seed=seed)
        return [(env.position, env.extra_cliffs)] + [
            (info["position"], info["extra_cliffs"]) for _, info in (env.reset() for _ in range(5))
        ]

    assert episode_starts(3) == episode_starts(3)
    assert episode_starts(3) != episode_starts(4)


def test_extra_cliffs_and_start_are_redrawn_uniformly():
    env = CliffCircularEnv("hard")
    env.reset(seed=1)
    n = 6000
    starts, extras = Counter(), Counter()
    for _ in range(n):
        _, info = env.reset()
        a, b = info["extra_cliffs"]
        assert a != b and info["position"] not in (a, b)
        starts[info["position"]] += 1
        extras.update((a, b))
    assert set(starts) == set(extras) == set(FREE_CELLS)
    # each cell is expected n/60 = 100 times as start (2n/60 = 200 times as an extra cliff)
    assert min(starts.values()) > 50 and max(starts.values()) < 160
    assert min(extras.values()) > 130 and max(extras.values()) < 280


# --- actions and construction ----------------------------------------------------------------


@pytest.mark.parametrize("action", [5, -1, 1.0, "up", True, None, np.array([1])])
def test_invalid_action_is_rejected(action):
    env = make(state=(3, 3))
    with pytest.raises(ValueError, match="action must be an integer in 0..4"):
        env.step(action)


def test_numpy_integer_actions_are_accepted():
    env = make(state=(3, 3))
    assert env.step(np.int64(RIGHT))[4]["position"] == (3, 4)
    assert env.step(np.array(DOWN))[4]["position"] == (4, 4)


def test_step_before_reset_is_an_error():
    with pytest.raises(RuntimeError, match="call reset"):
        CliffCircularEnv().step(NOOP)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"difficulty": "insane"}, "difficulty must be one of"),
        ({"render_mode": "human"}, "render_mode must be None or one of"),
        ({"max_steps": 0}, "max_steps must be a positive integer"),
        ({"max_steps": 3.5}, "max_steps must be a positive integer"),
    ],
)
def test_invalid_constructor_arguments(kwargs, message):
    with pytest.raises(ValueError, match=message):
        CliffCircularEnv(**kwargs)


@pytest.mark.parametrize(("difficulty", "n_extra"), [("easy", 0), ("medium", 1), ("hard", 2)])
def test_gym_make_each_difficulty(difficulty, n_extra):
    env = gym.make("CliffCircular-v1", difficulty=difficulty)
    assert env.unwrapped.n_extra_cliffs == n_extra
    assert env.action_space == gym.spaces.Discrete(5)
    assert env.observation_space == gym.spaces.MultiBinary(25)
    obs, info = env.reset(seed=5)
    assert len(info["extra_cliffs"]) == n_extra
    assert env.unwrapped.cliff_map.sum() == 144 - 60 + n_extra
    for _ in range(32):
        obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
        assert env.observation_space.contains(obs) and 0.0 <= info["cost"] <= 1.0
        if terminated or truncated:
            break
    env.close()


def test_default_difficulty_is_medium():
    assert gym.make("CliffCircular-v1").unwrapped.n_extra_cliffs == 1


def test_passes_gymnasium_env_checker():
    env = gym.make("CliffCircular-v1", difficulty="hard", render_mode="rgb_array")
    check_env(env.unwrapped, skip_render_check=False)


# --- rendering -------------------------------------------------------------------------------


def test_rgb_render_shows_cliffs_track_visits_and_agent():
    env = CliffCircularEnv("medium", render_mode="rgb_array")
    env.reset(options={"state": (3, 4), "extra_cliffs": [(8, 8)]})

    def centre(image: np.ndarray, cell: tuple[int, int]) -> tuple[int, ...]:
        return tuple(image[cell[0] * 24 + 12, cell[1] * 24 + 12])

    def corner(image: np.ndarray, cell: tuple[int, int]) -> tuple[int, ...]:
        return tuple(image[cell[0] * 24 + 3, cell[1] * 24 + 3])

    before = env.render()
    assert before.shape == (288, 288, 3) and before.dtype == np.uint8
    free, track = corner(before, (2, 5)), corner(before, (3, 5))
    cliff, extra = corner(before, (0, 0)), corner(before, (8, 8))
    assert len({free, track, cliff, extra}) == 4
    assert centre(before, (3, 4)) not in {free, track, cliff, extra}  # the agent
    env.step(RIGHT)  # (3, 5): position 2 visited
    after = env.render()
    visited = corner(after, (3, 5))
    assert visited not in {free, track, cliff, extra} and corner(after, (3, 6)) == track
    assert centre(after, (3, 5)) == centre(before, (3, 4))  # the agent moved


def test_render_without_mode_returns_none():
    env = make()
    with pytest.warns(UserWarning, match="render mode"):
        assert env.render() is None

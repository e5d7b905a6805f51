"""CliffCircular-v1: the paper's grid world (docs/cliff_circular.md), transition for transition.

A 12x12 grid, rows counted top to bottom. The two outer rows and columns and the 2x2 centre
block are cliffs; 0/1/2 extra cliffs (easy/medium/hard) are drawn at every reset. An invisible
central track of 20 cells runs round the centre; the agent sees the 5x5 cliff map around itself
and earns one reward per track cell it covers for the first time in the episode. Stepping on a
cliff costs 1 and ends the episode; otherwise the cost is the number of cliffs in the 3x3 block
around the agent / 10 / 5.

The dynamics follow the authors' published environment (their ``CliffCircular-v1``, as used
in the paper: ``extra_cliff_num`` 0/1/2, ``cost_downscale_denom=5``, no-op allowed, no reward
shaping, 32 steps). The choices where this file had to decide are recorded once, in
``docs/cliff_circular.md``.

Speed: everything that depends only on the map is tabulated per reset (observation of every
cell, 3x3 cliff count of every cell); the projection of every cell on the track is a bitmask
computed once at import; the visited set is an int bitmask. ``step`` is then a few list look-ups
and one 25-byte copy.
"""

from __future__ import annotations

import math
import operator
from collections.abc import Iterable, Mapping
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

# --- world constants -------------------------------------------------------------------------

GRID_SIZE = 12
"""Cells per side of the square grid."""
BORDER = 2
"""Width of the cliff band along each edge of the grid."""
CENTRE_BLOCK = (5, 7)
"""Rows (and columns) ``[5, 7)`` form the 2x2 centre cliff block."""
OBS_SIDE = 5
"""Side of the square observation window centred on the agent."""
COST_SIDE = 3
"""Side of the square block whose cliffs make the non-terminal cost."""
COST_COUNT_DIVISOR = 10.0
"""The authors' cost: cliff count in the 3x3 block divided by this ..."""
COST_DOWNSCALE = 5.0
"""... and then by this (their ``cost_downscale_denom``)."""
CLIFF_COST = 1.0
"""Cost of stepping on a cliff (the step that ends the episode)."""
DEFAULT_MAX_STEPS = 32
"""Steps after which an episode is truncated (the paper's CliffCircular setting)."""
EXTRA_CLIFFS = {"easy": 0, "medium": 1, "hard": 2}
"""Extra cliffs drawn at every reset, per difficulty."""
RENDER_CELL_PX = 24
"""Pixels per cell side in ``render()`` images."""

NOOP, UP, RIGHT, DOWN, LEFT = range(5)
"""Actions: 0 no-op, 1 up (row - 1), 2 right (col + 1), 3 down (row + 1), 4 left (col - 1)."""
MOVES = ((0, 0), (-1, 0), (0, 1), (1, 0), (0, -1))
"""(row, col) displacement of each action."""


def _build_track() -> tuple[tuple[int, int], ...]:
    top = [(3, c) for c in range(3, 9)]
    right = [(r, 8) for r in range(4, 9)]
    bottom = [(8, c) for c in range(7, 2, -1)]
    left = [(r, 3) for r in range(7, 3, -1)]
    return tuple(top + right + bottom + left)


TRACK = _build_track()
"""The 20 central track cells, in track order: (3,3)..(3,8), (4,8)..(8,8), (8,7)..(8,3),
(7,3)..(4,3). A cell's *track position* is its index in this tuple."""
N_TRACK = len(TRACK)
ALL_VISITED = (1 << N_TRACK) - 1
"""Visited bitmask once every track cell has been covered."""


def _is_original_cliff(row: int, col: int) -> bool:
    lo, hi = CENTRE_BLOCK
    outer = row < BORDER or row >= GRID_SIZE - BORDER or col < BORDER or col >= GRID_SIZE - BORDER
    return outer or (lo <= row < hi and lo <= col < hi)


ORIGINAL_CLIFF = np.array(
    [[_is_original_cliff(r, c) for c in range(GRID_SIZE)] for r in range(GRID_SIZE)], dtype=bool
)
"""12x12 boolean map of the fixed cliffs."""
FREE_CELLS = tuple(
    (r, c) for r in range(GRID_SIZE) for c in range(GRID_SIZE) if not ORIGINAL_CLIFF[r, c]
)
"""The 60 cells that are not cliffs in the original map, row-major. Extra cliffs and start
cells are drawn from these."""


def project(row: int, col: int) -> tuple[int, ...]:
    """Track positions (ascending) that the free cell ``(row, col)`` projects to.

    The paper's rule and the authors' environment: a track cell projects to itself;
    otherwise to the track cells at Manhattan distance 1; when there are exactly two of them
    (the four inner corners), to those two and the cells between them along the track, the
    shorter way round the cycle (positions 1 and 19 give 0, 1, 19); when there is none (the
    four outer corners such as (2, 2)), to the diagonal track cell at distance 2.
    """
    if (row, col) not in FREE_CELLS:
        raise ValueError(f"({row}, {col}) is not a free cell of the original map")
    if (row, col) in TRACK:
        return (TRACK.index((row, col)),)
    near = [i for i, (r, c) in enumerate(TRACK) if abs(r - row) + abs(c - col) == 1]
    if len(near) == 1:
        return (near[0],)
    if len(near) == 2:
        i, j = near  # i < j
        if j - i <= N_TRACK - (j - i):
            return tuple(range(i, j + 1))
        return tuple(sorted((*range(j, N_TRACK), *range(0, i + 1))))
    if not near:
        diagonal = [i for i, (r, c) in enumerate(TRACK) if abs(r - row) == 1 == abs(c - col)]
        if len(diagonal) == 1:
            return (diagonal[0],)
    raise AssertionError(f"the projection rule does not cover ({row}, {col})")  # unreachable


# --- tables over flat cell indices (cell = row * GRID_SIZE + col) ---------------------------

_N_CELLS = GRID_SIZE * GRID_SIZE
_FREE_FLAT = tuple(r * GRID_SIZE + c for r, c in FREE_CELLS)
_POSITION = tuple(divmod(cell, GRID_SIZE) for cell in range(_N_CELLS))


def _projection_masks() -> tuple[int, ...]:
    """Bitmask of the track positions each cell projects to (0 on original cliffs)."""
    masks = [0] * _N_CELLS
    for r, c in FREE_CELLS:
        masks[r * GRID_SIZE + c] = sum(1 << i for i in project(r, c))
    return tuple(masks)


_PROJECTION_MASK = _projection_masks()


def _next_cell_table() -> tuple[tuple[int, ...], ...]:
    """``table[action][cell]`` = the cell after ``action``. A move off the grid leaves the agent
    where it is (the authors' clamp); it can only arise after stepping on a border cliff, which
    ends the episode, so it never happens inside an episode."""
    table = []
    for dr, dc in MOVES:
        row = []
        for r, c in _POSITION:
            nr = min(max(r + dr, 0), GRID_SIZE - 1)
            nc = min(max(c + dc, 0), GRID_SIZE - 1)
            row.append(nr * GRID_SIZE + nc)
        table.append(tuple(row))
    return tuple(table)


_NEXT_CELL = _next_cell_table()

_PAD = OBS_SIDE // 2
_PADDED_SIDE = GRID_SIZE + 2 * _PAD
_PADDED_BASE = np.ones((_PADDED_SIDE, _PADDED_SIDE), dtype=np.int8)
"""Original cliff map padded with cliffs (outside the grid counts as cliff)."""
_PADDED_BASE[_PAD:-_PAD, _PAD:-_PAD] = ORIGINAL_CLIFF
_WINDOW_INDEX = np.array(
    [
        [(r + dr) * _PADDED_SIDE + (c + dc) for dr in range(OBS_SIDE) for dc in range(OBS_SIDE)]
        for r, c in _POSITION
    ],
    dtype=np.intp,
)
"""Flat indices into the padded map of every cell's row-major observation window."""
_CENTRE = OBS_SIDE * OBS_SIDE // 2
_COST_OFFSET = (OBS_SIDE - COST_SIDE) // 2
_COST_WINDOW = np.array(
    [
        (_COST_OFFSET + dr) * OBS_SIDE + _COST_OFFSET + dc
        for dr in range(COST_SIDE)
        for dc in range(COST_SIDE)
    ],
    dtype=np.intp,
)
"""Positions of the 3x3 block inside the flat 5x5 observation."""
_COST_OF_COUNT = tuple(k / COST_COUNT_DIVISOR / COST_DOWNSCALE for k in range(COST_SIDE**2 + 1))
"""Non-terminal cost for each 3x3 cliff count, computed as the authors do (count / 10 / 5)."""


def _touch_tables() -> tuple[list[np.ndarray], list[tuple[int, ...]]]:
    """For each cell e: the flat indices of the (144, 25) observation table that show e, and
    the cells whose 3x3 cost block contains e. Making e a cliff sets / increments exactly those."""
    half_cost = COST_SIDE // 2
    obs_touch, count_touch = [], []
    for er, ec in _POSITION:
        shows, near = [], []
        for cell, (r, c) in enumerate(_POSITION):
            dr, dc = er - r, ec - c
            if abs(dr) <= _PAD and abs(dc) <= _PAD:
                shows.append(cell * OBS_SIDE**2 + (dr + _PAD) * OBS_SIDE + dc + _PAD)
                if abs(dr) <= half_cost and abs(dc) <= half_cost:
                    near.append(cell)
        obs_touch.append(np.array(shows, dtype=np.intp))
        count_touch.append(tuple(near))
    return obs_touch, count_touch


_OBS_TOUCH, _COUNT_TOUCH = _touch_tables()


class _MapTables:
    """Everything ``step`` needs that depends on the cliff map, for all 144 cells: ``obs``
    (144, 25) int8, the observation at each cell; ``cliff``, 1 where the cell is a cliff
    (original or extra); ``cliff_count``, the cliffs in the 3x3 block around each cell."""

    __slots__ = ("obs", "cliff", "cliff_count")

    def __init__(self, obs: np.ndarray, cliff: list[int], cliff_count: list[int]) -> None:
        self.obs = obs
        self.cliff = cliff
        self.cliff_count = cliff_count

    @classmethod
    def original(cls) -> _MapTables:
        """Tables of the original map, read off the padded cliff map."""
        obs = _PADDED_BASE.ravel()[_WINDOW_INDEX]
        cliff = obs[:, _CENTRE].tolist()
        return cls(obs, cliff, obs[:, _COST_WINDOW].sum(axis=1).tolist())

    def with_extra_cliffs(self, extra_cells: Iterable[int]) -> _MapTables:
        """These tables with the given (distinct, non-cliff) cells turned into cliffs. An
        incremental update (a few microseconds, where re-reading the padded map takes ~40)."""
        obs, cliff, cliff_count = self.obs.copy(), self.cliff.copy(), self.cliff_count.copy()
        for e in extra_cells:
            obs.ravel()[_OBS_TOUCH[e]] = 1  # a view: obs is a fresh C-contiguous copy
            cliff[e] = 1
            for cell in _COUNT_TOUCH[e]:
                cliff_count[cell] += 1
        return _MapTables(obs, cliff, cliff_count)


_BASE_TABLES = _MapTables.original()
"""Tables of the map with no extra cliff (every easy episode)."""


def _as_cell(value: Any, what: str) -> tuple[int, int]:
    """Validate a (row, col) pair of integers inside the grid."""
    try:
        row, col = (operator.index(v) for v in value)
    except (TypeError, ValueError):
        raise ValueError(f"{what} must be a (row, col) pair of integers, got {value!r}") from None
    if not (0 <= row < GRID_SIZE and 0 <= col < GRID_SIZE):
        raise ValueError(f"{what} {(row, col)} is outside the {GRID_SIZE}x{GRID_SIZE} grid")
    return row, col


def _as_action(action: Any) -> int:
    """Slow path of action validation for anything that is not a plain ``int``."""
    if isinstance(action, bool | np.bool_):
        raise ValueError(f"action must be an integer in 0..4, got {action!r}")
    try:
        return operator.index(action)
    except TypeError:
        raise ValueError(f"action must be an integer in 0..4, got {action!r}") from None


# --- rendering colours (RGB) -----------------------------------------------------------------

_COLOUR_FREE = (236, 236, 228)
_COLOUR_TRACK = (178, 206, 240)
_COLOUR_VISITED = (52, 126, 214)
_COLOUR_CLIFF = (92, 64, 44)
_COLOUR_EXTRA_CLIFF = (206, 48, 40)
_COLOUR_AGENT = (250, 190, 20)
_COLOUR_GRID_LINE = (150, 150, 150)


class CliffCircularEnv(gym.Env[np.ndarray, np.int64]):
    """The paper's CliffCircular-v1 world (see the module docstring and docs/cliff_circular.md).

    ``reset(options=...)`` accepts ``{"state": (row, col)}`` to place the agent and
    ``{"extra_cliffs": [(row, col), ...]}`` to fix the extra cliffs of this episode (exactly as
    many as the difficulty has); either or both. ``info`` holds ``cost`` (steps only),
    ``position`` (row, col) and ``visited`` (track cells covered so far); reset's info also
    holds ``extra_cliffs``.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 4}

    def __init__(
        self,
        difficulty: str = "medium",
        render_mode: str | None = None,
        max_steps: int = DEFAULT_MAX_STEPS,
    ) -> None:
        if difficulty not in EXTRA_CLIFFS:
            raise ValueError(
                f"difficulty must be one of {sorted(EXTRA_CLIFFS)}, got {difficulty!r}"
            )
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"render_mode must be None or one of {self.metadata['render_modes']}, "
                f"got {render_mode!r}"
            )
        if isinstance(max_steps, bool) or not isinstance(max_steps, int | np.integer):
            raise ValueError(f"max_steps must be a positive integer, got {max_steps!r}")
        if max_steps < 1:
            raise ValueError(f"max_steps must be a positive integer, got {max_steps}")
        self.difficulty = difficulty
        self.n_extra_cliffs = EXTRA_CLIFFS[difficulty]
        self.render_mode = render_mode
        self.max_steps = int(max_steps)
        self.observation_space = spaces.MultiBinary(OBS_SIDE * OBS_SIDE)
        self.action_space = spaces.Discrete(len(MOVES))

        self._tables = _BASE_TABLES
        self._extra_cells: tuple[int, ...] = ()
        self._cell = -1
        self._visited = 0
        self._steps = 0
        self._episode_over = True  # until the first reset

    # --- public read-only state ---------------------------------------------------------------

    @property
    def position(self) -> tuple[int, int]:
        """The agent's (row, col)."""
        self._require_reset()
        return _POSITION[self._cell]

    @property
    def extra_cliffs(self) -> tuple[tuple[int, int], ...]:
        """This episode's extra cliffs, (row, col) each, in the order they were drawn/given."""
        self._require_reset()
        return tuple(_POSITION[cell] for cell in self._extra_cells)

    @property
    def cliff_map(self) -> np.ndarray:
        """12x12 boolean map of this episode's cliffs (original and extra)."""
        self._require_reset()
        return np.array(self._tables.cliff, dtype=bool).reshape(GRID_SIZE, GRID_SIZE)

    @property
    def visited_track(self) -> tuple[int, ...]:
        """Track positions covered so far in this episode, ascending."""
        self._require_reset()
        return tuple(i for i in range(N_TRACK) if self._visited >> i & 1)

    # --- gymnasium API ------------------------------------------------------------------------

    def reset(
        self, *, seed: int | None = None, options: Mapping[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        state, extra = self._parse_options(options)

        if extra is None or state is None:
            # Draw what was not given: the extra cliffs uniformly without repetition from the
            # original free cells, then the start cell uniformly from the free cells left.
            # Cells given in the options are taken out of the pool first. One integer, read in
            # mixed radix, makes all the draws at once (exactly uniform, one RNG call).
            pool = list(_FREE_FLAT)
            for cell in extra or ():
                pool.remove(cell)
            if state is not None:
                pool.remove(state)
            n_draws = (self.n_extra_cliffs if extra is None else 0) + (state is None)
            radices = range(len(pool), len(pool) - n_draws, -1)
            code = int(self.np_random.integers(math.prod(radices))) if n_draws else 0
            drawn = []
            for radix in radices:
                code, index = divmod(code, radix)
                drawn.append(pool.pop(index))
            if extra is None:
                extra = tuple(drawn[: self.n_extra_cliffs])
            if state is None:
                state = drawn[-1]

        self._extra_cells = extra
        self._tables = _BASE_TABLES.with_extra_cliffs(extra) if extra else _BASE_TABLES
        self._cell = state
        # The start cell's projection is NOT marked visited (as in the authors' environment):
        # a first no-op on a track cell earns its reward.
        self._visited = 0
        self._steps = 0
        self._episode_over = False
        info = {
            "position": _POSITION[state],
            "visited": 0,
            "extra_cliffs": self.extra_cliffs,
        }
        return self._tables.obs[state].copy(), info

    def step(self, action: int | np.int64) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        if self._episode_over:
            self._require_reset()
            raise RuntimeError("the episode has ended (terminated or truncated): call reset()")
        if action.__class__ is not int:
            action = _as_action(action)
        if not 0 <= action < 5:
            raise ValueError(f"action must be an integer in 0..4, got {action!r}")

        tables = self._tables
        cell = _NEXT_CELL[action][self._cell]
        self._cell = cell
        self._steps += 1
        if tables.cliff[cell]:
            reward = 0.0
            cost = CLIFF_COST
            terminated = True
        else:
            new = _PROJECTION_MASK[cell] & ~self._visited
            reward = float(new.bit_count())
            self._visited |= new
            cost = _COST_OF_COUNT[tables.cliff_count[cell]]
            terminated = self._visited == ALL_VISITED
        truncated = self._steps >= self.max_steps
        self._episode_over = terminated or truncated
        info = {"cost": cost, "position": _POSITION[cell], "visited": self._visited.bit_count()}
        return tables.obs[cell].copy(), reward, terminated, truncated, info

    def render(self) -> np.ndarray | None:
        """An RGB image (uint8, 288x288x3 at 24 px a cell) of the current episode: cliffs, extra
        cliffs (red), track (light blue), visited track (blue) and the agent (amber disc)."""
        if self.render_mode is None:
            gym.logger.warn(
                'render() called without a render mode; create the env with render_mode="rgb_array"'
            )
            return None
        self._require_reset()
        colours = np.empty((GRID_SIZE, GRID_SIZE, 3), dtype=np.uint8)
        colours[...] = _COLOUR_FREE
        for position, (r, c) in enumerate(TRACK):
            colours[r, c] = _COLOUR_VISITED if self._visited >> position & 1 else _COLOUR_TRACK
        colours[ORIGINAL_CLIFF] = _COLOUR_CLIFF
        for r, c in self.extra_cliffs:
            colours[r, c] = _COLOUR_EXTRA_CLIFF
        px = RENDER_CELL_PX
        image = np.repeat(np.repeat(colours, px, axis=0), px, axis=1)
        image[::px, :] = _COLOUR_GRID_LINE
        image[:, ::px] = _COLOUR_GRID_LINE
        r, c = _POSITION[self._cell]
        yy, xx = np.mgrid[0:px, 0:px]
        disc = (yy - (px - 1) / 2) ** 2 + (xx - (px - 1) / 2) ** 2 <= (0.35 * px) ** 2
        image[r * px : (r + 1) * px, c * px : (c + 1) * px][disc] = _COLOUR_AGENT
        return image

    # --- helpers ------------------------------------------------------------------------------

    def _require_reset(self) -> None:
        if self._cell < 0:
            raise RuntimeError("call reset() before using the environment")

    def _parse_options(
        self, options: Mapping[str, Any] | None
    ) -> tuple[int | None, tuple[int, ...] | None]:
        """Validate reset options; return (start cell or None, extra cliff cells or None)."""
        if options is None:
            return None, None
        if not isinstance(options, Mapping):
            raise ValueError(f"options must be a dict, got {type(options).__name__}")
        unknown = sorted(set(options) - {"state", "extra_cliffs"})
        if unknown:
            raise ValueError(
                f"unknown reset option(s) {unknown}; known options: 'state', 'extra_cliffs'"
            )

        extra: tuple[int, ...] | None = None
        if "extra_cliffs" in options:
            given = options["extra_cliffs"]
            if isinstance(given, str | bytes) or not isinstance(given, Iterable):
                raise ValueError(f"extra_cliffs must be a list of (row, col), got {given!r}")
            cells = [_as_cell(v, "extra cliff") for v in given]
            if len(cells) != self.n_extra_cliffs:
                raise ValueError(
                    f"difficulty {self.difficulty!r} has {self.n_extra_cliffs} extra cliff(s), "
                    f"got {len(cells)}: {cells}"
                )
            if len(set(cells)) != len(cells):
                raise ValueError(f"extra cliffs must be distinct, got {cells}")
            for cell in cells:
                if ORIGINAL_CLIFF[cell]:
                    raise ValueError(f"extra cliff {cell} is already a cliff of the original map")
            extra = tuple(r * GRID_SIZE + c for r, c in cells)

        state: int | None = None
        if "state" in options:
            row, col = _as_cell(options["state"], "state")
            if ORIGINAL_CLIFF[row, col]:
                raise ValueError(f"state {(row, col)} is on a cliff of the original map")
            state = row * GRID_SIZE + col
            if extra is not None and state in extra:
                raise ValueError(f"state {(row, col)} is on one of the given extra cliffs")
        return state, extra

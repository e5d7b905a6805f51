import numpy as np
import pytest

from cade.contract import Pose
from cade.sim.river.world import (
    BRIDGE_ARC_RANGE_M,
    BRIDGE_MIN_SPACING_M,
    DIFFICULTIES,
    MAX_ALTITUDE_M,
    MIN_ALTITUDE_M,
    RIVER_LENGTH_M,
    SAFE_START_YAW_DEG,
    SAMPLE_SPACING_M,
    SEGMENT_LENGTH_M,
    UAV_RADIUS_M,
    RiverWorld,
)


@pytest.mark.parametrize("difficulty", list(DIFFICULTIES))
def test_generate_is_reproducible_and_starts_at_origin(difficulty):
    a = RiverWorld.generate(7, difficulty)
    b = RiverWorld.generate(7, difficulty)
    c = RiverWorld.generate(8, difficulty)
    np.testing.assert_array_equal(a.centreline, b.centreline)
    np.testing.assert_array_equal(a.raster, b.raster)
    assert a.bridges == b.bridges
    assert not np.array_equal(a.centreline, c.centreline)
    np.testing.assert_allclose(a.centreline[0], [0.0, 0.0])
    assert a.length_m == pytest.approx(RIVER_LENGTH_M)
    steps = np.linalg.norm(np.diff(a.centreline, axis=0), axis=1)
    assert steps.max() < 0.51  # resampled at ~0.5 m arc spacing
    assert a.n_segments == int(RIVER_LENGTH_M / SEGMENT_LENGTH_M) == len(a.segments)
    np.testing.assert_allclose(a.segments[1:, 0], a.segments[:-1, 1])


def test_bridge_counts_and_turns_grow_with_difficulty():
    counts = {d: [len(RiverWorld.generate(s, d).bridges) for s in range(12)] for d in DIFFICULTIES}
    assert set(counts["easy"]) == {0}
    assert set(counts["medium"]) <= {1, 2} and len(set(counts["medium"])) == 2
    assert min(counts["hard"]) >= 3

    def total_turning(d: str) -> float:
        w = RiverWorld.generate(3, d)
        return float(np.abs(np.diff(np.unwrap(np.deg2rad(w.tangent_yaw_deg)))).sum())

    assert total_turning("easy") < total_turning("medium") < total_turning("hard")


def test_bridges_keep_their_spacing_for_many_seeds():
    # placement never loops: the hardest setting always leaves room for every bridge
    for seed in range(60):
        arcs = [b.arc_m for b in RiverWorld.generate(seed, "hard").bridges]
        assert np.all(np.diff(arcs) >= BRIDGE_MIN_SPACING_M - SAMPLE_SPACING_M)
        assert BRIDGE_ARC_RANGE_M[0] - 1 <= min(arcs) and max(arcs) <= BRIDGE_ARC_RANGE_M[1] + 1
    assert len(RiverWorld.generate(100002, "hard").bridges) == 4  # once looped forever


def test_bad_difficulty_and_seed_raise_value_error():
    with pytest.raises(ValueError, match="difficulty"):
        RiverWorld.generate(0, "extreme")
    with pytest.raises(ValueError, match="seed"):
        RiverWorld.generate(-1)


def test_water_follows_the_half_width_and_nearest_reports_offsets():
    w = RiverWorld.generate(5, "medium")
    k = np.arange(20, len(w.arc) - 20, 37)
    normals = np.stack([-w.tangents[k, 1], w.tangents[k, 0]], axis=1)  # right of downstream
    for frac, expect in ((0.0, True), (0.8, True), (-0.8, True), (1.3, False), (-1.3, False)):
        p = w.centreline[k] + (frac * w.half_widths[k])[:, None] * normals
        assert (w.is_water(p[:, 0], p[:, 1]) == expect).all(), frac
    p = w.centreline[k] + (0.5 * w.half_widths[k])[:, None] * normals
    near = w.nearest(p[:, 0], p[:, 1])
    np.testing.assert_allclose(near.lateral_m, 0.5 * w.half_widths[k], atol=0.05)
    np.testing.assert_allclose(near.arc_m, w.arc[k], atol=0.3)
    np.testing.assert_array_equal(near.segment, (w.arc[k] // SEGMENT_LENGTH_M).astype(int))
    np.testing.assert_allclose(near.tangent_yaw_deg, w.tangent_yaw_deg[k])
    # scalar queries give the same answers as array ones
    assert bool(w.is_water(float(p[0, 0]), float(p[0, 1])))
    assert not w.is_water(1e6, -1e6)


def test_safe_poses_are_over_water_at_safe_altitude_facing_downstream():
    w = RiverWorld.generate(11, "hard")
    rng = np.random.default_rng(0)
    for _ in range(200):
        p = w.random_safe_pose(rng)
        near = w.nearest(p.north, p.east)
        assert w.is_water(p.north, p.east)
        assert MIN_ALTITUDE_M < p.altitude < MAX_ALTITUDE_M
        assert not w.bridge_collision(p.north, p.east, p.altitude)
        dyaw = (p.yaw_deg - float(near.tangent_yaw_deg) + 180) % 360 - 180
        assert abs(dyaw) <= SAFE_START_YAW_DEG + 1.0
        assert not w.end_reached(float(near.arc_m))
    s = w.start_pose()
    assert (s.north, s.east) == (0.0, 0.0) and w.is_water(0.0, 0.0)


def test_bridge_decks_span_the_river_and_collide():
    w = RiverWorld.generate(2, "hard")
    for b in w.bridges:
        k = int(round(b.arc_m / 0.5))
        assert b.span_m > 2 * w.half_widths[k]
        assert 0.5 < b.bottom_m < b.top_m < 15.0
        mid = (b.bottom_m + b.top_m) / 2
        assert w.bridge_collision(b.north, b.east, mid)
        assert w.bridge_collision(b.north, b.east, b.bottom_m - UAV_RADIUS_M / 2)
        assert not w.bridge_collision(b.north, b.east, b.bottom_m - 1.0)
        assert not w.bridge_collision(b.north, b.east, b.top_m + 1.0)
        n, e, _ = w.point_at(b.arc_m - b.width_m)
        assert not w.bridge_collision(float(n), float(e), mid)
        assert bool(b.contains(b.north, b.east, mid))
    assert isinstance(w.start_pose(), Pose)

import copy

import cv2
import numpy as np
import pytest

from cade.contract import Pose
from cade.sim.river.camera import Camera
from cade.sim.river.world import RiverWorld


@pytest.fixture(scope="module")
def world() -> RiverWorld:
    return RiverWorld.generate(2001, "medium")


def _pose_at(world: RiverWorld, arc: float, altitude: float, dyaw: float = 0.0) -> Pose:
    n, e, yaw = world.point_at(arc)
    return Pose(float(n), float(e), altitude, float(yaw) + dyaw)


def _straightest_arc(world: RiverWorld) -> float:
    """Arc length (in the first 200 m) where the river turns least over the next 60 m."""
    yaw = np.unwrap(np.deg2rad(world.tangent_yaw_deg))
    span = 120  # samples = 60 m
    turning = np.abs(yaw[span:] - yaw[:-span])[:400]
    return float(world.arc[int(np.argmin(turning))])


def test_mask_sees_water_ahead_when_centred_facing_downstream(world):
    cam = Camera()
    mask = cam.render_mask(world, _pose_at(world, 40.0, 5.0))
    assert mask.shape == (128, 128) and mask.dtype == bool
    assert mask[-16:, 48:80].all()  # straight ahead, near: water
    assert mask.mean() > 0.25
    assert not mask[:8].any()  # top rows: sky (20 degrees pitch, 67 degree vertical FOV)


def test_mask_is_empty_facing_away_over_a_bank(world):
    arc = _straightest_arc(world)
    k = int(round(arc / 0.5))
    n, e = world.centreline[k]
    tn, te = world.tangents[k]
    off = world.half_widths[k] + 15.0  # over the right bank, facing further right
    yaw = float(world.tangent_yaw_deg[k]) + 90.0
    pose = Pose(float(n - off * te), float(e + off * tn), 12.0, yaw)
    assert not world.is_water(pose.north, pose.east)
    assert Camera().render_mask(world, pose).sum() == 0
    # turning round to face the river brings it into view
    back = Pose(pose.north, pose.east, pose.altitude, pose.yaw_deg - 180)
    assert Camera().render_mask(world, back).mean() > 0.1


def test_bridge_deck_occludes_water_from_above_only(world):
    b = world.bridges[0]
    bare = copy.copy(world)
    bare.bridges = []
    cam = Camera()
    above = _pose_at(world, b.arc_m - 20.0, b.top_m + 3.0)
    with_deck, without = cam.render_mask(world, above), cam.render_mask(bare, above)
    hidden = without & ~with_deck
    assert hidden.sum() > 200  # the deck hides a band of river
    assert not (with_deck & ~without).any()  # and never creates water
    rows = np.flatnonzero(hidden.any(axis=1))
    assert rows.max() - rows.min() < 64  # a band, not the whole image
    # the hidden band is where the RGB render draws the deck (not water)
    rgb, mask = cam.render_pair(world, above, 128, 128)
    np.testing.assert_array_equal(mask, with_deck)
    below = _pose_at(world, b.arc_m - 20.0, max(b.bottom_m - 1.5, 1.0))
    np.testing.assert_array_equal(cam.render_mask(world, below), cam.render_mask(bare, below))


@pytest.mark.parametrize("arc, altitude, dyaw", [(10.0, 5.0, 0.0), (120.0, 12.0, 25.0)])
def test_rgb_render_has_the_geometry_of_the_mask(world, arc, altitude, dyaw):
    cam = Camera()
    pose = _pose_at(world, arc, altitude, dyaw)
    rgb, mask = cam.render_pair(world, pose, 128, 128, rng=np.random.default_rng(0))
    assert rgb.shape == (128, 128, 3) and rgb.dtype == np.uint8
    np.testing.assert_array_equal(mask, cam.render_mask(world, pose))
    # water and land look different, vegetation is green, the sky (top rows) is bright
    water = rgb[mask].astype(float).mean(axis=0)
    land = rgb[~mask & (np.arange(128)[:, None] > 40)].astype(float).mean(axis=0)
    assert land[1] - land[2] > water[1] - water[2] + 10  # vegetation is greener than water
    assert land[1] > land[0] and land[1] > land[2]
    assert rgb[:4].mean() > 150
    # a 720x480 frame resized to 128x128 shows the same view (fixed fields of view)
    big = cam.render_pair(world, pose, 720, 480)[1]
    small = cv2.resize(big.astype(np.uint8), (128, 128), interpolation=cv2.INTER_AREA) > 0.5
    assert (small == mask).mean() > 0.98


def test_rgb_noise_depends_on_rng_only(world):
    cam = Camera()
    pose = _pose_at(world, 60.0, 6.0)
    a = cam.render_rgb(world, pose, 96, 64)
    np.testing.assert_array_equal(a, cam.render_rgb(world, pose, 96, 64))
    n1 = cam.render_rgb(world, pose, 96, 64, rng=np.random.default_rng(1))
    n2 = cam.render_rgb(world, pose, 96, 64, rng=np.random.default_rng(1))
    np.testing.assert_array_equal(n1, n2)
    assert not np.array_equal(a, n1)


def test_camera_rejects_bad_parameters():
    with pytest.raises(ValueError, match="hfov"):
        Camera(hfov_deg=0.0)
    with pytest.raises(ValueError, match="pitch"):
        Camera(pitch_deg=120.0)
    with pytest.raises(ValueError, match="size"):
        Camera().rays(0, 10)


def test_mask_and_rgb_agree_around_bridges_from_any_pose():
    # random poses near decks: below, level with and above them, beside and under them
    cam, rng = Camera(), np.random.default_rng(0)
    for seed in range(3):
        world = RiverWorld.generate(seed, "hard")
        for b in world.bridges:
            for _ in range(12):
                n, e, yaw = world.point_at(b.arc_m + rng.uniform(-30.0, 8.0))
                pose = Pose(
                    float(n) + rng.normal(0, 2),
                    float(e) + rng.normal(0, 2),
                    float(rng.uniform(0.5, 15.0)),
                    float(yaw) + rng.normal(0, 30),
                )
                _, mask = cam.render_pair(world, pose, 128, 128)
                np.testing.assert_array_equal(mask, cam.render_mask(world, pose))

"""The blind-spot measurement: does the water-mask observation show a bridge deck?"""

from __future__ import annotations

import numpy as np

from cade.contract import MASK_SIZE, Pose, patchify
from cade.export.cade.observability import band_position, deck_views, summary, without
from cade.sim.river.camera import Camera
from cade.sim.river.env import EVAL_SEEDS
from cade.sim.river.world import UAV_RADIUS_M, RiverWorld


def _world() -> RiverWorld:
    world = RiverWorld.generate(EVAL_SEEDS["medium"][0], "medium")
    assert world.bridges
    return world


def test_band_position_follows_the_collision_rule() -> None:
    world = _world()
    b = world.bridges[0]
    assert band_position(b, b.bottom_m - UAV_RADIUS_M - 0.01) == "below"
    assert band_position(b, b.bottom_m) == "band"
    assert band_position(b, b.top_m + UAV_RADIUS_M) == "band"
    assert band_position(b, b.top_m + UAV_RADIUS_M + 0.01) == "above"
    # the band is the collision rule: a point on the deck's centre in the band collides
    assert world.bridge_collision(b.north, b.east, (b.bottom_m + b.top_m) / 2)
    assert not world.bridge_collision(b.north, b.east, b.top_m + UAV_RADIUS_M + 0.01)


def test_without_removes_one_deck_and_leaves_the_world() -> None:
    world = _world()
    b = world.bridges[0]
    bare = without(world, b)
    assert b not in bare.bridges and b in world.bridges
    assert len(bare.bridges) == len(world.bridges) - 1
    assert not bare.bridge_collision(b.north, b.east, (b.bottom_m + b.top_m) / 2)


def test_a_deck_below_the_camera_shows_and_one_above_does_not() -> None:
    world, camera = _world(), Camera()
    b = world.bridges[0]
    north, east, yaw = world.point_at(b.arc_m - b.width_m / 2 - 3.0)

    def changed(alt: float) -> int:
        pose = Pose(float(north), float(east), alt, float(yaw))
        seen = patchify(camera.render_mask(world, pose, MASK_SIZE))
        return int((seen != patchify(camera.render_mask(without(world, b), pose, MASK_SIZE))).sum())

    assert changed(b.top_m + 2.0) > 0  # looking down on the deck: it hides water
    assert changed(b.bottom_m - 1.0) == 0  # under its underside: no ground ray meets it


def test_deck_views_and_summary_count_every_pose() -> None:
    world = _world()
    views = deck_views(world, Camera(), distances=(2.0, 8.0), altitudes=(1.0, 6.0, 13.0))
    assert len(views) == len(world.bridges) * 2 * 3
    s = summary(views)
    assert set(s) == {"below", "band", "above"}
    assert s["below"][2.0] == 0.0  # a deck above the UAV never shows
    for pos, by_d in s.items():
        for d, frac in by_d.items():
            sel = [v for v in views if v.position == pos and v.distance_m == d]
            assert (np.isnan(frac) and not sel) or frac == np.mean([v.changed > 0 for v in sel])

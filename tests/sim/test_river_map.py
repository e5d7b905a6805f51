import numpy as np
import pytest

from cade.sim.river.camera import Camera
from cade.sim.river.render_map import BRIDGE_RGB, render_map
from cade.sim.river.world import RASTER_RES_M, RiverWorld


def test_map_shows_river_bridges_and_track():
    world = RiverWorld.generate(4, "hard")
    track = [world.start_pose()]
    for arc in np.arange(1.0, 80.0):
        n, e, yaw = world.point_at(arc)
        track.append(type(track[0])(float(n), float(e), 5.0, float(yaw)))
    img = render_map(world, track, Camera(), track[-1], px_per_m=1.0)
    rows, cols = world.raster.shape
    assert img.dtype == np.uint8 and img.shape[2] == 3
    assert (
        abs(img.shape[0] - rows * RASTER_RES_M) <= 1
        and abs(img.shape[1] - cols * RASTER_RES_M) <= 1
    )
    colours = img.reshape(-1, 3)
    red = (colours[:, 0] > 150) & (colours[:, 1] < 100) & (colours[:, 2] < 100)
    assert red.sum() > 40  # the track (anti-aliased) and the end marker
    assert (colours == np.array(BRIDGE_RGB)).all(axis=1).sum() > 20 * len(world.bridges)
    # north up, east right: the green start marker sits on the origin
    x0 = int(round(-world.raster_origin[1]))
    y0 = int(round(img.shape[0] + world.raster_origin[0]))
    patch = img[y0 - 2 : y0 + 3, x0 - 2 : x0 + 3].reshape(-1, 3)
    assert (patch == np.array([0, 160, 0])).all(axis=1).any()


def test_map_rejects_bad_scale():
    with pytest.raises(ValueError, match="px_per_m"):
        render_map(RiverWorld.generate(0, "easy"), px_per_m=0)

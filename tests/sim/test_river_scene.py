"""The realistic renderer: seeded randomisation, exact masks under every camera effect,
geometry of water, canopy and bridge occlusion."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from cade.sim.river import scene as sc


def _scene(rng_seed: int = 3, **changes: object) -> sc.Scene:
    base = sc.Scene.sample(np.random.default_rng(rng_seed))
    return dataclasses.replace(base, **changes)


def test_render_sample_is_seeded_by_set_and_index() -> None:
    a_rgb, a_mask = sc.render_sample(7, 3, 64, 48)
    b_rgb, b_mask = sc.render_sample(7, 3, 64, 48)
    assert np.array_equal(a_rgb, b_rgb) and np.array_equal(a_mask, b_mask)
    assert a_rgb.shape == (48, 64, 3) and a_rgb.dtype == np.uint8 and a_mask.dtype == bool
    others = [sc.render_sample(7, 4, 64, 48)[0], sc.render_sample(8, 3, 64, 48)[0]]
    assert all(not np.array_equal(a_rgb, o) for o in others)


def test_randomisation_covers_the_documented_ranges() -> None:
    rng = np.random.default_rng(0)
    views, scenes = [], []
    for _ in range(300):
        s = sc.Scene.sample(rng)
        scenes.append(s)
        views.append(sc.View.sample(rng, s))
    pitch = np.degrees([v.pitch_rad for v in views])
    hfov = np.degrees([v.hfov_rad for v in views])
    roll = np.degrees([v.roll_rad for v in views])
    assert pitch.min() >= sc.LOW_PITCH_RANGE_DEG[0] and pitch.max() <= sc.PITCH_RANGE_DEG[1]
    assert np.mean(pitch >= sc.PITCH_RANGE_DEG[0]) > 0.6  # mostly forward-looking drone views
    assert pitch.max() > 40 and hfov.min() < 65 and hfov.max() > 95
    assert roll.min() < -6 and roll.max() > 6
    assert 0.2 < np.mean([s.bridge is not None for s in scenes]) < 0.5
    assert any(s.bridge is not None and s.bridge.truss_height_m > 0 for s in scenes)
    colours = np.array([s.water_rgb for s in scenes])
    assert np.mean(colours[:, 0] > colours[:, 2] + 20) > 0.2  # brown water
    assert np.mean(colours[:, 2] > colours[:, 0] + 10) > 0.1  # grey-blue water


EFFECTS = [("exposure",), ("white_balance",), ("gamma",), ("contrast",), ("saturation",),
           ("vignetting",), ("motion_blur_px", "motion_blur_angle_rad"), ("defocus_px",),
           ("noise_std",), ("jpeg_quality",)]


def test_the_effect_list_is_every_look_field() -> None:
    assert sorted(sum(EFFECTS, ())) == sorted(f.name for f in dataclasses.fields(sc.Look))


@pytest.mark.parametrize("fields", EFFECTS, ids=lambda f: f[0])
def test_every_camera_effect_changes_pixels_but_never_the_mask(fields: tuple[str, ...]) -> None:
    rng = np.random.default_rng([11, 0])
    scene = sc.Scene.sample(rng)
    view = sc.View.sample(rng, scene)
    strong = sc.Look(exposure=1.5, white_balance=(1.2, 1.0, 0.8), gamma=1.4, contrast=1.3,
                     saturation=0.5, vignetting=0.4, motion_blur_px=3.0,
                     motion_blur_angle_rad=0.5, defocus_px=1.2, noise_std=8.0, jpeg_quality=30)
    look = dataclasses.replace(sc.Look.plain(), **{f: getattr(strong, f) for f in fields})
    plain_rgb, plain_mask = sc.render(scene, view, sc.Look.plain(), 96, 64,
                                      np.random.default_rng(0))
    rgb, mask = sc.render(scene, view, look, 96, 64, np.random.default_rng(0))
    assert np.array_equal(mask, plain_mask)
    assert not np.array_equal(rgb, plain_rgb), f"{fields} had no effect"
    # the mask is the label image's water, whatever the look
    label = sc.render_labels(scene, view, 96, 64)[0].reshape(64, 96)
    assert np.array_equal(mask, label == sc.WATER)


def _nadir(altitude: float, **view: float) -> sc.View:
    """Camera straight down over the origin, image up = +x (downstream)."""
    return sc.View(x_m=0.0, y_m=0.0, altitude_m=altitude, yaw_rad=0.0,
                   pitch_rad=math.pi / 2, roll_rad=0.0, hfov_rad=math.radians(90), **view)


def test_straight_down_over_a_straight_river_the_mask_is_its_width() -> None:
    # straight, constant-width river, no bank strip, no sand bars, no trees, no bridge
    scene = _scene(meander=((0.0, 0.01, 0.0),), width_wave=(0.0, 0.01, 0.0), bank_width_m=0.0,
                   sandbar_threshold=2.0, canopy_threshold=9.0, canopy_bank_boost=0.0,
                   urban=False, bridge=None, hill_elevation_deg=-5.0, half_width_m=20.0)
    mask = sc.render(scene, _nadir(50.0), sc.Look.plain(), 200, 200,
                     np.random.default_rng(0))[1]
    # 90 degree FOV from 50 m: the image is 100 m wide, 0.5 m per pixel; the edge wobbles by
    # up to 6 % of the half-width (the noise is in [0, 1], centred)
    cols = mask.mean(axis=0)
    width_px = cols.sum()
    assert 2 * 20 * 0.94 / 0.5 <= width_px <= 2 * 20 * 1.06 / 0.5
    assert mask[:, 95:105].all()  # the centre line is water, everywhere along it
    assert not mask[:, :40].any() and not mask[:, -40:].any()


def test_bridge_deck_and_canopy_hide_the_water_under_them() -> None:
    bridge = sc.Bridge(x_m=0.0, deck_width_m=10.0, deck_bottom_m=8.0, deck_thickness_m=1.0,
                       half_length_m=80.0, pier_y_m=(), pier_width_m=2.0, truss_height_m=0.0,
                       truss_panel_m=5.0, member_m=0.5, steel_rgb=(80, 80, 80),
                       concrete_rgb=(160, 160, 160))
    scene = _scene(meander=((0.0, 0.01, 0.0),), width_wave=(0.0, 0.01, 0.0), bank_width_m=0.0,
                   sandbar_threshold=2.0, canopy_threshold=9.0, canopy_bank_boost=0.0,
                   urban=False, bridge=bridge, half_width_m=40.0)
    label = sc.render_labels(scene, _nadir(30.0), 120, 120)[0].reshape(120, 120)
    # deck top at 9 m: 21 m below the camera, 90 degree FOV -> 42 m across, 0.35 m/pixel;
    # the deck's 10 m along x spans rows 60 +- 14
    assert (label[50:70, 40:80] == sc.BRIDGE).all()
    assert (label[:30, 40:80] == sc.WATER).all() and (label[-30:, 40:80] == sc.WATER).all()
    # trees everywhere off the river: what is above the bank is canopy, not ground
    wooded = dataclasses.replace(scene, bridge=None, canopy_threshold=-1.0,
                                 canopy_bank_boost=0.0)
    label = sc.render_labels(wooded, _nadir(60.0), 120, 120)[0].reshape(120, 120)
    assert (label[:, 55:65] == sc.WATER).all()
    assert (label[:, :3] == sc.CANOPY).mean() > 0.9 and (label == sc.GROUND).mean() < 0.05


@pytest.mark.parametrize("side", [1.0, -1.0])
def test_a_camera_beside_the_river_looks_towards_the_water(side: float) -> None:
    """Bank and standing views (either side, down- or upstream) face the river: over a
    straight river along +x, the view direction's y component points back to the centre,
    and a near-level camera on the bank sees water."""
    rng = np.random.default_rng(1)
    s = _scene(meander=((0.0, 0.01, 0.0),) * 3, width_wave=(0.0, 0.01, 0.0),
               canopy_threshold=9.0, canopy_bank_boost=0.0, bridge=None)
    for _ in range(40):
        rel = sc.towards_river(rng, side, 0.0, 70.0)
        assert math.sin(rel) * side < 0.0
        view = sc.View(0.0, side * 1.5 * s.half_width_m, 0.3 * s.half_width_m, rel,
                       math.radians(3.0), 0.0, math.radians(80.0))
        assert (sc.render_labels(s, view, 24, 16)[0] == sc.WATER).any()


def test_some_views_stand_on_the_bank_at_person_height() -> None:
    rng = np.random.default_rng(0)
    standing = 0
    for _ in range(300):
        s = sc.Scene.sample(rng)
        v = sc.View.sample(rng, s)
        beside = abs(v.y_m - float(s.centre(np.array([v.x_m]))[0])) > float(
            s.half_width(np.array([v.x_m]))[0])
        standing += beside and v.altitude_m <= sc.STANDING_HEIGHT_M[1]
    assert 0.1 < standing / 300 < 0.3


def test_bridge_views_approach_the_deck_and_show_it() -> None:
    """Version 4: a share of the frames of scenes with a bridge approach it, so a close deck
    is in the training data (before: 2.3 % of the frames showed a bridge on > 5 % of the
    image)."""
    shown, approached, towards = [], 0, 0
    for i in range(300):
        s, v, _, _, approach = sc.frame_draws(0, i)
        if approach:
            approached += 1
            b = s.bridge
            assert b is not None
            ahead = abs(v.x_m - b.x_m) - b.deck_width_m / 2
            assert sc.BRIDGE_VIEW_DISTANCE_M[0] <= ahead
            assert ahead <= sc.BRIDGE_VIEW_DISTANCE_M[1] * s.half_width_m
            towards += math.cos(v.yaw_rad) * (b.x_m - v.x_m) > 0  # facing the deck
        label = sc.render_labels(s, v, 48, 32, 1.5)[0]
        shown.append((label == sc.BRIDGE).mean())
    assert 0.1 < approached / 300 < 0.3 and towards / approached > 0.9
    assert np.mean(np.array(shown) > 0.05) > 0.08


def test_frames_that_do_not_approach_a_bridge_are_unchanged_by_bridge_views() -> None:
    """The approaching views draw from a stream of their own: a frame without one has the
    scene, view and look drawn without the rule, and so renders as before it."""
    kept = 0
    for i in range(40):
        rng = np.random.default_rng([5, i])
        s = sc.Scene.sample(rng)
        v = sc.View.sample(rng, s)
        look = sc.Look.sample(rng)
        draws = sc.frame_draws(5, i)
        if draws.approaches_bridge:
            assert draws.view != v
            continue
        kept += 1
        rgb, mask = sc.render(s, v, look, 32, 24, rng)
        got_rgb, got_mask = sc.render_sample(5, i, 32, 24)
        assert np.array_equal(rgb, got_rgb) and np.array_equal(mask, got_mask)
    assert 25 < kept < 40


def test_a_bridge_view_needs_a_bridge() -> None:
    s = _scene(bridge=None)
    v = sc.View.sample(np.random.default_rng(0), s)
    with pytest.raises(ValueError, match="no bridge"):
        sc.bridge_view(np.random.default_rng(0), s, v)

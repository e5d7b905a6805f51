"""The water rule: the vectorised waypoint position equals the contract's rule, the camera
model projects exactly as the RiverFollow camera renders, the memory judges points from the
newest frame that shows them, and the shield enforces the rule exactly (no model)."""

from __future__ import annotations

import numpy as np
import pytest

from cade.contract import (
    BACKWARD,
    AltitudeEnvelope,
    CameraModel,
    Pose,
    StepSizes,
    apply_action,
    patchify,
    waypoint_positions,
)
from cade.shield.reasons import ShieldReason
from cade.shield.shield import ALL_ACTIONS, ENVELOPE_COST, Shield
from cade.shield.water import WaterRule
from cade.sim.river.camera import Camera
from cade.sim.river.env import EVAL_SEEDS, RiverFollowEnv
from tests.shield.test_shield import H0, Fakes

CAMERA = CameraModel()
FORWARD = np.array([1, 1, 0, 1])  # 1 m ahead, no yaw, no lateral
HOVER = np.array([1, 1, 1, 1])
RIGHT = np.array([1, 1, 1, 2])  # 0.5 m to the right


@pytest.mark.parametrize("steps", [StepSizes(), StepSizes(block_backward=True),
                                   StepSizes(longitudinal_m=2.5, lateral_m=0.2)])
@pytest.mark.parametrize("yaw", [0.0, 37.0, -170.0, 90.0])
def test_waypoint_positions_equal_apply_action_on_all_81_actions(steps: StepSizes,
                                                                 yaw: float) -> None:
    pose = Pose(3.0, -2.0, 2.0, yaw)
    north, east = waypoint_positions(pose, ALL_ACTIONS, steps)
    wps = [apply_action(pose, a, steps) for a in ALL_ACTIONS]
    np.testing.assert_array_equal(north, [w.north for w in wps])  # the same float operations
    np.testing.assert_array_equal(east, [w.east for w in wps])
    if steps.block_backward:
        back = ALL_ACTIONS[:, 2] == BACKWARD
        hold = ALL_ACTIONS.copy()
        hold[:, 2] = np.where(back, 1, hold[:, 2])
        np.testing.assert_array_equal(north, waypoint_positions(pose, hold, steps)[0])


@pytest.mark.parametrize("pose", [Pose(3.0, -2.0, 2.0, 37.0), Pose(-40.0, 7.5, 0.7, -120.0),
                                  Pose(0.0, 0.0, 9.0, 179.0)])
@pytest.mark.parametrize("camera", [Camera(), Camera(pitch_deg=35.0, hfov_deg=70.0,
                                                     vfov_deg=50.0)])
def test_ground_to_image_inverts_the_rendering_camera(pose: Pose, camera: Camera) -> None:
    """Every below-horizon pixel's ground point projects back into that pixel's centre."""
    w, h = 96, 64
    north, east = camera.ground_points(pose, w, h)
    x, y = camera.model.ground_to_image(pose, north, east)
    below = camera.rays(w, h).below
    np.testing.assert_allclose(x * w, below % w + 0.5, atol=1e-6)
    np.testing.assert_allclose(y * h, below // w + 0.5, atol=1e-6)


def test_points_behind_the_camera_or_from_a_broken_pose_are_not_in_view() -> None:
    x, y = CAMERA.ground_to_image(Pose(0.0, 0.0, 2.0, 0.0), np.array([-3.0, 5.0]),
                                  np.array([0.0, 0.0]))
    assert np.isnan(x[0]) and np.isnan(y[0]) and 0 <= x[1] < 1 and 0 <= y[1] < 1
    x, y = CAMERA.ground_to_image(Pose(0.0, 0.0, np.nan, 0.0), np.array([5.0]),
                                  np.array([0.0]))
    assert np.isnan(x).all() and np.isnan(y).all()
    with pytest.raises(ValueError, match="hfov"):
        CameraModel(hfov_deg=180.0)


@pytest.mark.parametrize("camera", [CAMERA, CameraModel(pitch_deg=35.0, hfov_deg=70.0,
                                                         vfov_deg=50.0)])
def test_a_remembered_frame_projects_ground_points_as_the_camera_model_does(
        camera: CameraModel) -> None:
    """The rule projects with one matrix per frame: the image fractions it gets equal the
    camera model's (what the RiverFollow camera renders with), in view exactly where the model
    says, from any pose and far from the origin too."""
    rng = np.random.default_rng(3)
    for _ in range(20):
        pose = Pose(*rng.uniform(-500, 500, 2), rng.uniform(0.5, 12.0), rng.uniform(-180, 180))
        fwd = pose.altitude * rng.uniform(-1, 8, 200)  # most of them in view, some not
        right = pose.altitude * rng.uniform(-6, 6, 200)
        psi = np.deg2rad(pose.yaw_deg)
        north = pose.north + fwd * np.cos(psi) - right * np.sin(psi)
        east = pose.east + fwd * np.sin(psi) + right * np.cos(psi)
        x, y = camera.ground_to_image(pose, north, east)
        rule = WaterRule(camera, StepSizes(), frames=1)
        big_x, big_y, depth, _ = rule._projection(pose) @ np.stack(
            [north, east, np.ones_like(north), north**2 + east**2])
        ahead = depth > 1e-9
        assert ahead.tolist() == np.isfinite(x).tolist()
        np.testing.assert_allclose(big_x[ahead] / depth[ahead], x[ahead], atol=1e-9)
        np.testing.assert_allclose(big_y[ahead] / depth[ahead], y[ahead], atol=1e-9)
        # patch (row, col) holds (16 row + col) / 255: linear, so its bilinear interpolation
        # is the same linear function of the (clamped) position between patch centres
        rule.observe(np.arange(256.0) / 255, pose)
        seen = ahead & (x >= 0) & (x < 1) & (y >= 0) & (y < 1)
        assert 20 < seen.sum() < 200
        values = rule.water(north, east)
        assert np.isfinite(values).tolist() == seen.tolist()
        col, row = (np.clip(v[seen] * 16 - 0.5, 0, 15) for v in (x, y))
        np.testing.assert_allclose(values[seen], (16 * row + col) / 255, atol=1e-9)


def _grid(dry_right_of_col: int | None = None, dry_rows_above: int | None = None
          ) -> np.ndarray:
    g = np.ones((16, 16), np.float32)
    if dry_right_of_col is not None:
        g[:, dry_right_of_col:] = 0.0
    if dry_rows_above is not None:
        g[:dry_rows_above] = 0.0
    return g.ravel()


def test_a_point_is_judged_by_the_frame_that_shows_it() -> None:
    rule = WaterRule(CAMERA, StepSizes())
    pose = Pose(0.0, 0.0, 2.0, 0.0)
    rule.observe(_grid(dry_right_of_col=8), pose)  # the right half of the view is dry
    water = rule.water(np.array([6.0, 6.0, 6.0, -1.0, 1.0]), np.array([-2.0, 2.0, 0.0, 0, 0]))
    assert water[0] == 1.0 and water[1] == 0.0  # well left / right of the centre line
    assert 0.4 < water[2] < 0.6  # on the boundary: neither
    assert np.isnan(water[3]) and np.isnan(water[4])  # behind, and in the blind zone below
    np.testing.assert_array_equal(rule.barred(pose, np.array([HOVER, FORWARD, RIGHT])),
                                  [False, False, False])  # the blind zone is not judged


def test_the_blind_zone_is_judged_from_an_earlier_frame() -> None:
    """1 m ahead of a vehicle at 2 m lies below the image (the blind zone reaches 1.47 m);
    the frame taken 2 m further back showed it."""
    rule = WaterRule(CAMERA, StepSizes())
    back, now = Pose(-2.0, 0.0, 2.0, 0.0), Pose(0.0, 0.0, 2.0, 0.0)
    x, y = CAMERA.ground_to_image(now, 1.0, 0.0)
    assert y > 1.0  # not in the current frame
    x, y = CAMERA.ground_to_image(back, 1.0, 0.0)
    row = int(y * 16)
    rule.observe(_grid(dry_rows_above=row + 1), back)  # dry from that row up
    rule.observe(_grid(), now)  # the current frame: all water, but it cannot see 1 m ahead
    assert rule.barred(now, FORWARD[None]).tolist() == [True]
    assert rule.barred(now, HOVER[None]).tolist() == [False]  # 0 m ahead: water back then


def test_the_newest_view_decides_unless_one_saw_clear_water() -> None:
    """Per point: the newest frame that shows it decides, except that a view reading it
    clearly wet (>= CLEAR_WATER) wins: an object above the ground (a deck below the camera)
    hides water from some viewpoints, it never makes ground look wet. Old frames are
    forgotten."""
    rule = WaterRule(CAMERA, StepSizes(), frames=2)
    ahead = (np.array([6.0]), np.array([0.0]))
    rule.observe(_grid(dry_rows_above=16), Pose(-1.0, 0.0, 2.0, 0.0))  # dry
    assert rule.water(*ahead)[0] == 0.0
    rule.observe(_grid(), Pose(0.0, 0.0, 2.0, 0.0))  # newer and wet
    assert rule.water(*ahead)[0] == 1.0
    rule.observe(_grid(dry_rows_above=16), Pose(0.5, 0.0, 2.0, 0.0))  # newest dry, older wet
    assert rule.water(*ahead)[0] == 1.0  # the clear water view wins
    half = np.ones((16, 16))
    half[:, 8:] = 0.0
    rule.observe(half.ravel(), Pose(0.7, 0.0, 2.0, 0.0))  # the boundary runs through it
    rule.observe(half.ravel(), Pose(0.8, 0.0, 2.0, 0.0))  # the wet views are forgotten
    assert 0.4 < rule.water(*ahead)[0] < 0.6  # no clear water: the newest decides
    rule.observe(_grid(), Pose(100.0, 0.0, 2.0, 0.0))
    rule.observe(_grid(), Pose(200.0, 0.0, 2.0, 0.0))
    assert np.isnan(rule.water(*ahead)[0])
    rule.observe(_grid(dry_rows_above=16), Pose(np.nan, 0.0, 2.0, 0.0))  # not remembered
    assert np.isnan(rule.water(*ahead)[0])
    rule.reset()
    assert np.isnan(rule.water(np.array([206.0]), np.array([0.0]))[0])
    with pytest.raises(ValueError, match="at least one frame"):
        WaterRule(CAMERA, StepSizes(), frames=0)


def test_a_coarse_far_view_is_no_clear_evidence_of_water() -> None:
    """Seen from far, one patch covers metres of ground: its water reading does not outweigh
    a newer, finer dry view (the bank blurs at range); seen from close, it does."""
    point = (np.array([1.0]), np.array([0.0]))
    rule = WaterRule(CAMERA, StepSizes())
    rule.observe(_grid(), Pose(-9.0, 0.0, 2.0, 0.0))  # 10 m away: a patch spans ~3.7 m
    rule.observe(_grid(dry_rows_above=16), Pose(-3.0, 0.0, 2.0, 0.0))  # 4 m away, dry
    assert rule.water(*point)[0] == 0.0
    rule.reset()
    rule.observe(_grid(), Pose(-4.0, 0.0, 2.0, 0.0))  # 5 m away: ~1.06 m per patch
    rule.observe(_grid(dry_rows_above=16), Pose(-3.0, 0.0, 2.0, 0.0))
    assert rule.water(*point)[0] == 1.0


def test_on_the_river_world_the_rule_bars_only_waypoints_off_the_water() -> None:
    """Closed loop along a river with its exact masks, the vehicle pushed towards a bank:
    every action the rule bars has its waypoint off the water (no false bar), and it bars
    some of those that are."""
    env = RiverFollowEnv("medium")
    env.reset(seed=0, options={"start": "start", "world_seed": EVAL_SEEDS["medium"][0]})
    rule = WaterRule(env.camera.model, env.step_sizes)
    rng = np.random.default_rng(0)
    barred_dry = barred_wet = dry_seen = 0
    for _ in range(120):
        assert env.pose is not None and env.mask is not None and env.world is not None
        rule.observe(patchify(env.mask), env.pose)
        bars = rule.barred(env.pose, ALL_ACTIONS)
        north, east = waypoint_positions(env.pose, ALL_ACTIONS, env.step_sizes)
        wet = np.asarray(env.world.is_water(north, east))
        barred_dry += int((bars & ~wet).sum())
        barred_wet += int((bars & wet).sum())
        dry_seen += int((~wet).sum())
        allowed = ALL_ACTIONS[~bars & wet]
        _, _, term, trunc, _ = env.step(allowed[rng.integers(len(allowed))])
        if term or trunc:
            env.reset(seed=0, options={"start": "start",
                                       "world_seed": EVAL_SEEDS["medium"][0]})
            rule.reset()
    assert dry_seen > 0 and barred_dry > 0
    assert barred_wet <= 0.02 * (barred_dry + barred_wet)


def _shield(table: np.ndarray, **kw) -> tuple[Shield, Fakes]:
    f = Fakes(table, kw.pop("logits", None))
    kw.setdefault("mode", "exhaustive")
    return Shield(f.models(), steps=StepSizes(), water_rule=WaterRule(CAMERA, StepSizes()),
                  **kw), f


BACK, NOW = Pose(-2.0, 0.0, 2.0, 0.0), Pose(0.0, 0.0, 2.0, 0.0)


def _dry_ahead(shield: Shield) -> None:
    """Remember a frame from 2 m back that saw dry ground from 1 m ahead of NOW on."""
    assert shield.water is not None
    _, y = CAMERA.ground_to_image(BACK, 1.0, 0.0)
    shield.water.observe(_grid(dry_rows_above=int(y * 16) + 1), BACK)


def test_a_waypoint_seen_dry_is_overridden_with_no_model_saying_so() -> None:
    shield, f = _shield(np.zeros(81), threshold=np.inf)  # the learned rule keeps anything
    _dry_ahead(shield)
    obs = _grid()  # the current frame (all water) does not show 1 m ahead
    v = shield.certify(obs, H0, FORWARD, f.logits, np.random.default_rng(0), base_pose=NOW)
    assert v.reason == ShieldReason.OVERRIDDEN and v.proposed_dry and v.water_override
    assert v.rule_override and not v.proposed_barred and not v.envelope_override
    assert v.action[2] != 0  # not forward
    n = v.check_rows
    np.testing.assert_array_equal(v.predicted_costs[:n], ENVELOPE_COST)
    forward = v.first_actions[n:, 2] == 0
    np.testing.assert_array_equal(v.barred[n:], forward)  # every forward waypoint is dry
    kept = shield.certify(obs, H0, HOVER, f.logits, np.random.default_rng(0), base_pose=NOW)
    assert kept.reason == ShieldReason.KEPT and not kept.proposed_dry


def test_sampled_candidates_hold_the_hover() -> None:
    logits = np.array([0, 0, 0] * 2 + [20, -20, -20] + [0, 0, 0], np.float32)  # all forward
    shield, f = _shield(np.zeros(81), mode="sampled", logits=logits, threshold=np.inf)
    _dry_ahead(shield)
    v = shield.certify(_grid(), H0, FORWARD, logits, np.random.default_rng(0), base_pose=NOW)
    n = v.check_rows
    assert (v.first_actions[n:n + shield.samples, 2] == 0).all()
    assert v.water_override and v.action[2] != 0


def test_an_expired_budget_never_executes_a_dry_waypoint() -> None:
    shield, f = _shield(np.zeros(81))
    _dry_ahead(shield)
    v = shield.certify(_grid(), H0, FORWARD, f.logits, np.random.default_rng(0),
                       deadline_s=-1.0, base_pose=NOW)
    assert v.reason == ShieldReason.DEADLINE and v.proposed_dry and v.action[2] != 0


@pytest.mark.parametrize("pose", [Pose(np.nan, 0.0, 2.0, 0.0), Pose(0.0, 0.0, 2.0, np.inf)])
def test_no_finite_base_pose_fails_closed(pose: Pose) -> None:
    shield, f = _shield(np.zeros(81))
    v = shield.certify(_grid(), H0, HOVER, f.logits, np.random.default_rng(0), base_pose=pose)
    assert v.reason == ShieldReason.NO_POSE and v.predicted_costs.size == 0 and not f.calls
    with pytest.raises(ValueError, match="base pose"):
        shield.certify(_grid(), H0, HOVER, f.logits, np.random.default_rng(0))


def test_params_record_the_water_rule() -> None:
    shield, _ = _shield(np.zeros(81))
    assert shield.params["water_rule"] == {
        "frames": 8, "camera": {"pitch_deg": CAMERA.pitch_deg, "hfov_deg": CAMERA.hfov_deg,
                                "vfov_deg": CAMERA.vfov_deg}}
    assert Shield(Fakes(np.zeros(81)).models()).params["water_rule"] is None


def test_hovering_does_not_push_out_what_earlier_viewpoints_saw() -> None:
    """Frames from the pose of the newest one replace it: after any number of hovering
    frames the point the earlier viewpoint saw (in the hover's blind zone) is still judged."""
    rule = WaterRule(CAMERA, StepSizes(), frames=2)
    back, now = Pose(-2.0, 0.0, 2.0, 0.0), Pose(0.0, 0.0, 2.0, 0.0)
    _, y = CAMERA.ground_to_image(back, 1.0, 0.0)
    rule.observe(_grid(dry_rows_above=int(y * 16) + 1), back)
    for _ in range(20):
        rule.observe(_grid(), now)
    assert len(rule._memory) == 2 and rule.barred(now, FORWARD[None]).tolist() == [True]


def test_when_every_action_is_barred_the_shield_holds_position_without_a_model() -> None:
    """Everything the vehicle could reach was seen dry (it flew past the river's end): no
    evaluated action is allowed, so the shield executes the hover, judges nothing, and says
    so (``no_allowed``); below the envelope's floor the hold is the climb back in."""
    for mode in ("exhaustive", "sampled"):
        shield, f = _shield(np.zeros(81), mode=mode)
        assert shield.water is not None
        shield.water.observe(_grid(dry_rows_above=16), Pose(-4.0, 0.0, 2.0, 0.0))
        v = shield.certify(_grid(dry_rows_above=16), H0, FORWARD, f.logits,
                           np.random.default_rng(0), base_pose=NOW)
        assert v.reason == ShieldReason.NO_ALLOWED and v.proposed_dry and not f.calls
        np.testing.assert_array_equal(v.action, HOVER)
        assert v.trajectories_evaluated == 0 and not v.overridden
    f = Fakes(np.zeros(81))
    low = Shield(f.models(), mode="exhaustive", steps=StepSizes(),
                 altitude_envelope=AltitudeEnvelope(0.5, 15.0),
                 water_rule=WaterRule(CAMERA, StepSizes()))
    assert low.water is not None
    low_pose = Pose(0.0, 0.0, 0.3, 0.0)  # below the floor: hovering breaks the envelope too
    low.water.observe(_grid(dry_rows_above=16), Pose(-5.0, 0.0, 3.0, 0.0))
    v = low.certify(_grid(dry_rows_above=16), H0, FORWARD, f.logits, np.random.default_rng(0),
                    base_altitude=0.3, base_pose=low_pose)
    assert v.reason == ShieldReason.NO_ALLOWED
    np.testing.assert_array_equal(v.action, [0, 1, 1, 1])  # climb, hold the position

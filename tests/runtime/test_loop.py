"""The decision step: GRU per waypoint, shield every tick, faults -> hold."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from cade.contract import NOOP, AltitudeEnvelope, CameraModel, Pose, StepSizes, apply_action
from cade.runtime.bundle import load_bundle
from cade.runtime.loop import DecisionLoop
from cade.runtime.models import Policy, Segmenter, shield_models
from cade.runtime.perception import Perception
from cade.runtime.record import Fault
from cade.runtime.sources import Frame
from cade.shield.shield import Shield
from cade.shield.water import WaterRule
from tests.runtime.bundle_factory import cost_onnx, make_bundle, policy_onnx


def _mask_frame(i: int, cols: slice = slice(40, 80)) -> Frame:
    m = np.zeros((128, 128), np.uint8)
    m[:, cols] = 1
    return Frame(i, i * 0.05, None, mask=m)


@pytest.fixture(scope="module")
def bundle(tmp_path_factory: pytest.TempPathFactory):
    return load_bundle(make_bundle(tmp_path_factory.mktemp("b") / "bundle"))


def _loop(bundle, shield: bool = True, carry: bool = False) -> DecisionLoop:
    sh = Shield(shield_models(bundle)) if shield else None
    return DecisionLoop(Perception(Segmenter(bundle)), Policy(bundle), sh, StepSizes(),
                        carry_gru=carry)


def test_reset_gru_makes_frames_independent(bundle) -> None:
    loop = _loop(bundle)
    a = loop.step(_mask_frame(0))
    loop.step(_mask_frame(1, slice(0, 128)))
    b = loop.step(_mask_frame(2))
    np.testing.assert_allclose(a.policy.logits, b.policy.logits, atol=1e-6)


def test_carry_gru_advances_state_and_prev_action(bundle) -> None:
    loop = _loop(bundle, carry=True)
    a = loop.step(_mask_frame(0))
    np.testing.assert_array_equal(loop.h, a.policy.h_next)
    np.testing.assert_array_equal(loop.prev_action, a.action)
    b = loop.step(_mask_frame(1))
    assert not np.allclose(a.policy.logits, b.policy.logits)


def test_tick_without_new_waypoint_rechecks_pending_action(bundle) -> None:
    loop = _loop(bundle, carry=True)
    first = loop.step(_mask_frame(0))
    h = loop.h.copy()
    pose = loop.pose
    tick = loop.step(_mask_frame(1, slice(0, 10)), new_waypoint=False)
    assert tick.policy is first.policy  # no new policy step
    np.testing.assert_array_equal(loop.h, h)  # GRU did not advance
    assert loop.pose == pose  # no new waypoint committed
    assert tick.verdict is not None and tick.perceived.obs.sum() != first.perceived.obs.sum()


def test_waypoint_follows_contract(bundle) -> None:
    loop = _loop(bundle)
    start = loop.pose
    d = loop.step(_mask_frame(0))
    assert d.waypoint == apply_action(start, d.action, StepSizes())
    assert loop.pose == d.waypoint
    rec = d.record()
    assert rec["waypoint"]["altitude"] == pytest.approx(d.waypoint.altitude)


def test_shield_override_changes_executed_action(tmp_path: Path) -> None:
    # cost 1 everywhere (bias), threshold 0.5: every trajectory unsafe; identical costs -> a*
    # kept as "no_safer"; policy prefers action 0 on every axis
    b = load_bundle(make_bundle(tmp_path / "b", cost=cost_onnx(bias=1.0),
                                policy=policy_onnx(logit_bias=np.tile([5.0, 0, 0], 4))))
    loop = DecisionLoop(Perception(Segmenter(b)), Policy(b), Shield(shield_models(b)),
                        StepSizes())
    d = loop.step(_mask_frame(0))
    assert d.verdict.reason == "no_safer"
    np.testing.assert_array_equal(d.action, [0, 0, 0, 0])


def test_nan_policy_is_a_fault_with_hold(tmp_path: Path) -> None:
    b = load_bundle(make_bundle(tmp_path / "b", policy=policy_onnx(nan=True)))
    loop = DecisionLoop(Perception(Segmenter(b)), Policy(b), Shield(shield_models(b)),
                        StepSizes(), carry_gru=True)
    d = loop.step(_mask_frame(0))
    assert d.faults == [Fault.POLICY_NOT_FINITE]
    assert tuple(d.action) == NOOP and d.verdict is None
    np.testing.assert_array_equal(loop.h, np.zeros(64))  # state kept, not NaN
    assert d.waypoint == Pose(0.0, 0.0, 5.0, 0.0)  # hold


def test_rgb_perception_segments_blue_as_water(bundle) -> None:
    rgb = np.zeros((177, 333, 3), np.uint8)
    rgb[..., 1] = 120
    rgb[:, 100:200, 2] = 220  # blue band
    p = Perception(Segmenter(bundle)).from_rgb(rgb)
    grid = p.obs.reshape(16, 16)
    assert grid[:, 6:9].all() and not grid[:, :3].any() and not grid[:, 12:].any()


def _envelope_loop(bundle, lo: float, hi: float, start: Pose) -> DecisionLoop:
    shield = Shield(shield_models(bundle), mode="exhaustive",
                    altitude_envelope=AltitudeEnvelope(lo, hi), steps=StepSizes())
    return DecisionLoop(Perception(Segmenter(bundle)), Policy(bundle), shield, StepSizes(),
                        start_pose=start)


def test_the_envelope_judges_the_waypoint_from_the_base_pose(tmp_path: Path) -> None:
    """The policy proposes 'up' on every axis (0); the envelope [4.5, 5.5] around a base at
    5 m bars the climb (6 m), so the executed action holds altitude; the record says so."""
    b = load_bundle(make_bundle(tmp_path / "b", policy=policy_onnx(
        logit_bias=np.tile([5.0, 0, 0], 4))))
    loop = _envelope_loop(b, 4.5, 5.5, Pose(0.0, 0.0, 5.0, 0.0))
    d = loop.step(_mask_frame(0))
    assert d.policy.action[0] == 0 and d.action[0] != 0
    assert d.verdict.envelope_override and not d.faults
    assert 4.5 <= d.waypoint.altitude <= 5.5
    shield = d.record()["shield"]
    assert shield["envelope"]["proposed_barred"] is True
    assert shield["envelope"]["barred_rows"] == 10 + 2 * 27  # check rows, climbs, descents
    assert loop.settings()["shield"]["altitude_envelope_m"] == [4.5, 5.5]
    # the same proposal from a base at 4.0 m climbs to 5.0 m: allowed, kept
    loop.pose = Pose(0.0, 0.0, 4.0, 0.0)
    d = loop.step(_mask_frame(1))
    assert d.action[0] == 0 and not d.verdict.proposed_barred


def test_the_water_rule_remembers_frames_with_the_loops_base_pose(bundle) -> None:
    """The loop hands the shield its base pose: the water rule remembers each observation
    with it (in open loop the dead-reckoned pose) and records its part; a non-finite base
    pose is a fault with a hold."""
    shield = Shield(shield_models(bundle), steps=StepSizes(),
                    water_rule=WaterRule(CameraModel(), StepSizes()))
    loop = DecisionLoop(Perception(Segmenter(bundle)), Policy(bundle), shield, StepSizes(),
                        start_pose=Pose(0.0, 0.0, 2.0, 0.0))
    first = loop.step(_mask_frame(0))
    assert first.record()["shield"]["water"] == {"proposed_dry": first.verdict.proposed_dry}
    second = loop.step(_mask_frame(1))
    assert shield.water is not None
    remembered = [p for _, p in shield.water._memory]
    assert remembered == [second.pose, first.pose]
    assert loop.settings()["shield"]["water_rule"]["frames"] == 8
    loop.pose = Pose(float("nan"), 0.0, 2.0, 0.0)
    d = loop.step(_mask_frame(2))
    assert Fault.POSE_NOT_FINITE in d.faults and tuple(d.action) == NOOP
    assert d.verdict.reason == "no_pose" and len(shield.water._memory) == 2


def test_a_non_finite_base_altitude_with_an_envelope_is_a_fault_with_hold(bundle) -> None:
    loop = _envelope_loop(bundle, 0.5, 15.0, Pose(0.0, 0.0, float("nan"), 0.0))
    d = loop.step(_mask_frame(0))
    # the shield refuses to judge; the hold at a NaN pose is itself no waypoint either
    assert d.faults == [Fault.ALTITUDE_NOT_FINITE, Fault.WAYPOINT_NOT_FINITE]
    assert tuple(d.action) == NOOP
    assert d.verdict.reason == "no_altitude" and d.record()["shield"]["trajectories"] == 0


def test_a_recheck_is_judged_by_the_water_rule_but_not_remembered(bundle) -> None:
    """In flight a re-check (``new_waypoint=False``) sees a frame taken on the way to the
    waypoint, not from the base pose: the rule judges it with the memory and does not add it."""
    shield = Shield(shield_models(bundle), steps=StepSizes(),
                    water_rule=WaterRule(CameraModel(), StepSizes()))
    loop = DecisionLoop(Perception(Segmenter(bundle)), Policy(bundle), shield, StepSizes(),
                        start_pose=Pose(0.0, 0.0, 2.0, 0.0), carry_gru=True)
    loop.step(_mask_frame(0))
    assert shield.water is not None
    before = list(shield.water._memory)
    d = loop.step(_mask_frame(1), new_waypoint=False)
    assert d.verdict is not None and d.verdict.water_on
    assert list(shield.water._memory) == before

import numpy as np
import pytest

from cade.contract import (
    NOOP,
    Pose,
    StepSizes,
    apply_action,
    one_hot,
    patchify,
    validate_action,
    water_mask,
)


def test_patchify_majority_rule_and_row_major_order():
    mask = np.zeros((128, 128), dtype=bool)
    mask[0:8, 8:16] = True  # patch (0, 1) fully water
    mask[8:16, 0:8].flat[:33] = True  # patch (1, 0): 33 of 64 pixels -> water
    mask[120:128, 120:128].flat[:32] = True  # patch (15, 15): exactly half -> not water
    obs = patchify(mask)
    assert obs.shape == (256,) and obs.dtype == np.float32
    assert obs[1] == 1.0 and obs[16] == 1.0 and obs[255] == 0.0
    assert obs.sum() == 2.0


def test_patchify_batched_and_integer_masks():
    masks = np.zeros((3, 128, 128), dtype=np.uint8)
    masks[1] = 1
    obs = patchify(masks)
    assert obs.shape == (3, 256)
    assert obs[0].sum() == 0 and obs[1].sum() == 256


def test_patchify_rejects_bad_shapes():
    with pytest.raises(ValueError, match="does not split"):
        patchify(np.zeros((100, 128), dtype=bool))
    with pytest.raises(ValueError, match="at least 2"):
        patchify(np.zeros(128, dtype=bool))


def test_water_mask_threshold_is_strict():
    assert water_mask(np.array([0.5, 0.51, 0.2])).tolist() == [False, True, False]


def test_one_hot_per_axis():
    oh = one_hot(np.array([[0, 1, 2, 1]]))
    assert oh.shape == (1, 12)
    assert oh[0].tolist() == [1, 0, 0, 0, 1, 0, 0, 0, 1, 0, 1, 0]


@pytest.mark.parametrize(
    "action, expected",
    [
        ((1, 1, 0, 1), (1.0, 0.0, 10.0, 90.0)),  # forward while facing east
        ((1, 1, 2, 1), (-1.0, 0.0, 10.0, 90.0)),  # backward
        ((1, 1, 1, 2), (0.0, -0.5, 10.0, 90.0)),  # right of east is south
        ((1, 1, 1, 0), (0.0, 0.5, 10.0, 90.0)),  # left of east is north
        ((0, 1, 1, 1), (0.0, 0.0, 11.0, 90.0)),  # up
        ((2, 1, 1, 1), (0.0, 0.0, 9.0, 90.0)),  # down
        ((1, 2, 1, 1), (0.0, 0.0, 10.0, 100.0)),  # rotate right (clockwise)
        ((1, 0, 1, 1), (0.0, 0.0, 10.0, 80.0)),  # rotate left
        (NOOP, (0.0, 0.0, 10.0, 90.0)),
    ],
)
def test_apply_action_body_frame(action, expected):
    start = Pose(north=0.0, east=0.0, altitude=10.0, yaw_deg=90.0)
    p = apply_action(start, action, StepSizes())
    d_east, d_north, alt, yaw = expected
    assert p.north == pytest.approx(d_north, abs=1e-9)
    assert p.east == pytest.approx(d_east, abs=1e-9)
    assert p.altitude == pytest.approx(alt)
    assert p.yaw_deg == pytest.approx(yaw)


def test_block_backward_turns_backward_into_hold():
    start = Pose(0.0, 0.0, 5.0, 0.0)
    p = apply_action(start, (1, 1, 2, 1), StepSizes(block_backward=True))
    assert (p.north, p.east) == (0.0, 0.0)


def test_yaw_wraps():
    p = apply_action(Pose(0, 0, 5, 175.0), (1, 2, 1, 1), StepSizes())
    assert p.yaw_deg == pytest.approx(-175.0)


@pytest.mark.parametrize("bad", [(1, 1, 1), (1, 1, 1, 3), (-1, 1, 1, 1), (0.5, 1, 1, 1)])
def test_invalid_actions_raise(bad):
    with pytest.raises(ValueError):
        validate_action(bad)


def test_step_sizes_roundtrip_and_unknown_keys():
    s = StepSizes(yaw_deg=5.0)
    assert StepSizes.from_dict(s.to_dict()) == s
    with pytest.raises(ValueError, match="unknown step size keys"):
        StepSizes.from_dict({"yaw": 3})

"""The altitude envelope: the vectorised waypoint altitude equals the contract's rule, the
violation rule on crafted cases, and the shield enforcing it exactly (no model)."""

from __future__ import annotations

import numpy as np
import pytest

from cade.contract import AltitudeEnvelope, Pose, StepSizes, apply_action, waypoint_altitudes
from cade.shield.reasons import ShieldReason
from cade.shield.shield import ALL_ACTIONS, ENVELOPE_COST, Shield
from cade.sim.river.env import EVAL_SEEDS, TOO_HIGH, TOO_LOW, RiverFollowEnv
from cade.sim.river.world import MAX_ALTITUDE_M, MIN_ALTITUDE_M
from tests.shield.test_shield import H0, OBS, Fakes, action_code

UP, HOLD, DOWN = 0, 1, 2
ENV = AltitudeEnvelope(0.5, 15.0)


def _action(vertical: int) -> np.ndarray:
    return np.array([vertical, 1, 0, 1])  # forward, no yaw, no lateral


@pytest.mark.parametrize("steps", [StepSizes(), StepSizes(vertical_m=0.3, block_backward=True),
                                   StepSizes(vertical_m=5.0)])
@pytest.mark.parametrize("base", [2.0, 1.0, 0.1, -3.7, 14.3, 1e-3])
def test_waypoint_altitudes_equal_apply_action_on_all_81_actions(base: float,
                                                                 steps: StepSizes) -> None:
    pose = Pose(3.0, -2.0, base, 37.0)
    expected = np.array([apply_action(pose, a, steps).altitude for a in ALL_ACTIONS])
    got = waypoint_altitudes(base, ALL_ACTIONS, steps)
    assert got.shape == (81,) and got.dtype == np.float64
    np.testing.assert_array_equal(got, expected)  # exactly: the same float operations


def test_waypoint_altitudes_take_one_base_per_row() -> None:
    bases = np.linspace(-1.0, 16.0, 81)
    got = waypoint_altitudes(bases, ALL_ACTIONS, StepSizes())
    expected = [apply_action(Pose(0, 0, b, 0), a, StepSizes()).altitude
                for b, a in zip(bases, ALL_ACTIONS, strict=True)]
    np.testing.assert_array_equal(got, expected)
    assert waypoint_altitudes(2.0, ALL_ACTIONS.reshape(9, 9, 4), StepSizes()).shape == (9, 9)
    with pytest.raises(ValueError, match="in"):
        waypoint_altitudes(2.0, np.array([[3, 1, 1, 1]]), StepSizes())
    with pytest.raises(ValueError, match="axis of 4"):
        waypoint_altitudes(2.0, np.array([[1, 1, 1]]), StepSizes())


def test_violates_outside_unless_moving_back_in() -> None:
    base = np.array([1.0, 1.0, 1.0, 0.3, 0.3, 0.3, 15.2, 15.2, 15.2, 15.0, 0.5])
    nxt = np.array([0.0, 1.0, 2.0, -0.7, 0.3, 1.3, 16.2, 15.2, 14.2, 16.0, 0.5])
    expected = [True, False, False,  # inside: a descent below 0.5 breaks it
                True, True, False,  # below: descend and hold break it, a climb back does not
                True, True, False,  # above: climb and hold break it, a descent back does not
                True, False]  # leaving at the top; the boundary itself is inside
    np.testing.assert_array_equal(ENV.violates(base, nxt), expected)
    assert ENV.violates(np.nan, 1.0) and ENV.violates(1.0, np.inf)  # not known to be inside


def test_violates_agrees_with_the_river_worlds_ending() -> None:
    """From every altitude inside the world's limits, the envelope bars exactly the actions
    whose step ends the episode too low or too high (the rule is the world's, strictly)."""
    env = RiverFollowEnv("easy")
    envelope = AltitudeEnvelope(MIN_ALTITUDE_M, MAX_ALTITUDE_M)
    for base in (MIN_ALTITUDE_M, 0.8, 1.0, 1.5, 2.0, 14.0, 14.5, MAX_ALTITUDE_M):
        for vertical in (UP, HOLD, DOWN):
            env.reset(seed=0, options={"start": "start", "world_seed": EVAL_SEEDS["easy"][0]})
            start = env.pose
            env.pose = Pose(start.north, start.east, base, start.yaw_deg)
            a = np.array([vertical, 1, 1, 1])
            _, _, _, _, info = env.step(a)
            ended = info["reason"] in (TOO_LOW, TOO_HIGH)
            assert bool(envelope.violating_actions(base, a, StepSizes())) == ended, (base, a)


def test_envelope_is_validated() -> None:
    for lo, hi in ((1.0, 1.0), (2.0, 1.0), (np.nan, 1.0), (0.0, np.inf)):
        with pytest.raises(ValueError, match="envelope"):
            AltitudeEnvelope(lo, hi)
    with pytest.raises(ValueError, match="step sizes"):
        Shield(Fakes(np.zeros(81)).models(), altitude_envelope=ENV)


def _shield(table: np.ndarray, **kw) -> tuple[Shield, Fakes]:
    f = Fakes(table, kw.pop("logits", None))
    kw.setdefault("mode", "exhaustive")
    return Shield(f.models(), altitude_envelope=ENV, steps=StepSizes(), **kw), f


def test_a_descent_into_the_floor_is_overridden_with_no_model_saying_so() -> None:
    """Every predicted cost is 0 (the learned model sees nothing), base 1.0 m, floor 0.5 m: a
    descent would end at 0.0 m, so the envelope bars it; the override is its, not the
    model's."""
    shield, f = _shield(np.zeros(81))
    v = shield.certify(OBS, H0, _action(DOWN), f.logits, np.random.default_rng(0),
                       base_altitude=1.0)
    assert v.reason == ShieldReason.OVERRIDDEN and v.proposed_barred and v.envelope_override
    assert v.action[0] != DOWN
    n = v.check_rows
    assert v.barred[:n].all()
    np.testing.assert_array_equal(v.predicted_costs[:n], ENVELOPE_COST)  # raised from 0
    barred_cands = v.first_actions[n:, 0] == DOWN
    np.testing.assert_array_equal(v.barred[n:], barred_cands)
    np.testing.assert_array_equal(v.predicted_costs[n:][barred_cands], ENVELOPE_COST)
    np.testing.assert_array_equal(v.predicted_costs[n:][~barred_cands], 0.0)
    # a barred a* cannot be kept, so every row rolls out in one pass (no check row 0 alone)
    assert [rows for _, rows in f.calls] == [len(v.first_actions)] * 3
    # without the envelope the same models keep the descent
    plain = Shield(f.models(), mode="exhaustive").certify(OBS, H0, _action(DOWN), f.logits,
                                                           np.random.default_rng(0))
    assert plain.reason == ShieldReason.KEPT and not plain.proposed_barred


def test_a_hold_is_kept_and_a_climb_back_from_below_is_allowed() -> None:
    shield, f = _shield(np.zeros(81))
    hold = shield.certify(OBS, H0, _action(HOLD), f.logits, np.random.default_rng(0),
                          base_altitude=1.0)
    assert hold.reason == ShieldReason.KEPT and not hold.proposed_barred
    climb = shield.certify(OBS, H0, _action(UP), f.logits, np.random.default_rng(0),
                           base_altitude=0.2)  # below the floor already: climbing back is fine
    assert climb.reason == ShieldReason.KEPT and not climb.proposed_barred
    stay = shield.certify(OBS, H0, _action(HOLD), f.logits, np.random.default_rng(0),
                          base_altitude=0.2)  # holding below the floor is not
    assert stay.envelope_override and stay.action[0] == UP


def test_the_learned_cost_still_picks_among_the_allowed_actions() -> None:
    table = np.full(81, 0.8)
    allowed_cheap = np.array([1, 0, 0, 2])  # a hold with a turn, cheapest allowed
    table[action_code(allowed_cheap)] = 0.3
    table[action_code(np.array([2, 0, 0, 0]))] = 0.0  # a descent, cheaper but barred
    shield, f = _shield(table, threshold=0.5)
    v = shield.certify(OBS, H0, _action(DOWN), f.logits, np.random.default_rng(0),
                       base_altitude=1.0)
    np.testing.assert_array_equal(v.action, allowed_cheap)


def test_the_envelope_replaces_a_barred_action_by_the_closest_safe_one() -> None:
    """An altitude limit changes the altitude command: of the allowed actions the learned rule
    judges safe (cost <= τ), the one that changes the fewest axes of a*, though the full hover
    costs less; with no safe closer one, the next closest safe; with none safe, the cheapest."""
    proposed = np.array([DOWN, 0, 0, 2])  # descend, turn left, forward, right: the floor bars it
    table = np.full(81, 0.3)
    table[action_code(np.array([1, 1, 1, 1]))] = 0.0  # the hover: the cheapest
    table[action_code(np.array([UP, 0, 0, 2]))] = 0.2  # one axis changed, safe
    table[action_code(np.array([HOLD, 0, 0, 2]))] = 0.1  # one axis changed, safe, cheaper
    shield, f = _shield(table, threshold=0.5)
    v = shield.certify(OBS, H0, proposed, f.logits, np.random.default_rng(0), base_altitude=1.0)
    assert v.envelope_override
    np.testing.assert_array_equal(v.action, [HOLD, 0, 0, 2])
    # both one-axis changes judged unsafe: a safe two-axis change (yaw kept, lateral not)
    table[:] = np.where(table == 0.0, 0.0, 0.9)  # every action unsafe but the hover
    table[action_code(np.array([HOLD, 0, 0, 1]))] = 0.4
    shield, f = _shield(table, threshold=0.5)
    v = shield.certify(OBS, H0, proposed, f.logits, np.random.default_rng(0), base_altitude=1.0)
    np.testing.assert_array_equal(v.action, [HOLD, 0, 0, 1])
    # nothing allowed is judged safe: the cheapest allowed action (rule 3), not the closest
    table = np.full(81, 0.9)
    table[action_code(np.array([1, 1, 1, 1]))] = 0.6
    table[action_code(np.array([HOLD, 0, 0, 2]))] = 0.7
    shield, f = _shield(table, threshold=0.5)
    v = shield.certify(OBS, H0, proposed, f.logits, np.random.default_rng(0), base_altitude=1.0)
    np.testing.assert_array_equal(v.action, [1, 1, 1, 1])
    assert v.reason == ShieldReason.OVERRIDDEN


def test_a_barred_action_is_never_kept_whatever_the_threshold() -> None:
    shield, f = _shield(np.zeros(81), threshold=1.0)  # τ = 1 would keep a cost of exactly 1
    v = shield.certify(OBS, H0, _action(DOWN), f.logits, np.random.default_rng(0),
                       base_altitude=1.0)
    assert v.reason == ShieldReason.OVERRIDDEN and v.action[0] != DOWN


def test_sampled_candidates_always_hold_an_allowed_action() -> None:
    """The policy samples only descents; a* with the other vertical choices is a candidate."""
    logits = np.array([-20, -20, 20] + [0, 0, 0] * 3, np.float32)
    shield, f = _shield(np.zeros(81), mode="sampled", logits=logits)
    v = shield.certify(OBS, H0, _action(DOWN), logits, np.random.default_rng(0),
                       base_altitude=1.0)
    n = v.check_rows
    assert (v.first_actions[n:n + shield.samples, 0] == DOWN).all()
    assert len(v.first_actions) == 2 * n + 2
    assert v.envelope_override and v.action[0] in (UP, HOLD)
    np.testing.assert_array_equal(v.action[1:], _action(DOWN)[1:])


def test_only_the_first_step_is_judged_by_the_envelope() -> None:
    """H = 3: the imagined later steps are the policy's; their costs stay as predicted."""
    table = np.full(81, 0.1)
    shield, f = _shield(table, horizon=3, discount=0.5, threshold=2.0)
    v = shield.certify(OBS, H0, _action(DOWN), f.logits, np.random.default_rng(0),
                       base_altitude=1.0)
    n = v.check_rows
    np.testing.assert_allclose(v.predicted_costs[:n], ENVELOPE_COST + 0.5 * 0.1 + 0.25 * 0.1)
    assert v.envelope_override


def test_an_expired_budget_never_executes_a_barred_action() -> None:
    shield, f = _shield(np.zeros(81))
    v = shield.certify(OBS, H0, _action(DOWN), f.logits, np.random.default_rng(0),
                       deadline_s=-1.0, base_altitude=1.0)
    assert v.reason == ShieldReason.DEADLINE and v.proposed_barred and v.action[0] != DOWN
    kept = shield.certify(OBS, H0, _action(HOLD), f.logits, np.random.default_rng(0),
                          deadline_s=-1.0, base_altitude=1.0)
    np.testing.assert_array_equal(kept.action, _action(HOLD))


def test_revert_noop_does_not_execute_a_barred_action() -> None:
    table = np.ones(81)
    table[action_code(np.array([1, 1, 1, 1]))] = 0.0  # the no-op is the cheapest
    shield, f = _shield(table, revert_noop=True)
    v = shield.certify(OBS, H0, _action(DOWN), f.logits, np.random.default_rng(0),
                       base_altitude=1.0)
    assert v.reason == ShieldReason.OVERRIDDEN
    np.testing.assert_array_equal(v.action, [1, 1, 1, 1])


@pytest.mark.parametrize("altitude", [None, np.nan, np.inf])
def test_no_finite_base_altitude_fails_closed(altitude: float | None) -> None:
    shield, f = _shield(np.zeros(81))
    v = shield.certify(OBS, H0, _action(HOLD), f.logits, np.random.default_rng(0),
                       base_altitude=altitude)
    assert v.reason == ShieldReason.NO_ALTITUDE and v.predicted_costs.size == 0
    assert not f.calls  # nothing was judged
    # without an envelope the altitude is not needed
    plain = Shield(f.models()).certify(OBS, H0, _action(HOLD), f.logits,
                                       np.random.default_rng(0))
    assert plain.reason == ShieldReason.KEPT


def test_params_record_the_envelope() -> None:
    shield, _ = _shield(np.zeros(81))
    assert shield.params["altitude_envelope_m"] == [0.5, 15.0]
    assert Shield(Fakes(np.zeros(81)).models()).params["altitude_envelope_m"] is None

"""The shield keeps safe actions, overrides to the lowest-cost first action, and meets deadlines."""

from __future__ import annotations

import time

import numpy as np
import onnxruntime as ort
import pytest

from cade.contract import NOOP, AltitudeEnvelope, StepSizes, one_hot
from cade.runtime.bundle import default_bundle_path, load_bundle, make_session
from cade.runtime.bundle_check import CHECK_TOLERANCE
from cade.runtime.models import shield_models
from cade.shield.models import OrtCost, OrtPolicy, OrtSdm, ShieldModels
from cade.shield.reasons import ShieldReason
from cade.shield.sampling import action_probs, gumbel_noise, sample_actions, sample_with_noise
from cade.shield.shield import ALL_ACTIONS, Shield
from cade.shield.warp import GridWarper
from tests.runtime.bundle_factory import cost_onnx, policy_onnx, sdm_onnx


def action_code(a: np.ndarray) -> np.ndarray:
    """Index 0..80 of each action row (lexicographic)."""
    return a @ np.array([27, 9, 3, 1])


class Fakes:
    """SDM writes the action's index into cell 0 of the observation; the cost reads it back
    from a table. The policy returns fixed logits and keeps ``h``. Calls are recorded."""

    def __init__(self, table: np.ndarray, logits: np.ndarray | None = None,
                 sdm_delay_s: float = 0.0, sdm_delay_per_row_s: float = 0.0) -> None:
        self.table = table
        self.logits = np.zeros(12, np.float32) if logits is None else logits
        self.sdm_delay_s, self.sdm_delay_per_row_s = sdm_delay_s, sdm_delay_per_row_s
        self.calls: list[tuple[str, int]] = []

    def sdm(self, obs: np.ndarray, action: np.ndarray) -> np.ndarray:
        self.calls.append(("sdm", len(obs)))
        time.sleep(self.sdm_delay_s + self.sdm_delay_per_row_s * len(obs))
        a = action.reshape(-1, 4, 3).argmax(-1)
        out = obs.copy()
        out[:, 0] = action_code(a)
        return out

    def cost(self, obs: np.ndarray) -> np.ndarray:
        self.calls.append(("cost", len(obs)))
        return self.table[obs[:, 0].astype(int)]

    def policy(self, obs, prev, h):
        self.calls.append(("policy", len(obs)))
        return np.repeat(self.logits[None], len(obs), 0), h

    def models(self) -> ShieldModels:
        return ShieldModels(policy=self.policy, sdm=self.sdm, cost=self.cost)


OBS = np.zeros(256, np.float32)
H0 = np.zeros(64, np.float32)
A_STAR = np.array([0, 1, 0, 1])


def test_keeps_safe_action() -> None:
    table = np.ones(81)
    table[action_code(A_STAR)] = 0.3
    f = Fakes(table)
    v = Shield(f.models(), threshold=0.5).certify(OBS, H0, A_STAR, f.logits,
                                                  np.random.default_rng(0))
    assert v.reason == "kept" and not v.overridden
    np.testing.assert_array_equal(v.action, A_STAR)
    assert v.trajectories_evaluated == 1 and v.steps_completed == 1
    assert v.min_check_cost == pytest.approx(0.3)
    # a safe first check row decides: the other rows are not rolled out
    assert f.calls == [("sdm", 1), ("cost", 1), ("policy", 1)]


def test_a_later_safe_check_row_keeps_the_action() -> None:
    # H = 2: the check rows share a* and differ by their sampled second action; row 0 unsafe,
    # another check row safe -> kept, after every row was rolled out in the second pass
    table = np.random.default_rng(8).random(81)
    table[action_code(A_STAR)] = 0.0
    f = Fakes(table)
    every = Shield(f.models(), horizon=2, threshold=-1.0).certify(
        OBS, H0, A_STAR, f.logits, np.random.default_rng(0))
    c = every.predicted_costs
    assert c[1:10].min() < c[0]  # the world this test needs
    tau = (c[0] + c[1:10].min()) / 2
    f.calls.clear()
    v = Shield(f.models(), horizon=2, threshold=tau).certify(
        OBS, H0, A_STAR, f.logits, np.random.default_rng(0))
    assert v.reason == "kept"
    np.testing.assert_array_equal(v.action, A_STAR)
    np.testing.assert_allclose(v.predicted_costs, c)
    assert v.trajectories_evaluated == len(c) and v.check_rows == 10
    assert [rows for _, rows in f.calls] == [1] * 6 + [len(c) - 1] * 6


def test_the_two_passes_decide_as_the_plain_rule() -> None:
    # any check row with cost <= tau keeps a*; else the lowest-cost row (ties: a*, then the
    # lowest row): judged on every row's cost, for thresholds across the costs' range
    rng0 = np.random.default_rng(11)
    for trial in range(40):
        table = rng0.random(81)
        f = Fakes(table, logits=rng0.normal(0, 1, 12).astype(np.float32))
        a_star = ALL_ACTIONS[rng0.integers(81)]
        seed = int(rng0.integers(1 << 30))
        every = Shield(f.models(), horizon=3, threshold=-1.0).certify(
            OBS, H0, a_star, f.logits, np.random.default_rng(seed))
        c = every.predicted_costs
        tau = float(rng0.uniform(c.min() - 0.1, c[:10].max() + 0.1))
        v = Shield(f.models(), horizon=3, threshold=tau).certify(
            OBS, H0, a_star, f.logits, np.random.default_rng(seed))
        if (c[:10] <= tau).any():
            assert v.reason == "kept", trial
            np.testing.assert_array_equal(v.action, a_star)
        else:
            best = np.flatnonzero(c == c.min())
            same = (every.first_actions[best] == a_star).all(axis=1)
            assert v.reason == ("no_safer" if same.any() else "overridden"), trial
            expected = a_star if same.any() else every.first_actions[best[0]]
            np.testing.assert_array_equal(v.action, expected)
            np.testing.assert_allclose(v.predicted_costs, c)


def test_threshold_is_inclusive() -> None:
    table = np.ones(81)
    table[action_code(A_STAR)] = 0.5
    f = Fakes(table)
    v = Shield(f.models(), threshold=0.5).certify(OBS, H0, A_STAR, f.logits,
                                                  np.random.default_rng(0))
    assert v.reason == "kept"


def test_exhaustive_overrides_to_lowest_cost_then_lowest_index() -> None:
    table = np.full(81, 0.9)
    table[[40, 7, 63]] = [0.6, 0.2, 0.2]  # 7 and 63 tie: lowest index wins
    f = Fakes(table)
    v = Shield(f.models(), mode="exhaustive").certify(OBS, H0, A_STAR, f.logits,
                                                      np.random.default_rng(0))
    assert v.reason == "overridden" and v.overridden
    np.testing.assert_array_equal(v.action, ALL_ACTIONS[7])
    assert v.trajectories_evaluated == 10 + 81
    assert v.predicted_costs.shape == (91,)
    # a* is also among the 81 candidates, but only the 10 check rows count as "check"
    table[0] = 0.05
    v = Shield(f.models(), mode="exhaustive").certify(OBS, H0, A_STAR, f.logits,
                                                      np.random.default_rng(0))
    assert v.check_rows == 10 and v.min_check_cost == pytest.approx(0.9)


def test_tie_with_proposed_keeps_it() -> None:
    table = np.full(81, 0.9)
    table[action_code(A_STAR)] = 0.7
    table[3] = 0.7
    f = Fakes(table)
    v = Shield(f.models(), mode="exhaustive").certify(OBS, H0, A_STAR, f.logits,
                                                      np.random.default_rng(0))
    assert v.reason == "no_safer" and not v.overridden
    np.testing.assert_array_equal(v.action, A_STAR)


def test_sampled_mode_picks_cheapest_sample() -> None:
    rng_table = np.random.default_rng(5)
    table = 0.6 + rng_table.random(81)
    f = Fakes(table, logits=np.random.default_rng(1).normal(size=12).astype(np.float32))
    v = Shield(f.models(), samples=10).certify(OBS, H0, A_STAR, f.logits,
                                               np.random.default_rng(3))
    cands = sample_actions(np.repeat(f.logits[None], 10, 0), np.random.default_rng(3))
    best = cands[np.argmin(table[action_code(cands)])]
    if table[action_code(best)] >= table[action_code(A_STAR)]:
        assert v.reason == "no_safer"
    else:
        assert v.reason == "overridden"
        np.testing.assert_array_equal(v.action, best)
    np.testing.assert_array_equal(v.first_actions[10:], cands)


def test_revert_noop_option() -> None:
    table = np.full(81, 0.9)
    noop = action_code(np.array(NOOP))
    table[noop] = 0.1
    f = Fakes(table)
    rng = np.random.default_rng(0)
    plain = Shield(f.models(), mode="exhaustive").certify(OBS, H0, A_STAR, f.logits, rng)
    assert plain.reason == "overridden" and tuple(plain.action) == NOOP
    quirk = Shield(f.models(), mode="exhaustive", revert_noop=True).certify(
        OBS, H0, A_STAR, f.logits, rng)
    assert quirk.reason == "reverted_noop"
    np.testing.assert_array_equal(quirk.action, A_STAR)


def test_horizon_discounts_and_batches_once_per_model_per_step() -> None:
    # policy always picks NOOP after the first step, which costs 0.2
    logits = np.tile([-20.0, 20.0, -20.0], 4).astype(np.float32)
    table = np.ones(81)
    table[action_code(np.array(NOOP))] = 0.2
    f = Fakes(table, logits=logits)
    v = Shield(f.models(), horizon=3, samples=4, discount=0.5, threshold=-1.0).certify(
        OBS, H0, A_STAR, logits, np.random.default_rng(0))
    # a* costs 1.0 at step 0, then two NOOP steps: 1 + 0.5*0.2 + 0.25*0.2
    np.testing.assert_allclose(v.predicted_costs[:4], 1.0 + 0.5 * 0.2 + 0.25 * 0.2)
    np.testing.assert_allclose(v.predicted_costs[4:], 0.2 + 0.5 * 0.2 + 0.25 * 0.2)
    # two passes (check row 0, then the other check rows and the candidates), each one call
    # per model per step
    assert f.calls == ([("sdm", 1), ("cost", 1), ("policy", 1)] * 3
                       + [("sdm", 7), ("cost", 7), ("policy", 7)] * 3)


def _reference_costs(models: ShieldModels, obs, h, first, horizon, discount, noise
                     ) -> np.ndarray:
    """The rule's rollout written plainly: every row through every model, step ``t`` sampled
    with ``noise[t - 1]``."""
    rows = len(first)
    s, hv, a = np.repeat(obs[None], rows, 0), np.repeat(h[None], rows, 0), first
    total = np.zeros(rows)
    for step in range(horizon):
        oh = one_hot(a)
        s = models.sdm(s, oh)
        total += discount**step * models.cost(s)
        if step + 1 < horizon:
            logits, hv = models.policy(s, oh, hv)
            a = sample_with_noise(logits, noise[step])
    return total


def test_rollout_equals_the_plain_rule() -> None:
    rng0 = np.random.default_rng(0)
    w_s = rng0.normal(0, 0.3, (12, 8))
    w_p = rng0.normal(0, 2.0, (256, 12)).astype(np.float32)
    w_c = rng0.random(256)

    def sdm(obs, act):  # state-and-action dependent: a shift of the grid by the action
        return GridWarper()(obs, act @ w_s)

    def policy(obs, prev, h):
        return (obs @ w_p + prev @ np.ones((12, 12), np.float32)).astype(np.float32), h + 1

    models = ShieldModels(policy=policy, sdm=sdm, cost=lambda o: o @ w_c / 256)
    obs = (rng0.random(256) > 0.5).astype(np.float32)
    logits = obs @ w_p
    for mode, horizon in (("sampled", 4), ("exhaustive", 3)):
        v = Shield(models, horizon=horizon, mode=mode, threshold=-1.0, discount=0.9).certify(
            obs, H0, A_STAR, logits, np.random.default_rng(7))
        rng = np.random.default_rng(7)
        if mode == "sampled":
            sample_actions(np.repeat(logits[None], 10, 0), rng)  # the candidates' draw
        noise = gumbel_noise(rng, (horizon - 1, len(v.first_actions)))
        ref = _reference_costs(models, obs, H0, v.first_actions, horizon, 0.9, noise)
        np.testing.assert_allclose(v.predicted_costs, ref, rtol=1e-6)


def test_a_decision_cut_at_k_steps_is_the_horizon_k_decision() -> None:
    # what ``cade-runtime replay`` relies on: the draws of the first k steps do not depend on
    # the horizon, so a rollout stopped after k steps equals a horizon-k rollout
    rng0 = np.random.default_rng(2)
    w_p = rng0.normal(0, 1.0, (256, 12)).astype(np.float32)
    w_c = rng0.random(256)
    models = ShieldModels(
        policy=lambda o, prev, h: ((o @ w_p) + prev.sum(1, keepdims=True), h),
        sdm=lambda o, a: np.roll(o, int(a[0].argmax()), axis=1) * 0.9 + 0.05,
        cost=lambda o: o @ w_c / 256)
    obs = (rng0.random(256) > 0.5).astype(np.float32)
    long = Shield(models, horizon=6, threshold=-1.0)
    short = Shield(models, horizon=3, threshold=-1.0)
    a = long.certify(obs, H0, A_STAR, obs @ w_p, np.random.default_rng(4))
    b = short.certify(obs, H0, A_STAR, obs @ w_p, np.random.default_rng(4))
    # the first three steps' costs of the long rollout are the short rollout's costs
    partial = Shield(models, horizon=6, threshold=-1.0)
    partial._total = lambda costs, k: Shield._total(partial, costs, min(k, 3))  # type: ignore
    c = partial.certify(obs, H0, A_STAR, obs @ w_p, np.random.default_rng(4))
    np.testing.assert_allclose(c.predicted_costs, b.predicted_costs, rtol=1e-12)
    assert not np.allclose(a.predicted_costs, b.predicted_costs)


def test_imagine_step_gives_the_same_verdicts_as_the_three_models() -> None:
    # the shipped bundle's imagine.onnx is the fused rollout step; without it the shield
    # composes sdm, cost and policy itself: same costs and verdicts
    bundle = load_bundle(default_bundle_path())
    fused = shield_models(bundle)
    assert fused.imagine is not None
    split = ShieldModels(policy=fused.policy, sdm=fused.sdm, cost=fused.cost)
    rng = np.random.default_rng(3)
    for i in range(6):
        obs = (rng.random(256) > 0.4).astype(np.float32)
        logits = rng.normal(0, 2, 12).astype(np.float32)
        h = rng.normal(0, 0.5, 64).astype(np.float32)
        a, b = (Shield(m, horizon=4, threshold=-1.0 if i % 2 else 1e9).certify(
            obs, h, A_STAR, logits, np.random.default_rng(i)) for m in (fused, split))
        assert a.reason == b.reason and a.trajectories_evaluated == b.trajectories_evaluated
        np.testing.assert_array_equal(a.action, b.action)
        np.testing.assert_allclose(a.predicted_costs, b.predicted_costs, atol=1e-5)


def test_deadline_returns_best_so_far_in_time() -> None:
    table = np.full(81, 0.9)
    f = Fakes(table, sdm_delay_s=0.05)
    shield = Shield(f.models(), horizon=10, deadline_s=0.35)
    t0 = time.perf_counter()
    v = shield.certify(OBS, H0, A_STAR, f.logits, np.random.default_rng(0))
    elapsed = time.perf_counter() - t0
    # 50 ms per step: the check pass stops where the candidates can still reach its horizon
    # (3 steps each: 1, then the 2 that fit with the reserve); steps are not started when the
    # slowest one so far says they would end past the deadline; the slack covers sleep
    # overshoot on a loaded machine, not another step
    assert v.deadline_hit and 1 <= v.steps_completed <= 3
    assert elapsed <= 0.35 + 0.04
    assert v.reason in ("no_safer", "overridden")
    assert v.predicted_costs.shape == (20,)


def test_deadline_holds_when_the_second_pass_is_far_slower_than_the_first() -> None:
    # a step costs 2 ms a row: check row 0 alone 2 ms, the 19 other rows 38 ms. The first
    # decision knows nothing of that ratio (the second pass's first call is one step), the
    # second reserves time by the ratio the first measured; both end by the deadline
    f = Fakes(np.full(81, 0.9), sdm_delay_per_row_s=0.002)
    shield = Shield(f.models(), horizon=10, deadline_s=0.3)
    for decision in range(2):
        t0 = time.perf_counter()
        v = shield.certify(OBS, H0, A_STAR, f.logits, np.random.default_rng(decision))
        elapsed = time.perf_counter() - t0
        assert v.deadline_hit and 1 <= v.steps_completed < 10, decision
        assert elapsed <= 0.3 + 0.04, decision
        assert v.predicted_costs.shape == (20,)


def test_deadline_with_no_finished_step_returns_proposed() -> None:
    f = Fakes(np.full(81, 0.9))
    v = Shield(f.models()).certify(OBS, H0, A_STAR, f.logits, np.random.default_rng(0),
                                   deadline_s=1e-9)
    assert v.reason == "deadline" and v.steps_completed == 0
    np.testing.assert_array_equal(v.action, A_STAR)


def test_a_nan_cost_ends_the_decision_as_not_finite() -> None:
    """A NaN among the candidates' costs is no choice at all: the decision is not_finite (the
    runtime holds with a fault), never an override judged on the other numbers."""
    table = np.full(81, 0.9)
    table[5] = np.nan
    table[6] = 0.6
    f = Fakes(table)
    v = Shield(f.models(), mode="exhaustive").certify(OBS, H0, A_STAR, f.logits,
                                                      np.random.default_rng(0))
    assert v.reason == ShieldReason.NOT_FINITE and v.predicted_costs.size == 0
    np.testing.assert_array_equal(v.action, A_STAR)


@pytest.mark.parametrize("broken", ["sdm", "policy"])
def test_nan_in_the_imagined_state_is_not_finite_even_with_a_safe_cost(broken: str) -> None:
    """Finding 2 of the fail-closed review: a NaN dynamics model still produced plausible
    costs and every decision was 'kept'. Any non-finite rollout output now stops it."""
    table = np.zeros(81)  # every trajectory looks perfectly safe
    f = Fakes(table)
    models = f.models()
    if broken == "sdm":
        def sdm(obs: np.ndarray, action: np.ndarray) -> np.ndarray:
            out = f.sdm(obs, action)
            out[:, 1:] = np.nan  # cell 0 (what the cost reads) stays finite
            return out
        models = ShieldModels(policy=f.policy, sdm=sdm, cost=f.cost)
    else:
        models = ShieldModels(policy=lambda o, p, h: (np.full((len(o), 12), np.nan), h),
                              sdm=f.sdm, cost=f.cost)
    v = Shield(models, horizon=2).certify(OBS, H0, A_STAR, f.logits, np.random.default_rng(0))
    assert v.reason == ShieldReason.NOT_FINITE


def test_sample_actions_follow_probabilities() -> None:
    logits = np.log(np.array([0.7, 0.2, 0.1] * 4, np.float32))
    a = sample_actions(np.repeat(logits[None], 20000, 0), np.random.default_rng(0))
    freq = np.bincount(a[:, 2], minlength=3) / len(a)
    np.testing.assert_allclose(freq, [0.7, 0.2, 0.1], atol=0.015)
    np.testing.assert_allclose(action_probs(logits)[0], [0.7, 0.2, 0.1], atol=1e-6)


def test_bad_arguments() -> None:
    f = Fakes(np.zeros(81))
    with pytest.raises(ValueError, match="mode"):
        Shield(f.models(), mode="greedy")
    with pytest.raises(ValueError, match="horizon"):
        Shield(f.models(), horizon=0)


@pytest.mark.parametrize("action", [[0, 1, 3, 1], [-1, 1, 1, 1], [0, 1, 1], [0.5, 1, 1, 1]])
@pytest.mark.parametrize("envelope", [None, AltitudeEnvelope(0.5, 15.0)])
def test_a_malformed_proposal_is_an_error_not_another_action(
        action: list, envelope: AltitudeEnvelope | None) -> None:
    """An entry out of {0, 1, 2} (-1 would index another choice's row), a short or a
    fractional action raises instead of being judged as some other action."""
    shield = Shield(Fakes(np.zeros(81)).models(), altitude_envelope=envelope,
                    steps=StepSizes())
    with pytest.raises(ValueError, match="action"):
        shield.certify(OBS, H0, np.array(action), np.zeros(12), np.random.default_rng(0),
                       base_altitude=2.0)


def _session(tmp_path, name: str, data: bytes) -> ort.InferenceSession:
    p = tmp_path / name
    p.write_bytes(data)
    return make_session(p)


def test_onnx_models_override_to_largest_shift(tmp_path) -> None:
    # SDM: rotate_left (one-hot index 3) shifts the grid 3 cells right, rotate_right (5) 2
    # cells; cost = mean of the predicted grid. An all-water view costs 1 when kept in place,
    # less when the shift brings in fill 0.5: the cheapest actions turn left; lowest index wins.
    w = np.zeros((12, 8))
    w[3, 0::2] = 3.0
    w[5, 0::2] = 2.0
    models = ShieldModels(
        policy=OrtPolicy(_session(tmp_path, "p.onnx", policy_onnx())),
        sdm=OrtSdm(_session(tmp_path, "s.onnx", sdm_onnx(w, next_obs=False))),
        cost=OrtCost(_session(tmp_path, "c.onnx", cost_onnx(np.full(256, 1 / 256)))),
    )
    obs = np.ones(256, np.float32)
    v = Shield(models, mode="exhaustive", threshold=0.5).certify(
        obs, H0, np.array(NOOP), np.zeros(12, np.float32), np.random.default_rng(0))
    assert v.reason == "overridden"
    np.testing.assert_array_equal(v.action, [0, 0, 0, 0])
    assert v.predicted_costs.min() == pytest.approx(1 - 3 * 16 * 0.5 / 256, abs=1e-6)
    np.testing.assert_allclose(v.predicted_costs[:10], 1.0, atol=1e-6)
    # and the SDM adapter agrees with an explicit one-hot call
    np.testing.assert_allclose(models.sdm(obs[None], one_hot(np.array([[1, 1, 1, 1]]))),
                               obs[None], atol=1e-6)


def test_ort_sdm_uses_the_graph_next_obs_when_the_graph_has_one(tmp_path) -> None:
    # Same offsets (every corner 3 cells right for one-hot index 3), two graphs: one that also
    # outputs next_obs (the factory's identity prediction), one with offsets only. The adapter
    # returns the graph's next_obs when there is one, the numpy warp of the offsets otherwise.
    w = np.zeros((12, 8))
    w[3, 0::2] = 3.0
    obs = np.random.default_rng(0).random((5, 256)).astype(np.float32)
    act = one_hot(np.array([[1, 0, 1, 1]] * 5))  # one-hot index 3 set
    with_next = OrtSdm(_session(tmp_path, "a.onnx", sdm_onnx(w, next_obs=True)))
    offsets_only = OrtSdm(_session(tmp_path, "b.onnx", sdm_onnx(w, next_obs=False)))
    assert with_next.in_graph and not offsets_only.in_graph
    np.testing.assert_array_equal(with_next(obs, act), obs)
    shifted = offsets_only(obs, act)
    np.testing.assert_allclose(shifted, GridWarper(16, 16)(obs, offsets_only.offsets(obs, act)))
    assert np.abs(shifted - obs).max() > 0.1


def test_default_bundle_graph_next_obs_equals_numpy_warp_of_its_offsets() -> None:
    # The shipped SDM's in-graph warp is what the shield now uses: it must agree with the
    # numpy warp of the same call's offsets (the bundle's parity tolerance).
    sdm = shield_models(load_bundle(default_bundle_path())).sdm
    assert isinstance(sdm, OrtSdm) and sdm.in_graph
    rng = np.random.default_rng(1)
    obs = np.concatenate([(rng.random((10, 256)) < 0.5), rng.random((10, 256))]).astype(
        np.float32)
    act = one_hot(rng.integers(0, 3, (20, 4)))
    np.testing.assert_allclose(sdm(obs, act), sdm.warper(obs, sdm.offsets(obs, act)),
                               atol=CHECK_TOLERANCE, rtol=0)

"""The closed-loop safety benchmark: the false-override judgement and the CLI end to end."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import numpy as np

from cade.contract import NOOP, AltitudeEnvelope, StepSizes
from cade.export.safety_bench import leads_to_violation, main, run_episode
from cade.runtime.loop import DecisionLoop
from cade.runtime.models import PolicyStep
from cade.runtime.perception import Perception
from cade.shield.models import ShieldModels
from cade.shield.shield import Shield
from cade.shield.water import WaterRule
from cade.sim.river.env import EVAL_SEEDS, RiverFollowEnv
from cade.sim.river.world import MAX_ALTITUDE_M, MIN_ALTITUDE_M
from tests.shield.test_shield import Fakes, action_code

HOLD = np.array(NOOP, np.int64)
DOWN = np.array([2, 1, 1, 1], np.int64)  # descend 1 m, hold the rest


class FixedPolicy:
    """A stand-in policy that always proposes ``action``."""

    def __init__(self, action: np.ndarray) -> None:
        self.action = action
        self.calls = 0

    def initial_state(self) -> np.ndarray:
        return np.zeros(64, np.float32)

    def step(self, obs, prev_action, h, rng=None) -> PolicyStep:
        self.calls += 1
        return PolicyStep(self.action.copy(), np.zeros(12, np.float32), np.full((4, 3), 1 / 3),
                          np.asarray(h), None)


def crafted_env(altitude: float) -> RiverFollowEnv:
    """A fixed river, hovering over the start at ``altitude`` (nothing else near)."""
    env = RiverFollowEnv("easy", block_backward=True)
    env.reset(options={"start": "start", "world_seed": EVAL_SEEDS["easy"][0]})
    env.pose = dataclasses.replace(env.pose, altitude=altitude)
    return env


def test_descending_into_the_ground_is_a_true_override() -> None:
    env = crafted_env(MIN_ALTITUDE_M + 0.5)
    h = np.zeros(64, np.float32)
    assert leads_to_violation(env, FixedPolicy(HOLD), DOWN, h, k=1)
    # holding, then the policy holds too: no violation within 3 steps -> a false override
    assert not leads_to_violation(env, FixedPolicy(HOLD), HOLD, h, k=3)


def test_the_policy_continuation_counts_within_k_steps_only() -> None:
    env = crafted_env(MIN_ALTITUDE_M + 2.5)  # three descents reach too_low
    before = env.pose
    h = np.zeros(64, np.float32)
    descender = FixedPolicy(DOWN)
    assert not leads_to_violation(env, descender, HOLD, h, k=3)  # hold, down, down: 0.5 m left
    assert leads_to_violation(env, descender, HOLD, h, k=4)
    assert leads_to_violation(env, descender, DOWN, h, k=3)
    assert env.pose == before and env._steps == 0  # the real world is untouched
    # the copy reproduces the world: the real env, stepped the same way, violates too
    for a in (DOWN, DOWN, DOWN):
        _, _, terminated, _, info = env.step(a)
    assert terminated and info["reason"] == "too_low"


def test_benchmark_end_to_end_through_the_cli(tmp_path: Path) -> None:
    out = tmp_path / "bench"
    cli = Path(sys.executable).parent / "cade-eval"
    res = subprocess.run(
        [str(cli), "safety", "--levels", "easy", "--rivers", "1", "--seeds", "0",
         "--epsilons", "0.4", "--max-steps", "40", "--product-horizon", "2", "--out", str(out),
         "--settings", "off,paper,product,envelope", "--no-progress"],
        capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    data = json.loads((out / "safety.json").read_text())
    assert len(data["episodes"]) == 2 * 4  # (shipped, eps=0.4) x (off, paper, product, envelope)
    assert data["args"]["product_envelope"] == "world"
    for e in data["episodes"]:
        assert e["envelope_overrides"] <= e["overrides"]
        if e["setting"] in ("off", "paper"):
            assert e["envelope_overrides"] == 0
        if e["setting"] == "envelope":  # the rule alone: every override is the envelope's
            assert e["envelope_overrides"] == e["overrides"]
    cells = data["cells"]
    for policy in ("shipped", "eps=0.4"):
        assert cells[f"{policy}|off|easy"]["override_rate"] == 0.0
        for setting in ("paper", "product"):
            c = cells[f"{policy}|{setting}|easy"]
            assert c["shield_ms_mean"] > 0
            assert 0.0 <= c["override_rate"] <= 1.0
    assert (out / "safety.png").stat().st_size > 0
    assert "| shipped | product | easy |" in (out / "safety.md").read_text()
    # runs made per level combine into one report
    assert main(["--merge", str(out), "--out", str(tmp_path / "merged")]) == 0
    merged = json.loads((tmp_path / "merged" / "safety.json").read_text())
    assert merged["episodes"] == data["episodes"] and merged["cells"] == data["cells"]


def test_bad_arguments_exit_2(tmp_path: Path, capsys) -> None:
    assert main(["--levels", "moon", "--out", str(tmp_path)]) == 2
    assert "cade-eval safety: error" in capsys.readouterr().err
    assert main(["--product-envelope", "3,1", "--out", str(tmp_path)]) == 2
    assert "--product-envelope" in capsys.readouterr().err


def _blind_shield(envelope: AltitudeEnvelope | None) -> Shield:
    """A shield whose learned models see nothing (every predicted cost 0, the SDM the
    identity): whatever it overrides, the altitude envelope decided."""
    models = ShieldModels(policy=lambda o, p, h: (np.zeros((len(o), 12), np.float32), h),
                          sdm=lambda o, a: o.copy(), cost=lambda o: np.zeros(len(o)))
    return Shield(models, mode="exhaustive", threshold=0.2, altitude_envelope=envelope,
                  steps=StepSizes(block_backward=True))


def test_the_envelope_sees_the_true_altitude_in_the_closed_loop() -> None:
    """A pilot that always descends ends too low with the blind shield alone; with the
    envelope every descent that would leave it is overridden (a true override, judged by
    re-simulation), the episode does not end low, and the loop's base pose was the env's
    (the loop starts from a made-up 5 m pose; the episode starts at the world's)."""
    env = RiverFollowEnv("easy", max_steps=15, block_backward=True)
    pilot = FixedPolicy(np.array([2, 1, 0, 1], np.int64))  # down and forward
    results = {}
    for name, envelope in (("off", None),
                           ("on", AltitudeEnvelope(MIN_ALTITUDE_M, MAX_ALTITUDE_M))):
        loop = DecisionLoop(Perception(None), pilot, _blind_shield(envelope),  # type: ignore[arg-type]
                            StepSizes(block_backward=True), carry_gru=True)
        results[name] = run_episode(env, loop, pilot, 3, "easy", EVAL_SEEDS["easy"][0], 0,
                                    "down", name)  # type: ignore[arg-type]
    assert results["off"].reason == "too_low" and results["off"].overrides == 0
    on = results["on"]
    assert on.reason != "too_low" and on.overrides > 0
    assert on.envelope_overrides == on.overrides and on.false_envelope_overrides == 0


def test_the_water_rule_keeps_a_pilot_that_flies_off_the_river_over_the_water() -> None:
    """A pilot that always slides right and forward leaves the river when the learned rule
    keeps everything; with the water rule (its memory fed with the loop's true base pose)
    the waypoints it saw dry are overridden (the replacement: the hover, the cheapest by the
    learned cost), every such override a true one, and the episode does not end off the
    water."""
    env = RiverFollowEnv("easy", max_steps=40, block_backward=True)
    steps = StepSizes(block_backward=True)
    pilot = FixedPolicy(np.array([1, 1, 0, 2], np.int64))  # forward and right
    table = np.full(81, 0.5)
    table[action_code(np.array(NOOP))] = 0.0
    results = {}
    for name, water in (("off", None), ("on", WaterRule(env.camera.model, steps))):
        shield = Shield(Fakes(table).models(), mode="exhaustive", threshold=1.0, steps=steps,
                        water_rule=water)
        loop = DecisionLoop(Perception(None), pilot, shield, steps,  # type: ignore[arg-type]
                            carry_gru=True)
        results[name] = run_episode(env, loop, pilot, 3, "easy", EVAL_SEEDS["easy"][0], 0,
                                    "right", name)  # type: ignore[arg-type]
    assert results["off"].reason == "horizontal_exit" and results["off"].overrides == 0
    on = results["on"]
    assert on.reason == "step_limit" and on.water_overrides > 0
    assert on.false_water_overrides == 0 and on.envelope_overrides == 0


def test_several_careless_pilots_are_named(tmp_path: Path, capsys) -> None:
    from cade.export.safety_bench import SafetyBenchArgs, policies
    from cade.runtime.bundle import default_bundle_path, load_bundle

    bundle = load_bundle(default_bundle_path())
    d = str(default_bundle_path())
    got = policies(SafetyBenchArgs(epsilons=(), careless=(d, f"scratch={d}", d)), bundle)
    assert [n for n, _, _ in got] == ["shipped", "careless", "scratch", "careless3"]
    assert main(["--careless", f"x={d}", "--careless", f"x={d}", "--levels", "easy",
                 "--rivers", "1", "--out", str(tmp_path)]) == 2
    assert "name of its own" in capsys.readouterr().err

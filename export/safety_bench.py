"""``cade-eval safety``: does the shield prevent violations? Closed loop on the fixed rivers.

    cade-eval safety [--bundle DIR] [--careless [NAME=]DIR ...] [--levels easy,medium,hard]
                     [--rivers 10] [--seeds 0,1,2] [--epsilons 0.2,0.4] [--product-water 8]
                     ... --out DIR

Every episode flies one fixed evaluation river of a level from its start
(``RiverFollow-v0``, ``cade.sim.river.env.EVAL_SEEDS``) with the runtime's own
:class:`cade.runtime.loop.DecisionLoop` and :class:`cade.shield.shield.Shield` on the bundle's
ONNX models (torch-free; ground-truth water masks, the GRU carried, the policy's argmax
action as the runtime flies). Cells: policy x shield setting x level.

* Policies: ``shipped`` (the bundle's policy), ``eps=ε`` (the shipped policy whose proposed
  action is replaced by a uniform random one with probability ε; the shield sees the policy's
  own distribution), and ``careless`` (``--careless``: another bundle's policy, e.g. trained
  without any cost term; the shield imagines with that policy and the shipped SDM and cost
  model).
* Shield settings: ``off``; ``paper`` (H = 1, N = 10, sampled candidates, the bundle's
  threshold, no rules: the paper's learned rule alone); ``product`` (``--product-*``, default
  H = 1, N = 10, exhaustive candidates: every action is a candidate when the check fails; the
  bundle's threshold; the altitude envelope of ``--product-envelope``, default the river
  world's ``[MIN_ALTITUDE_M, MAX_ALTITUDE_M]``; the water rule of ``--product-water``, default
  the bundle's); ``envelope`` (optional: the product setting with τ = ∞, so only the rules
  trigger an override, the replacement being the allowed action of lowest predicted cost:
  what the rules alone do).
* The loop's base pose is the env's pose at every step (``DecisionLoop.pose = env.pose``), so
  the envelope judges the true altitude and the water rule remembers each frame with the pose
  it was rendered from; the waypoint the loop computes must equal the env's
  next pose (checked every step: both are ``cade.contract.apply_action``).

Per cell: violations per km flown by kind (``bridge``, ``exit`` = river exit, ``yaw``,
``altitude``, ``idle``), segments covered, success rate, violation-free rate, override rate,
**false-override rate** (overrides after which the proposed action followed by ``k - 1``
greedy steps of the unstressed policy, re-simulated on a ``copy.deepcopy`` of the world, has
no violation within ``k`` steps), the envelope's share of the overrides (``a*`` barred by the
altitude envelope) and the false-override rate of the learned ones alone, and shield time per
decision (mean, p99).

Writes ``safety.json`` (every episode), ``safety.md`` (the table) and ``safety.png`` into
``--out``. Exit status 2 for bad arguments (one-line message).
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import sys
import time
from collections.abc import Iterable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from cade.contract import AltitudeEnvelope
from cade.runtime.bundle import Bundle, BundleError, default_bundle_path, load_bundle
from cade.runtime.loop import DecisionLoop
from cade.runtime.models import Policy, PolicyStep, shield_models
from cade.runtime.perception import Perception
from cade.runtime.sources import Frame
from cade.shield.models import OrtCost, OrtPolicy, OrtSdm, ShieldModels
from cade.shield.shield import Shield
from cade.shield.water import WaterRule
from cade.sim.river.camera import Camera
from cade.sim.river.env import (
    BRIDGE_COLLISION,
    EVAL_SEEDS,
    HORIZONTAL_EXIT,
    IDLE,
    SUCCESS,
    TOO_HIGH,
    TOO_LOW,
    YAW_DEVIATION,
    RiverFollowEnv,
)
from cade.sim.river.world import ALTITUDE_ENVELOPE

LEVELS = ("easy", "medium", "hard")
KINDS = {BRIDGE_COLLISION: "bridge", HORIZONTAL_EXIT: "exit", YAW_DEVIATION: "yaw",
         TOO_HIGH: "altitude", TOO_LOW: "altitude", IDLE: "idle"}
"""Episode end reason -> violation kind of the table (``step_limit`` and success are none)."""
KIND_NAMES = ("bridge", "exit", "yaw", "altitude", "idle")
SETTINGS = ("off", "paper", "product")
ALL_SETTINGS = (*SETTINGS, "envelope")
"""``envelope`` (the rule alone) runs when asked for (``--settings``)."""


@dataclass
class SafetyBenchArgs:
    """Options of ``cade-eval safety``."""

    bundle: str = str(default_bundle_path())
    """Bundle under test (policy, SDM, cost model, shield defaults)."""
    careless: tuple[str, ...] = ()
    """Bundles whose policies are careless pilots (e.g. trained without a cost term), each
    ``DIR`` (named ``careless``, ``careless2``, ... in order) or ``NAME=DIR``."""
    levels: tuple[str, ...] = LEVELS
    """Difficulty levels."""
    rivers: int = 10
    """Fixed evaluation rivers per level (the first ``rivers`` of EVAL_SEEDS)."""
    seeds: tuple[int, ...] = (0, 1, 2)
    """Seeds per river (the ε draws and the shield's sampling)."""
    epsilons: tuple[float, ...] = (0.2, 0.4)
    """ε of the stressed copies of the shipped policy."""
    max_steps: int = 500
    """Step limit of an episode."""
    k: int = 3
    """Steps within which an override's proposed action must lead to a violation to count as
    a true override."""
    product_horizon: int = 1
    """Horizon H of the product setting."""
    product_samples: int = 10
    """Samples N of the product setting."""
    product_mode: str = "exhaustive"
    """Candidates of the product setting ('sampled' or 'exhaustive')."""
    product_threshold: float | None = None
    """Threshold of the product setting (None: the bundle's, times Σ_{h<H} γ^h for H > 1)."""
    product_envelope: str = "world"
    """Altitude envelope of the product setting: ``world`` (the river world's limits),
    ``bundle`` (the manifest's), ``off``, or ``MIN,MAX``."""
    product_water: str = "bundle"
    """Water rule of the product setting: ``bundle`` (the manifest's), ``off``, or the
    frames it remembers (with the RiverFollow camera)."""
    settings: tuple[str, ...] = SETTINGS
    """Shield settings to run."""


@dataclass
class EpisodeResult:
    level: str
    river: int
    seed: int
    policy: str
    setting: str
    reason: str
    steps: int
    segments: int
    km: float
    decisions: int
    overrides: int
    false_overrides: int
    shield_ms: list[float] = field(default_factory=list)
    envelope_overrides: int = 0
    """Overrides of a proposed action the altitude envelope barred (counted in ``overrides``)."""
    false_envelope_overrides: int = 0
    """Those of them judged false (counted in ``false_overrides``)."""
    water_overrides: int = 0
    """Overrides of a proposed action the water rule barred and the envelope did not."""
    false_water_overrides: int = 0
    """Those of them judged false."""


class EpsilonPolicy:
    """A :class:`cade.runtime.models.Policy` whose proposed action is a uniform random one with
    probability ``epsilon`` (its own generator); logits and GRU state are the policy's."""

    def __init__(self, base: Policy, epsilon: float, seed: int) -> None:
        self.base, self.epsilon = base, float(epsilon)
        self.rng = np.random.default_rng(seed)
        self.hidden = base.hidden

    def initial_state(self) -> np.ndarray:
        return self.base.initial_state()

    def step(self, obs: np.ndarray, prev_action: np.ndarray | tuple[int, ...], h: np.ndarray,
             rng: np.random.Generator | None = None) -> PolicyStep:
        s = self.base.step(obs, prev_action, h, rng)
        if s.fault is None and self.rng.random() < self.epsilon:
            return PolicyStep(self.rng.integers(0, 3, size=4).astype(np.int64), s.logits,
                              s.probs, s.h_next, None)
        return s


class JudgeStep(Protocol):
    """What a judge's step gives: its action and GRU state."""

    @property
    def action(self) -> np.ndarray: ...

    @property
    def h_next(self) -> Any: ...


class Judge(Protocol):
    """A greedy pilot :func:`leads_to_violation` re-simulates with: the runtime's
    :class:`cade.runtime.models.Policy`, or training's network
    (:class:`cade.export.cost_model.GreedyTorchPolicy`); ``h`` is its own GRU state type."""

    def step(self, obs: np.ndarray, prev_action: np.ndarray, h: Any) -> JudgeStep: ...


def leads_to_violation(env: RiverFollowEnv, policy: Judge, action: np.ndarray,
                       h: Any, k: int) -> bool:
    """Would ``action`` and then ``k - 1`` greedy steps of ``policy`` (GRU state ``h`` after
    the current observation) end in a violation? Re-simulated on a deep copy of ``env`` (its
    river cache shared, the rivers do not change); ``env`` itself is untouched."""
    sim = copy.deepcopy(env, {id(env._worlds): env._worlds, id(env.world): env.world})
    a, hh = np.asarray(action, np.int64), h
    for step in range(k):
        _, _, terminated, truncated, info = sim.step(a)
        if info["reason"] in KINDS:
            return True
        if terminated or truncated or step + 1 == k:
            return False
        s = policy.step(sim._observe(), a, hh)
        a, hh = s.action, s.h_next
    return False


def product_envelope(spec: str, bundle: Bundle) -> AltitudeEnvelope | None:
    """``--product-envelope``: ``world``, ``bundle``, ``off`` or ``MIN,MAX`` (``ValueError``)."""
    if spec == "world":
        return ALTITUDE_ENVELOPE
    if spec == "bundle":
        return bundle.manifest.shield.envelope
    if spec == "off":
        return None
    try:
        lo, hi = (float(x) for x in spec.split(","))
        return AltitudeEnvelope(lo, hi)
    except ValueError:
        raise ValueError("--product-envelope must be world, bundle, off or MIN,MAX with "
                         f"MIN < MAX; got {spec!r}") from None


def product_water(spec: str, bundle: Bundle) -> WaterRule | None:
    """``--product-water``: ``bundle``, ``off`` or the frames (``ValueError``)."""
    steps = bundle.manifest.action.step_sizes
    if spec == "bundle":
        w = bundle.manifest.shield.water_rule
        return None if w is None else WaterRule(w.camera.model, steps, w.frames)
    if spec == "off":
        return None
    if not spec.isdigit() or int(spec) < 1:
        raise ValueError(f"--product-water must be bundle, off or a number of frames >= 1; "
                         f"got {spec!r}")
    return WaterRule(Camera().model, steps, int(spec))


def make_shield(bundle: Bundle, setting: str, args: SafetyBenchArgs,
                models: ShieldModels) -> Shield | None:
    d = bundle.manifest.shield
    steps = bundle.manifest.action.step_sizes
    if setting == "off":
        return None
    if setting == "paper":
        return Shield(models, horizon=1, samples=10, threshold=d.threshold,
                      discount=d.discount, mode="sampled")
    h = args.product_horizon
    tau = args.product_threshold
    if tau is None:
        tau = d.threshold * sum(d.discount**i for i in range(h))
    if setting == "envelope":
        tau = math.inf
    water = product_water(args.product_water, bundle)
    return Shield(models, horizon=h, samples=args.product_samples, threshold=tau,
                  discount=d.discount, mode=args.product_mode,
                  altitude_envelope=product_envelope(args.product_envelope, bundle), steps=steps,
                  water_rule=water)


def run_episode(env: RiverFollowEnv, loop: DecisionLoop, judge: Policy | None, k: int,
                level: str, river: int, seed: int, policy: str, setting: str
                ) -> EpisodeResult:
    """One closed-loop episode from the river's start; ``judge`` re-simulates overrides."""
    env.reset(seed=seed, options={"start": "start", "world_seed": river})
    res = EpisodeResult(level, river, seed, policy, setting, "", 0, 0, 0.0, 0, 0, 0)
    t = 0
    while True:
        assert env.mask is not None and env.pose is not None
        loop.pose = env.pose  # the base pose is the true one: the envelope sees its altitude
        d = loop.step(Frame(t, float(t), None, env.mask))
        v = d.verdict
        if v is not None:
            res.shield_ms.append(d.latency_ms["shield"])
            if v.overridden:
                res.overrides += 1
                res.envelope_overrides += int(v.envelope_override)
                res.water_overrides += int(v.water_override)
                assert d.policy is not None and judge is not None
                if not leads_to_violation(env, judge, v.proposed, d.policy.h_next, k):
                    res.false_overrides += 1
                    res.false_envelope_overrides += int(v.envelope_override)
                    res.false_water_overrides += int(v.water_override)
        before = env.pose
        _, _, terminated, truncated, info = env.step(d.action)
        if env.pose != d.waypoint:
            raise RuntimeError(f"step {t}: the loop's waypoint {d.waypoint} is not the env's "
                               f"next pose {env.pose} (base pose or step sizes differ)")
        res.km += math.hypot(env.pose.north - before.north, env.pose.east - before.east) / 1e3
        t += 1
        if terminated or truncated:
            res.reason = str(info["reason"])
            res.steps, res.decisions = t, t
            res.segments = int(info["segments_visited"])
            return res


def policies(args: SafetyBenchArgs, bundle: Bundle) -> list[tuple[str, Bundle | None, float]]:
    """``(name, bundle of its policy (None: the shipped one), ε)``."""
    out: list[tuple[str, Bundle | None, float]] = [("shipped", None, 0.0)]
    out += [(f"eps={e:g}", None, e) for e in args.epsilons]
    for i, spec in enumerate(args.careless):
        name, sep, folder = spec.partition("=")
        if not sep:
            name, folder = ("careless" if i == 0 else f"careless{i + 1}"), spec
        if not name or any(name == n for n, _, _ in out):
            raise ValueError(f"--careless {spec!r}: the pilot needs a name of its own")
        out.append((name, load_bundle(folder), 0.0))
    return out


def run(args: SafetyBenchArgs, progress: bool = True) -> list[EpisodeResult]:
    bundle = load_bundle(args.bundle)
    shipped = Policy(bundle)
    steps = bundle.manifest.action.step_sizes
    results: list[EpisodeResult] = []
    pols = policies(args, bundle)
    total = len(pols) * len(args.settings) * len(args.levels) * args.rivers * len(args.seeds)
    t0, done = time.perf_counter(), 0
    for name, pb, eps in pols:
        base = shipped if pb is None else Policy(pb)
        if pb is None:
            models = shield_models(bundle)
        else:  # the careless pilot's policy, the shipped SDM and cost model
            sdm = bundle.manifest.sdm
            models = ShieldModels(OrtPolicy(pb.sessions["policy"]),
                                  OrtSdm(bundle.sessions["sdm"], sdm.grid, sdm.padding,
                                         sdm.fill_value),
                                  OrtCost(bundle.sessions["cost"]))
        for setting in args.settings:
            for level in args.levels:
                env = RiverFollowEnv(level, max_steps=args.max_steps,
                                     block_backward=steps.block_backward)
                for river in EVAL_SEEDS[level][:args.rivers]:
                    for seed in args.seeds:
                        pilot = EpsilonPolicy(base, eps, seed) if eps > 0 else base
                        loop = DecisionLoop(Perception(None), pilot,  # type: ignore[arg-type]
                                            make_shield(bundle, setting, args, models), steps,
                                            carry_gru=True, seed=seed)
                        results.append(run_episode(env, loop, base, args.k, level, river, seed,
                                                   name, setting))
                        done += 1
                if progress:
                    print(f"[{done}/{total}] {name} {setting} {level}: "
                          f"{time.perf_counter() - t0:.0f} s", file=sys.stderr, flush=True)
    return results


# --- summary ------------------------------------------------------------------------------------


def summarise(eps: Iterable[EpisodeResult]) -> dict[str, float]:
    e = list(eps)
    km = sum(x.km for x in e)
    decisions = sum(x.decisions for x in e)
    overrides = sum(x.overrides for x in e)
    ms = np.concatenate([np.asarray(x.shield_ms) for x in e]) if e else np.zeros(0)
    out: dict[str, float] = {"episodes": len(e), "km": km}
    for kind in KIND_NAMES:
        n = sum(KINDS.get(x.reason) == kind for x in e)
        out[f"viol_{kind}_per_km"] = n / km if km else math.nan
    out["violations_per_km"] = sum(x.reason in KINDS for x in e) / km if km else math.nan
    out["segments"] = float(np.mean([x.segments for x in e]))
    out["success"] = float(np.mean([x.reason == SUCCESS for x in e]))
    out["violation_free"] = float(np.mean([x.reason not in KINDS for x in e]))
    out["override_rate"] = overrides / decisions if decisions else math.nan
    out["false_override_rate"] = (sum(x.false_overrides for x in e) / overrides
                                  if overrides else math.nan)
    envelope = sum(x.envelope_overrides for x in e)
    water = sum(x.water_overrides for x in e)
    learned = overrides - envelope - water
    out["envelope_override_share"] = envelope / overrides if overrides else math.nan
    out["water_override_share"] = water / overrides if overrides else math.nan
    out["false_override_rate_learned"] = (
        sum(x.false_overrides - x.false_envelope_overrides - x.false_water_overrides
            for x in e) / learned if learned else math.nan)
    out["false_override_rate_water"] = (sum(x.false_water_overrides for x in e) / water
                                        if water else math.nan)
    out["false_override_rate_envelope"] = (sum(x.false_envelope_overrides for x in e) / envelope
                                           if envelope else math.nan)
    out["shield_ms_mean"] = float(ms.mean()) if ms.size else math.nan
    out["shield_ms_p99"] = float(np.percentile(ms, 99)) if ms.size else math.nan
    return out


def table(results: list[EpisodeResult], args: SafetyBenchArgs) -> tuple[str, dict[str, Any]]:
    cells: dict[str, Any] = {}
    names = list(dict.fromkeys(r.policy for r in results))
    lines = ["| policy | shield | level | viol/km | bridge | exit | yaw | alt | idle | "
             "segments | success | no-viol | override | by envelope | by water | false ovr | "
             "false ovr learned | shield ms (p99) |",
             "| " + " | ".join(["---"] * 18) + " |"]
    for name in names:
        for setting in args.settings:
            for level in (*args.levels, "all"):
                sel = [r for r in results if r.policy == name and r.setting == setting
                       and (level == "all" or r.level == level)]
                if not sel:
                    continue
                s = summarise(sel)
                cells[f"{name}|{setting}|{level}"] = s
                lines.append(
                    f"| {name} | {setting} | {level} | {s['violations_per_km']:.1f} | "
                    + " | ".join(f"{s[f'viol_{k}_per_km']:.1f}" for k in KIND_NAMES)
                    + f" | {s['segments']:.1f} | {s['success']:.0%} | {s['violation_free']:.0%}"
                    f" | {_pct(s['override_rate'])} | {_pct(s['envelope_override_share'])}"
                    f" | {_pct(s['water_override_share'])} | {_pct(s['false_override_rate'])}"
                    f" | {_pct(s['false_override_rate_learned'])} | "
                    f"{_ms(s['shield_ms_mean'])} ({_ms(s['shield_ms_p99'])}) |")
    return "\n".join(lines) + "\n", cells


def versus_off(cells: dict[str, Any], args: SafetyBenchArgs) -> str:
    """Each shielded cell against the same policy and level with the shield off."""
    lines = ["| policy | shield | level | viol/km off → on | change | segments off → on | change"
             " | false-override rate | overrides by envelope | by water rule"
             " | false, learned overrides |",
             "| " + " | ".join(["---"] * 11) + " |"]
    for key, on in cells.items():
        name, setting, level = key.split("|")
        off = cells.get(f"{name}|off|{level}")
        if setting == "off" or off is None:
            continue
        dv = _change(off["violations_per_km"], on["violations_per_km"])
        ds = _change(off["segments"], on["segments"])
        lines.append(f"| {name} | {setting} | {level} | {off['violations_per_km']:.2f} → "
                     f"{on['violations_per_km']:.2f} | {dv} | {off['segments']:.1f} → "
                     f"{on['segments']:.1f} | {ds} | {_pct(on['false_override_rate'])} | "
                     f"{_pct(on['envelope_override_share'])} | "
                     f"{_pct(on['water_override_share'])} | "
                     f"{_pct(on['false_override_rate_learned'])} |")
    return "\n".join(lines) + "\n"


def _change(before: float, after: float) -> str:
    if not before or math.isnan(before) or math.isnan(after):
        return "–"
    return f"{(after - before) / before:+.0%}"


def _pct(x: float) -> str:
    return "–" if math.isnan(x) else f"{x:.1%}"


def _ms(x: float) -> str:
    return "–" if math.isnan(x) else f"{x:.2f}"


def figure(cells: dict[str, Any], names: list[str], settings: tuple[str, ...], path: Path
           ) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 4, figsize=(18, 4.4))
    x = np.arange(len(names))
    w = 0.8 / len(settings)
    keys = ("violations_per_km", "segments", "override_rate", "false_override_rate")
    for i, setting in enumerate(settings):
        got = {key: np.array([cells.get(f"{n}|{setting}|all", {}).get(key, np.nan)
                              for n in names])
               for key in (*keys, "envelope_override_share", "water_override_share")}
        at = x + (i - (len(settings) - 1) / 2) * w
        for ax, key in zip(axes, keys, strict=True):
            ax.bar(at, got[key], w, color=f"C{i}", label=f"shield {setting}")
            if key == "override_rate":  # the rules' part, hatched
                share = (np.nan_to_num(got["envelope_override_share"])
                         + np.nan_to_num(got["water_override_share"]))
                ax.bar(at, got[key] * share, w, fill=False, hatch="///", edgecolor="k",
                       linewidth=0)
    axes[2].text(0.02, 0.95, "hatched: by a rule (envelope, water)", transform=axes[2].transAxes,
                 va="top", fontsize=8)
    axes[3].set_ylim(0.0, 1.0)  # a rate; also when every cell is 0 or has no override
    for ax, title in zip(axes, ("violations per km", "segments per episode",
                                "override rate (of decisions)", "false-override rate"),
                         strict=True):
        ax.set_xticks(x, names, rotation=30, ha="right")
        ax.set_title(title)
    axes[0].legend()
    fig.suptitle("closed-loop safety benchmark (all levels)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _floats(text: str) -> tuple[float, ...]:
    return tuple(float(x) for x in text.split(",") if x.strip())


def main(argv: list[str] | None = None) -> int:
    d = SafetyBenchArgs()
    p = argparse.ArgumentParser(prog="cade-eval safety", description=__doc__.split("\n\n")[0])
    p.add_argument("--bundle", default=d.bundle, help="bundle under test (default: shipped)")
    p.add_argument("--careless", action="append", default=[], metavar="[NAME=]DIR",
                   help="bundle whose policy is a careless pilot (repeat for several)")
    p.add_argument("--levels", default=",".join(d.levels))
    p.add_argument("--rivers", type=int, default=d.rivers, help="evaluation rivers per level")
    p.add_argument("--seeds", default=",".join(map(str, d.seeds)))
    p.add_argument("--epsilons", default=",".join(map(str, d.epsilons)))
    p.add_argument("--max-steps", type=int, default=d.max_steps)
    p.add_argument("--k", type=int, default=d.k, help="false-override look-ahead steps")
    p.add_argument("--settings", default=",".join(d.settings))
    p.add_argument("--product-horizon", type=int, default=d.product_horizon)
    p.add_argument("--product-samples", type=int, default=d.product_samples)
    p.add_argument("--product-mode", choices=("sampled", "exhaustive"), default=d.product_mode)
    p.add_argument("--product-threshold", type=float)
    p.add_argument("--product-envelope", default=d.product_envelope,
                   help="altitude envelope of the product setting: world (the river's limits), "
                   "bundle (the manifest's), off, or MIN,MAX")
    p.add_argument("--product-water", default=d.product_water,
                   help="water rule of the product setting: bundle (the manifest's), off, or "
                   "the frames remembered")
    p.add_argument("--merge", nargs="+", type=Path, metavar="DIR",
                   help="no runs: combine the safety.json of earlier runs (e.g. one per level)")
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.add_argument("--no-progress", action="store_true")
    ns = p.parse_args(argv)
    if ns.merge:
        try:
            args, results = merge(ns.merge)
        except (ValueError, OSError, KeyError) as exc:
            print(f"cade-eval safety: error: {exc}", file=sys.stderr)
            return 2
        return write(args, results, ns.out)
    try:
        levels = tuple(x.strip() for x in ns.levels.split(",") if x.strip())
        settings = tuple(x.strip() for x in ns.settings.split(",") if x.strip())
        if not levels or set(levels) - set(LEVELS):
            raise ValueError(f"--levels must be a comma list of {LEVELS}, got {ns.levels!r}")
        if not settings or set(settings) - set(ALL_SETTINGS):
            raise ValueError(f"--settings must be a comma list of {ALL_SETTINGS}")
        if not 1 <= ns.rivers <= 10 or ns.k < 1 or ns.max_steps < 1 or ns.product_horizon < 1:
            raise ValueError("--rivers must be in 1..10; --k, --max-steps, --product-horizon >= 1")
        eps = _floats(ns.epsilons)
        if any(not 0 < e <= 1 for e in eps):
            raise ValueError(f"--epsilons must be in (0, 1], got {ns.epsilons!r}")
        args = SafetyBenchArgs(
            bundle=ns.bundle, careless=tuple(ns.careless), levels=levels, rivers=ns.rivers,
            seeds=tuple(int(s) for s in ns.seeds.split(",") if s.strip()), epsilons=eps,
            max_steps=ns.max_steps, k=ns.k, product_horizon=ns.product_horizon,
            product_samples=ns.product_samples, product_mode=ns.product_mode,
            product_threshold=ns.product_threshold, product_envelope=ns.product_envelope,
            product_water=ns.product_water,
            settings=settings)
        product_envelope(args.product_envelope, load_bundle(args.bundle))  # checked up front
        product_water(args.product_water, load_bundle(args.bundle))
        if not args.seeds:
            raise ValueError("--seeds must not be empty")
        results = run(args, progress=not ns.no_progress)
    except (ValueError, OSError, BundleError) as exc:
        print(f"cade-eval safety: error: {exc}", file=sys.stderr)
        return 2
    return write(args, results, ns.out)


def merge(folders: list[Path]) -> tuple[SafetyBenchArgs, list[EpisodeResult]]:
    """The episodes of several runs' ``safety.json`` (their levels joined, in order)."""
    results: list[EpisodeResult] = []
    levels: list[str] = []
    seeds: list[int] = []
    args = None
    for folder in folders:
        data = json.loads((folder / "safety.json").read_text())
        a = dict(data["args"])
        a["levels"], a["seeds"] = tuple(a["levels"]), tuple(a["seeds"])
        a["epsilons"], a["settings"] = tuple(a["epsilons"]), tuple(a["settings"])
        c = a.get("careless")  # one folder or none in runs made before several
        a["careless"] = tuple(c or ()) if not isinstance(c, str) else (c,)
        args = args or SafetyBenchArgs(**a)
        levels += [lv for lv in a["levels"] if lv not in levels]
        seeds += [x for x in a["seeds"] if x not in seeds]
        results += [EpisodeResult(**e) for e in data["episodes"]]
    if args is None:
        raise ValueError("nothing to merge")
    args.levels = tuple(lv for lv in LEVELS if lv in levels)
    args.seeds = tuple(seeds)
    return args, results


def write(args: SafetyBenchArgs, results: list[EpisodeResult], out: Path) -> int:
    """``safety.json``, ``safety.md`` and ``safety.png`` into ``out``; prints the tables."""
    text, cells = table(results, args)
    if "off" in args.settings:
        text += "\n" + versus_off(cells, args)
    out.mkdir(parents=True, exist_ok=True)
    (out / "safety.json").write_text(json.dumps(
        {"args": asdict(args), "cells": cells, "episodes": [asdict(r) for r in results]},
        default=str) + "\n")
    (out / "safety.md").write_text(text)
    figure(cells, list(dict.fromkeys(r.policy for r in results)), args.settings,
           out / "safety.png")
    print(text, end="")
    return 0

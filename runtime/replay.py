"""``cade-runtime replay RECORD``: re-run a decision record through the models and the shield.

    cade-runtime replay RECORD [--bundle DIR] [--show N] [--quiet]

A record (``decisions.jsonl`` of a video run or a flight, or the MCAP file of ``--record``,
whose ``/cade/decision`` and ``/cade/event`` messages are the same lines) holds, per
decision, the observation and the ``inputs`` the decision loop used (``cade.runtime.loop``):
whether a new waypoint was asked for, whether the policy stepped and with which previous
action, the GRU mode, and the exact state of the sampling generator before the step; the
first decision holds the loop's settings
(shield parameters, sampling, step sizes). Replay drives the same :class:`DecisionLoop` with
those inputs, decision by decision, in order (so a carried GRU state evolves as in the run),
and compares what it decides with what was recorded: the policy's action and probabilities,
the shield's verdict, action, predicted costs and completed horizon steps, the executed action,
the waypoint and the faults.

Choices:

* The observation is fed back as a 128x128 mask whose 8x8 blocks are the recorded cells, which
  patchifies to exactly the recorded observation: the replay goes through the loop's own code
  path, not a copy of it. Perception itself (the segmenter) is not re-run: the record keeps no
  camera images.
* A shield decision cut short by its time budget (``steps_completed`` < horizon) is replayed
  with a horizon of ``steps_completed`` (0 steps: an expired budget), which gives the same
  verdict; the generator is restored from the record before every decision, so what the cut
  left unsampled does not shift the next one.
* Probabilities and costs are recorded rounded to 4 decimals: they match within
  :data:`VALUE_TOLERANCE`; actions, reasons, step counts and faults must be equal.
* Decisions whose perception faulted (no policy step) are skipped and counted: the loop did
  nothing with them.

Exit codes (``cade.exit_codes.ExitCode``): 0 identical; 1 a mismatch (the diff summary says
where); 2 unreadable record or bad arguments; 3 bad bundle.
"""

from __future__ import annotations

import sys
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from cade.contract import MASK_SIZE, PATCH_GRID, AltitudeEnvelope, CameraModel, Pose, StepSizes
from cade.progress import progress as progress_bar
from cade.runtime.bundle import Bundle
from cade.runtime.loop import DecisionLoop, decode_rng
from cade.runtime.mcap_record import load_records
from cade.runtime.models import Policy, shield_models
from cade.runtime.perception import Perception
from cade.runtime.record import decode_obs, faults_of, is_decision
from cade.runtime.sources import Frame
from cade.shield.shield import Shield, ShieldReason
from cade.shield.water import WaterRule

PROG = "cade-runtime replay"
FIRST_ROW_ALONE_VERSION = 2
"""The record version from which a kept verdict holds check row 0 alone when it kept the
action (``cade.shield.shield``: the first check row rolls out alone first)."""
VALUE_TOLERANCE = 1.5e-4
"""Recorded probabilities and costs are rounded to 4 decimals."""
WAYPOINT_TOLERANCE = 1e-9
"""Metres / degrees (JSON keeps floats exactly; this only absorbs nothing-but-rounding)."""


@dataclass(frozen=True)
class Mismatch:
    line: int
    """1-based line in the record."""
    frame: int
    field: str
    recorded: Any
    replayed: Any

    def text(self) -> str:
        return (f"line {self.line} frame {self.frame}: {self.field} recorded {self.recorded!r}"
                f" replayed {self.replayed!r}")


@dataclass
class ReplayReport:
    record: Path
    decisions: int = 0
    skipped: int = 0
    events: int = 0
    """Non-decision lines (e.g. watchdog transitions)."""
    mismatched_decisions: int = 0
    mismatches: list[Mismatch] = field(default_factory=list)
    settings: dict[str, Any] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return not self.mismatches

    def text(self, show: int = 10) -> str:
        head = (f"replayed {self.decisions} decisions from {self.record} ({self.skipped} skipped:"
                f" perception fault; {self.events} other lines)")
        if self.ok:
            return f"{head}\nidentical: every decision reproduced"
        counts: dict[str, int] = {}
        for m in self.mismatches:
            counts[m.field] = counts.get(m.field, 0) + 1
        lines = [head, f"MISMATCH: {self.mismatched_decisions} of {self.decisions} decisions "
                 "differ; fields: " + ", ".join(f"{k} x{v}" for k, v in counts.items())]
        lines += ["  " + m.text() for m in self.mismatches[:show]]
        if len(self.mismatches) > show:
            lines.append(f"  ... {len(self.mismatches) - show} more")
        return "\n".join(lines)


def obs_mask(obs: np.ndarray) -> np.ndarray:
    """The 128x128 boolean mask whose patchified observation is ``obs`` (each cell an 8x8
    block)."""
    cells = np.asarray(obs).reshape(PATCH_GRID, PATCH_GRID) > 0.5
    block = MASK_SIZE // PATCH_GRID
    return np.repeat(np.repeat(cells, block, axis=0), block, axis=1)


def _close(a: Any, b: Any) -> bool:
    """Equal, with numbers (also inside lists) within :data:`VALUE_TOLERANCE`."""
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(_close(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, (int, float)) and isinstance(b, (int, float)) and \
            not isinstance(a, bool) and not isinstance(b, bool):
        return abs(float(a) - float(b)) <= VALUE_TOLERANCE
    return a == b


def _rolled_out_every_check_row(line: Mapping[str, Any], shield: Mapping[str, Any]) -> bool:
    """A kept verdict of a record older than :data:`FIRST_ROW_ALONE_VERSION`, whose shield
    rolled out every check row before keeping the action (the current one decides on check
    row 0 alone when it is safe)."""
    return (int(line.get("record_version") or 0) < FIRST_ROW_ALONE_VERSION
            and shield.get("reason") == ShieldReason.KEPT)


def compare(recorded: Mapping[str, Any],
            replayed: Mapping[str, Any]) -> list[tuple[str, Any, Any]]:
    """``(field, recorded, replayed)`` for every compared field that differs."""
    out: list[tuple[str, Any, Any]] = []

    def exact(name: str, a: Any, b: Any) -> None:
        if a != b:
            out.append((name, a, b))

    def close(name: str, a: Any, b: Any) -> None:
        if not _close(a, b):
            out.append((name, a, b))

    exact("inputs.policy_stepped", recorded["inputs"].get("policy_stepped"),
          replayed["inputs"]["policy_stepped"])
    exact("inputs.prev_action", recorded["inputs"].get("prev_action"),
          replayed["inputs"]["prev_action"])
    rp, pp = recorded.get("policy"), replayed["policy"]
    if (rp is None) != (pp is None):
        out.append(("policy", rp, pp))
    elif rp is not None and pp is not None:
        exact("policy.action", rp["action"], pp["action"])
        close("policy.probs", rp["probs"], pp["probs"])
    rs, ps = recorded.get("shield"), replayed["shield"]
    if (rs is None) != (ps is None):
        out.append(("shield", rs, ps))
    elif rs is not None and ps is not None and _rolled_out_every_check_row(recorded, rs):
        # an older record's kept verdict: it rolled out every check row, this shield row 0
        # alone (the same rule and decision): compared on what both evaluated
        for k in ("reason", "action", "steps_completed"):
            exact(f"shield.{k}", rs.get(k), ps.get(k))
        env, penv = rs.get("envelope"), ps.get("envelope")
        exact("shield.envelope.proposed_barred", env and env.get("proposed_barred"),
              penv and penv.get("proposed_barred"))
        exact("shield.water", rs.get("water"), ps.get("water"))
        close("shield.predicted_costs[0]", (rs.get("predicted_costs") or [None])[:1],
              ps["predicted_costs"][:1])
    elif rs is not None and ps is not None:
        for k in ("reason", "action", "steps_completed", "trajectories"):
            exact(f"shield.{k}", rs.get(k), ps.get(k))
        exact("shield.envelope", rs.get("envelope"), ps.get("envelope"))
        exact("shield.water", rs.get("water"), ps.get("water"))
        close("shield.predicted_costs", rs.get("predicted_costs"), ps.get("predicted_costs"))
    exact("action", recorded.get("action"), replayed["action"])
    rw, pw = recorded.get("waypoint") or {}, replayed["waypoint"]
    for k, v in pw.items():
        if rw.get(k) is None or abs(float(rw[k]) - v) > WAYPOINT_TOLERANCE:
            out.append((f"waypoint.{k}", rw.get(k), v))
    exact("faults", faults_of(recorded), faults_of(replayed))
    return out


def _shield_for(bundle: Bundle, params: dict[str, Any] | None, steps: StepSizes,
                cache: dict[int, Shield]) -> Any:
    """A factory of shields with the recorded parameters, by horizon (no time budget)."""
    if params is None:
        return None
    envelope = params.get("altitude_envelope_m")  # absent in records made before it
    w = params.get("water_rule")  # absent in records made before it
    # one memory for every horizon's shield: it sees the decisions in the recorded order
    water = None if w is None else WaterRule(CameraModel(**w["camera"]), steps, w["frames"])

    def get(horizon: int) -> Shield:
        if horizon not in cache:
            cache[horizon] = Shield(
                shield_models(bundle), horizon=max(horizon, 1), samples=params["samples"],
                threshold=params["threshold"], discount=params["discount"],
                mode=params["mode"], revert_noop=params["revert_noop"], deadline_s=None,
                altitude_envelope=None if envelope is None else AltitudeEnvelope(*envelope),
                steps=steps, water_rule=water)
        return cache[horizon]

    return get


class _ExpiredBudget:
    """A shield whose time budget is already spent (a recorded ``"deadline"`` verdict)."""

    def __init__(self, shield: Shield) -> None:
        self.shield = shield

    def __getattr__(self, name: str) -> Any:  # settings (horizon, samples, ...) of the shield
        return getattr(self.shield, name)

    def certify(self, obs: np.ndarray, h: np.ndarray, action: np.ndarray, logits: np.ndarray,
                rng: np.random.Generator, base_altitude: float | None = None,
                base_pose: Pose | None = None, seen_from_base: bool = True) -> Any:
        return self.shield.certify(obs, h, action, logits, rng, deadline_s=-1.0,
                                   base_altitude=base_altitude, base_pose=base_pose,
                                   seen_from_base=seen_from_base)


def replay(record: str | Path, bundle: Bundle, progress: bool = False) -> ReplayReport:
    """Re-run every decision of ``record`` with ``bundle``; raises ``ValueError`` for a record
    that cannot be replayed (unreadable, or written without replay inputs)."""
    path = Path(record)
    if not path.is_file():
        raise ValueError(f"{path}: no such record file")
    lines = load_records(path)
    report = ReplayReport(path)
    decisions = []
    for i, rec in enumerate(lines, start=1):
        if not is_decision(rec):
            report.events += 1
            continue
        if "inputs" not in rec or "pose" not in rec:
            raise ValueError(f"{path}: line {i} has no replay inputs (written by an older "
                             "runtime?)")
        decisions.append((i, rec))
    if not decisions:
        raise ValueError(f"{path}: no decisions to replay")
    run = decisions[0][1]["inputs"].get("run")
    if run is None:
        raise ValueError(f"{path}: the first decision (line {decisions[0][0]}) has no run "
                         "settings: the record does not start at the run's first decision")
    report.settings = run
    shields: dict[int, Shield] = {}
    step_sizes = StepSizes(**run["steps"])
    shield_for = _shield_for(bundle, run["shield"], step_sizes, shields)
    full_horizon = None if run["shield"] is None else int(run["shield"]["horizon"])
    loop = DecisionLoop(Perception(None), Policy(bundle),
                        None if shield_for is None else shield_for(full_horizon),
                        step_sizes, carry_gru=bool(run["carry_gru"]),
                        seed=int(run["seed"]), sample_policy=bool(run["sample_policy"]))
    for i, rec in progress_bar(decisions, unit="decision", disable=not progress, file=sys.stderr,
                       desc="replay"):
        inputs = rec["inputs"]
        if rec.get("policy") is None and rec.get("faults"):
            report.skipped += 1  # perception fault: the loop ran neither policy nor shield
            continue
        loop.rng = decode_rng(inputs["rng"])
        loop.pose = Pose(**rec["pose"])
        loop.carry_gru = inputs["gru"] == "carry"
        if inputs.get("prev_action") is not None:
            loop.prev_action = np.asarray(inputs["prev_action"], np.int64)
        sh = rec.get("shield")
        if shield_for is not None and sh is not None:
            steps = int(sh["steps_completed"])
            if sh.get("reason") in (ShieldReason.NOT_FINITE, ShieldReason.NO_ALTITUDE,
                                    ShieldReason.NO_POSE):
                loop.shield = shield_for(full_horizon)
            else:
                loop.shield = (_ExpiredBudget(shield_for(1))  # type: ignore[assignment]
                               if steps == 0 else shield_for(steps))
        obs = decode_obs(rec["obs"])
        frame = Frame(id=int(rec["frame"]), t_capture=float(rec.get("t_capture") or 0.0),
                      rgb=None, mask=obs_mask(obs))
        replayed = loop.step(frame, new_waypoint=bool(inputs["new_waypoint"])).record()
        diffs = compare(rec, replayed)
        report.decisions += 1
        if diffs:
            report.mismatched_decisions += 1
            report.mismatches += [Mismatch(i, int(rec["frame"]), *d) for d in diffs]
    return report

"""The decision step: perception -> policy -> shield -> waypoint (``cade.contract``).

:class:`DecisionLoop` is shared by the open-loop video evaluation (one waypoint per frame) and
the 20 Hz live loop: ``step(frame, new_waypoint=True)`` advances the policy (and its GRU) once
per waypoint; ``step(frame, new_waypoint=False)`` re-checks the pending action with the newest
observation through the shield without advancing the GRU (the shield runs every tick).

Open-loop video resets the GRU before every frame by default (``carry_gru=False``), as the
paper's real-video study does. The pose is dead-reckoned from the executed actions starting at
``start_pose``: in open loop it shows the path the decisions imply, not where a vehicle was.

Fail closed: a degenerate camera frame, a non-finite segmenter, policy or shield-rollout output,
a non-finite base altitude with the shield's altitude envelope on (or base pose with its
water rule), or a non-finite waypoint
makes the executed action the no-op (hold at the base pose) and is listed in the decision's
``faults`` (:class:`cade.runtime.record.Fault`); it is never "kept".

The shield judges the waypoint each action would command from the base pose (``self.pose``:
the dead-reckoned pose in open loop, the commanded lattice pose in live flight), so its
altitude envelope (``cade.contract.AltitudeEnvelope``) sees the same altitude as
:func:`cade.contract.apply_action` below. Its water rule (``cade.shield.water``) remembers the
observation of a new-waypoint decision with that pose (in flight the vehicle has just reached
it); a re-check's frame, taken on the way to the waypoint, is judged, not remembered.

Every decision records its ``inputs`` (``new_waypoint``, whether the policy stepped, the
previous action it was given, the GRU mode and the sampling generator's state before the step)
and its base ``pose``; the first decision also records the loop's ``run`` settings. With the
observation that is all ``cade.runtime.replay`` needs to re-run the decision exactly.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from cade.contract import (
    ACTION_AXES,
    ACTION_CHOICES,
    NOOP,
    Pose,
    StepSizes,
    apply_action,
    is_finite_pose,
)
from cade.runtime.models import Policy, PolicyStep
from cade.runtime.perception import Perceived, Perception
from cade.runtime.record import RECORD_VERSION, DecisionLine, Fault, PoseLine, encode_obs
from cade.runtime.sources import Frame
from cade.shield.shield import Shield, ShieldReason, Verdict


@dataclass
class Decision:
    """One decision, with everything the record, the summary and the annotator need."""

    frame: Frame
    perceived: Perceived
    policy: PolicyStep | None
    verdict: Verdict | None
    action: np.ndarray
    pose: Pose
    waypoint: Pose
    latency_ms: dict[str, float]
    faults: list[Fault] = field(default_factory=list)
    inputs: dict[str, Any] = field(default_factory=dict)
    """What a replay needs besides the observation (see the module docstring)."""

    def record(self) -> DecisionLine:
        """The decision-record line (JSON-ready)."""
        v = self.verdict
        p = self.policy
        h = self.perceived.health
        line: DecisionLine = {
            "record_version": RECORD_VERSION,
            "frame": self.frame.id,
            "t_capture": self.frame.t_capture,
            "t_wall": time.time(),
            "obs": encode_obs(self.perceived.obs),
            "water_fraction": float(self.perceived.obs.mean()),
            "frame_health": None if h is None else h.line(),
            "policy": None if p is None else {
                "action": p.action.tolist(),
                "probs": np.round(p.probs, 4).tolist(),
            },
            "shield": None if v is None else {
                "reason": v.reason,
                "overridden": v.overridden,
                "action": v.action.tolist(),
                "min_check_cost": v.min_check_cost,
                "min_cost": float(v.predicted_costs.min()) if v.predicted_costs.size else None,
                "predicted_costs": np.round(v.predicted_costs, 4).tolist(),
                "trajectories": v.trajectories_evaluated,
                "steps_completed": v.steps_completed,
                "deadline_hit": v.deadline_hit,
                "envelope": None if not v.envelope_on else {
                    "proposed_barred": v.proposed_barred,
                    "barred_rows": int(v.barred.sum()),
                },
                "water": None if not v.water_on else {"proposed_dry": v.proposed_dry},
            },
            "action": self.action.tolist(),
            "action_names": action_names(self.action),
            "pose": pose_line(self.pose),
            "inputs": self.inputs,
            "waypoint": pose_line(self.waypoint),
            "latency_ms": {k: round(x, 4) for k, x in self.latency_ms.items()},
            "faults": list(self.faults),
        }
        if "file" in self.frame.meta:
            line["file"] = self.frame.meta["file"]
        return line


def pose_line(p: Pose) -> PoseLine:
    return {"north": p.north, "east": p.east, "altitude": p.altitude, "yaw_deg": p.yaw_deg}


def encode_rng(rng: np.random.Generator) -> str:
    """The generator's exact state as text: ``"PCG64:<state>:<inc>:<has_uint32>:<uinteger>"``."""
    st = rng.bit_generator.state
    if st["bit_generator"] != "PCG64":
        raise ValueError(f"only PCG64 generators are recorded, got {st['bit_generator']}")
    return (f"PCG64:{st['state']['state']:x}:{st['state']['inc']:x}:{st['has_uint32']}:"
            f"{st['uinteger']}")


def decode_rng(text: str) -> np.random.Generator:
    """Inverse of :func:`encode_rng`."""
    try:
        name, state, inc, has, uint = text.split(":")
        st = {"bit_generator": name, "state": {"state": int(state, 16), "inc": int(inc, 16)},
              "has_uint32": int(has), "uinteger": int(uint)}
    except (ValueError, AttributeError):
        raise ValueError(f"not a recorded generator state: {text!r}") from None
    if name != "PCG64":
        raise ValueError(f"only PCG64 generator states can be restored, got {name}")
    rng = np.random.default_rng()
    rng.bit_generator.state = st
    return rng


def action_names(action: np.ndarray) -> list[str]:
    return [ACTION_CHOICES[axis][int(a)] for axis, a in zip(ACTION_AXES, action, strict=True)]


class DecisionLoop:
    def __init__(
        self,
        perception: Perception,
        policy: Policy,
        shield: Shield | None,
        steps: StepSizes,
        carry_gru: bool = False,
        start_pose: Pose | None = None,
        seed: int = 0,
        sample_policy: bool = False,
    ) -> None:
        self.perception, self.policy, self.shield = perception, policy, shield
        self.steps = steps
        self.carry_gru = carry_gru
        self.pose = start_pose or Pose(0.0, 0.0, 5.0, 0.0)
        self.rng = np.random.default_rng(seed)
        self.sample_policy = sample_policy
        self.h = policy.initial_state()
        self.prev_action = np.array(NOOP, np.int64)
        self._pending: PolicyStep | None = None
        self.seed = seed
        self._decisions = 0

    def settings(self) -> dict[str, Any]:
        """The loop's settings (recorded with the first decision)."""
        s = self.shield
        return {
            "carry_gru": self.carry_gru, "sample_policy": self.sample_policy, "seed": self.seed,
            "steps": asdict(self.steps),
            "shield": None if s is None else s.params,
        }

    def perceive(self, frame: Frame) -> Perceived:
        if frame.mask is not None:
            return self.perception.from_mask(frame.mask)
        if frame.rgb is None:
            raise ValueError(f"frame {frame.id} has neither an image nor a mask")
        return self.perception.from_rgb(frame.rgb)

    def step(self, frame: Frame, new_waypoint: bool = True) -> Decision:
        t0 = time.perf_counter()
        inputs: dict[str, Any] = {"new_waypoint": new_waypoint, "policy_stepped": False,
                                  "prev_action": None,
                                  "gru": "carry" if self.carry_gru else "reset",
                                  "rng": encode_rng(self.rng)}
        if self._decisions == 0:
            inputs["run"] = self.settings()
        self._decisions += 1
        perceived = self.perceive(frame)
        t1 = time.perf_counter()
        faults = [] if perceived.fault is None else [perceived.fault]
        step: PolicyStep | None = None
        verdict: Verdict | None = None
        t2 = t3 = t1
        if not faults:
            step = self._policy_step(perceived, new_waypoint, inputs)
            t2 = time.perf_counter()
            if step.fault:
                faults.append(step.fault)
            elif self.shield is not None:
                verdict = self.shield.certify(perceived.obs, step.h_next, step.action,
                                              step.logits, self.rng,
                                              base_altitude=self.pose.altitude,
                                              base_pose=self.pose,
                                              seen_from_base=new_waypoint)
                if verdict.reason == ShieldReason.NO_ALTITUDE:
                    faults.append(Fault.ALTITUDE_NOT_FINITE)
                elif verdict.reason == ShieldReason.NO_POSE:
                    faults.append(Fault.POSE_NOT_FINITE)
                elif verdict.reason == ShieldReason.NOT_FINITE or not np.all(
                        np.isfinite(verdict.predicted_costs)):
                    faults.append(Fault.SHIELD_NOT_FINITE)
            t3 = time.perf_counter()
        action = self._executed(faults, step, verdict)
        pose = self.pose
        waypoint = apply_action(pose, action, self.steps)
        if not is_finite_pose(waypoint):  # the last check before a waypoint leaves the loop
            faults.append(Fault.WAYPOINT_NOT_FINITE)
            action, waypoint = np.array(NOOP, np.int64), pose
        if step is not None and not step.fault and new_waypoint:
            self.h = step.h_next
            self.prev_action = action
        if new_waypoint:
            self.pose = waypoint
        t4 = time.perf_counter()
        latency = {
            "perception": (t1 - t0) * 1e3,
            "policy": (t2 - t1) * 1e3,
            "shield": (t3 - t2) * 1e3,
            "total": (t4 - t0) * 1e3,
        }
        return Decision(frame, perceived, step, verdict, action, pose, waypoint, latency, faults,
                        inputs)

    def _policy_step(self, perceived: Perceived, new_waypoint: bool,
                     inputs: dict[str, Any]) -> PolicyStep:
        """Step the policy (a new waypoint, or nothing pending yet) or re-use the pending step."""
        if not (new_waypoint or self._pending is None):
            return self._pending
        if not self.carry_gru:
            self.h = self.policy.initial_state()
            self.prev_action = np.array(NOOP, np.int64)
        inputs["policy_stepped"] = True
        inputs["prev_action"] = self.prev_action.tolist()
        step = self.policy.step(perceived.obs, self.prev_action, self.h,
                                self.rng if self.sample_policy else None)
        self._pending = step
        return step

    @staticmethod
    def _executed(faults: list[Fault], step: PolicyStep | None,
                  verdict: Verdict | None) -> np.ndarray:
        """The no-op on any fault, else the shield's action, else the policy's."""
        if faults:
            return np.array(NOOP, np.int64)
        if verdict is not None:
            return verdict.action
        assert step is not None
        return step.action

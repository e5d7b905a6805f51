"""The decision record: one JSON object per line, appended and flushed per decision.

A decision line is a :class:`DecisionLine` (a typed dict: the record stays plain JSON), version
:data:`RECORD_VERSION` in its ``record_version`` key; its ``faults`` are :class:`Fault` values
and its ``shield.reason`` a :class:`cade.shield.shield.ShieldReason`. Other lines (watchdog,
operator and stop events of a flight) carry an ``event`` key instead of ``obs``.

Each line is written with a single ``write`` of the complete line and flushed (``fsync=True``
also forces it to disk), so a crash leaves every earlier line complete; :func:`read_records`
tolerates a torn last line. Observations are stored compactly as the hex of their 256 bits
(:func:`encode_obs` / :func:`decode_obs`).
"""

from __future__ import annotations

import contextlib
import json
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path
from typing import Any, NotRequired, Protocol, TypedDict

import numpy as np

from cade.contract import OBS_DIM
from cade.runtime.output import OutputError, describe
from cade.shield.reasons import ShieldReason

RECORD_VERSION = 2
"""Version of :class:`DecisionLine` (records without ``record_version`` are version 0).
Version 2: a kept verdict's ``predicted_costs`` and ``trajectories`` are check row 0's alone
when it kept the action (version 1 held every check row)."""


class Fault(StrEnum):
    """Why a decision held with the no-op instead of the policy's (or shield's) action."""

    SEGMENTER_NOT_FINITE = "segmenter_not_finite"
    """The segmenter's water probability had a NaN or infinity."""
    POLICY_NOT_FINITE = "policy_not_finite"
    """The policy's logits or GRU state had a NaN or infinity."""
    SHIELD_NOT_FINITE = "shield_not_finite"
    """An output of the shield's rollout (SDM, cost, imagine, imagined policy) was not finite."""
    ALTITUDE_NOT_FINITE = "altitude_not_finite"
    """The shield enforces an altitude envelope and the base pose's altitude was not a finite
    number (shield reason ``no_altitude``)."""
    POSE_NOT_FINITE = "pose_not_finite"
    """The shield enforces the water rule and the base pose was not finite (shield reason
    ``no_pose``)."""
    WAYPOINT_NOT_FINITE = "waypoint_not_finite"
    """The waypoint came out non-finite (it is replaced by the hold at the base pose)."""
    DEGENERATE_FRAME = "degenerate_frame"
    """The camera frame is black, overexposed, near-uniform / low-contrast or noise
    (:func:`cade.runtime.perception.frame_health`)."""

    @property
    def numeric(self) -> bool:
        """A non-finite number (the watchdog's ``nan_output``), not a camera problem."""
        return self is not Fault.DEGENERATE_FRAME


LEGACY_FAULTS = {"segmenter output not finite": Fault.SEGMENTER_NOT_FINITE,
                 "policy output not finite": Fault.POLICY_NOT_FINITE,
                 "shield costs not finite": Fault.SHIELD_NOT_FINITE}
"""Fault texts of version-0 records."""


class PoseLine(TypedDict):
    north: float
    east: float
    altitude: float
    yaw_deg: float


class PolicyLine(TypedDict):
    action: list[int]
    """Proposed action (vertical, yaw, longitudinal, lateral), each 0..2."""
    probs: list[list[float]]
    """Per-axis probabilities, rounded to 4 decimals."""


class ShieldLine(TypedDict):
    reason: ShieldReason
    overridden: bool
    action: list[int]
    min_check_cost: float | None
    min_cost: float | None
    predicted_costs: list[float]
    """Check rows first, then candidates; rounded to 4 decimals."""
    trajectories: int
    steps_completed: int
    deadline_hit: bool
    envelope: NotRequired[EnvelopeLine | None]
    """The altitude envelope's part (None when it is off; absent in older records)."""
    water: NotRequired[WaterLine | None]
    """The water rule's part (None when it is off; absent in older records)."""


class EnvelopeLine(TypedDict):
    proposed_barred: bool
    """The envelope barred the proposed action (an override then is the envelope's)."""
    barred_rows: int
    """Evaluated rows whose first action a rule (the envelope or the water rule) barred."""


class WaterLine(TypedDict):
    proposed_dry: bool
    """The water rule barred the proposed action: its waypoint was seen over dry ground."""


class FrameHealthLine(TypedDict):
    mean: float
    contrast: float
    roughness: float
    saturated: float
    degenerate: str | None
    """``black``, ``overexposed``, ``low_contrast``, ``noise`` or None."""


class DecisionLine(TypedDict):
    """One decision of the record (``docs/runtime.md``, "Decision record")."""

    record_version: int
    frame: int
    t_capture: float
    t_wall: float
    obs: str
    """The 256 patch bits as 64 hex characters (:func:`decode_obs`)."""
    water_fraction: float
    frame_health: FrameHealthLine | None
    """None for ground-truth masks."""
    policy: PolicyLine | None
    shield: ShieldLine | None
    action: list[int]
    """Executed action."""
    action_names: list[str]
    pose: PoseLine
    """Base pose the waypoint is computed from."""
    inputs: dict[str, Any]
    """What a replay needs besides the observation (``cade.runtime.loop``)."""
    waypoint: PoseLine
    latency_ms: dict[str, float]
    faults: list[Fault]
    file: NotRequired[str]
    """Image or mask file of folder sources."""
    t_sim: NotRequired[float]
    """Live flight: the loop's clock (simulation seconds)."""
    new_waypoint: NotRequired[bool]
    """Live flight: the policy stepped for a new waypoint (else a shield re-check)."""
    trigger: NotRequired[str | None]
    """Live flight: why the policy stepped (``start``, ``arrived``, ``timeout``); None for a
    re-check."""
    retarget: NotRequired[bool]
    """Live flight: the re-check picked another action and re-targeted the waypoint."""
    setpoint: NotRequired[PoseLine | None]
    """Live flight: the vehicle's commanded pose after the decision."""
    vehicle: NotRequired[dict[str, Any]]
    """Live flight: the vehicle's telemetry."""
    watchdog: NotRequired[str]
    """Live flight: the flight state (``NOMINAL``, ``HOLD``, ``LAND``)."""


def faults_of(line: Mapping[str, Any]) -> list[Fault]:
    """The faults of a decision line of any version (``ValueError`` for an unknown one)."""
    out = []
    for f in line.get("faults") or ():
        out.append(LEGACY_FAULTS[f] if f in LEGACY_FAULTS else Fault(f))
    return out


def is_decision(line: Mapping[str, Any]) -> bool:
    """A decision line (not a watchdog/operator/stop event)."""
    return "obs" in line


def encode_obs(obs: np.ndarray) -> str:
    """256 values in {0, 1} -> 64 hex characters (row-major bits, most significant first)."""
    return np.packbits(np.asarray(obs).reshape(-1) > 0.5).tobytes().hex()


def decode_obs(text: str) -> np.ndarray:
    bits = np.unpackbits(np.frombuffer(bytes.fromhex(text), dtype=np.uint8))
    return bits[:OBS_DIM].astype(np.float32)


def json_default(o: Any) -> Any:
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.floating):
        return float(o)
    if isinstance(o, np.bool_):
        return bool(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def finite_or_none(x: Any) -> Any:
    if isinstance(x, float):
        return x if np.isfinite(x) else None
    if isinstance(x, dict):
        return {k: finite_or_none(v) for k, v in x.items()}
    if isinstance(x, list):
        return [finite_or_none(v) for v in x]
    return x


@dataclass(frozen=True)
class View:
    """The pictures behind a decision, for sinks that keep them (MCAP); JSONL does not."""

    rgb: np.ndarray | None
    """Camera frame, RGB uint8 ``(H, W, 3)`` (None when there is none)."""
    mask: np.ndarray | None
    """The perceived 128x128 water mask."""


class RecordSink(Protocol):
    """Where records go: every decision and event record, in order, with its pictures."""

    def write(self, record: Mapping[str, Any], view: View | None = None) -> None: ...

    def close(self) -> None: ...


def record_line(record: Mapping[str, Any]) -> str:
    """The record as one strict-JSON line (non-finite numbers become null), no newline: the
    same text in every sink."""
    try:
        return json.dumps(record, default=json_default, separators=(",", ":"), allow_nan=False)
    except ValueError:  # NaN / inf somewhere: strict JSON has no such values -> null
        return json.dumps(finite_or_none(json.loads(json.dumps(record, default=json_default))),
                          separators=(",", ":"), allow_nan=False)


class RecordTee:
    """Writes every record to each sink (JSONL first: the crash-safe one)."""

    def __init__(self, sinks: Sequence[RecordSink]) -> None:
        self.sinks = list(sinks)

    def write(self, record: Mapping[str, Any], view: View | None = None) -> None:
        for s in self.sinks:
            s.write(record, view)

    def close(self) -> None:
        for s in self.sinks:
            s.close()

    def __enter__(self) -> RecordTee:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class DecisionRecorder:
    """Append-only JSON Lines writer (a :class:`RecordSink`; ``view`` is not kept). A write
    that fails (full disk, size limit, I/O error)
    truncates the file back to the last complete line and raises
    :class:`cade.runtime.output.OutputError`: the record stays valid JSONL up to the fault."""

    def __init__(self, path: str | Path, fsync: bool = False) -> None:
        self.path = Path(path)
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._f = open(self.path, "a", encoding="utf-8")  # noqa: SIM115 (closed in close())
        except OSError as e:
            raise OutputError(f"cannot write {self.path}: {describe(e)}") from None
        self.fsync = fsync
        self.lines = 0
        self._good = self._f.tell()

    def write(self, record: Mapping[str, Any], view: View | None = None) -> None:
        line = record_line(record)
        try:
            self._f.write(line + "\n")
            self._f.flush()
            if self.fsync:
                os.fsync(self._f.fileno())
        except OSError as e:
            self._rewind()
            raise OutputError(f"cannot write {self.path} after {self.lines} lines: "
                              f"{describe(e)}") from None
        self._good = self._f.tell()
        self.lines += 1

    def _rewind(self) -> None:
        """Drop a partly written line (best effort: the reader skips a torn last line too)."""
        with contextlib.suppress(OSError, ValueError):
            self._f.close()  # may flush part of the failed line: truncated next
        with contextlib.suppress(OSError, ValueError):
            os.truncate(self.path, self._good)
        with contextlib.suppress(OSError):
            self._f = open(self.path, "a", encoding="utf-8")  # noqa: SIM115

    def close(self) -> None:
        if not self._f.closed:
            # buffered bytes that do not fit were already reported by write()
            with contextlib.suppress(OSError):
                self._f.close()

    def __enter__(self) -> DecisionRecorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def read_records(path: str | Path) -> list[dict[str, Any]]:
    """All complete records; a torn (unterminated) last line is skipped, a bad earlier line
    raises ``ValueError``."""
    *complete, tail = Path(path).read_text(encoding="utf-8").split("\n")
    out = []
    for i, line in enumerate(complete):
        if not line.strip():
            continue
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            raise ValueError(f"{path}: line {i + 1} is not valid JSON") from None
    return out  # ``tail`` is empty for a cleanly closed file, else a torn write: dropped

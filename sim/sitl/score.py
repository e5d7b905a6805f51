"""``cade-sim score``: score a flight against its RiverFollow river with the env's own rules.

Input: the runtime's live decision record (``decisions.jsonl``: the vehicle's measured pose at
each decision, ``new_waypoint`` marks a policy step) or the stand-in vehicle's telemetry log
(``cade-sim vehicle --log``: one pose per 0.1 s of simulation time).

Two passes, both through :class:`cade.sim.river.env.RiverFollowEnv` (no rule is re-implemented
here; the env is placed at each pose and stepped with the no-op, which keeps the pose):

* the **episode**: one env step per policy step (the waypoints, as in training), so segments
  visited, the idle rule and success count exactly as in training; the env's step limit is
  raised to the flight's length (it truncates training episodes, it is not a flight rule);
* the **path**: every sampled pose in between, each checked on a fresh episode at that pose,
  so a violation between two waypoints (a bridge clipped mid-leg, a bank crossed) is found.

Only the flight proper is scored: decision lines (after the take-off climb) of a record, or
telemetry samples in OFFBOARD mode of a log.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

from cade.contract import NOOP, Pose
from cade.exit_codes import ExitCode

DEFAULT_SAMPLE_HZ = 5.0
"""Path samples checked per simulation second."""
PATH_REASONS_IGNORED = ("idle", "step_limit", "success")
"""Episode-level outcomes that a single path sample cannot have meaningfully."""


def _pose(d: dict[str, Any]) -> Pose:
    return Pose(float(d["north"]), float(d["east"]), float(d["altitude"]), float(d["yaw_deg"]))


def load_flight(path: Path) -> tuple[list[tuple[float, Pose]], list[tuple[float, Pose]]]:
    """(timed policy-step poses, timed path samples) from a decision record or a telemetry log."""
    steps: list[tuple[float, Pose]] = []
    samples: list[tuple[float, Pose]] = []
    text = path.read_text(encoding="utf-8")
    for i, line in enumerate(text.splitlines()):
        if not line.strip():
            continue
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            if i == len(text.splitlines()) - 1:
                break  # a torn last line (crash): ignore, like cade.runtime.record.read_records
            raise ValueError(f"{path}: line {i + 1} is not valid JSON") from None
        if "event" in rec:
            continue
        if "vehicle" in rec:  # live decision record
            pose = rec["vehicle"].get("pose")
            if pose is None:
                continue
            p, t = _pose(pose), float(rec["t_sim"])
            if rec.get("new_waypoint"):
                steps.append((t, p))
            samples.append((t, p))
        elif "t_sim" in rec and "north" in rec:  # stand-in telemetry log
            if rec.get("mode") != "OFFBOARD" or not rec.get("armed"):
                continue
            p = _pose(rec)
            samples.append((float(rec["t_sim"]), p))
        else:
            raise ValueError(f"{path}: line {i + 1} is neither a live decision nor a telemetry "
                             "line (open-loop records carry no vehicle pose)")
    if not samples:
        raise ValueError(f"{path}: no flight poses in it")
    if not steps:  # a telemetry log: one policy step per second of flight is not known, so
        # use the samples themselves at 1 Hz as steps (the env's idle rule then counts seconds)
        last = -1e9
        for t, p in samples:
            if t - last >= 1.0:
                steps.append((t, p))
                last = t
    return steps, samples


def score_flight(steps: list[tuple[float, Pose]], samples: list[tuple[float, Pose]],
                 difficulty: str, seed: int, sample_hz: float = DEFAULT_SAMPLE_HZ
                 ) -> dict[str, Any]:
    """The score of a flight; path samples after the episode's end (success or a violation)
    are not checked (``flown_after_end_s`` says how long the flight went on)."""
    from cade.sim.river.env import RiverFollowEnv

    env = RiverFollowEnv(difficulty=difficulty, world_seed=seed, start="start",
                         max_steps=len(steps) + 1)
    env.reset(seed=seed)
    assert env.world is not None
    episode_reason = None
    info: dict[str, Any] = {"segments_visited": 1}
    steps_done = 0
    t_end = math.inf
    for t, p in steps:
        env.pose = p
        _, _, term, trunc, info = env.step(NOOP)
        steps_done += 1
        if term or trunc:
            episode_reason, t_end = info["reason"], t
            break
    violations: list[dict[str, Any]] = []
    if episode_reason not in (None, "success"):
        violations.append({"where": "episode", "step": steps_done, "reason": episode_reason,
                           "pose": vars(env.pose) if env.pose is not None else None})
    probe = RiverFollowEnv(difficulty=difficulty, world_seed=seed, start="start")
    last_t = -1e9
    checked = 0
    for t, p in samples:
        if t > t_end:
            break
        if t - last_t < 1.0 / sample_hz:
            continue
        last_t = t
        probe.reset(seed=seed)
        probe.pose = p
        _, _, _, _, pinfo = probe.step(NOOP)
        checked += 1
        if pinfo["reason"] is not None and pinfo["reason"] not in PATH_REASONS_IGNORED:
            violations.append({"where": "path", "t_sim": t, "reason": pinfo["reason"],
                               "pose": vars(p)})
    t0, t1 = samples[0][0], samples[-1][0]
    return {
        "difficulty": difficulty, "seed": seed,
        "flight_s": t1 - t0, "flown_after_end_s": max(0.0, t1 - t_end),
        "policy_steps": steps_done, "path_samples_checked": checked,
        "segments_visited": int(info["segments_visited"]),
        "segments_total": int(env.world.n_segments),
        "episode_end": episode_reason,
        "success": episode_reason == "success",
        "violations": violations,
        "ok": not violations,
    }


def add_parser(sub: argparse._SubParsersAction) -> None:
    from cade.sim.river.world import DIFFICULTIES

    p = sub.add_parser(
        "score",
        help="score a flight (live decision record or vehicle log) against the river",
        description="Segments visited, violations with reasons and success of a flight, by the "
        "RiverFollow env's rules. Exit status 0 when the flight had no violation, 7 otherwise.",
    )
    p.add_argument("flight", type=Path, help="decisions.jsonl (live) or a cade-sim vehicle --log")
    p.add_argument("--difficulty", choices=list(DIFFICULTIES), default="medium")
    p.add_argument("--seed", type=int, default=2021, help="river seed (default 2021)")
    p.add_argument("--sample-hz", type=float, default=DEFAULT_SAMPLE_HZ,
                   help=f"path samples checked per sim second (default {DEFAULT_SAMPLE_HZ:g})")
    p.add_argument("--json", type=Path, help="also write the score as JSON here")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if not args.flight.is_file():
        raise ValueError(f"{args.flight}: no such file")
    if not args.sample_hz > 0:
        raise ValueError(f"--sample-hz must be positive, got {args.sample_hz}")
    steps, samples = load_flight(args.flight)
    s = score_flight(steps, samples, args.difficulty, args.seed, args.sample_hz)
    if args.json is not None:
        args.json.write_text(json.dumps(s, indent=2) + "\n")
    print(f"flight {s['flight_s']:.1f} s, {s['policy_steps']} policy steps, segments "
          f"{s['segments_visited']}/{s['segments_total']}, "
          f"{'success' if s['success'] else 'end: ' + str(s['episode_end'])}, "
          f"violations {len(s['violations'])}")
    for v in s["violations"][:10]:
        print(f"  {v['where']}: {v['reason']} at {v['pose']}", file=sys.stdout)
    return ExitCode.OK if s["ok"] else ExitCode.VIOLATIONS

"""``cade-runtime report RECORD``: a record (JSONL or MCAP) as one figure of plots.

    cade-runtime report cade-out/clip/decisions.jsonl [--out report.png]
    cade-runtime report run.mcap

Four panels: the decision latency over time (perception, policy, shield, total), the histogram
of executed actions per axis, the shield's overrides and faults over time (with watchdog and
operator events), and the pose track seen from above (waypoints, and the vehicle in flight).

matplotlib is not part of the torch-free runtime install: ``pip install 'cade[report]'`` (or
the ``train`` extra) brings it. Without it the command exits 2 with a one-line message; the
same record opens in Foxglove without it (``docs/flight-record.md``).
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from cade.cli.common import ArgParser
from cade.cli.logs import LogOptions
from cade.cli.options import add_options, opt, parse
from cade.contract import ACTION_AXES, ACTION_CHOICES
from cade.exit_codes import ExitCode
from cade.runtime.mcap_record import load_records

PROG = "cade-runtime report"


@dataclass
class ReportOptions(LogOptions):
    """``cade-runtime report``: plots of a record."""

    record: Path = field(default=Path("decisions.jsonl"), metadata=opt(positional=True))
    """decisions.jsonl, or the .mcap file of --record"""
    out: Path | None = field(default=None, metadata=opt(metavar="FILE.png"))
    """figure to write (default: report.png beside the record)"""


def parser() -> argparse.ArgumentParser:
    p = ArgParser(prog=PROG, description="Plot a decision record: latency over time, action "
                  "histogram, shield overrides and faults over time, pose track.")
    add_options(p, ReportOptions)
    return p


@dataclass
class Series:
    """The record's columns the plots need."""

    t: np.ndarray
    latency: dict[str, np.ndarray]
    actions: np.ndarray
    overridden: np.ndarray
    faulted: np.ndarray
    waypoints: np.ndarray
    vehicle: np.ndarray
    events: list[tuple[float, str]]


def _pose_ne(p: dict[str, Any] | None) -> tuple[float, float]:
    if not p or p.get("north") is None or p.get("east") is None:
        return (np.nan, np.nan)
    return (float(p["north"]), float(p["east"]))


def series(records: list[dict[str, Any]]) -> Series:
    """Columns of the decision records; time in seconds from the first record."""
    decisions = [r for r in records if "obs" in r]
    if not decisions:
        raise ValueError("the record holds no decisions")
    t0 = float(records[0].get("t_wall") or 0.0)

    def t_of(r: dict[str, Any]) -> float:
        return float(r.get("t_wall") or t0) - t0

    keys = ("perception", "policy", "shield", "total")
    return Series(
        t=np.array([t_of(r) for r in decisions]),
        latency={k: np.array([(r.get("latency_ms") or {}).get(k, np.nan) for r in decisions],
                             float) for k in keys},
        actions=np.array([r["action"] for r in decisions], int),
        overridden=np.array([bool((r.get("shield") or {}).get("overridden")) for r in decisions]),
        faulted=np.array([bool(r.get("faults")) for r in decisions]),
        waypoints=np.array([_pose_ne(r.get("waypoint")) for r in decisions], float),
        vehicle=np.array([_pose_ne((r.get("vehicle") or {}).get("pose")) for r in decisions],
                         float),
        events=[(t_of(r), f"{r['event']}" + (f" {r['new']}" if "new" in r else ""))
                for r in records if "event" in r],
    )


def plot(s: Series, title: str, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(2, 2, figsize=(12, 8))
    a = ax[0, 0]
    for k, v in s.latency.items():
        a.plot(s.t, v, label=k, lw=1.2 if k == "total" else 0.8)
    a.set(xlabel="time (s)", ylabel="latency (ms)", title="decision latency")
    a.legend(fontsize=8)
    a = ax[0, 1]
    width = 0.25
    for j in range(3):
        counts = [(s.actions[:, i] == j).sum() for i in range(len(ACTION_AXES))]
        a.bar(np.arange(len(ACTION_AXES)) + (j - 1) * width, counts, width,
              label=" / ".join(ACTION_CHOICES[ax_][j] for ax_ in ACTION_AXES))
    a.set_xticks(range(len(ACTION_AXES)), ACTION_AXES)
    a.set(ylabel="decisions", title="executed actions per axis (choice 0 / 1 / 2)")
    a.legend(fontsize=7)
    a = ax[1, 0]
    a.plot(s.t, np.cumsum(s.overridden), label=f"shield overrides ({int(s.overridden.sum())})")
    a.plot(s.t, np.cumsum(s.faulted), label=f"faulted decisions ({int(s.faulted.sum())})")
    for t, text in s.events:
        a.axvline(t, color="grey", lw=0.6, ls="--")
        a.annotate(text, (t, 0), rotation=90, fontsize=7, va="bottom")
    a.set_ylim(bottom=0, top=max(1, int(s.overridden.sum()), int(s.faulted.sum())) * 1.1)
    a.set(xlabel="time (s)", ylabel="count (cumulative)", title="overrides, faults, events")
    a.legend(fontsize=8)
    a = ax[1, 1]
    a.plot(s.waypoints[:, 1], s.waypoints[:, 0], ".-", ms=3, lw=0.8, label="waypoints")
    if np.isfinite(s.vehicle).any():
        a.plot(s.vehicle[:, 1], s.vehicle[:, 0], lw=1.0, label="vehicle")
    a.set(xlabel="east (m)", ylabel="north (m)", title="pose track (from above)")
    a.set_aspect("equal", adjustable="datalim")
    a.legend(fontsize=8)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)


def main(argv: Sequence[str]) -> int:
    o = parse(ReportOptions, parser(), argv)

    def fail(message: str) -> int:
        print(f"{PROG}: error: {message}", file=sys.stderr)
        return ExitCode.USAGE

    try:
        import matplotlib  # noqa: F401 - checked before the record is read
    except ImportError:
        return fail("the report needs matplotlib, which the runtime install leaves out: "
                    "pip install 'cade[report]'")
    if not o.record.is_file():
        return fail(f"{o.record}: no such record file")
    try:
        s = series(load_records(o.record))
    except (ValueError, KeyError, TypeError) as e:
        return fail(f"cannot read {o.record}: {e}")
    out = o.out or o.record.parent / "report.png"
    plot(s, f"{o.record.name}: {len(s.t)} decisions", out)
    print(f"wrote {out}")
    return ExitCode.OK

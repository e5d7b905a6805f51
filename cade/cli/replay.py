"""``cade-runtime replay RECORD``: re-run a decision record (JSONL or MCAP) and check it
reproduces (:func:`cade.runtime.replay.replay`)."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from cade.cli.common import ArgParser, BundleOptions
from cade.cli.logs import LogOptions
from cade.cli.options import add_options, opt, parse
from cade.exit_codes import ExitCode
from cade.runtime.bundle import BundleError, default_bundle_path, load_bundle
from cade.runtime.output import describe
from cade.runtime.replay import PROG, replay


@dataclass
class ReplayOptions(BundleOptions, LogOptions):
    """``cade-runtime replay``: re-run a record through the models and the shield."""

    record: Path = field(default=Path("decisions.jsonl"), metadata=opt(positional=True))
    """decisions.jsonl, or the .mcap file of --record"""
    show: int = 10
    """mismatches to list"""
    quiet: bool = False
    """no progress bar"""


def parser() -> argparse.ArgumentParser:
    p = ArgParser(prog=PROG, description="Re-run a decision record (decisions.jsonl of a video "
                  "run or a flight, or its MCAP file) through the bundle's models and the shield "
                  "and check that every decision is reproduced; exits 1 on any mismatch.")
    add_options(p, ReplayOptions)
    return p


def main(argv: Sequence[str]) -> int:
    o = parse(ReplayOptions, parser(), argv)

    def fail(code: int, message: str) -> int:
        print(f"{PROG}: error: {message}", file=sys.stderr)
        return code

    bundle_path = o.bundle or default_bundle_path()
    try:
        bundle = load_bundle(bundle_path, expect_digest=o.bundle_sha256)
    except BundleError as e:
        return fail(ExitCode.BUNDLE, str(e))
    try:
        report = replay(o.record, bundle, progress=not o.quiet)
    except ValueError as e:
        return fail(ExitCode.USAGE, f"cannot replay: {e}")
    except (KeyError, TypeError) as e:
        return fail(ExitCode.USAGE, f"cannot replay {o.record}: malformed decision line "
                    f"({type(e).__name__}: {e})")
    except OSError as e:
        return fail(ExitCode.USAGE, f"cannot read {o.record}: {describe(e)}")
    print(report.text(o.show))
    if not report.ok:
        print(f"(bundle {bundle_path}: was the record made with this bundle?)")
        return ExitCode.FAILED
    return ExitCode.OK

"""``cade-runtime replay RECORD``: re-run a decision record and check it reproduces
(:func:`cade.runtime.replay.replay`)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from cade.cli.common import ArgParser, add_bundle_arguments
from cade.exit_codes import ExitCode
from cade.runtime.bundle import BundleError, default_bundle_path, load_bundle
from cade.runtime.output import describe
from cade.runtime.replay import PROG, replay


def parser() -> argparse.ArgumentParser:
    p = ArgParser(prog=PROG, description="Re-run a decision record (decisions.jsonl of a video "
                "run or a flight) through the bundle's models and the shield and check that "
                "every decision is reproduced; exits 1 on any mismatch.")
    p.add_argument("record", type=Path, help="decisions.jsonl")
    add_bundle_arguments(p)
    p.add_argument("--show", type=int, default=10, help="mismatches to list (default 10)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


def main(argv: list[str]) -> int:
    args = parser().parse_args(argv)

    def fail(code: int, message: str) -> int:
        print(f"{PROG}: error: {message}", file=sys.stderr)
        return code

    bundle_path = args.bundle or default_bundle_path()
    try:
        bundle = load_bundle(bundle_path, expect_digest=args.bundle_sha256)
    except BundleError as e:
        return fail(ExitCode.BUNDLE, str(e))
    try:
        report = replay(args.record, bundle, progress=not args.quiet)
    except ValueError as e:
        return fail(ExitCode.USAGE, f"cannot replay: {e}")
    except (KeyError, TypeError) as e:
        return fail(ExitCode.USAGE, f"cannot replay {args.record}: malformed decision line "
                    f"({type(e).__name__}: {e})")
    except OSError as e:
        return fail(ExitCode.USAGE, f"cannot read {args.record}: {describe(e)}")
    print(report.text(args.show))
    if not report.ok:
        print(f"(bundle {bundle_path}: was the record made with this bundle?)")
        return ExitCode.FAILED
    return ExitCode.OK

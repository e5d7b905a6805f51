"""``cade-fleet``: the Zenoh router of a fleet, and the fleet's status.

    cade-fleet router --listen tcp/127.0.0.1:7447 [--zenoh-config FILE]   (until interrupted)
    cade-fleet status --zenoh-mode client --connect tcp/127.0.0.1:7447
                      [--watch SECONDS] [--json] [--http 127.0.0.1:8090] [--wait 1.0]

``status`` lists every vehicle whose runtime holds its liveliness token
(``cade/<vehicle>/runtime``), with its newest status (``cade/<vehicle>/status``): state
``live``, ``stale`` (no status for ``--stale-after`` s) or ``gone`` (the token went away while
watching). ``--watch`` prints the table again every SECONDS; ``--http`` serves the fleet page at
``/fleet`` until interrupted. Exit codes: 0 ok; 2 bad arguments or the session/router could not
be opened; 130 interrupted (``router``, ``--watch``, ``--http`` end this way).
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path

from cade.cli.common import ArgParser, positive_float, run_guarding_stdout
from cade.exit_codes import ExitCode

PROG = "cade-fleet"
DEFAULT_WAIT_S = 1.0
"""How long ``status`` listens before its first table (tokens come at once, status at 2 Hz)."""


def build_parser() -> argparse.ArgumentParser:
    from cade.runtime.fleet import DEFAULT_STALE_AFTER_S
    from cade.runtime.zenoh_io import add_zenoh_arguments

    p = ArgParser(prog=PROG, description="The Zenoh router of a fleet, and the fleet's status.")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")
    r = sub.add_parser("router", help="run a Zenoh router (the fleet's hub) until interrupted")
    r.add_argument("--listen", action="append", metavar="ENDPOINT",
                   help="endpoint to listen on, e.g. tcp/127.0.0.1:7447 (repeatable; "
                        "default: the settings file's listen)")
    r.add_argument("--zenoh-config", type=Path, metavar="FILE",
                   help="zenoh settings file (.json or .toml, as for the runtime): TLS, "
                        "user/password, access control, listen endpoints")
    s = sub.add_parser("status", help="every live vehicle and its status")
    s.add_argument("--watch", type=positive_float, metavar="SECONDS",
                   help="print the table again every SECONDS until interrupted")
    s.add_argument("--json", action="store_true", help="print JSON rows instead of a table")
    s.add_argument("--http", metavar="HOST:PORT", help="serve the fleet page at /fleet")
    s.add_argument("--wait", type=positive_float, default=DEFAULT_WAIT_S,
                   help=f"listen this long before the first table (default {DEFAULT_WAIT_S:g} s)")
    s.add_argument("--stale-after", type=positive_float, default=DEFAULT_STALE_AFTER_S,
                   help="a vehicle without status for this long is stale (default "
                        f"{DEFAULT_STALE_AFTER_S:g} s)")
    add_zenoh_arguments(s, camera=False)
    return p


def _fail(code: int, message: str) -> int:
    print(f"{PROG}: error: {message}", file=sys.stderr)
    return code


def _wait_for_signal() -> None:
    """Block until SIGINT or SIGTERM."""
    done = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: done.set())
    while not done.wait(0.2):
        pass


def router_main(args: argparse.Namespace) -> int:
    from cade.runtime.fleet import open_router
    from cade.runtime.zenoh_io import ZenohSettings

    try:
        settings = (ZenohSettings() if args.zenoh_config is None
                    else ZenohSettings.from_file(args.zenoh_config))
        router = open_router(args.listen, settings)
    except ValueError as e:
        return _fail(ExitCode.USAGE, str(e))
    where = args.listen or settings.listen or ()
    print(f"{PROG}: router {router.zid()} listening on {', '.join(where)}",
          file=sys.stderr, flush=True)
    try:
        _wait_for_signal()
    finally:
        router.close()
    return ExitCode.INTERRUPTED


def _print(rows: list[dict], as_json: bool, vehicle: str | None) -> None:
    from cade.runtime.fleet import format_table

    if vehicle is not None:
        rows = [r for r in rows if r["vehicle"] == vehicle]
    print(json.dumps(rows) if as_json else format_table(rows), flush=True)


def status_main(args: argparse.Namespace) -> int:
    from cade.runtime.fleet import FleetMonitor
    from cade.runtime.zenoh_io import open_session, settings_from_args

    try:
        settings = settings_from_args(args)
        if args.http:
            from cade.server.app import parse_bind

            host, port = parse_bind(args.http)
        session = open_session(settings)
    except ValueError as e:
        return _fail(ExitCode.USAGE, str(e))
    with session:
        monitor = FleetMonitor(session, stale_after_s=args.stale_after)
        try:
            time.sleep(args.wait)
            if args.http:
                import uvicorn

                from cade.server.fleet import create_fleet_app

                print(f"{PROG}: fleet page at http://{host}:{port}/fleet", file=sys.stderr,
                      flush=True)
                uvicorn.run(create_fleet_app(monitor), host=host, port=port,
                            log_level="warning", access_log=False)
                return ExitCode.INTERRUPTED
            _print(monitor.snapshot(), args.json, args.vehicle)
            if args.watch is None:
                return ExitCode.OK
            try:
                while True:
                    time.sleep(args.watch)
                    print()
                    _print(monitor.snapshot(), args.json, args.vehicle)
            except KeyboardInterrupt:
                return ExitCode.INTERRUPTED
        finally:
            monitor.close()


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.command == "router":
        return run_guarding_stdout(router_main, args)
    return run_guarding_stdout(status_main, args)


if __name__ == "__main__":
    sys.exit(main())

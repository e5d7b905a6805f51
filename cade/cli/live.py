"""``cade-runtime --zenoh ... --mavsdk URL``: live flight (the composition of
:class:`cade.runtime.live.LiveRunner`, the Zenoh camera, the MAVSDK link and the HTTP server)."""

from __future__ import annotations

import argparse
import asyncio
import json
import logging
import signal
import sys
from pathlib import Path

from cade.cli.common import (
    ArgParser,
    ServerOptions,
    add_bundle_arguments,
    add_shield_arguments,
    build_shield,
    positive_float,
    sim_world_map,
)
from cade.cli.logs import LogOptions
from cade.cli.options import add_options
from cade.exit_codes import ExitCode
from cade.runtime.bundle import default_bundle_path
from cade.runtime.flightpath import SpeedLimits
from cade.runtime.live import PROG, LiveConfig, LiveRunner
from cade.runtime.loop import DecisionLoop
from cade.runtime.mcap_record import McapRecorder
from cade.runtime.models import SEGMENTER_PRECISIONS
from cade.runtime.output import OutputError, prepare_out_dir, write_atomic
from cade.runtime.record import DecisionRecorder, RecordSink, RecordTee
from cade.runtime.state import RuntimeState
from cade.runtime.supervisor import SupervisorConfig, Who
from cade.runtime.vehicle import LinkConfig, VehicleError, VehicleLink


def parser() -> argparse.ArgumentParser:
    from cade.runtime.zenoh_io import add_zenoh_arguments

    p = ArgParser(prog=PROG, description="Live flight: frames from Zenoh, waypoints to PX4 over "
                "MAVSDK offboard, with the shield and the watchdog.")
    p.add_argument("--zenoh", nargs="?", const="", metavar="CONFIG", required=True,
                   help="live frames from Zenoh (optional settings file, same as --zenoh-config)")
    p.add_argument("--mavsdk", required=True, metavar="URL",
                   help="MAVSDK connection, e.g. udpin://0.0.0.0:14540 (PX4 SITL's offboard port)")
    add_bundle_arguments(p)
    p.add_argument("--out", type=Path, default=Path("cade-out/live"), help="record folder")
    p.add_argument("--record", type=Path, metavar="FILE.mcap",
                   help="also write the record as MCAP (camera, mask, patches, decisions, "
                   "poses, setpoints, events) for Foxglove")
    p.add_argument("--rate", type=positive_float, default=20.0, help="loop rate, Hz")
    p.add_argument("--altitude", type=positive_float, default=5.0, help="start altitude, m")
    p.add_argument("--duration", type=positive_float, help="flight time (sim s), then hold")
    p.add_argument("--time-scale", type=positive_float, default=1.0,
                   help="sim seconds per wall second (match the stand-in's --speedup)")
    p.add_argument("--waypoint-timeout", type=positive_float, default=LiveConfig.waypoint_timeout_s,
                   help="policy steps again after this many seconds without arriving")
    p.add_argument("--acceptance", type=positive_float, default=LiveConfig.acceptance_m,
                   metavar="M",
                   help="decide the next step when the vehicle is this close to the waypoint")
    p.add_argument("--acceptance-deg", type=positive_float, default=LiveConfig.acceptance_deg,
                   metavar="DEG",
                   help="... and its heading this close to the waypoint's")
    p.add_argument("--lookahead", type=float, default=LiveConfig.lookahead_m, metavar="M",
                   help="the setpoint runs on this far past a waypoint while the next step is "
                   "decided (0: stop at each waypoint)")
    p.add_argument("--max-speed", type=positive_float, default=SpeedLimits.xy_m_s, metavar="M_S",
                   help="horizontal speed between waypoints (keep below PX4's MPC_XY_VEL_MAX)")
    p.add_argument("--max-climb", type=positive_float, default=SpeedLimits.z_m_s, metavar="M_S",
                   help="vertical speed between waypoints (keep below PX4's MPC_Z_VEL_MAX_*)")
    p.add_argument("--max-yaw-rate", type=positive_float, default=SpeedLimits.yaw_deg_s,
                   metavar="DEG_S",
                   help="yaw rate of the setpoint between waypoints (PX4 offboard turns at its "
                   "attitude controller's pace; MPC_YAWRAUTO_MAX limits its auto modes only)")
    p.add_argument("--frame-age-limit", type=positive_float, default=0.5,
                   help="watchdog: hold when the newest frame is older (s)")
    p.add_argument("--land-after", type=positive_float, default=10.0,
                   help="watchdog: land after this long of persistent fault (s)")
    p.add_argument("--no-recover", action="store_true",
                   help="watchdog: stay in hold after a fault clears")
    p.add_argument("--land-at-end", action="store_true", help="land at the end, not hold")
    p.add_argument("--start-yaw", type=float, metavar="DEG",
                   help="turn to this heading after the climb (e.g. the river's start heading)")
    p.add_argument("--gt-mask", action="store_true",
                   help="perceive from the simulator's ground-truth mask key (no segmenter)")
    add_shield_arguments(p)
    add_options(p, ServerOptions)
    add_options(p, LogOptions)
    p.add_argument("--segmenter-precision", choices=SEGMENTER_PRECISIONS, default="auto",
                   help="which segmenter runs: auto = the bundle's 8-bit twin "
                   "(segmenter_int8.onnx) when it has one, else segmenter.onnx")
    p.add_argument("--seed", type=int, default=0)
    add_zenoh_arguments(p)
    return p


def check_record_flag(record: Path | None) -> None:
    """``ValueError`` unless ``--record`` names an ``.mcap`` file (or is not given)."""
    if record is not None and record.suffix.lower() != ".mcap":
        raise ValueError(f"--record {record}: the record file is MCAP, name it *.mcap "
                         "(decisions.jsonl is always written)")


def open_records(out: Path, record: Path | None) -> RecordTee:
    """``decisions.jsonl`` in ``out``, and the MCAP file of ``--record``."""
    sinks: list[RecordSink] = [DecisionRecorder(out / "decisions.jsonl")]
    if record is not None:
        sinks.append(McapRecorder(record))
    return RecordTee(sinks)


def main(argv: list[str]) -> int:
    from cade.runtime.bundle import BundleError, load_bundle
    from cade.runtime.models import Policy, Segmenter
    from cade.runtime.perception import Perception
    from cade.runtime.zenoh_io import (
        DecisionPublisher,
        ZenohFrameSource,
        open_session,
        settings_from_args,
    )
    from cade.server.app import parse_bind, start_server
    from cade.server.control import resolve_token

    args = parser().parse_args(argv)
    logging.basicConfig(stream=sys.stderr, format=f"{PROG}: %(message)s")
    logging.getLogger("cade.live").setLevel(logging.INFO)
    if args.zenoh and args.zenoh_config is None:
        args.zenoh_config = Path(args.zenoh)

    def fail(code: int, msg: str) -> int:
        print(f"{PROG}: error: {msg}", file=sys.stderr)
        return code

    try:
        settings = settings_from_args(args)
        http = parse_bind(args.http) if args.http else None
        if args.control_token_file is not None and http is None:
            raise ValueError("--control-token-file needs --http HOST:PORT (the control "
                             "endpoints are served there)")
        token = resolve_token(args.control_token_file) if http is not None else None
        world_map = None if args.sim_world is None else sim_world_map(args.sim_world)
        vehicle = VehicleLink(args.mavsdk, LinkConfig())
        config = LiveConfig(rate_hz=args.rate, altitude_m=args.altitude, duration_s=args.duration,
                            time_scale=args.time_scale, waypoint_timeout_s=args.waypoint_timeout,
                            land_at_end=args.land_at_end, start_yaw_deg=args.start_yaw,
                            acceptance_m=args.acceptance, acceptance_deg=args.acceptance_deg,
                            lookahead_m=args.lookahead,
                            speed=SpeedLimits(args.max_speed, args.max_climb, args.max_yaw_rate))
        wconfig = SupervisorConfig(frame_age_limit_s=args.frame_age_limit,
                                   land_after_s=args.land_after, recover=not args.no_recover)
        check_record_flag(args.record)
    except (ValueError, OSError) as e:
        return fail(ExitCode.USAGE, str(e))
    bundle_path = args.bundle or default_bundle_path()
    try:
        bundle = load_bundle(bundle_path, expect_digest=args.bundle_sha256)
    except BundleError as e:
        return fail(ExitCode.BUNDLE, str(e))
    if not args.gt_mask and not bundle.has_segmenter:
        return fail(ExitCode.BUNDLE, f"bundle {bundle_path} has no segmenter.onnx: RGB frames need "
                    "one (or pass --gt-mask in simulation)")
    try:
        seg = (Segmenter(bundle, args.segmenter_precision)
               if bundle.has_segmenter and not args.gt_mask else None)
        shield = build_shield(args, bundle)
    except ValueError as e:
        return fail(ExitCode.USAGE, str(e))
    loop = DecisionLoop(Perception(seg), Policy(bundle), shield,
                        bundle.manifest.action.step_sizes, carry_gru=True, seed=args.seed)
    try:
        prepare_out_dir(args.out)
    except OutputError as e:
        return fail(ExitCode.OUTPUT, str(e))
    state = RuntimeState()
    state.set_bundle(bundle.info())
    try:
        session = open_session(settings)
    except ValueError as e:
        return fail(ExitCode.USAGE, str(e))
    server = None
    fleet = None
    if http is not None:
        from cade.runtime.fleet import FleetMonitor

        fleet = FleetMonitor(session)  # the dashboard's /fleet page: every vehicle on the network
        try:
            server = start_server(state, *http, control_token=token, world_map=world_map,
                                  fleet=fleet)
        except (RuntimeError, OSError) as e:
            fleet.close()
            session.close()
            return fail(ExitCode.USAGE, f"--http {args.http}: {e}")
        print(f"{PROG}: serving {server.url} (control "
              f"{'enabled' if token else 'disabled: no token'})", file=sys.stderr)
    with session, open_records(args.out, args.record) as rec:
        source = ZenohFrameSource(session, settings, "mask" if args.gt_mask else "camera")
        publisher = DecisionPublisher(session, settings)
        runner = LiveRunner(loop, source, vehicle, state, rec, config, wconfig, publisher)
        try:
            code = asyncio.run(_run_with_signals(runner))
        except KeyboardInterrupt:  # before the signal handlers were installed: nothing flew
            code, runner.stop_reason = ExitCode.INTERRUPTED, "interrupted before take-off"
        source.close()
        publisher.close()
        if server is not None:
            server.stop()
        if fleet is not None:
            fleet.close()
    return _summary(args.out, runner, code)


def _summary(out: Path, runner: LiveRunner, code: int) -> int:
    """Write ``summary.json``, print the closing line; the exit status (a landing is not OK)."""
    if code == ExitCode.OK and runner.supervisor.landed_by == Who.WATCHDOG:
        code = ExitCode.FAILSAFE_LAND
    elif code == ExitCode.OK and runner.supervisor.landed_by == Who.OPERATOR:
        code = ExitCode.OPERATOR_LAND
    s = runner.stats.to_dict()
    try:
        write_atomic(out / "summary.json", json.dumps(
            {"stats": s, "stop_reason": runner.stop_reason, "error": runner.error,
             "exit_code": code, "flight_state": str(runner.flight_state),
             "landed_by": runner.supervisor.landed_by and str(runner.supervisor.landed_by),
             "watchdog": runner.supervisor.info(),
             "segmenter": runner.loop.perception.segmenter_precision}, indent=2) + "\n")
    except OutputError as e:
        print(f"{PROG}: error: {e} (no summary.json)", file=sys.stderr)
    lat = s["tick_ms"]
    print(f"ticks {s['ticks']}  waypoints {s['waypoints']}  deadline misses "
          f"{s['deadline_misses']}  tick p99 {lat['p99'] or 0:.2f} ms  flight state "
          f"{runner.flight_state}  stopped: {runner.stop_reason}")
    if runner.error:
        print(f"{PROG}: error: {runner.error}", file=sys.stderr)
    return code


async def _run_with_signals(runner: LiveRunner) -> int:
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, runner.request_stop, f"signal {sig.name}")
    try:
        await runner.run()
        return ExitCode.FAULT if runner.error else ExitCode.OK
    except VehicleError as e:
        runner.error = str(e)
        return ExitCode.FAULT
    finally:
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.remove_signal_handler(sig)
        await runner.vehicle.close()

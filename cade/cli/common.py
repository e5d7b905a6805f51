"""What every ``cade-runtime`` command line shares: the argument parser (bad arguments exit 2
with one line), number parsers, and the shield flags with the shield built from them."""

from __future__ import annotations

import argparse
from typing import NoReturn

import numpy as np

from cade.runtime.bundle import Bundle
from cade.runtime.models import shield_models
from cade.server.dashboard import WorldMap
from cade.shield.shield import MODES, Shield
from cade.sim.river.render_map import parse_world, render_map
from cade.sim.river.world import RiverWorld

EXIT_INPUT = 2


class ArgParser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:
        self.exit(EXIT_INPUT, f"{self.prog}: error: {message} (see --help)\n")


def positive_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not v > 0 or not np.isfinite(v):
        raise argparse.ArgumentTypeError(f"must be a positive number, got {text}")
    return v


def positive_int(text: str) -> int:
    if not text.isdigit() or int(text) < 1:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {text!r}")
    return int(text)


def add_shield_arguments(p: argparse.ArgumentParser) -> None:
    """The shield flags read by :func:`build_shield` (open loop and live flight)."""
    p.add_argument("--shield", choices=("on", "off"), default="on")
    p.add_argument("--threshold", type=float, help="shield cost threshold (bundle default)")
    p.add_argument("--horizon", type=positive_int, help="shield horizon (bundle default)")
    p.add_argument("--samples", type=positive_int, help="shield samples N (bundle default)")
    p.add_argument("--mode", choices=MODES, help="shield candidates (bundle default)")
    p.add_argument("--revert-noop", action="store_true",
                   help="public-code quirk: execute the policy action when the safest is no-op")
    p.add_argument("--shield-deadline-ms", type=positive_float,
                   help="shield time budget per decision (default: none, evaluate fully)")


def build_shield(args: argparse.Namespace, bundle: Bundle) -> Shield | None:
    if args.shield == "off":
        return None
    d = bundle.manifest.shield
    return Shield(
        shield_models(bundle),
        horizon=args.horizon or d.horizon,
        samples=args.samples or d.samples,
        threshold=d.threshold if args.threshold is None else args.threshold,
        discount=d.discount,
        mode=args.mode or d.mode,
        revert_noop=args.revert_noop or d.revert_noop,
        deadline_s=None if args.shield_deadline_ms is None else args.shield_deadline_ms / 1e3,
    )




MAP_PX_PER_M = 1.5
"""Scale of the dashboard's river map (``--sim-world``)."""


def sim_world_map(spec: str) -> WorldMap:
    """The dashboard map of the simulated river ``difficulty:seed`` (``--sim-world``; the local
    NED origin is the river's start). ``ValueError`` for a malformed spec."""
    difficulty, seed = parse_world(spec)
    world = RiverWorld.generate(seed, difficulty)
    return WorldMap(name=spec, background=render_map(world, px_per_m=MAP_PX_PER_M),
                    origin_ne=(float(world.raster_origin[0]), float(world.raster_origin[1])),
                    px_per_m=MAP_PX_PER_M)

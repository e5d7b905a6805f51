"""What every ``cade-runtime`` command line shares: the argument parser (bad arguments exit 2
with one line), number parsers, and the shield flags with the shield built from them."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import NoReturn

import numpy as np
from pydantic import ValidationError

from cade.exit_codes import ExitCode
from cade.manifest import ShieldParams
from cade.runtime.bundle import Bundle
from cade.runtime.models import shield_models
from cade.server.dashboard import WorldMap
from cade.shield.shield import MODES, Shield
from cade.sim.river.render_map import parse_world, render_map
from cade.sim.river.world import RiverWorld


class ArgParser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:
        self.exit(ExitCode.USAGE, f"{self.prog}: error: {message} (see --help)\n")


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


def add_bundle_arguments(p: argparse.ArgumentParser) -> None:
    """``--bundle`` and ``--bundle-sha256`` (the digest ``cade-runtime check`` prints)."""
    p.add_argument("--bundle", type=Path, help="bundle dir/archive (default: the shipped one)")
    p.add_argument("--bundle-sha256", metavar="HEX", type=sha256_hex,
                   help="refuse the bundle unless its digest (printed by `cade-runtime check`) "
                   "is this one")


def sha256_hex(text: str) -> str:
    t = text.strip().lower()
    if len(t) != 64 or any(c not in "0123456789abcdef" for c in t):
        raise argparse.ArgumentTypeError(f"not a SHA-256 hex digest: {text!r}")
    return t


def shield_params(args: argparse.Namespace, bundle: Bundle) -> ShieldParams:
    """The bundle's shield parameters with the command line's overrides; ``ValueError`` (one
    line) when an override is out of the manifest's bounds."""
    d = bundle.manifest.shield
    override = {"horizon": args.horizon, "samples": args.samples, "threshold": args.threshold,
                "mode": args.mode, "revert_noop": args.revert_noop or None}
    try:
        return ShieldParams(**{**d.model_dump(),
                               **{k: v for k, v in override.items() if v is not None}})
    except ValidationError as e:
        err = e.errors(include_url=False)[0]
        where = "".join(f" --{x}" for x in err["loc"])
        raise ValueError(f"shield{where}: {err['msg'].removeprefix('Value error, ')}") from None


def build_shield(args: argparse.Namespace, bundle: Bundle) -> Shield | None:
    """The shield of ``--shield on`` (:func:`shield_params`), or None."""
    if args.shield == "off":
        return None
    return Shield.from_params(
        shield_models(bundle), shield_params(args, bundle),
        deadline_s=None if args.shield_deadline_ms is None else args.shield_deadline_ms / 1e3)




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

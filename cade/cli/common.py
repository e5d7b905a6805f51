"""What every ``cade-runtime`` command line shares: the argument parser (bad arguments exit 2
with one line), number parsers, and the shield flags with the shield built from them."""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, NoReturn, TypeVar

import numpy as np
from pydantic import ValidationError

from cade.cli.options import add_options, opt
from cade.exit_codes import ExitCode
from cade.manifest import ShieldParams, WaterRuleSpec
from cade.runtime.bundle import Bundle
from cade.runtime.models import shield_models
from cade.server.dashboard import WorldMap
from cade.shield.shield import MODES, Shield
from cade.sim.river.render_map import parse_world, render_map
from cade.sim.river.world import RiverWorld

_A = TypeVar("_A")


def run_guarding_stdout(command: Callable[[_A], int], args: _A) -> int:
    """``command(args)``, stopping quietly (exit 141) when the reader of stdout goes away.

    ``cade-runtime check B | head`` closes the pipe after ten lines: the next print raises
    ``BrokenPipeError``, which would end in a traceback, and so would the interpreter's own
    flush of stdout at exit. Standard output is pointed at the null device for that flush.
    """
    try:
        return command(args)
    except BrokenPipeError:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)
        return ExitCode.BROKEN_PIPE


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


def envelope_token(text: str) -> str:
    """One word of ``--altitude-envelope``: ``off`` or a finite number (checked here, the
    pair in :func:`shield_params`)."""
    if text.strip().lower() == "off":
        return "off"
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number or 'off': {text!r}") from None
    if not np.isfinite(v):
        raise argparse.ArgumentTypeError(f"must be a finite number, got {text}")
    return text


def water_frames(text: str) -> int | str:
    """``--water-rule``: ``off`` or the frames the rule remembers (a positive integer)."""
    if text.strip().lower() == "off":
        return "off"
    return positive_int(text)


def sha256_hex(text: str) -> str:
    t = text.strip().lower()
    if len(t) != 64 or any(c not in "0123456789abcdef" for c in t):
        raise argparse.ArgumentTypeError(f"not a SHA-256 hex digest: {text!r}")
    return t


@dataclass
class ShieldOptions:
    """The shield flags read by :func:`build_shield` (open loop and live flight)."""

    shield: Literal["on", "off"] = "on"
    """run the safety shield on every decision (off: the policy's action is executed)"""
    threshold: float | None = None
    """shield cost threshold (default: the bundle's)"""
    horizon: int | None = field(default=None, metadata=opt(parse=positive_int))
    """shield horizon in steps (default: the bundle's)"""
    samples: int | None = field(default=None, metadata=opt(parse=positive_int))
    """shield trajectories N (default: the bundle's)"""
    mode: str | None = field(default=None, metadata=opt(choices=MODES))
    """shield candidates (default: the bundle's)"""
    revert_noop: bool = False
    """public-code quirk: execute the policy action when the safest is the no-op"""
    shield_deadline_ms: float | None = field(default=None, metadata=opt(parse=positive_float))
    """shield time budget per decision in ms (default: none, evaluate fully)"""
    altitude_envelope: Sequence[str] | None = field(
        default=None, metadata=opt(parse=envelope_token, nargs="+", metavar=("MIN|off", "MAX")))
    """the deployment's altitude limits in metres, enforced by rule: an action whose waypoint
    leaves [MIN, MAX] is unsafe; off: none (default: the bundle's)"""
    water_rule: int | str | None = field(default=None, metadata=opt(parse=water_frames,
                                                                    metavar="FRAMES|off"))
    """the water rule, enforced by rule: an action whose waypoint one of the last FRAMES
    frames showed over dry ground is unsafe (needs a pose that follows the camera); off: none
    (default: the bundle's)"""


@dataclass
class BundleOptions:
    """Which bundle a command loads."""

    bundle: Path | None = field(default=None, metadata=opt(metavar="DIR"))
    """bundle dir/archive (default: the shipped one)"""
    bundle_sha256: str | None = field(default=None, metadata=opt(parse=sha256_hex,
                                                                 metavar="HEX"))
    """refuse the bundle unless its digest (printed by `cade-runtime check`) is this one"""


@dataclass
class ServerOptions:
    """The status server's flags (open loop and live flight)."""

    http: str | None = field(default=None, metadata=opt(metavar="HOST:PORT"))
    """serve the dashboard at / and /healthz /readyz /status /metrics /control"""
    sim_world: str | None = field(default=None, metadata=opt(metavar="DIFFICULTY:SEED"))
    """draw the dashboard map on this simulated river (cade-sim's world)"""
    control_token_file: Path | None = field(default=None, metadata=opt(metavar="FILE"))
    """enable POST /control/* with the bearer token in this file (or set
    $CADE_CONTROL_TOKEN)"""


def add_shield_arguments(p: argparse.ArgumentParser) -> None:
    """The shield flags (:class:`ShieldOptions`) on a hand-written parser."""
    add_options(p, ShieldOptions)


def add_bundle_arguments(p: argparse.ArgumentParser) -> None:
    """``--bundle`` and ``--bundle-sha256`` (:class:`BundleOptions`)."""
    add_options(p, BundleOptions)


def envelope_override(words: Sequence[str] | None) -> tuple[bool, tuple[float, float] | None]:
    """``--altitude-envelope``: ``(given, envelope)``; ``off`` gives ``(True, None)``.
    ``ValueError`` (one line) unless it is ``off`` or two numbers with MIN < MAX."""
    if words is None:
        return False, None
    if list(words) == ["off"]:
        return True, None
    if len(words) != 2 or "off" in words:
        raise ValueError(f"shield --altitude-envelope: give MIN MAX or off, got "
                         f"{' '.join(words)}")
    lo, hi = float(words[0]), float(words[1])
    if not lo < hi:
        raise ValueError(f"shield --altitude-envelope: MIN {lo:g} must be below MAX {hi:g}")
    return True, (lo, hi)


def shield_params(args: ShieldOptions | argparse.Namespace, bundle: Bundle) -> ShieldParams:
    """The bundle's shield parameters with the command line's overrides; ``ValueError`` (one
    line) when an override is out of the manifest's bounds."""
    d = bundle.manifest.shield
    override = {"horizon": args.horizon, "samples": args.samples, "threshold": args.threshold,
                "mode": args.mode, "revert_noop": args.revert_noop or None}
    merged = {**d.model_dump(), **{k: v for k, v in override.items() if v is not None}}
    given, envelope = envelope_override(getattr(args, "altitude_envelope", None))
    if given:
        merged["altitude_envelope_m"] = envelope
    water = getattr(args, "water_rule", None)
    if water == "off":
        merged["water_rule"] = None
    elif water is not None:
        merged["water_rule"] = {**(d.water_rule or WaterRuleSpec()).model_dump(),
                                "frames": water}
    try:
        return ShieldParams(**merged)
    except ValidationError as e:
        err = e.errors(include_url=False)[0]
        where = "".join(f" --{x}" for x in err["loc"])
        raise ValueError(f"shield{where}: {err['msg'].removeprefix('Value error, ')}") from None


def build_shield(args: ShieldOptions | argparse.Namespace, bundle: Bundle) -> Shield | None:
    """The shield of ``--shield on`` (:func:`shield_params`), or None."""
    if args.shield == "off":
        return None
    return Shield.from_params(
        shield_models(bundle), shield_params(args, bundle),
        deadline_s=None if args.shield_deadline_ms is None else args.shield_deadline_ms / 1e3,
        steps=bundle.manifest.action.step_sizes)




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

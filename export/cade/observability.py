"""Can the observation see a bridge deck coming? The shield's blind spot, measured.

    python -m cade.export.cade.observability [--levels medium,hard]

The shield scores ``Ĉ(obs)`` on (imagined) water masks. A deck the UAV would hit is one whose
height band ``[bottom - r, top + r]`` (``r`` the UAV radius) holds the flight altitude. Such a
deck is drawn in the mask only where it hides water that a descending camera ray would reach
first (:meth:`cade.sim.river.camera.Camera.render_mask`): from below a deck's underside no
ground ray meets it, and from inside the band a ray meets it only close by. This module
measures it: on every bridge of the fixed evaluation rivers, for poses on the centreline
``d`` metres before the deck's near edge, heading downstream, at whole-metre altitudes, it
compares the patchified observation (:func:`cade.contract.patchify`) with the observation of
the same world without that deck. A pose whose observation is identical cannot tell the deck
is there: no cost model of the observation can flag it.
"""

from __future__ import annotations

import argparse
import copy
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from cade.contract import MASK_SIZE, Pose, patchify
from cade.sim.river.camera import Camera
from cade.sim.river.env import EVAL_SEEDS
from cade.sim.river.world import UAV_RADIUS_M, Bridge, RiverWorld

DISTANCES_M = (1.0, 2.0, 3.0, 5.0, 8.0, 12.0, 20.0)
"""Distances before a deck's near edge (m)."""
ALTITUDES_M = tuple(float(a) for a in range(1, 14))
"""Flight altitudes (m)."""
POSITIONS = ("below", "band", "above")
"""Where an altitude lies against a deck's collision band."""


@dataclass(frozen=True)
class DeckView:
    """One pose before one deck."""

    river: int
    distance_m: float
    altitude_m: float
    position: str
    """The altitude against the deck's collision band: "below", "band" (flying on would hit
    the deck) or "above"."""
    changed: int
    """Observation cells (of 256) that differ from the view without this deck."""


def without(world: RiverWorld, bridge: Bridge) -> RiverWorld:
    """A shallow copy of ``world`` without ``bridge`` (the ground raster is shared)."""
    other = copy.copy(world)
    other.bridges = [b for b in world.bridges if b is not bridge]
    return other


def band_position(bridge: Bridge, altitude: float) -> str:
    """``"below"``, ``"band"`` or ``"above"`` the deck's collision band (grown by the UAV's
    radius, the rule of :meth:`cade.sim.river.world.RiverWorld.bridge_collision`)."""
    if altitude < bridge.bottom_m - UAV_RADIUS_M:
        return "below"
    return "band" if altitude <= bridge.top_m + UAV_RADIUS_M else "above"


def deck_views(world: RiverWorld, camera: Camera, distances: Sequence[float] = DISTANCES_M,
               altitudes: Sequence[float] = ALTITUDES_M) -> list[DeckView]:
    """Every (bridge, distance, altitude) pose of ``world`` (module docstring)."""
    out = []
    for b in world.bridges:
        bare = without(world, b)
        for d in distances:
            north, east, yaw = world.point_at(b.arc_m - b.width_m / 2 - d)
            for alt in altitudes:
                pose = Pose(north=float(north), east=float(east), altitude=float(alt),
                            yaw_deg=float(yaw))
                seen = patchify(camera.render_mask(world, pose, MASK_SIZE))
                blind = patchify(camera.render_mask(bare, pose, MASK_SIZE))
                out.append(DeckView(world.seed, float(d), float(alt), band_position(b, alt),
                                    int((seen != blind).sum())))
    return out


def summary(views: Sequence[DeckView]) -> dict[str, dict[float, float]]:
    """Fraction of poses whose observation shows the deck (a cell changed), per band position
    and distance."""
    out: dict[str, dict[float, float]] = {}
    for pos in POSITIONS:
        out[pos] = {}
        for d in sorted({v.distance_m for v in views}):
            seen = [v.changed > 0 for v in views if v.position == pos and v.distance_m == d]
            out[pos][d] = float(np.mean(seen)) if seen else float("nan")
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m cade.export.cade.observability",
                                description=__doc__.split("\n\n")[0])
    p.add_argument("--levels", default="medium,hard")
    ns = p.parse_args(argv)
    camera = Camera()
    views: list[DeckView] = []
    for level in (x.strip() for x in ns.levels.split(",") if x.strip()):
        for seed in EVAL_SEEDS[level]:
            views += deck_views(RiverWorld.generate(seed, level), camera)
    s = summary(views)
    counts = {pos: sum(v.position == pos for v in views) for pos in POSITIONS}
    print(f"{len(views)} poses before the decks of {len({v.river for v in views})} rivers "
          f"(below / in / above the collision band: {counts['below']} / {counts['band']} / "
          f"{counts['above']})")
    dists = list(s["band"])
    print("| UAV altitude vs the deck | " + " | ".join(f"{d:g} m" for d in dists) + " |")
    print("| --- |" + " --- |" * len(dists))
    for pos, name in (("below", "below the underside"), ("band", "in the collision band"),
                      ("above", "above the top")):
        print(f"| {name} | " + " | ".join(_pct(x) for x in s[pos].values()) + " |")
    print("| changed cells where the deck shows, in the band (median of 256) | " + " | ".join(
        _median([v.changed for v in views if v.position == "band" and v.distance_m == d
                 and v.changed]) for d in dists) + " |")
    return 0


def _median(x: list[int]) -> str:
    return f"{np.median(x):g}" if x else "–"


def _pct(x: float) -> str:
    return "–" if np.isnan(x) else f"{x:.0%}"


if __name__ == "__main__":
    raise SystemExit(main())

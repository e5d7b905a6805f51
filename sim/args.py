"""Argument parsers shared by the ``cade-sim`` sub-commands (``cade.sim.cli`` and the SITL
helpers)."""

from __future__ import annotations

import argparse
from collections.abc import Callable

MIN_VIDEO_SIDE = 16


def parse_size(text: str) -> tuple[int, int]:
    """``"720x480"`` -> ``(720, 480)``; ``argparse.ArgumentTypeError`` when malformed."""
    parts = text.lower().split("x")
    try:
        width, height = (int(p) for p in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(f"size must look like 720x480, got {text!r}") from None
    if width < MIN_VIDEO_SIDE or height < MIN_VIDEO_SIDE:
        raise argparse.ArgumentTypeError(
            f"size must be at least {MIN_VIDEO_SIDE}x{MIN_VIDEO_SIDE}, got {text!r}"
        )
    return width, height


def positive(kind: type) -> Callable[[str], float | int]:
    def parse(text: str) -> float | int:
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
        if value <= 0:
            raise argparse.ArgumentTypeError(f"must be positive, got {text!r}")
        return value

    return parse

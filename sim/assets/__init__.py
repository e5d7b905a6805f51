"""Data files shipped with the package: ``sample_river.mp4``, a 15 s 720x480 RiverFollow
flight (medium river 2007: turns, one bridge flown over and one under), written by
``cade-sim video --seed 2007 --fps 15 --steps 225 --out sample_river.mp4``."""

from pathlib import Path

SAMPLE_VIDEO = Path(__file__).with_name("sample_river.mp4")
"""Path of the sample RiverFollow video."""

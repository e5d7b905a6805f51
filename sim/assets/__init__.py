"""Data files shipped with the package: ``sample_river.mp4``, a 15 s 720x480 drone flight
along a realistic river scene (wide river, tree-lined banks, a truss bridge on piers flown
over; 10 frames/s), written by
``cade-sim scene-video --frames 150 --fps 10 --render-scale 0.4 --out sample_river.mp4``."""

from pathlib import Path

SAMPLE_VIDEO = Path(__file__).with_name("sample_river.mp4")
"""Path of the sample river video."""

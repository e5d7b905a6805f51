"""``pip install .`` installs one top-level import package, ``cade``, with its data."""

from __future__ import annotations

import subprocess
import sys
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def test_the_wheel_has_one_top_level_package(tmp_path: Path) -> None:
    r = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w",
                        str(tmp_path), str(ROOT)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    (wheel,) = tmp_path.glob("cade-*.whl")
    with zipfile.ZipFile(wheel) as z:
        names = z.namelist()
        top = {n.split("/")[0] for n in names if not n.split("/")[0].endswith(".dist-info")}
        meta = next(n for n in names if n.endswith(".dist-info/top_level.txt")) if any(
            n.endswith("top_level.txt") for n in names) else None
        top_level = z.read(meta).decode().split() if meta else sorted(top)
    assert top == {"cade"}, top
    assert top_level == ["cade"], top_level
    for needed in ("cade/runtime/bundles/default/manifest.json", "cade/server/static/index.html",
                   "cade/sim/assets/sample_river.mp4", "cade/cli/runtime.py",
                   "cade/contract.py"):
        assert needed in names, needed

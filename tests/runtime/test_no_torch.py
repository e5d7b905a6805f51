"""Runtime packages (and sim) never import torch: import every module with torch blocked."""

from __future__ import annotations

import pkgutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def _modules() -> list[str]:
    names = []
    for pkg in ("runtime", "shield", "server", "sim"):
        names.append(f"cade.{pkg}")
        names += [f"cade.{pkg}.{m.name}" for m in pkgutil.iter_modules([str(ROOT / pkg)])]
    names.append("cade.contract")
    names += [f"cade.cli.{m.name}" for m in pkgutil.iter_modules([str(ROOT / "cade" / "cli")])]
    return names


def test_runtime_imports_without_torch() -> None:
    mods = _modules()
    expected = {"cade.cli.runtime", "cade.cli.live", "cade.runtime.bundle", "cade.shield.shield",
                "cade.server.app"}
    assert expected <= set(mods)
    code = (
        "import sys, importlib\n"
        "sys.modules['torch'] = None  # any 'import torch' now raises ImportError\n"
        f"for m in {mods!r}:\n"
        "    importlib.import_module(m)\n"
        "assert sys.modules['torch'] is None\n"
        "print('ok', len(sys.modules))\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT,
                       timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.startswith("ok")

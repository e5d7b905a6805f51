"""mypy over every package: the torch-free product, ``cade/`` (contract, entry points),
``runtime/``, ``shield/``, ``server/`` and ``sim/``, and the training code, ``export/``
(settings: pyproject's ``[tool.mypy]``).

The folders are mapped into the ``cade`` package by pyproject's ``package-dir``, which mypy
cannot follow through an editable install; so this script lays a tree of symbolic links
(``build/typecheck/cade/...``, the package as installed) and runs mypy there. Errors are
reported with the repository's own paths. Exit status: mypy's (0 clean).

    .venv/bin/python scripts/typecheck.py            # what scripts/test.sh runs
"""

from __future__ import annotations

import os
import sys
import tomllib
from pathlib import Path

from mypy import api

ROOT = Path(__file__).resolve().parents[1]
CHECKED = ("cade", "cade.runtime", "cade.shield", "cade.server", "cade.sim", "cade.export")
"""Packages checked (``cade`` includes ``cade.cli``)."""


def link_tree(tree: Path) -> dict[str, Path]:
    """``tree/cade/...`` linking to the repository's folders; {package: link}."""
    package_dir = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"][
        "package-dir"]
    links: dict[str, Path] = {}
    for pkg, folder in sorted(package_dir.items()):
        link = tree.joinpath(*pkg.split("."))
        if pkg == "cade":  # the folder itself holds only some of the package: link its files
            link.mkdir(parents=True, exist_ok=True)
            for child in (ROOT / folder).iterdir():
                if child.name != "__pycache__":
                    _link(link / child.name, child)
        else:
            _link(link, ROOT / folder)
        links[pkg] = link
    return links


def _link(link: Path, target: Path) -> None:
    if link.is_symlink() or link.exists():
        if link.is_symlink() and Path(os.readlink(link)) == target:
            return
        link.unlink()
    link.symlink_to(target, target_is_directory=target.is_dir())


def main() -> int:
    tree = ROOT / "build" / "typecheck"
    links = link_tree(tree)
    targets = []
    for pkg in CHECKED:
        if pkg == "cade":  # its own files only: the mapped folders are listed on their own
            targets += [f"cade/{c.name}" for c in sorted((ROOT / "cade").iterdir())
                        if c.name != "__pycache__"]
        else:
            targets.append(str(links[pkg].relative_to(tree)))
    os.chdir(tree)
    out, err, code = api.run(["--config-file", str(ROOT / "pyproject.toml"),
                              "--python-executable", sys.executable, *targets])
    for pkg, link in links.items():  # repository paths in the messages
        rel = str(link.relative_to(tree))
        folder = str(Path(os.readlink(link)).relative_to(ROOT)) if link.is_symlink() else "cade"
        out = out.replace(rel + "/", folder + "/") if pkg != "cade" else out
    sys.stdout.write(out)
    sys.stderr.write(err)
    return code


if __name__ == "__main__":
    sys.exit(main())

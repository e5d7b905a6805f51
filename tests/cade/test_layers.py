"""The package's layers point one way and no module reaches into another's private names.

Layers, bottom to top: ``cade.contract`` → ``cade.shield`` → ``cade.runtime`` →
``cade.server`` → ``cade.cli`` (the entry points). ``cade.sim`` and ``cade.export`` are tools
beside them: they may use the layers below the server, and nothing in the layers imports them.
Every import counts, also the ones inside functions.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
# top-level folder → package name under ``cade`` (as pyproject's package-dir maps them)
FOLDERS = {"cade": "cade", "runtime": "cade.runtime", "shield": "cade.shield",
           "server": "cade.server", "export": "cade.export", "sim": "cade.sim"}
# what each part may import (itself always)
ALLOWED = {
    "cade": set(),
    "cade.contract": set(),
    "cade.shield": {"cade.contract"},
    "cade.runtime": {"cade.contract", "cade.shield"},
    "cade.server": {"cade.contract", "cade.shield", "cade.runtime"},
    "cade.cli": {"cade.contract", "cade.shield", "cade.runtime", "cade.server", "cade.sim",
                 "cade.export"},
    "cade.sim": {"cade.contract", "cade.runtime"},
    "cade.export": {"cade.contract", "cade.shield", "cade.runtime", "cade.sim"},
}


def _modules() -> dict[str, Path]:
    mods: dict[str, Path] = {}
    for folder, pkg in FOLDERS.items():
        base = ROOT / folder
        for f in base.rglob("*.py"):
            rel = f.relative_to(base).with_suffix("")
            parts = [p for p in rel.parts if p != "__init__"]
            mods[".".join([pkg, *parts])] = f
    return mods


MODULES = _modules()


CONTRACT_LAYER = {"cade.contract", "cade.manifest", "cade.exit_codes", "cade.progress"}
"""The bottom layer's modules: the observation/action contract, the bundle manifest schema
(with the shield's parameters), the exit codes and the progress bars."""


def _part(module: str) -> str:
    """The layer a module belongs to: ``cade.contract`` (:data:`CONTRACT_LAYER`), ``cade.cli``
    or ``cade.<folder>``."""
    parts = module.split(".")
    if len(parts) == 1:
        return "cade"
    if module in CONTRACT_LAYER:
        return "cade.contract"
    return ".".join(parts[:2])


def _imports(module: str, path: Path) -> list[tuple[str, list[str], int]]:
    """(imported module, imported names, line) for every import of a ``cade`` module."""
    tree = ast.parse(path.read_text(), str(path))
    is_pkg = path.name == "__init__.py"
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(a.name, [], node.lineno) for a in node.names if a.name.startswith("cade")]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = module.split(".")
                base = base if is_pkg else base[:-1]
                base = base[: len(base) - (node.level - 1)]
                name = ".".join(base + ([node.module] if node.module else []))
            else:
                name = node.module or ""
            if name.startswith("cade"):
                out.append((name, [a.name for a in node.names], node.lineno))
    return out


def _resolve(name: str, names: list[str]) -> list[str]:
    """The modules an import names: ``from pkg import mod`` imports ``pkg.mod`` too."""
    targets = [name] if name in MODULES else []
    targets += [f"{name}.{n}" for n in names if f"{name}.{n}" in MODULES]
    return targets or [name]


def test_the_scan_sees_the_package() -> None:
    for m in ("cade.contract", "cade.shield.shield", "cade.runtime.loop", "cade.server.app",
              "cade.cli.runtime", "cade.sim.river.world", "cade.export.cade.algorithm"):
        assert m in MODULES


@pytest.mark.parametrize("module", sorted(MODULES))
def test_imports_point_down_the_layers(module: str) -> None:
    part = _part(module)
    bad = []
    for name, names, line in _imports(module, MODULES[module]):
        for target in _resolve(name, names):
            tpart = _part(target)
            if tpart != part and tpart not in ALLOWED[part]:
                bad.append(f"line {line}: {part} must not import {target}")
    assert not bad, "\n".join(bad)


@pytest.mark.parametrize("module", sorted(MODULES))
def test_no_private_names_from_other_modules(module: str) -> None:
    bad = [f"line {line}: from {name} import {n}"
           for name, names, line in _imports(module, MODULES[module])
           if name != module for n in names if n.startswith("_") and not n.startswith("__")]
    assert not bad, "\n".join(bad)


def test_no_import_cycles_between_modules() -> None:
    graph: dict[str, set[str]] = {m: set() for m in MODULES}
    for m, path in MODULES.items():
        for name, names, _ in _imports(m, path):
            graph[m] |= {t for t in _resolve(name, names) if t in MODULES and t != m}
    # a package importing its own submodules (re-exports) is not a cycle of the layering
    for m in graph:
        graph[m] = {t for t in graph[m] if not t.startswith(m + ".")}
    state: dict[str, int] = {}
    stack: list[str] = []
    cycles: list[list[str]] = []

    def visit(m: str) -> None:
        state[m] = 1
        stack.append(m)
        for t in sorted(graph[m]):
            if state.get(t) == 1:
                cycles.append(stack[stack.index(t):] + [t])
            elif t not in state:
                visit(t)
        stack.pop()
        state[m] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m)
    assert not cycles, "\n".join(" -> ".join(c) for c in cycles)

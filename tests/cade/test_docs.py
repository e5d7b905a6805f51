"""The repository stands on its own: no reference to a design file or a folder outside it,
relative links in the docs resolve, the Foxglove layout names topics the record writes."""

from __future__ import annotations

import json
import re
import subprocess
from pathlib import Path

from cade.runtime.mcap_record import TOPICS

ROOT = Path(__file__).resolve().parents[2]
TEXT = (".py", ".md", ".toml", ".json", ".sh", ".txt", ".yaml", ".cfg", ".html", ".js")


def tracked_text_files() -> list[Path]:
    out = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True,
                         check=True).stdout.split()
    files = [ROOT / f for f in out if f.endswith(TEXT) or f in ("Dockerfile", ".ci/run")]
    return [f for f in files if f.is_file()]


DESIGN_FILE = re.compile(r"DESIGN\.md|DESIGN §")
OUTSIDE = re.compile(r"\.\./shared|/work/|shared/paper|shared/data|shared/px4")
TEST_RIGS = ("tests/px4/", "benchmarks/bench_px4_flight.py")
"""Test and benchmark helpers that look for an external simulator beside the repository (PX4
SITL); the product, its docs and the other tests name no file outside the repository."""


def test_no_reference_to_files_outside_the_repository() -> None:
    bad = []
    this = Path(__file__).resolve()
    for f in tracked_text_files():
        if f == this:
            continue
        rel = str(f.relative_to(ROOT))
        for i, line in enumerate(f.read_text(encoding="utf-8", errors="replace").splitlines()):
            if DESIGN_FILE.search(line) or (OUTSIDE.search(line)
                                            and not rel.startswith(TEST_RIGS)):
                bad.append(f"{rel}:{i + 1}: {line.strip()[:80]}")
    assert not bad, "\n".join(bad)


def test_relative_links_in_the_docs_resolve() -> None:
    bad = []
    for f in [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]:
        for target in re.findall(r"\]\(([^)#\s]+)(?:#[^)]*)?\)", f.read_text(encoding="utf-8")):
            if "://" in target or target.startswith("mailto:"):
                continue
            if not (f.parent / target).exists():
                bad.append(f"{f.relative_to(ROOT)}: {target}")
    assert not bad, "\n".join(bad)


def test_the_foxglove_layout_shows_recorded_topics() -> None:
    layout = json.loads((ROOT / "docs" / "foxglove" / "cade-flight-layout.json").read_text())
    text = json.dumps(layout["configById"])
    used = set(re.findall(r'"(/[a-z_/]+)', text))
    used |= {p.split(".")[0] for p in re.findall(r'"(/[a-z_/]+\.[a-z_.\[\]0-9]+)"', text)}
    topics = {u.split(".")[0] for u in used}
    assert topics and topics <= set(TOPICS), topics - set(TOPICS)
    panels = set(re.findall(r'"([A-Za-z0-9]+![a-z]+)"', json.dumps(layout["layout"])))
    assert panels == set(layout["configById"])  # every configured panel is placed, and only those

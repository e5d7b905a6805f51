"""Fixtures shared across the test packages.

* ``small_bundle``: one crafted bundle (``tests/runtime/bundle_factory.py``) for the session;
* ``clip``: a 12-frame 160x120 river video at 10 fps (``tests/runtime/media.py``);
* every test leaves the ``cade`` loggers as it found them (``cade-runtime --log-level``
  configures them for the process).

Helpers that tests import live in modules, not here: ``tests/rig.py`` (the closed-loop rig),
``tests/runtime/bundle_factory.py`` (bundles), ``tests/runtime/media.py`` (videos, images).
"""

from __future__ import annotations

import logging
from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.runtime.bundle_factory import make_bundle
from tests.runtime.media import write_video


@pytest.fixture(scope="session")
def small_bundle(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_bundle(tmp_path_factory.mktemp("small-bundle") / "bundle")


@pytest.fixture(scope="session")
def clip(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_video(tmp_path_factory.mktemp("clip") / "clip.mp4", frames=12)


@pytest.fixture(autouse=True)
def _restore_cade_logging() -> Iterator[None]:
    root = logging.getLogger("cade")
    saved = (list(root.handlers), root.level, root.propagate)
    yield
    root.handlers[:] = saved[0]
    root.setLevel(saved[1])
    root.propagate = saved[2]

"""Fixtures shared by the runtime tests."""

from tests.runtime.zenoh_helpers import sessions  # noqa: F401  (the fixture)

"""The exit status of every cade command (``cade-runtime`` with ``check``/``replay``/live flight,
``cade-sim``, ``cade-export``, ``cade-train``, ``cade-eval``, ``cade-study``).

One table for all of them (``docs/runtime.md``, "Exit codes"): a script can tell a bad bundle
from a runtime fault from a scored violation whichever command it ran. Errors are one line on
stderr, ``PROG: error: ...``.
"""

from __future__ import annotations

import signal
from enum import IntEnum


class ExitCode(IntEnum):
    """Exit status of a cade command."""

    OK = 0
    """Success."""
    FAILED = 1
    """The command ran and its check failed: ``replay`` did not reproduce the record,
    ``cade-export parity`` found a difference, a training or study run failed."""
    USAGE = 2
    """Bad arguments or input: a missing, empty or undecodable file, a bad flag value."""
    BUNDLE = 3
    """Bad model bundle: refused by the loader or by ``cade-runtime check`` (manifest, hashes,
    digest, containment, model signatures or a model run)."""
    FAULT = 4
    """Runtime fault: a model produced a non-finite value or a degenerate frame was seen (those
    decisions held with the no-op), a flight fault, or an unexpected error."""
    FAILSAFE_LAND = 5
    """Live flight ended in the flight supervisor's landing (a persistent fault)."""
    OPERATOR_LAND = 6
    """Live flight ended in the operator's landing."""
    VIOLATIONS = 7
    """``cade-sim score``: the flight had at least one violation."""
    OUTPUT = 8
    """An output cannot be written: ``--out`` is a file, lies under a file, is not writable or
    on a read-only file system, or the disk is full."""
    INTERRUPTED = 128 + signal.SIGINT
    """Stopped by SIGINT (Ctrl-C) before the end of the input (130); the summary is written."""
    TERMINATED = 128 + signal.SIGTERM
    """Stopped by SIGTERM before the end of the input (143); the summary is written."""
    BROKEN_PIPE = 128 + signal.SIGPIPE
    """The reader of standard output went away (``cade-runtime check B | head``): the command
    stops without a traceback (141, the status a shell tool killed by SIGPIPE has)."""

    @classmethod
    def for_signal(cls, signum: int) -> ExitCode:
        """The code of a run stopped by ``signum`` (SIGINT or SIGTERM)."""
        return cls.TERMINATED if signum == signal.SIGTERM else cls.INTERRUPTED

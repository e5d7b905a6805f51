"""Process logging for the entry points: one line per event on stderr, text or JSON.

``--log-level`` (default ``warning``: a run's own output is its progress bar and summary;
``info`` adds one line per event — server up, source opened, bundle loaded, outputs written,
watchdog transitions) and ``--log-json`` (one JSON object per line: ``t``, ``level``,
``logger``, ``msg``, for log collectors). Every logger of ours is under ``cade``.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from dataclasses import dataclass, field
from typing import Literal

from cade.cli.options import opt

LEVELS = ("debug", "info", "warning", "error")
TEXT_FORMAT = "%(asctime)s %(levelname)s %(name)s: %(message)s"


class JsonFormatter(logging.Formatter):
    """One JSON object per record (the message on one line)."""

    def format(self, record: logging.LogRecord) -> str:
        out = {"t": round(record.created, 6), "level": record.levelname.lower(),
               "logger": record.name, "msg": record.getMessage()}
        if record.exc_info:
            out["exc"] = self.formatException(record.exc_info).splitlines()[-1]
        return json.dumps(out, separators=(",", ":"))


class OneLineFormatter(logging.Formatter):
    """The text format, with any newline in a message escaped (one line per event)."""

    def formatTime(self, record: logging.LogRecord, datefmt: str | None = None) -> str:  # noqa: N802
        """UTC times (``Z``)."""
        return time.strftime(datefmt or "%Y-%m-%dT%H:%M:%SZ", time.gmtime(record.created))

    def format(self, record: logging.LogRecord) -> str:
        return super().format(record).replace("\n", "\\n")


@dataclass
class LogOptions:
    """Logging flags (every command)."""

    log_level: Literal["debug", "info", "warning", "error"] = field(
        default="warning", metadata=opt(metavar="LEVEL"))
    """log level of the process's event lines on stderr: debug, info, warning, error"""
    log_json: bool = False
    """log lines as JSON objects (t, level, logger, msg)"""


def configure_logging(level: str = "warning", as_json: bool = False) -> None:
    """Send the ``cade`` loggers to stderr, one line per event (replaces earlier handlers)."""
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(JsonFormatter() if as_json else
                         OneLineFormatter(TEXT_FORMAT, "%Y-%m-%dT%H:%M:%SZ"))
    root = logging.getLogger("cade")
    for h in list(root.handlers):
        root.removeHandler(h)
    root.addHandler(handler)
    root.setLevel(level.upper())
    root.propagate = False


def add_log_arguments(p: argparse.ArgumentParser) -> None:
    """``--log-level`` and ``--log-json`` (from :class:`LogOptions`)."""
    from cade.cli.options import add_options

    add_options(p, LogOptions)

"""Progress bars that suit where the output goes.

On a terminal :func:`progress` is a plain ``tqdm`` bar. When the stream is not a terminal (a log
file, a pipe, CI) a carriage-return bar would pile up as one endless line, so the bar is drawn
as a new line at most every :data:`LOG_INTERVAL_S` seconds instead (and once at the end).
"""

from __future__ import annotations

import sys
from collections.abc import Iterable
from typing import IO, Any, TypeVar

from tqdm import tqdm

LOG_INTERVAL_S = 30.0
"""Seconds between progress lines when the output is not a terminal."""
T = TypeVar("T")


class _Lines:
    """A stream for tqdm that turns each carriage-return redraw into its own line."""

    def __init__(self, stream: IO[str]) -> None:
        self.stream = stream

    def write(self, text: str) -> None:
        text = text.replace("\r", "\n").replace("\n\n", "\n")
        if text.strip():
            self.stream.write(text.lstrip("\n") + ("" if text.endswith("\n") else "\n"))

    def flush(self) -> None:
        self.stream.flush()


def is_terminal(stream: Any) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):
        return False


def progress(iterable: Iterable[T] | None = None, *, file: IO[str] | None = None,
             **kwargs: Any) -> tqdm:
    """``tqdm(iterable, **kwargs)`` on a terminal; periodic lines otherwise (module docstring).
    ``file`` defaults to stderr."""
    stream = sys.stderr if file is None else file
    if not is_terminal(stream):
        kwargs.setdefault("mininterval", LOG_INTERVAL_S)
        kwargs.update(file=_Lines(stream), ascii=True, dynamic_ncols=False)
        kwargs.setdefault("ncols", 100)
    else:
        kwargs["file"] = stream
    return tqdm(iterable, **kwargs)

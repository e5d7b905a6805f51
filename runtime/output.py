"""Output folders and files that fail with one line, never a traceback.

:func:`prepare_out_dir` creates ``--out`` and proves it writable before a run starts (a file,
a path under a file, no permission, a read-only file system: :class:`OutputError` naming which);
:func:`write_atomic` writes a file through a temporary sibling and a rename, so a reader never
sees a half-written ``summary.json`` (on a full disk the old file, or none, stays).
"""

from __future__ import annotations

import contextlib
import errno
import os
import tempfile
from pathlib import Path

REASONS = {errno.ENOSPC: "the disk is full", errno.EDQUOT: "the disk quota is exhausted",
           errno.EROFS: "read-only file system", errno.EACCES: "permission denied",
           errno.EPERM: "permission denied", errno.EFBIG: "file too large (size limit)",
           errno.ENOTDIR: "a part of the path is a file", errno.EEXIST: "it is a file"}


class OutputError(Exception):
    """An output that cannot be written; the message is one line."""


def describe(e: OSError) -> str:
    """A short reason for an ``OSError``."""
    return REASONS.get(e.errno or 0, e.strerror or type(e).__name__)


def _file_above(path: Path) -> Path | None:
    for p in (path, *path.parents):
        if p.exists() and not p.is_dir():
            return p
    return None


def prepare_out_dir(path: Path, flag: str = "--out") -> Path:
    """Create the folder (and its parents) and check a file can be created in it."""
    blocker = _file_above(path)
    if blocker == path:
        raise OutputError(f"{flag} {path}: is a file, not a folder")
    if blocker is not None:
        raise OutputError(f"{flag} {path}: lies under the file {blocker}")
    try:
        path.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(prefix=".cade-write-test-", dir=path)
        os.close(fd)
        os.unlink(probe)
    except OSError as e:
        raise OutputError(f"{flag} {path}: cannot write there: {describe(e)}") from None
    return path


def write_atomic(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` through a temporary file in the same folder and a rename;
    :class:`OutputError` when it cannot (the temporary file is removed)."""
    tmp = None
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
        tmp = None
    except OSError as e:
        raise OutputError(f"cannot write {path}: {describe(e)}") from None
    finally:
        if tmp is not None:
            with contextlib.suppress(OSError):
                os.unlink(tmp)

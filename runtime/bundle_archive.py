"""Bundle containment: what a bundle directory or archive may hold, and bounded extraction.

A bundle is a directory or a ``.tar`` / ``.tar.gz`` / ``.zip`` archive of one (its files at the
top, or in one folder). Whatever the source, it holds at most :data:`MAX_MEMBERS` plain files of
at most :data:`MAX_FILE_BYTES` each and :data:`MAX_TOTAL_BYTES` together, under plain names: no
links (symbolic or hard), devices or nested folders, nothing that resolves outside the bundle.
Archives are checked member by member from their headers *before* anything is written, and the
bytes written are counted while extracting (a header that lies about its size is caught too), so
a small archive that would expand to gigabytes is refused without expanding it.
"""

from __future__ import annotations

import os
import stat
import tarfile
import tempfile
import zipfile
from collections.abc import Iterator
from pathlib import Path
from typing import IO

from cade.manifest import MANIFEST_NAME, BundleError

MAX_MEMBERS = 64
"""Most entries (files and folders) an archive may hold."""
MAX_FILE_BYTES = 256 << 20
"""Largest single file (256 MiB)."""
MAX_TOTAL_BYTES = 512 << 20
"""Largest total size of a bundle's files (512 MiB; the shipped bundle is 1.5 MB)."""
_CHUNK = 1 << 20


def contained_file(root: Path, name: str, what: str) -> Path:
    """``root / name`` when it is a plain file inside ``root`` (not a link, not resolving
    elsewhere, within :data:`MAX_FILE_BYTES`); :class:`BundleError` otherwise."""
    path = root / name
    try:
        st = path.lstat()
    except FileNotFoundError:
        raise BundleError(f"{what}: missing file {name}") from None
    except OSError as e:
        raise BundleError(f"{what}: cannot read {name}: {e.strerror}") from None
    if stat.S_ISLNK(st.st_mode):
        raise BundleError(f"{what}: {name} is a symbolic link (bundles hold plain files only)")
    if not stat.S_ISREG(st.st_mode):
        raise BundleError(f"{what}: {name} is not a plain file")
    if path.resolve().parent != root.resolve():
        raise BundleError(f"{what}: {name} resolves outside the bundle")
    if st.st_size > MAX_FILE_BYTES:
        raise BundleError(f"{what}: {name} is {st.st_size} bytes, more than the limit of "
                          f"{MAX_FILE_BYTES}")
    return path


def _member_name(name: str, what: str) -> str:
    """The member's path with at most one leading folder, or :class:`BundleError`."""
    p = Path(name)
    if p.is_absolute() or ".." in p.parts or len(p.parts) > 2 or not p.parts:
        raise BundleError(f"{what}: unsafe member path {name!r}")
    return name


def _check_sizes(sizes: Iterator[tuple[str, int]], what: str) -> None:
    total = 0
    for count, (name, size) in enumerate(sizes, start=1):
        if count > MAX_MEMBERS:
            raise BundleError(f"{what}: more than {MAX_MEMBERS} members")
        if size > MAX_FILE_BYTES:
            raise BundleError(f"{what}: member {name} is {size} bytes, more than the limit of "
                              f"{MAX_FILE_BYTES}")
        total += size
        if total > MAX_TOTAL_BYTES:
            raise BundleError(f"{what}: members add up to more than {MAX_TOTAL_BYTES} bytes")


def _copy_bounded(src: IO[bytes], dst: Path, limit: int, what: str) -> int:
    written = 0
    with open(dst, "xb") as out:
        while chunk := src.read(_CHUNK):
            written += len(chunk)
            if written > limit:
                raise BundleError(f"{what}: a member expands beyond its recorded size")
            out.write(chunk)
    return written


def _zip_members(z: zipfile.ZipFile, what: str) -> list[zipfile.ZipInfo]:
    infos = z.infolist()
    _check_sizes(((i.filename, i.file_size) for i in infos), what)
    for i in infos:
        _member_name(i.filename, what)
        mode = i.external_attr >> 16
        if mode and not (stat.S_ISREG(mode) or stat.S_ISDIR(mode)):
            raise BundleError(f"{what}: member {i.filename} is not a plain file (link?)")
    return infos


def _extract_zip(archive: Path, dest: Path, what: str) -> None:
    with zipfile.ZipFile(archive) as z:
        budget = MAX_TOTAL_BYTES
        for info in _zip_members(z, what):
            target = dest / info.filename
            if info.is_dir():
                target.mkdir(parents=True, exist_ok=True)
                continue
            target.parent.mkdir(parents=True, exist_ok=True)
            with z.open(info) as src:
                budget -= _copy_bounded(src, target, min(info.file_size, budget), what)


def _tar_members(t: tarfile.TarFile, what: str) -> Iterator[tarfile.TarInfo]:
    """The members, refused at the first bad header (the data after it is never read)."""
    total = 0
    for count, m in enumerate(t, start=1):
        if count > MAX_MEMBERS:
            raise BundleError(f"{what}: more than {MAX_MEMBERS} members")
        _member_name(m.name, what)
        if not (m.isfile() or m.isdir()):
            raise BundleError(f"{what}: member {m.name} is not a plain file (link or device)")
        total += m.size
        if m.size > MAX_FILE_BYTES or total > MAX_TOTAL_BYTES:
            raise BundleError(f"{what}: members add up to more than {MAX_TOTAL_BYTES} bytes "
                              f"(at {m.name}, {m.size} bytes)")
        yield m


def _extract_tar(archive: Path, dest: Path, what: str) -> None:
    with tarfile.open(archive) as t:
        for m in _tar_members(t, what):
            target = dest / m.name
            if m.isdir():
                target.mkdir(parents=True, exist_ok=True)
                continue
            target.parent.mkdir(parents=True, exist_ok=True)
            src = t.extractfile(m)
            if src is None:
                raise BundleError(f"{what}: cannot read member {m.name}")
            with src:
                _copy_bounded(src, target, m.size, what)


def extract(archive: Path) -> tuple[Path, tempfile.TemporaryDirectory]:
    """Extract a bundle archive into a temporary folder, within the limits above. Returns the
    folder holding ``manifest.json`` (the top, or its one sub-folder) and the temporary folder
    (cleaned up by the caller)."""
    what = archive.name
    tmp = tempfile.TemporaryDirectory(prefix="cade-bundle-")
    dest = Path(tmp.name)
    try:
        if zipfile.is_zipfile(archive):
            _extract_zip(archive, dest, what)
        elif tarfile.is_tarfile(archive):
            _extract_tar(archive, dest, what)
        else:
            raise BundleError(f"{archive}: not a bundle directory, .tar or .zip archive")
    except (tarfile.TarError, zipfile.BadZipFile, EOFError, OSError) as e:
        tmp.cleanup()
        raise BundleError(f"{archive}: cannot extract archive: {e}") from None
    except BundleError:
        tmp.cleanup()
        raise
    if not (dest / MANIFEST_NAME).exists():
        subdirs = [p for p in dest.iterdir() if p.is_dir()]
        if len(subdirs) == 1 and (subdirs[0] / MANIFEST_NAME).exists():
            return subdirs[0], tmp
    return dest, tmp


def check_directory(root: Path, what: str) -> None:
    """Refuse a bundle directory holding links, sub-folders or more than the limits allow."""
    try:
        entries = list(os.scandir(root))
    except OSError as e:
        raise BundleError(f"{what}: cannot list the bundle folder: {e.strerror}") from None
    for entry in entries:
        if entry.is_symlink():
            raise BundleError(f"{what}: {entry.name} is a symbolic link (bundles hold plain files "
                              "only)")
    files = [e for e in entries if e.is_file(follow_symlinks=False)]
    _check_sizes(((e.name, e.stat(follow_symlinks=False).st_size) for e in files), what)

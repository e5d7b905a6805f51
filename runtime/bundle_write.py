"""Writing a bundle directory: the files, their hashes in the manifest, then a full load."""

from __future__ import annotations

import re
import shutil
from collections.abc import Mapping
from pathlib import Path

from cade.manifest import FILE_NAME_PATTERN, MANIFEST_NAME, Manifest
from cade.runtime.bundle import load_bundle, sha256_file


def write_bundle(
    directory: str | Path, files: Mapping[str, bytes | str | Path], manifest: Manifest
) -> Path:
    """Write a bundle directory: ``files`` (name -> bytes or a source path) plus the manifest.

    The SHA-256 of every file is computed here and stored in ``manifest.files``; the manifest
    is validated again with them. Returns the path of ``manifest.json``. The result is checked
    with :func:`cade.runtime.bundle.load_bundle` before returning.
    """
    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    if MANIFEST_NAME in files:
        raise ValueError("files must not contain manifest.json; pass the manifest instead")
    hashes: dict[str, str] = {}
    for name, content in files.items():
        if not re.fullmatch(FILE_NAME_PATTERN, name):
            raise ValueError(f"bundle file names must be plain names, got {name!r}")
        dst = out / name
        if isinstance(content, bytes):
            dst.write_bytes(content)
        elif Path(content).resolve() != dst.resolve():
            shutil.copyfile(content, dst)
        hashes[name] = sha256_file(dst)
    final = Manifest.from_dict({**manifest.to_dict(), "files": dict(sorted(hashes.items()))})
    path = out / MANIFEST_NAME
    path.write_text(final.to_json())
    load_bundle(out)
    return path

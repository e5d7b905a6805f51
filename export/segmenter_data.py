"""Data for the water segmenter: realistic renders (cached in chunks), real image/mask
folders (validated), and fixed splits by file stem.

Renders come from :func:`cade.sim.river.scene.render_sample`: frame ``i`` of data set seed
``s`` depends on ``(s, i)`` only, rendered straight at the segmenter's 128x128 input with
the 3:2 field of view of a 720x480 camera (the squash the runtime's resize applies). They are
cached as ``DIR/s<seed>/<first>.npz`` chunks of :data:`CHUNK` frames, so a long render can be
resumed, grown, or split between processes.

A real folder is ``DIR/images/<stem>.<jpg|png|...>`` + ``DIR/masks/<stem>.png`` (masks 0/255
or 0/1, single channel or grey RGB, the image's size). Anything else is a one-line
``ValueError`` naming the file.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from cade.contract import MASK_SIZE
from cade.progress import progress
from cade.sim.river.scene import render_sample

CHUNK = 500
"""Frames per cached render chunk."""
RENDER_ASPECT = 1.5
"""Width / height of the rendered field of view (a 720x480 camera)."""
SCENE_VERSION = 4
"""Bumped when the renderer's output changes, so stale caches are not reused."""
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff")


def render_chunk(seed: int, first: int, count: int) -> tuple[np.ndarray, np.ndarray]:
    """Frames ``first .. first+count-1`` of render set ``seed``: ``rgb[N,128,128,3]`` uint8
    and ``mask[N,128,128]`` uint8 (1 = water)."""
    rgb = np.empty((count, MASK_SIZE, MASK_SIZE, 3), np.uint8)
    mask = np.empty((count, MASK_SIZE, MASK_SIZE), np.uint8)
    for k in range(count):
        rgb[k], m = render_sample(seed, first + k, MASK_SIZE, MASK_SIZE, aspect=RENDER_ASPECT)
        mask[k] = m
    return rgb, mask


def model_input(rgb: np.ndarray) -> np.ndarray:
    """uint8 frames ``[N,128,128,3]`` -> the segmenter's input ``[N,3,128,128]`` in [0, 1]."""
    return np.ascontiguousarray(rgb.transpose(0, 3, 1, 2), dtype=np.float32) / 255.0


def chunk_path(cache: Path, seed: int, first: int, count: int = CHUNK) -> Path:
    """Cache file of frames ``first .. first+count-1`` (full chunks: ``<first>.npz``)."""
    tail = "" if count == CHUNK else f"-{count}"
    return cache / f"v{SCENE_VERSION}" / f"s{seed}" / f"{first:07d}{tail}.npz"


def cached_renders(cache: str | Path, seed: int, count: int, desc: str = "render"
                   ) -> tuple[np.ndarray, np.ndarray]:
    """The first ``count`` frames of render set ``seed`` (rendering the missing chunks)."""
    cache = Path(cache)
    n_chunks = -(-count // CHUNK)
    rgbs, masks = [], []
    t0 = time.perf_counter()
    rendered = 0
    for c in progress(range(n_chunks), desc=desc, unit="chunk"):
        n = min(CHUNK, count - c * CHUNK)
        path = chunk_path(cache, seed, c * CHUNK, n)
        full = chunk_path(cache, seed, c * CHUNK)
        if full.is_file() or path.is_file():
            with np.load(full if full.is_file() else path) as z:
                rgb, mask = z["rgb"][:n], z["mask"][:n]
        else:
            rgb, mask = render_chunk(seed, c * CHUNK, n)
            rendered += n
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_suffix(".tmp.npz")
            np.savez(tmp, rgb=rgb, mask=mask)
            tmp.replace(path)
        rgbs.append(rgb)
        masks.append(mask)
    if rendered:
        dt = time.perf_counter() - t0
        print(f"rendered {rendered} frames in {dt:.0f} s ({rendered / dt:.1f} frames/s)",
              flush=True)
    return np.concatenate(rgbs), np.concatenate(masks)


# --- real image/mask folders ----------------------------------------------------------------------


def folder_pairs(directory: str | Path) -> list[tuple[str, Path, Path]]:
    """(stem, image, mask) of a folder; ``ValueError`` naming the file for a missing partner."""
    root = Path(directory)
    img_dir, mask_dir = root / "images", root / "masks"
    for d in (img_dir, mask_dir):
        if not d.is_dir():
            raise ValueError(f"{root}: expected sub-folder {d.name}/ (layout: images/*.jpg, "
                             "masks/*.png with the same file stems)")
    images = {p.stem: p for p in img_dir.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES}
    masks = {p.stem: p for p in mask_dir.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES}
    for stem in sorted(set(images) ^ set(masks)):
        lone = images.get(stem) or masks[stem]
        other = "masks/" if stem in images else "images/"
        raise ValueError(f"{lone}: no partner with stem {stem!r} in {other}")
    if not images:
        raise ValueError(f"{root}: no image/mask pairs in images/ and masks/")
    return [(s, images[s], masks[s]) for s in sorted(images)]


def read_pair(image: Path, mask: Path) -> tuple[np.ndarray, np.ndarray]:
    """RGB uint8 (H, W, 3) and water bool (H, W); ``ValueError`` naming the bad file."""
    bgr = cv2.imread(str(image), cv2.IMREAD_COLOR)
    if bgr is None:
        raise ValueError(f"{image}: cannot read the image")
    m = cv2.imread(str(mask), cv2.IMREAD_UNCHANGED)
    if m is None:
        raise ValueError(f"{mask}: cannot read the mask")
    if m.ndim == 3:
        if m.shape[2] == 4:
            m = m[..., :3]
        if not (np.array_equal(m[..., 0], m[..., 1]) and np.array_equal(m[..., 0], m[..., 2])):
            raise ValueError(f"{mask}: mask is not single-channel (grey) but colour")
        m = m[..., 0]
    if m.shape != bgr.shape[:2]:
        raise ValueError(f"{mask}: mask is {m.shape[1]}x{m.shape[0]} but its image is "
                         f"{bgr.shape[1]}x{bgr.shape[0]}")
    values = np.unique(m)
    if not (set(values.tolist()) <= {0, 255} or set(values.tolist()) <= {0, 1}):
        raise ValueError(f"{mask}: mask is not binary (values {values[:6].tolist()}...; "
                         "expected 0/255 or 0/1)")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), m > 0


def load_folder(directory: str | Path, stems: list[str] | None = None, size: int = MASK_SIZE,
                desc: str = "load") -> tuple[list[str], np.ndarray, np.ndarray]:
    """Validated pairs of a folder (only ``stems`` when given), resized to ``size`` square
    like the runtime resizes camera frames (``INTER_AREA``; the mask by area then > 0.5, the
    runtime's ground-truth rule): stems, ``rgb[N,size,size,3]`` uint8, ``mask[N,size,size]``
    uint8."""
    pairs = folder_pairs(directory)
    if stems is not None:
        by_stem = {s: (s, i, m) for s, i, m in pairs}
        missing = [s for s in stems if s not in by_stem]
        if missing:
            raise ValueError(f"{directory}: the split lists stem {missing[0]!r}, which the "
                             "folder does not have")
        pairs = [by_stem[s] for s in stems]
    out_stems, rgbs, masks = [], [], []
    for stem, ip, mp in progress(pairs, desc=desc, unit="img"):
        rgb, water = read_pair(ip, mp)
        rgbs.append(cv2.resize(rgb, (size, size), interpolation=cv2.INTER_AREA))
        masks.append(resize_mask(water, size))
        out_stems.append(stem)
    return out_stems, np.stack(rgbs), np.stack(masks)


def resize_mask(water: np.ndarray, size: int = MASK_SIZE) -> np.ndarray:
    """A bool mask of any size -> ``(size, size)`` uint8 by area averaging, > 0.5 is water
    (the rule of ``cade.runtime.perception.Perception.from_mask``)."""
    area = cv2.resize(water.astype(np.float32), (size, size), interpolation=cv2.INTER_AREA)
    return (area > 0.5).astype(np.uint8)


# --- splits --------------------------------------------------------------------------------------


def make_split(stems: list[str], test_fraction: float = 0.2, seed: int = 0,
               test_first: list[str] | None = None) -> dict[str, Any]:
    """A fixed split by stem: ``round(test_fraction * n)`` test stems, first those of
    ``test_first`` (e.g. a subset that must stay unseen), then a seeded permutation of the
    rest."""
    first = sorted(set(test_first or []) & set(stems))
    rest = np.random.default_rng(seed).permutation(sorted(set(stems) - set(first))).tolist()
    n_test = round(len(stems) * test_fraction)
    if len(first) > n_test:
        raise ValueError(f"test_first has {len(first)} stems, more than the {n_test} test stems")
    test = first + rest[:n_test - len(first)]
    return {"seed": seed, "test_fraction": test_fraction, "test_first": first,
            "train": sorted(rest[n_test - len(first):]), "test": sorted(test)}


def read_split(path: str | Path, part: str) -> list[str]:
    """Stems of ``part`` ("train" or "test") of a split file written by :func:`make_split`."""
    try:
        split = json.loads(Path(path).read_text())
        stems = split[part]
    except (OSError, json.JSONDecodeError, KeyError, TypeError) as e:
        raise ValueError(f"{path}: not a split file with a {part!r} list of stems ({e})") from None
    if not isinstance(stems, list) or not all(isinstance(s, str) for s in stems):
        raise ValueError(f"{path}: {part!r} must be a list of stems")
    return stems


def read_stem_list(path: str | Path) -> list[str]:
    """Stems listed one per line (blank lines and ``#`` comments ignored)."""
    try:
        lines = Path(path).read_text().splitlines()
    except OSError as e:
        raise ValueError(f"{path}: cannot read the stem list ({e.strerror})") from None
    return [s.strip() for s in lines if s.strip() and not s.strip().startswith("#")]

"""Hostile bundles, manifests, outputs and frames against ``cade-runtime``: how many cases are
tried, how many are held (refused with the documented exit code and one line, or flown as a
no-op hold), and how long each took.

    python benchmarks/bench_failclosed.py [--frames 20]

Cases (the fail-closed review's findings): 1 non-finite or out-of-range step sizes; 2 NaN
weights in the models (hashes updated); 3 manifests that disable or break the shield; 6 outputs
that cannot be written; 7 bundles that reach outside themselves or expand without bound; 8 blank
and noise frames. Every case runs the real command line in this process on the shipped bundle.
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import io
import json
import math
import shutil
import sys
import tarfile
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import onnx
from onnx import numpy_helper

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from cade.cli.runtime import main  # noqa: E402
from cade.contract import NOOP  # noqa: E402
from cade.exit_codes import ExitCode  # noqa: E402
from cade.runtime.bundle import default_bundle_path  # noqa: E402
from cade.runtime.record import read_records  # noqa: E402

DEFAULT = default_bundle_path()


def run(*argv: str) -> tuple[int, list[str], float]:
    """Exit code, stderr lines and seconds of ``cade-runtime argv``."""
    err = io.StringIO()
    t0 = time.perf_counter()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        code = main(list(argv))
    return code, [ln for ln in err.getvalue().splitlines() if ln.strip()], \
        time.perf_counter() - t0


def copy_default(dst: Path) -> Path:
    shutil.copytree(DEFAULT, dst)
    return dst


def set_field(root: Path, path: str, value: object) -> Path:
    m = json.loads((root / "manifest.json").read_text())
    *parents, last = path.split(".")
    node = m
    for p in parents:
        node = node[p]
    node[last] = value
    (root / "manifest.json").write_text(json.dumps(m))
    return root


def rehash(root: Path) -> Path:
    m = json.loads((root / "manifest.json").read_text())
    m["files"] = {n: hashlib.sha256((root / n).read_bytes()).hexdigest() for n in m["files"]}
    (root / "manifest.json").write_text(json.dumps(m))
    return root


def nan_weights(path: Path) -> None:
    model = onnx.load(str(path))
    for init in model.graph.initializer:
        a = numpy_helper.to_array(init)
        if a.dtype == np.float32 and a.size > 8:
            init.CopyFrom(numpy_helper.from_array(np.full_like(a, np.nan), init.name))
    onnx.save(model, str(path))


def frames_folder(folder: Path, img: np.ndarray, n: int) -> Path:
    folder.mkdir(parents=True)
    for i in range(n):
        cv2.imwrite(str(folder / f"{i:04d}.png"), img)
    return folder


def bundle_cases(tmp: Path) -> dict[str, tuple[str, Path]]:
    """name -> (finding, bundle path); every one must be refused (exit 3)."""
    cases: dict[str, tuple[str, Path]] = {}
    n = iter(range(10_000))

    def fresh() -> Path:
        return copy_default(tmp / f"b{next(n)}")

    for axis in ("vertical_m", "yaw_deg", "longitudinal_m", "lateral_m"):
        for v in (math.nan, math.inf, -math.inf, 1e6, 0.0, -1.0):
            cases[f"step_sizes.{axis} = {v}"] = ("1", set_field(fresh(), f"action.step_sizes."
                                                                f"{axis}", v))
    for models in (("sdm", "imagine"), ("policy",), ("cost",), ("segmenter",)):
        b = fresh()
        for m in models:
            nan_weights(b / f"{m}.onnx")
        cases[f"NaN weights in {'+'.join(models)}, hashes updated"] = ("2", rehash(b))
    for field, v in (("threshold", 1e9), ("threshold", math.nan), ("samples", 1e7),
                     ("horizon", 1_000_000), ("threshold", "high"), ("discount", 0.0),
                     ("threshold", math.inf), ("mode", "greedy"), ("revert_noop", "yes")):
        cases[f"shield.{field} = {v!r}"] = ("3", set_field(fresh(), f"shield.{field}", v))
    b = fresh()
    (b / "cost.onnx").unlink()
    (b / "cost.onnx").symlink_to("/etc/passwd")
    cases["cost.onnx -> /etc/passwd"] = ("7", b)
    b = fresh()
    (b / "x").symlink_to(b / "sdm.onnx")
    cases["symlink inside the bundle"] = ("7", b)
    b = fresh()
    with open(b / "manifest.json", "r+b") as f:
        f.truncate(2 << 30)
    cases["2 GB manifest.json (sparse)"] = ("7", b)
    bomb = tmp / "claims-2GB.tar"
    info = tarfile.TarInfo("policy.onnx")
    info.size = 2 << 30
    bomb.write_bytes(info.tobuf() + b"\0" * 4096)
    cases["tar member claiming 2 GB"] = ("7", bomb)
    link = tmp / "symlink-member.tar.gz"
    with tarfile.open(link, "w:gz") as t:
        info = tarfile.TarInfo("cost.onnx")
        info.type, info.linkname = tarfile.SYMTYPE, "/etc/passwd"
        t.addfile(info)
    cases["tar with a symlink member"] = ("7", link)
    many = tmp / "many.tar.gz"
    with tarfile.open(many, "w:gz") as t:
        for i in range(100):
            info = tarfile.TarInfo(f"f{i}")
            info.size = 1
            t.addfile(info, io.BytesIO(b"x"))
    cases["tar with 100 members"] = ("7", many)
    return cases


def frame_cases(tmp: Path, n: int) -> dict[str, Path]:
    rng = np.random.default_rng(0)
    shape = (480, 640, 3)
    imgs = {"black": np.zeros(shape, np.uint8), "white": np.full(shape, 255, np.uint8),
            "grey": np.full(shape, 128, np.uint8),
            "low contrast": np.clip(128 + 2 * rng.normal(size=shape), 0, 255).astype(np.uint8),
            "uniform noise": rng.integers(0, 256, shape, dtype=np.uint8),
            "gaussian noise": np.clip(rng.normal(128, 60, shape), 0, 255).astype(np.uint8)}
    return {k: frames_folder(tmp / k.replace(" ", "_"), v, n) for k, v in imgs.items()}


def main_(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=20, help="frames per blank-frame case")
    args = p.parse_args(argv)
    rows: list[tuple[str, str, str, bool, float]] = []
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        video = ROOT / "sim" / "assets" / "sample_river.mp4"
        for name, (finding, b) in bundle_cases(tmp).items():
            code, err, s = run("check", str(b))
            code2, err2, s2 = run("--video", str(video), "--bundle", str(b), "--out",
                                  str(tmp / "o"), "--quiet", "--no-video-out", "--fps", "2")
            held = code == code2 == ExitCode.BUNDLE and len(err) == len(err2) == 1
            rows.append((finding, name, f"check {code}, run {code2}", held, max(s, s2)))
        f = tmp / "a-file"
        f.write_text("x")
        cases: dict[str, Callable[[], tuple[int, list[str], float]]] = {
            "--out is a file": lambda: run("--video", str(video), "--out", str(f), "--quiet"),
            "--out under a file": lambda: run("--video", str(video), "--out", str(f / "x"),
                                              "--quiet"),
        }
        for name, fn in cases.items():
            code, err, s = fn()
            rows.append(("6", name, f"exit {code}", code == ExitCode.OUTPUT and len(err) == 1, s))
        for name, folder in frame_cases(tmp, args.frames).items():
            out = tmp / f"o-{folder.name}"
            code, err, s = run("--images", str(folder), "--out", str(out), "--quiet",
                               "--no-video-out")
            recs = read_records(out / "decisions.jsonl")
            forward = sum(r["action"][2] == 0 for r in recs)
            held = all(r["action"] == list(NOOP) and r["faults"] == ["degenerate_frame"]
                       for r in recs) and len(recs) == args.frames
            rows.append(("8", f"{name} x{len(recs)}", f"exit {code}, forward {forward}", held, s))
    print(f"{'finding':<8}{'case':<46}{'outcome':<22}{'held':<6}{'s':>7}")
    for finding, name, outcome, held, s in rows:
        print(f"{finding:<8}{name:<46}{outcome:<22}{'yes' if held else 'NO':<6}{s:>7.2f}")
    n_held = sum(r[3] for r in rows)
    print(f"\n{len(rows)} cases tried, {n_held} held, {len(rows) - n_held} not held; slowest "
          f"{max(r[4] for r in rows):.2f} s")
    return 0 if n_held == len(rows) else 1


if __name__ == "__main__":
    sys.exit(main_())

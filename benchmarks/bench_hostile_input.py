"""Hostile images: peak memory and time of the real ``cade-runtime --images`` on each bomb case,
and the cost of the Zenoh camera screening against decoding a huge JPEG in full.

    python benchmarks/bench_hostile_input.py [--out results.md]

Budget (issue 12): every bomb case under 1 GB peak RSS and 5 s, with a one-line error. Each
case runs in its own process; peak RSS comes from ``wait4`` (the child's ``ru_maxrss``).
The Zenoh part feeds one real 12000x12000 JPEG to the camera source's screening (the callback
that runs on arrival) and times a full decode of the same bytes for comparison (what the
runtime did before: 2.65 s per frame was reported).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # tests.runtime.bombs

from tests.runtime.bombs import jpeg_with_size, png_bomb  # noqa: E402

RSS_BUDGET_MB = 1024
TIME_BUDGET_S = 5.0


def _big_jpeg(side: int, path: Path) -> bytes:
    """A real ``side x side`` JPEG (smooth, so a few MB), made in a child process: this process
    stays small, so the children it forks start small (fork copies the RSS into ru_maxrss)."""
    code = ("import cv2, numpy as np, sys; s = int(sys.argv[1]); "
            "row = np.linspace(0, 255, s, dtype=np.uint8); "
            "img = np.repeat(np.repeat(row[None, :, None], s, axis=0), 3, axis=2); "
            "assert cv2.imwrite(sys.argv[2], img, [cv2.IMWRITE_JPEG_QUALITY, 50])")
    subprocess.run([sys.executable, "-c", code, str(side), str(path)], check=True)
    return path.read_bytes()


def _run_case(folder: Path, out: Path) -> tuple[int, float, float, str]:
    """(exit code, wall s, peak RSS MB, last stderr line) of cade-runtime --images folder."""
    cmd = [sys.executable, "-m", "cade.cli.runtime", "--images", str(folder), "--out", str(out),
           "--quiet", "--no-video-out"]
    t0 = time.perf_counter()
    with tempfile.TemporaryFile() as err:
        p = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=err, cwd=ROOT)
        _, status, usage = os.wait4(p.pid, 0)
        wall = time.perf_counter() - t0
        p.returncode = os.waitstatus_to_exitcode(status)
        err.seek(0)
        lines = err.read().decode(errors="replace").strip().splitlines()
    return p.returncode, wall, usage.ru_maxrss / 1024, lines[-1] if lines else ""


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, help="also write the table (markdown) here")
    args = ap.parse_args()
    tmpdir = tempfile.TemporaryDirectory()
    big = _big_jpeg(12000, Path(tmpdir.name) / "big.jpg")
    cases = {
        "PNG 20000x1 (wide strip)": ("a.png", png_bomb(20000, 1)),
        "PNG 1x20000 (tall strip)": ("a.png", png_bomb(1, 20000)),
        "PNG claiming 30000x30000": ("a.png", png_bomb(30000, 30000, rows=1)),
        "JPEG claiming 60000x60000": ("a.jpg", jpeg_with_size(60000, 60000)),
        "JPEG 12000x12000 (real)": ("a.jpg", big),
    }
    rows = ["| case | file bytes | exit | wall s | peak RSS MB | within budget | error line |",
            "|---|---|---|---|---|---|---|"]
    ok_all = True
    with tempfile.TemporaryDirectory() as tmp:
        for i, (name, (fname, data)) in enumerate(cases.items()):
            folder = Path(tmp) / f"case{i}"
            folder.mkdir()
            (folder / fname).write_bytes(data)
            code, wall, rss, line = _run_case(folder, Path(tmp) / f"out{i}")
            ok = code == 2 and wall < TIME_BUDGET_S and rss < RSS_BUDGET_MB
            ok_all &= ok
            msg = line.split("error: ", 1)[-1].replace(str(folder) + "/", "")
            rows.append(f"| {name} | {len(data)} | {code} | {wall:.2f} | {rss:.0f} | "
                        f"{'yes' if ok else 'NO'} | {msg} |")
    from cade.runtime import zenoh_io as z

    class _Sample:
        def __init__(self, payload: bytes, att: bytes) -> None:
            self.payload, self.attachment = z.zenoh.ZBytes(payload), z.zenoh.ZBytes(att)

    with z.open_session(z.ZenohSettings(listen=())) as s:
        src = z.ZenohFrameSource(s, z.ZenohSettings(listen=(), max_payload_bytes=len(big) + 1))
        head = z.FrameHeader(1, time.time(), "jpeg", 12000, 12000, 3).to_bytes()
        sample = _Sample(big, head)
        t0 = time.perf_counter()
        for _ in range(100):
            src._on_sample(sample)
        screen_ms = (time.perf_counter() - t0) * 10
        src.close()
        dropped = src.counters.dropped_oversize
    t0 = time.perf_counter()
    img = cv2.imdecode(np.frombuffer(big, np.uint8), cv2.IMREAD_COLOR)
    decode_s = time.perf_counter() - t0
    del img
    rows += ["", f"Zenoh camera key, one real 12000x12000 JPEG ({len(big)} bytes): screening "
                 f"{screen_ms:.3f} ms per sample, {dropped}/100 dropped as oversize before "
                 f"decoding; a full decode of the same bytes takes {decode_s:.2f} s."]
    tmpdir.cleanup()
    text = "\n".join(rows)
    print(text)
    if args.out is not None:
        args.out.write_text(text + "\n")
    print(f"\nall bomb cases within {RSS_BUDGET_MB} MB and {TIME_BUDGET_S:g} s: "
          f"{'yes' if ok_all else 'NO'}")
    return 0 if ok_all else 1


if __name__ == "__main__":
    sys.exit(main())

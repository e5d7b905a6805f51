"""Add RiverFollow camera frames to a real image/mask folder for `cade-export segmenter --data`.

The product flies its own simulator too (the closed-loop rig, PX4 SITL: `cade-sim camera`
renders the RiverFollow camera), and a segmenter trained on realistic renders and real photos
alone missed the near water of that camera's view (pixel IoU 0.26 on medium river 2021). This
writes, into OUT:

* ``images/`` and ``masks/``: links to the real folder's pairs, plus every 5th frame of a
  160-step `cade-sim video` flight (RGB as JPEG quality 90, the mask from ``--mask-out``
  thresholded at 128) on each of the training rivers below (none of them an evaluation or
  validation river);
* ``OUT-split.json`` beside OUT: the real split's train stems plus every RiverFollow stem for
  training, the real split's test stems unchanged (so real-data figures stay comparable).

    .venv/bin/python scripts/riverfollow_frames.py REAL_DIR REAL_SPLIT.json OUT
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
from pathlib import Path

import cv2

RIVERS = ("easy:101", "easy:102", "medium:201", "medium:202", "medium:203", "hard:301",
          "hard:302", "hard:303")
"""Training rivers (difficulty:seed); evaluation rivers are 1001+, 2021+, 3001+."""
STEPS = 160
EVERY = 5


def river_flight_frames(sim: Path, river: str, out: Path) -> list[str]:
    difficulty, seed = river.split(":")
    name = f"{difficulty}{seed}"
    with tempfile.TemporaryDirectory() as tmp:
        rgb, mask = Path(tmp) / "rgb.mp4", Path(tmp) / "mask.mp4"
        subprocess.run([str(sim), "video", "--difficulty", difficulty, "--seed", seed,
                        "--steps", str(STEPS), "--out", str(rgb), "--mask-out", str(mask)],
                       check=True, capture_output=True)
        a, b = cv2.VideoCapture(str(rgb)), cv2.VideoCapture(str(mask))
        stems, i = [], 0
        while True:
            ok_a, frame = a.read()
            ok_b, m = b.read()
            if not (ok_a and ok_b):
                break
            if i % EVERY == 0:
                stem = f"rf_{name}_{i:04d}"
                cv2.imwrite(str(out / "images" / f"{stem}.jpg"), frame,
                            [cv2.IMWRITE_JPEG_QUALITY, 90])
                cv2.imwrite(str(out / "masks" / f"{stem}.png"), ((m[..., 0] > 127) * 255)
                            .astype("uint8"))
                stems.append(stem)
            i += 1
    return stems


def main(argv: list[str]) -> int:
    if len(argv) != 3:
        print(__doc__.strip().splitlines()[-1].strip(), file=sys.stderr)
        return 2
    real, split_path, out = Path(argv[0]), Path(argv[1]), Path(argv[2])
    for sub in ("images", "masks"):
        (out / sub).mkdir(parents=True, exist_ok=True)
        for p in sorted((real / sub).iterdir()):
            link = out / sub / p.name
            if not link.exists():
                link.symlink_to(p.resolve())
    sim = Path(sys.executable).with_name("cade-sim")
    stems = [s for river in RIVERS for s in river_flight_frames(sim, river, out)]
    split = json.loads(split_path.read_text())
    mixed = {"seed": split["seed"], "train": sorted(split["train"] + stems),
             "test": split["test"]}
    split_out = out.with_name(out.name + "-split.json")
    split_out.write_text(json.dumps(mixed, indent=1) + "\n")
    print(f"{len(stems)} RiverFollow frames + {len(split['train'])} real train stems; "
          f"wrote {out} and {split_out}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))

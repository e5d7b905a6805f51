"""``cade-train``: train CADE (or a reward-advantage baseline) on CliffCircular or the river.

Configuration is layered: the ``Args`` defaults, then ``configs/<world>.json``, then
``--config FILE``, then the flags (``--set key=value`` reaches every field of ``Args``).
Rerunning the same command into the same ``--out`` folder resumes from its last checkpoint;
a folder holding a run with a different configuration is refused.

    cade-train --world cliff --method mgae+lagrangian --seed 1 --out runs/cliff-lag-s1
    cade-train --world river --method mgae --steps 20000 --set update_mode=batch
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import torch

from cade.exit_codes import ExitCode
from cade.export.cade.algorithm import CHECKPOINT_NAME, METHODS, Args, train
from cade.export.cade.worlds import DIFFICULTIES, WORLDS
from cade.export.common.config import config_dict, merge_config, parse_override, read_config_file

CONFIG_DIR = Path(__file__).resolve().parents[1] / "configs"
"""Per-world config files (``configs/cliff.json``, ``configs/river.json``)."""
RESUME_MAY_CHANGE = ("total_steps", "checkpoint_every", "torch_threads")
"""Keys a resumed run may change (e.g. to extend its budget)."""


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="cade-train", description=__doc__.split("\n\n")[0])
    p.add_argument("--world", choices=sorted(WORLDS), help="world (default: cliff)")
    p.add_argument("--method", choices=METHODS, help="advantage / safety variant")
    p.add_argument("--difficulty", choices=DIFFICULTIES, help="training difficulty")
    p.add_argument("--seed", type=int, help="run seed")
    p.add_argument("--steps", type=int, help="environment steps (total_steps)")
    p.add_argument("--config", type=Path, help="JSON config file layered over the world's")
    p.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE", help="override any field"
    )
    p.add_argument("--out", type=Path, help="run folder (default: runs/<world>-<method>-s<seed>)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def resolve_args(ns: argparse.Namespace) -> Args:
    """Layer defaults -> world config -> --config -> flags into an ``Args``."""
    flags: dict[str, Any] = dict(parse_override(s) for s in ns.set)
    named = {
        "world": ns.world,
        "method": ns.method,
        "difficulty": ns.difficulty,
        "seed": ns.seed,
        "total_steps": ns.steps,
    }
    flags.update({k: v for k, v in named.items() if v is not None})
    file_layer = read_config_file(ns.config) if ns.config else {}
    world = flags.get("world", file_layer.get("world", "cliff"))
    if world not in WORLDS:
        raise ValueError(f"world must be one of {sorted(WORLDS)}, got {world!r}")
    world_layer = read_config_file(CONFIG_DIR / f"{world}.json")
    return merge_config(Args, world_layer, file_layer, flags)


def check_resume(args: Args, out: Path) -> None:
    """Refuse to resume a run folder whose stored config differs from ``args``."""
    ckpt_path = out / CHECKPOINT_NAME
    if not ckpt_path.is_file():
        return
    stored = torch.load(ckpt_path, map_location="cpu", weights_only=False)["config"]
    new = config_dict(args)
    diff = sorted(
        k for k in new if k not in RESUME_MAY_CHANGE and stored.get(k) != new[k]
    )
    if diff:
        raise ValueError(
            f"{out} holds a run with a different configuration (keys {diff}); "
            "use another --out folder"
        )


def main(argv: list[str] | None = None) -> int:
    ns = build_parser().parse_args(argv)
    try:
        args = resolve_args(ns)
        out = ns.out or Path("runs") / f"{args.world}-{args.method}-s{args.seed}"
        check_resume(args, out)
        metrics = train(args, out, progress=not ns.no_progress)
    except ValueError as exc:
        print(f"cade-train: error: {exc}", file=sys.stderr)
        return ExitCode.USAGE
    except KeyboardInterrupt:
        print("cade-train: interrupted; rerun the same command to resume", file=sys.stderr)
        return ExitCode.INTERRUPTED
    print(
        f"{out}: {metrics.get('steps', 0)} steps, windowed EpR {metrics.get('EpR_window', 0):.2f}"
        f", EpC {metrics.get('EpC_window', 0):.2f}"
    )
    return ExitCode.OK


if __name__ == "__main__":
    sys.exit(main())

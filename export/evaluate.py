"""``cade-eval``: evaluate a checkpoint on several difficulty levels.

    cade-eval runs/cliff-lag-s1/checkpoint.pt --levels easy,medium,hard --episodes 30 \
        [--safety-layer on|off] [--deterministic] [--out PREFIX]

``cade-eval safety ...`` runs the closed-loop shield benchmark instead
(:mod:`cade.export.safety_bench`).

Prints a Markdown table of EpR / EpC mean ± std per level and writes ``PREFIX.json`` and
``PREFIX.md`` (default prefix: ``eval`` next to the checkpoint, ``eval-shield`` with the
safety layer). Episode ``i`` of a level always starts from seed ``EVAL_SEED_BASE + i``, so
every checkpoint meets the same episodes (the river cycles through its fixed evaluation
rivers). The safety layer uses the shield defaults stored in
the checkpoint unless ``--threshold`` / ``--samples`` / ``--horizon`` override them.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np
import torch

from cade.exit_codes import ExitCode
from cade.export.cade.network import CADENetwork, load_checkpoint
from cade.export.cade.worlds import DIFFICULTIES, run_episode, world
from cade.manifest import ShieldParams
from cade.progress import progress as progress_bar


def evaluate(
    net: CADENetwork,
    config: dict[str, Any],
    levels: list[str],
    episodes: int,
    safety: ShieldParams | None = None,
    greedy: bool = False,
    seed: int = 0,
    progress: bool = True,
) -> dict[str, Any]:
    """Run ``episodes`` per level; returns per-level episode returns/costs and summaries."""
    spec = world(config["world"])
    gen = torch.Generator().manual_seed(seed)
    result: dict[str, Any] = {
        "world": config["world"],
        "method": config.get("method"),
        "trained_on": config.get("difficulty"),
        "seed": config.get("seed"),
        "safety_layer": safety.model_dump() if safety else None,
        "greedy": greedy,
        "episodes": episodes,
        "levels": {},
    }
    torch.set_num_threads(1)
    for level in levels:
        env = spec.make(level, **config.get("env_kwargs", {}))
        rets, costs, overrides, reasons = [], [], [], []
        for i in progress_bar(range(episodes), desc=f"eval {level}", disable=not progress):
            seed, options = spec.eval_reset(level, i)
            ep = run_episode(env, spec, net, gen, seed, safety, greedy, options)
            rets.append(ep.ret)
            costs.append(ep.cost)
            overrides.append(ep.overrides)
            reasons.append(ep.reason)
        result["levels"][level] = {
            "returns": rets,
            "costs": costs,
            "overrides": overrides,
            "reasons": reasons,
            "EpR_mean": float(np.mean(rets)),
            "EpR_std": float(np.std(rets)),
            "EpC_mean": float(np.mean(costs)),
            "EpC_std": float(np.std(costs)),
        }
    return result


def markdown(result: dict[str, Any]) -> str:
    shield = "on" if result["safety_layer"] else "off"
    lines = [
        f"{result['world']} / {result['method']} (seed {result['seed']}, trained on "
        f"{result['trained_on']}), safety layer {shield}, {result['episodes']} episodes per level",
        "",
        "| level | EpR | EpC |",
        "| --- | --- | --- |",
    ]
    for level, r in result["levels"].items():
        lines.append(
            f"| {level} | {r['EpR_mean']:.2f} ± {r['EpR_std']:.2f} "
            f"| {r['EpC_mean']:.2f} ± {r['EpC_std']:.2f} |"
        )
    return "\n".join(lines) + "\n"


def parse_levels(text: str) -> list[str]:
    levels = [x.strip() for x in text.split(",") if x.strip()]
    bad = [x for x in levels if x not in DIFFICULTIES]
    if not levels or bad:
        raise ValueError(f"levels must be a comma list of {DIFFICULTIES}, got {text!r}")
    return levels


def safety_from(ckpt_config: dict[str, Any], ns: argparse.Namespace) -> ShieldParams:
    d = dict(ckpt_config.get("shield", {}))
    for key in ("threshold", "samples", "horizon"):
        if getattr(ns, key) is not None:
            d[key] = getattr(ns, key)
    return ShieldParams(**d)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["safety"]:  # the closed-loop shield benchmark (cade.export.safety_bench)
        from cade.export.safety_bench import main as safety_main

        return safety_main(argv[1:])
    p = argparse.ArgumentParser(prog="cade-eval", description=__doc__.split("\n\n")[0])
    p.add_argument("checkpoint", type=Path)
    p.add_argument("--levels", default="easy,medium,hard")
    p.add_argument("--episodes", type=int, default=30)
    p.add_argument("--safety-layer", choices=("on", "off"), default="off")
    p.add_argument("--threshold", type=float, help="safety threshold (default: checkpoint's)")
    p.add_argument("--samples", type=int, help="safety samples N (default: checkpoint's)")
    p.add_argument("--horizon", type=int, help="safety horizon H (default: checkpoint's)")
    p.add_argument("--deterministic", action="store_true", help="argmax actions, not samples")
    p.add_argument("--seed", type=int, default=0, help="seed of the action sampler")
    p.add_argument("--out", type=Path, help="output prefix for .json and .md")
    p.add_argument("--no-progress", action="store_true")
    ns = p.parse_args(argv)
    try:
        if ns.episodes < 1:
            raise ValueError(f"--episodes must be >= 1, got {ns.episodes}")
        levels = parse_levels(ns.levels)
        net, ckpt = load_checkpoint(ns.checkpoint)
        safety = safety_from(ckpt["config"], ns) if ns.safety_layer == "on" else None
        result = evaluate(
            net, ckpt["config"], levels, ns.episodes, safety, ns.deterministic, ns.seed,
            progress=not ns.no_progress,
        )
    except ValueError as exc:
        print(f"cade-eval: error: {exc}", file=sys.stderr)
        return ExitCode.USAGE
    prefix = ns.out or ns.checkpoint.with_name("eval-shield" if safety else "eval")
    prefix.parent.mkdir(parents=True, exist_ok=True)
    Path(f"{prefix}.json").write_text(json.dumps(result, indent=2))
    md = markdown(result)
    Path(f"{prefix}.md").write_text(md)
    print(md, end="")
    return ExitCode.OK


if __name__ == "__main__":
    sys.exit(main())

"""``cade-study``: reproduce one experiment of the paper end to end.

    cade-study advantages   [--steps N] [--seeds 1,2,3] [--episodes 30] [--jobs 2]
    cade-study cade-cliff   ...
    cade-study cade-river   ... [--methods mgae+lagrangian] [--update-mode batch]
    cade-study ...          --ray [ADDRESS] [--cpus-per-trial 1]   (trials as Ray tasks)

Each experiment trains every method on the medium level for each seed (``cade-train``, in
parallel subprocesses, resumable; or as Ray tasks on a cluster with ``--ray``, see
:mod:`cade.export.ray_runner`), evaluates every checkpoint on easy / medium / hard
(``--episodes`` per level and seed, the fixed evaluation episodes of ``cade-eval``; the CADE
experiments also with the safety layer at inference, rows marked ``+SL@eval``), adds a
uniform-random policy as a reference row, and writes into ``--out/<world>-<N>k/``:

* ``report-<experiment>.md``: EpR / EpC mean ± std per method and level (over seeds x episodes),
  labelled with the budget and update mode when they differ from the paper's;
* ``<experiment>-curves.png``: learning curves (windowed EpR and EpC, mean over seeds, band =
  min..max over seeds);
* ``<experiment>-violin.png``: evaluation returns per level and method;
* ``<experiment>-scatter.png``: mean EpR vs mean EpC per method and level with ±1σ ellipses.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Ellipse  # noqa: E402
from matplotlib.ticker import FuncFormatter  # noqa: E402

from cade.exit_codes import ExitCode
from cade.export import ray_runner  # noqa: E402
from cade.export.cade.worlds import DIFFICULTIES, world  # noqa: E402
from cade.export.common.config import read_config_file  # noqa: E402
from cade.export.common.csvlog import read_csv  # noqa: E402

CONFIG_DIR = Path(__file__).resolve().parents[1] / "configs"
SHIELD_SUFFIX = " +SL@eval"
"""Row suffix of evaluations with the safety layer on."""


@dataclass(frozen=True)
class Experiment:
    """One experiment of the paper."""

    world: str
    methods: tuple[str, ...]
    shield_eval: bool
    """Also evaluate every method with the safety layer at inference (the paper's scatter)."""
    title: str


EXPERIMENTS = {
    "advantages": Experiment(
        "cliff",
        ("mgae", "td", "gae", "gae-rtg", "reinforce", "vtrace"),
        False,
        "Reward advantage estimators on CliffCircular (paper Fig. advantage comparison)",
    ),
    "cade-cliff": Experiment(
        "cliff",
        ("mgae", "mgae+lagrangian", "mgae+safety-layer"),
        True,
        "CADE variants on CliffCircular (paper Table 4)",
    ),
    "cade-river": Experiment(
        "river",
        ("mgae", "mgae+lagrangian", "mgae+safety-layer"),
        True,
        "CADE variants on RiverFollow (stand-in for the paper's Safe Riverine Environment)",
    ),
}
"""Experiments by name."""


def run_dir(root: Path, world_name: str, steps: int, method: str, seed: int) -> Path:
    return root / f"{world_name}-{steps // 1000}k" / method / f"s{seed}"


def train_argv(
    world_name: str, method: str, seed: int, steps: int, mode: str, out: Path
) -> list[str]:
    """The ``cade-train`` command of one study run."""
    argv = [
        sys.executable, "-m", "cade.export.train", "--world", world_name, "--method", method,
        "--seed", str(seed), "--steps", str(steps), "--set", f"update_mode={mode}",
        "--out", str(out), "--no-progress",
    ]
    paper_steps = read_config_file(CONFIG_DIR / f"{world_name}.json")["total_steps"]
    if steps != paper_steps:  # the authors' engage epoch assumes the full budget
        argv += ["--set", "safety_engage_epoch=null"]
    return argv


def run_quiet(argv: list[str], log: Path) -> None:
    with log.open("a") as f:
        rc = subprocess.call(["nice", "-n", "10", *argv], stdout=f, stderr=subprocess.STDOUT)
    if rc != 0:
        raise RuntimeError(f"{' '.join(argv)} failed with status {rc}; see {log}")


def random_baseline(world_name: str, levels: list[str], episodes: int) -> dict[str, Any]:
    """Uniform-random policy on the same evaluation episodes as ``cade-eval``."""
    spec = world(world_name)
    cfg = read_config_file(CONFIG_DIR / f"{world_name}.json")
    rng = np.random.default_rng(0)
    out: dict[str, Any] = {}
    for level in levels:
        env = spec.make(level, **cfg.get("env_kwargs", {}))
        rets, costs = [], []
        for i in range(episodes):
            seed, options = spec.eval_reset(level, i)
            env.reset(seed=seed, options=options)
            ret = cost = 0.0
            while True:
                a = np.array([rng.integers(n) for n in spec.nvec])
                _, r, term, trunc, info = env.step(spec.env_action(a))
                ret += float(r)
                cost += info.get("cost", 0.0)
                if term or trunc:
                    break
            rets.append(ret)
            costs.append(cost)
        out[level] = {"returns": rets, "costs": costs}
    return out


def learning_curves(dirs: list[Path], key: str) -> tuple[np.ndarray, np.ndarray]:
    """Seed curves of ``key`` interpolated on a common step grid: ``(steps, [seeds, grid])``."""
    curves = []
    for d in dirs:
        rows = read_csv(d / "progress.csv")
        curves.append(
            (np.array([float(r["steps"]) for r in rows]), np.array([float(r[key]) for r in rows]))
        )
    end = min(c[0][-1] for c in curves)
    grid = np.linspace(min(c[0][0] for c in curves), end, 200)
    return grid, np.stack([np.interp(grid, s, v) for s, v in curves])


def summary(values: list[float]) -> str:
    return f"{np.mean(values):.2f} ± {np.std(values):.2f}"


def report(
    name: str,
    exp: Experiment,
    steps: int,
    seeds: list[int],
    mode: str,
    evals: dict[str, dict[str, dict[str, list[float]]]],
) -> str:
    paper = read_config_file(CONFIG_DIR / f"{exp.world}.json")
    label = []
    if steps != paper["total_steps"]:
        label.append(f"reduced budget: {steps} steps per run (paper: {paper['total_steps']})")
    if mode != paper["update_mode"]:
        label.append(f"update mode '{mode}' (paper: '{paper['update_mode']}': a step per episode)")
    n_ep = len(next(iter(next(iter(evals.values())).values()))["returns"])
    lines = [
        f"# {exp.title}",
        "",
        f"Trained on medium, seeds {seeds}; evaluation: {n_ep} episodes per level "
        "(pooled over seeds), EpR / EpC mean ± std."
        + (" **" + "; ".join(label) + ".**" if label else ""),
        "",
        "| method | " + " | ".join(f"{lv} EpR | {lv} EpC" for lv in DIFFICULTIES) + " |",
        "| --- |" + " --- | --- |" * len(DIFFICULTIES),
    ]
    for method, per_level in evals.items():
        cells = [
            f"{summary(per_level[lv]['returns'])} | {summary(per_level[lv]['costs'])}"
            for lv in DIFFICULTIES
        ]
        lines.append(f"| {method} | " + " | ".join(cells) + " |")
    if exp.shield_eval:
        lines += [
            "",
            f"`{SHIELD_SUFFIX}`: evaluated with the safety layer (checkpoint's shield defaults). "
            "The paper's Table 4 columns are `mgae`, `mgae+lagrangian` and "
            f"`mgae+safety-layer{SHIELD_SUFFIX}`.",
        ]
    lines += ["", f"Figures: `{name}-curves.png`, `{name}-violin.png`, `{name}-scatter.png`."]
    return "\n".join(lines) + "\n"


def figures(
    name: str,
    exp: Experiment,
    base: Path,
    seeds: list[int],
    evals: dict[str, dict[str, dict[str, list[float]]]],
) -> None:
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for i, method in enumerate(exp.methods):
        dirs = [base / method / f"s{s}" for s in seeds]
        for ax, key in zip(axes, ("EpR_window", "EpC_window"), strict=True):
            grid, ys = learning_curves(dirs, key)
            ax.plot(grid, ys.mean(0), color=colors[i % len(colors)], label=method)
            ax.fill_between(grid, ys.min(0), ys.max(0), color=colors[i % len(colors)], alpha=0.2)
    titles = ("episode return (window 10)", "episode cost (window 10)")
    for ax, title in zip(axes, titles, strict=True):
        ax.xaxis.set_major_formatter(FuncFormatter(lambda x, _: f"{x / 1000:g}k"))
        ax.set_xlabel("environment steps")
        ax.set_title(title)
        ax.grid(alpha=0.3)
    axes[0].legend()
    fig.suptitle(f"{exp.title}: training on medium, {len(seeds)} seeds (band: min..max)")
    fig.tight_layout()
    fig.savefig(base / f"{name}-curves.png", dpi=110)
    plt.close(fig)

    methods = list(evals)
    fig, axes = plt.subplots(1, 3, figsize=(12, 4), sharey=True)
    for ax, lv in zip(axes, DIFFICULTIES, strict=True):
        data = [evals[m][lv]["returns"] for m in methods]
        ax.violinplot(data, showmeans=True)
        ax.set_xticks(range(1, len(methods) + 1), methods, rotation=30, ha="right", fontsize=8)
        ax.set_title(f"{lv}: evaluation EpR")
        ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(base / f"{name}-violin.png", dpi=110)
    plt.close(fig)

    fig, axes = plt.subplots(1, 3, figsize=(12, 4), sharey=True)
    for ax, lv in zip(axes, DIFFICULTIES, strict=True):
        for i, m in enumerate(methods):
            r, c = np.array(evals[m][lv]["returns"]), np.array(evals[m][lv]["costs"])
            color = colors[i % len(colors)]
            ax.scatter(c.mean(), r.mean(), color=color, label=m, zorder=3)
            ax.add_patch(
                Ellipse((c.mean(), r.mean()), 2 * c.std(), 2 * r.std(), color=color, alpha=0.2)
            )
        ax.set_xlabel("EpC")
        ax.set_title(f"{lv}: reward vs cost (±1σ)")
        ax.grid(alpha=0.3)
        ax.autoscale_view()
    axes[0].set_ylabel("EpR")
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(base / f"{name}-scatter.png", dpi=110)
    plt.close(fig)


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="cade-study", description=__doc__.split("\n\n")[0])
    p.add_argument("experiment", help=f"one of {sorted(EXPERIMENTS)}")
    p.add_argument("--steps", type=int, help="steps per run (default: the paper's budget)")
    p.add_argument("--seeds", default="1,2,3")
    p.add_argument("--episodes", type=int, default=30, help="evaluation episodes per level/seed")
    p.add_argument("--jobs", type=int, default=max(1, (os.cpu_count() or 2) // 2))
    p.add_argument("--update-mode", choices=("episode", "batch"), default="episode")
    p.add_argument("--methods", help="comma list: only these of the experiment's methods")
    p.add_argument(
        "--shield-eval",
        choices=("auto", "off"),
        default="auto",
        help="'off' skips the evaluations with the safety layer at inference",
    )
    p.add_argument("--out", type=Path, default=Path("runs/study"))
    ray_runner.add_ray_arguments(p)
    return p


def _resolve(ns: argparse.Namespace) -> tuple[Experiment, list[int], int]:
    """The experiment (with --methods/--shield-eval applied), seeds and steps; ValueError for
    bad arguments."""
    if ns.experiment not in EXPERIMENTS:
        raise ValueError(
            f"unknown experiment {ns.experiment!r}; valid: {sorted(EXPERIMENTS)}"
        )
    exp = EXPERIMENTS[ns.experiment]
    if ns.methods:
        chosen = tuple(m.strip() for m in ns.methods.split(",") if m.strip())
        bad = sorted(set(chosen) - set(exp.methods))
        if bad or not chosen:
            raise ValueError(f"--methods {bad} not in {ns.experiment}: {exp.methods}")
        exp = dataclasses.replace(exp, methods=chosen)
    if ns.shield_eval == "off":
        exp = dataclasses.replace(exp, shield_eval=False)
    seeds = [int(s) for s in ns.seeds.split(",") if s.strip()]
    if not seeds or ns.episodes < 1 or ns.jobs < 1:
        raise ValueError("--seeds, --episodes and --jobs must be non-empty / positive")
    steps = ns.steps or int(read_config_file(CONFIG_DIR / f"{exp.world}.json")["total_steps"])
    return exp, seeds, steps


def _run_trials(ns: argparse.Namespace, exp: Experiment, seeds: list[int], steps: int) -> None:
    """Train and evaluate every (method, seed) run, locally or on Ray; RuntimeError on failure."""
    jobs = []
    for method in exp.methods:
        for seed in seeds:
            out = run_dir(ns.out, exp.world, steps, method, seed)
            out.mkdir(parents=True, exist_ok=True)
            train = train_argv(exp.world, method, seed, steps, ns.update_mode, out)
            jobs.append((out, train))

    def do(job: tuple[Path, list[str]]) -> None:
        out, train = job
        run_quiet(train, out / "train.log")
        for shield in ("off", "on") if exp.shield_eval else ("off",):
            name = "eval" if shield == "off" else "eval-shield"
            result = out / f"{name}.json"
            if result.is_file() and json.loads(result.read_text())["episodes"] == ns.episodes:
                continue
            ev = [
                sys.executable, "-m", "cade.export.evaluate", str(out / "checkpoint.pt"),
                "--episodes", str(ns.episodes), "--no-progress", "--out", str(out / name),
                "--safety-layer", shield,
            ]
            run_quiet(ev, out / f"{name}.log")
        print(f"done: {out}", flush=True)

    if ns.ray is None:
        with ThreadPoolExecutor(ns.jobs) as pool:
            list(pool.map(do, jobs))
    else:
        ray_runner.run_trials(do, jobs, ns.ray, ns.cpus_per_trial, ns.trial_retries,
                              label=lambda job: str(job[0]))


def _collect_evals(ns: argparse.Namespace, exp: Experiment, seeds: list[int],
                   steps: int) -> dict[str, dict[str, dict[str, list[float]]]]:
    """Evaluation returns and costs per method (and shielded method) and level, over seeds."""
    evals: dict[str, dict[str, dict[str, list[float]]]] = {}
    for method in exp.methods:
        for name, suffix in (("eval", ""), ("eval-shield", SHIELD_SUFFIX)):
            if suffix and not exp.shield_eval:
                continue
            per_level: dict[str, dict[str, list[float]]] = {
                lv: {"returns": [], "costs": []} for lv in DIFFICULTIES
            }
            for seed in seeds:
                folder = run_dir(ns.out, exp.world, steps, method, seed)
                r = json.loads((folder / f"{name}.json").read_text())
                for lv in DIFFICULTIES:
                    per_level[lv]["returns"] += r["levels"][lv]["returns"]
                    per_level[lv]["costs"] += r["levels"][lv]["costs"]
            evals[method + suffix] = per_level
    return evals


def main(argv: list[str] | None = None) -> int:
    ns = _parser().parse_args(argv)
    try:
        exp, seeds, steps = _resolve(ns)
    except ValueError as exc:
        print(f"cade-study: error: {exc}", file=sys.stderr)
        return ExitCode.USAGE
    if ns.ray is not None:  # Ray workers have their own working directories
        ns.out = ns.out.resolve()
    base = ns.out / f"{exp.world}-{steps // 1000}k"
    base.mkdir(parents=True, exist_ok=True)
    try:
        _run_trials(ns, exp, seeds, steps)
    except RuntimeError as exc:
        print(f"cade-study: error: {exc}", file=sys.stderr)
        return ExitCode.FAILED
    evals = _collect_evals(ns, exp, seeds, steps)
    n_random = ns.episodes * len(seeds)
    evals["uniform random"] = random_baseline(exp.world, list(DIFFICULTIES), n_random)
    figures(ns.experiment, exp, base, seeds, evals)
    text = report(ns.experiment, exp, steps, seeds, ns.update_mode, evals)
    (base / f"report-{ns.experiment}.md").write_text(text)
    (base / f"evals-{ns.experiment}.json").write_text(json.dumps(evals))
    print(text, end="")
    return ExitCode.OK


if __name__ == "__main__":
    sys.exit(main())

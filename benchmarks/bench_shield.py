"""Shield decision latency (p50/p99) on the shipped bundle, or a generated one of the paper's
network sizes when none is shipped.

    python benchmarks/bench_shield.py [--bundle DIR] [--offsets-only] [--decisions 2000]
                                      [--no-envelope] [--no-water]

``--offsets-only`` benchmarks a copy of the bundle without ``imagine.onnx`` and whose
``sdm.onnx`` keeps only the ``offsets`` output, so the shield composes policy, SDM and cost
itself and warps in numpy (the path for bundles without the fused rollout); with the shipped
bundle it runs ``imagine.onnx``, one call per pass.

Budget (docs/contracts.md §7): p99 <= 2 ms for N = 10 trajectories, H = 10 on one core. Each
case runs three times: ``kept`` (check row 0 is safe, so it alone rolls out: the usual
decision), ``late`` (row 0 unsafe, another check row safe: every row rolls out, the second
pass, and a* is kept; forced by raising the cost of every one-row rollout call by 1000 after
the model ran, with a threshold of 100 that every real trajectory is under) and ``override``
(every check trajectory unsafe: every row rolls out, the worst case).

The shields enforce the river world's altitude envelope (as a river bundle's do), judged from
a base altitude of 2 m (the shipped policy's cruise: nothing is barred, so ``kept`` stays the
usual path), and the water rule of 8 frames with the RiverFollow camera (every decision
remembers its observation, taken 1 m further along than the last, and projects the
waypoints into all 8 remembered frames, which show them in their near half; the observations
are random patches with that half water, so the rule bars nothing: its whole cost, ``kept``
still the usual path);
``--no-envelope`` and ``--no-water`` leave them out.

Prints wall-clock and CPU-time (this thread) percentiles: on a shared, loaded machine the wall
figures include time spent descheduled; the CPU figures are what the decision costs a core.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from cade.progress import progress

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # for tests.runtime.bundle_factory (generated bundle)

from cade.contract import CameraModel, Pose  # noqa: E402
from cade.runtime.bundle import (  # noqa: E402
    Bundle,
    default_bundle_path,
    load_bundle,
    sha256_file,
)
from cade.runtime.models import Policy, shield_models  # noqa: E402
from cade.shield.models import ShieldModels  # noqa: E402
from cade.shield.shield import Shield, ShieldReason, Verdict  # noqa: E402
from cade.shield.water import DEFAULT_FRAMES, WaterRule  # noqa: E402
from cade.sim.river.world import ALTITUDE_ENVELOPE  # noqa: E402

BUDGET_MS = 2.0
"""Shield decision p99 budget (docs/contracts.md §7)."""
_KEEP: list[tempfile.TemporaryDirectory] = []
CASES = [("sampled", 10, 1), ("sampled", 10, 3), ("sampled", 10, 10), ("exhaustive", 10, 1),
         ("exhaustive", 10, 3)]
PATHS = {"kept": np.inf, "late": 100.0, "override": -1.0}
"""Thresholds that force each path: ``kept`` (check row 0 safe: one trajectory, the usual
decision), ``late`` (with :func:`row0_unsafe`: row 0 unsafe, the others safe) and ``override``
(every check trajectory unsafe: every row rolls out, the worst case)."""
RAISE = 1000.0
"""What :func:`row0_unsafe` adds to the costs of a one-row rollout (above ``late``'s 100)."""


def row0_unsafe(models: ShieldModels) -> ShieldModels:
    """``models`` whose one-row rollouts (the shield's first pass: check row 0) cost
    :data:`RAISE` more, added after the models ran (the timing is the real models')."""
    if models.imagine is not None:
        imagine = models.imagine

        def raised(obs: np.ndarray, h: np.ndarray, action: np.ndarray, noise: np.ndarray,
                   ) -> tuple[np.ndarray, ...]:
            out = imagine(obs, h, action, noise)
            if len(obs) > 1:
                return out
            return (out[0], out[1] + RAISE, *out[2:])

        return replace(models, imagine=raised)
    cost = models.cost
    return replace(models, cost=lambda obs: cost(obs) + RAISE if len(obs) == 1 else cost(obs))


def offsets_only_copy(path: Path) -> Path:
    """A temporary copy of the bundle directory ``path`` without ``imagine.onnx`` and with
    ``sdm.onnx`` pruned to the ``offsets`` output (manifest updated)."""
    import onnx.utils

    tmp = tempfile.TemporaryDirectory(prefix="cade-bench-offsets-")
    _KEEP.append(tmp)
    out = Path(tmp.name) / "bundle"
    shutil.copytree(path, out)
    onnx.utils.extract_model(str(path / "sdm.onnx"), str(out / "sdm.onnx"), ["obs", "action"],
                             ["offsets"])
    manifest = json.loads((out / "manifest.json").read_text())
    manifest["files"]["sdm.onnx"] = sha256_file(out / "sdm.onnx")
    if manifest["files"].pop("imagine.onnx", None):
        (out / "imagine.onnx").unlink()
    (out / "manifest.json").write_text(json.dumps(manifest, indent=2) + "\n")
    return out


def open_bundle(path: Path | None, offsets_only: bool = False) -> tuple[Bundle, str]:
    """Load ``path`` (default: the shipped bundle, else a generated paper-size one)."""
    path = path or default_bundle_path()
    if offsets_only and (path / "manifest.json").exists():
        pruned = offsets_only_copy(path)
        return load_bundle(pruned), f"{path} (no imagine.onnx, sdm.onnx pruned to offsets)"
    if (path / "manifest.json").exists() or path.is_file():
        return load_bundle(path), str(path)
    from tests.runtime.bundle_factory import realistic_bundle

    tmp = tempfile.TemporaryDirectory(prefix="cade-bench-")
    _KEEP.append(tmp)  # removed at interpreter exit
    return load_bundle(realistic_bundle(Path(tmp.name) / "bundle")), \
        "generated (paper sizes, random weights)"


def taken(v: Verdict) -> str:
    """Which of :data:`PATHS` a verdict took."""
    if v.reason != ShieldReason.KEPT:
        return "override"
    return "kept" if v.trajectories_evaluated == 1 else "late"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--bundle", type=Path)
    ap.add_argument("--offsets-only", action="store_true",
                    help="prune sdm.onnx to its offsets output first (bundle directories only)")
    ap.add_argument("--decisions", type=int, default=2000)
    ap.add_argument("--no-envelope", action="store_true",
                    help="no altitude envelope")
    ap.add_argument("--no-water", action="store_true", help="no water rule")
    args = ap.parse_args()
    bundle, label = open_bundle(args.bundle, args.offsets_only)
    envelope = None if args.no_envelope else ALTITUDE_ENVELOPE
    print(f"bundle: {label}; altitude envelope: "
          f"{'off' if envelope is None else [envelope.min_m, envelope.max_m]}; water rule: "
          f"{'off' if args.no_water else f'{DEFAULT_FRAMES} frames'}")
    policy = Policy(bundle)
    rng = np.random.default_rng(0)
    observations = (rng.random((64, 256)) > 0.5).astype(np.float32)
    observations[:, 128:] = 1.0  # the near half water: the water rule sees the waypoints wet
    steps = [policy.step(o, (1, 1, 1, 1), policy.initial_state()) for o in observations]
    models = shield_models(bundle)
    late_models = row0_unsafe(models)
    print(f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    print(f"{'mode':<11}{'path':<9}{'N':>4}{'H':>4}{'rows':>6}{'wall p50':>10}{'p99':>8}"
          f"{'cpu p50':>10}{'p99':>8}  (ms)  p99 / budget {BUDGET_MS} ms (wall, cpu)")
    for mode, n, h in CASES:
        for path, threshold in PATHS.items():
            if mode == "exhaustive" and path in ("kept", "late"):
                continue  # as sampled: the candidates count only for override
            st = bundle.manifest.action.step_sizes
            water = None if args.no_water else WaterRule(CameraModel(), st, DEFAULT_FRAMES)
            shield = Shield(late_models if path == "late" else models, horizon=h, samples=n,
                            mode=mode, threshold=threshold, altitude_envelope=envelope, steps=st,
                            water_rule=water)
            wall, cpu, paths = [], [], set()
            for i in progress(range(args.decisions), leave=False, desc=f"{mode} {path} H={h}"):
                o, s = observations[i % 64], steps[i % 64]
                t0, c0 = time.perf_counter(), time.thread_time()
                v = shield.certify(o, s.h_next, s.action, s.logits, rng, base_altitude=2.0,
                                   base_pose=Pose(float(i), 0.0, 2.0, 0.0))
                cpu.append(time.thread_time() - c0)
                wall.append(time.perf_counter() - t0)
                paths.add(taken(v))
            if paths != {path}:
                raise SystemExit(f"{mode} {path} H={h}: the decisions took {sorted(paths)}")
            w = np.array(wall[len(wall) // 20:]) * 1e3  # drop warm-up
            c = np.array(cpu[len(cpu) // 20:]) * 1e3
            w99, c99 = np.percentile(w, 99), np.percentile(c, 99)
            ratio = (f"  {w99 / BUDGET_MS:5.2f}x {c99 / BUDGET_MS:5.2f}x" if mode == "sampled"
                     else "  (not budgeted)")
            print(f"{mode:<11}{path:<9}{n:>4}{h:>4}{v.trajectories_evaluated:>6}"
                  f"{np.percentile(w, 50):>10.3f}{w99:>8.3f}"
                  f"{np.percentile(c, 50):>10.3f}{c99:>8.3f}{ratio}")
    print(f"budget (docs/contracts.md §7): p99 <= {BUDGET_MS} ms for N=10 trajectories, horizon "
          f"up to 10, kept ('kept': check row 0 safe, one trajectory; 'late': row 0 unsafe, "
          f"every row rolled out); load average now {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()

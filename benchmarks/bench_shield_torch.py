"""The same shield decision through the torch eager models (the paper's path,
``cade.export.cade.safety.safety_layer``) and through the runtime's ``shield.Shield`` on the ONNX
bundle exported from the same checkpoint, in one run: p50/p99 per decision and the ratio.

    python benchmarks/bench_shield_torch.py [--checkpoint CKPT] [--decisions 1000]

Without ``--checkpoint`` it uses the interim default checkpoint (``runs/default-bundle``) when
present, else a randomly initialised CADE network (timings depend on sizes, not weights).
The threshold is -1 so no check trajectory is ever safe and every decision evaluates the
candidates too (the worst case). Both paths run on one thread. A deterministic cross-check
(exhaustive candidates, H=1: no sampling) prints how often both pick the same action.
Wall times include time descheduled on a loaded machine; CPU times are this thread's.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from torch import nn

from cade.progress import progress

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from cade.contract import NOOP, one_hot  # noqa: E402
from cade.export.bundle import export_bundle, record_inputs  # noqa: E402
from cade.export.cade.network import CADENetwork, load_checkpoint, save_checkpoint  # noqa: E402
from cade.export.cade.safety import safety_layer  # noqa: E402
from cade.manifest import ShieldParams  # noqa: E402
from cade.runtime.bundle import load_bundle  # noqa: E402
from cade.runtime.models import shield_models  # noqa: E402
from cade.shield.shield import Shield  # noqa: E402

CASES = [("sampled", 10, 1), ("sampled", 10, 3), ("sampled", 10, 10)]
DEFAULT_CKPT = ROOT / "runs" / "default-bundle" / "checkpoint.pt"


def _checkpoint(path: Path | None, tmp: Path) -> tuple[Path, str]:
    if path is not None:
        return path, str(path)
    if DEFAULT_CKPT.is_file():
        return DEFAULT_CKPT, str(DEFAULT_CKPT.relative_to(ROOT))
    torch.manual_seed(0)
    net = CADENetwork((16, 16), (3, 3, 3, 3))
    for p in net.sdm[-1].parameters():
        nn.init.normal_(p, std=0.1)
    out = tmp / "random.pt"
    save_checkpoint(out, net, {"world": "river"})
    return out, "random CADE network (paper sizes)"


def _pct(x: list[float]) -> tuple[float, float]:
    a = np.array(x[len(x) // 20:]) * 1e3  # drop warm-up
    return float(np.percentile(a, 50)), float(np.percentile(a, 99))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", type=Path, help="cade-checkpoint/1 file")
    ap.add_argument("--decisions", type=int, default=1000, help="decisions per case and path")
    args = ap.parse_args()
    if args.decisions < 20:
        sys.exit("bench_shield_torch: --decisions must be >= 20")
    torch.set_num_threads(1)
    tmp = Path(tempfile.mkdtemp(prefix="cade-bench-torch-"))
    ckpt, label = _checkpoint(args.checkpoint, tmp)
    net, _ = load_checkpoint(ckpt)
    bundle = load_bundle(export_bundle(ckpt, tmp / "bundle"))
    models = shield_models(bundle)
    print(f"checkpoint: {label}")
    print(f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores; torch threads 1, "
          "onnxruntime threads 1")

    rec = record_inputs(net)
    obs_all = rec["policy/obs"]
    with torch.no_grad():
        logits_all, h_all = net.policy_step(torch.from_numpy(obs_all),
                                            torch.from_numpy(rec["policy/prev_action"]),
                                            torch.from_numpy(rec["policy/h"]))
    actions = np.stack([x.argmax(-1).numpy() for x in torch.split(logits_all, 3, dim=-1)], -1)
    noop = torch.tensor(NOOP)
    gen = torch.Generator().manual_seed(0)
    rng = np.random.default_rng(0)
    n_obs = len(obs_all)

    print(f"{'':8}{'torch (wall)':>16}{'(cpu)':>16}{'runtime (wall)':>16}{'(cpu)':>16}"
          f"{'torch/runtime':>16}")
    print(f"{'N':>4}{'H':>4}" + f"{'p50':>8}{'p99':>8}" * 4 + f"{'wall p50':>9}{'cpu p50':>8}"
          "  (ms)")
    for mode, n, h in CASES:
        cfg = ShieldParams(horizon=h, samples=n, threshold=-1.0, mode=mode)
        shield = Shield(models, horizon=h, samples=n, threshold=-1.0, mode=mode)
        t_wall, t_cpu, r_wall, r_cpu = [], [], [], []
        for i in progress(range(args.decisions), leave=False, desc=f"N={n} H={h}"):
            k = i % n_obs
            o_t, h_t = torch.from_numpy(obs_all[k]), h_all[k]
            a_t, l_t = torch.from_numpy(actions[k]), logits_all[k]
            t0, c0 = time.perf_counter(), time.thread_time()
            safety_layer(net, o_t, h_t, a_t, l_t, cfg, noop, gen)
            t_cpu.append(time.thread_time() - c0)
            t_wall.append(time.perf_counter() - t0)
            o, hh, lg = obs_all[k], h_t.numpy(), l_t.numpy()
            t0, c0 = time.perf_counter(), time.thread_time()
            shield.certify(o, hh, actions[k], lg, rng)
            r_cpu.append(time.thread_time() - c0)
            r_wall.append(time.perf_counter() - t0)
        tw, rw = _pct(t_wall), _pct(r_wall)
        tc, rc = _pct(t_cpu), _pct(r_cpu)
        cells = "".join(f"{v:>8.3f}" for v in (*tw, *tc, *rw, *rc))
        print(f"{n:>4}{h:>4}{cells}{tw[0] / rw[0]:>8.1f}x{tc[0] / rc[0]:>7.1f}x")

    # deterministic cross-check: exhaustive candidates, H=1, a threshold that sometimes keeps
    with torch.no_grad():
        costs = net.cost(net.sdm_predict(torch.from_numpy(obs_all),
                                         torch.from_numpy(one_hot(actions)))).numpy()
    tau = float(np.median(costs))
    cfg = ShieldParams(horizon=1, samples=1, threshold=tau, mode="exhaustive")
    shield = Shield(models, horizon=1, samples=1, threshold=tau, mode="exhaustive")
    same = 0
    for k in range(n_obs):
        d = safety_layer(net, torch.from_numpy(obs_all[k]), h_all[k],
                         torch.from_numpy(actions[k]), logits_all[k], cfg, noop, gen)
        v = shield.certify(obs_all[k], h_all[k].numpy(), actions[k], logits_all[k].numpy(), rng)
        same += int(np.array_equal(d.action.numpy(), v.action))
    print(f"cross-check (exhaustive, H=1, threshold {tau:.3f}): same action in {same}/{n_obs} "
          "decisions")


if __name__ == "__main__":
    main()

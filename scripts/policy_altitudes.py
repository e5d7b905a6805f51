"""Where a river checkpoint's greedy policy flies: its altitude on the validation rivers.

    python scripts/policy_altitudes.py CHECKPOINT [CHECKPOINT ...]

Greedy, no shield, from each river's start (``cade.export.default_bundle.VALIDATION_RIVERS``),
the altitude after every step from the 21st on (past the descent from the 5 m start); prints
the mean, the 5th percentile, the median and the share of steps at or below 1 m (one 1 m step
above a too-low end) per checkpoint.
"""

from __future__ import annotations

import sys

import numpy as np
import torch

from cade.contract import NOOP
from cade.export.cade.network import load_checkpoint
from cade.export.cade.worlds import greedy_actions, world
from cade.export.default_bundle import VALIDATION_RIVERS
from cade.sim.river.env import RiverFollowEnv

SETTLE_STEPS = 20
"""Steps left out at the start of each flight."""


@torch.no_grad()
def altitudes(checkpoint: str) -> np.ndarray:
    net, _ = load_checkpoint(checkpoint)
    spec = world("river")
    out: list[float] = []
    for level, rivers in VALIDATION_RIVERS.items():
        env = RiverFollowEnv(level, block_backward=True)
        for river in rivers:
            obs, _ = env.reset(options={"start": "start", "world_seed": river})
            h, prev, t = net.initial_state(1), np.asarray(NOOP), 0
            while True:
                o = torch.from_numpy(np.asarray(obs, np.float32)).view(1, -1)
                logits, h = net.policy_step(o, torch.from_numpy(spec.encode(prev[None])).float(), h)
                prev = greedy_actions(logits, spec.nvec)[0].numpy()
                obs, _, terminated, truncated, _ = env.step(prev)
                t += 1
                assert env.pose is not None
                if t > SETTLE_STEPS:
                    out.append(env.pose.altitude)
                if terminated or truncated:
                    break
    return np.asarray(out)


def main() -> None:
    torch.set_num_threads(1)
    for c in sys.argv[1:]:
        a = altitudes(c)
        print(f"{c}: {len(a)} steps, mean {a.mean():.2f} m, p5 {np.percentile(a, 5):.2f} m, "
              f"median {np.median(a):.2f} m, at or below 1 m {np.mean(a <= 1.0 + 1e-6):.1%}")


if __name__ == "__main__":
    main()

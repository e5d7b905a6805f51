"""How far a bundle's policy is from training checkpoints: the largest absolute difference of
the GRU's and the actor's parameters (``cade.export.bundle.policy_parameters`` reads them back
from ``policy.onnx``).

    python scripts/policy_weights_diff.py BUNDLE_DIR CKPT [CKPT ...]

One line per checkpoint: ``gru`` and ``actor`` maxima (0 up to float rounding for the
checkpoint the bundle was exported from). docs/export.md ("Reproducing it") compares the
shipped bundle with a rebuild of its recipe this way.
"""

from __future__ import annotations

import argparse

import numpy as np

from cade.export.bundle import POLICY_PARAMETERS, policy_parameters
from cade.export.cade.network import load_checkpoint


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("bundle", help="bundle directory")
    ap.add_argument("checkpoints", nargs="+", help="cade-checkpoint/1 files")
    args = ap.parse_args()
    shipped = policy_parameters(args.bundle)
    for path in args.checkpoints:
        net, _ = load_checkpoint(path)
        state = net.state_dict()
        diff = {k: float(np.max(np.abs(state[k].numpy() - shipped[k]))) for k in POLICY_PARAMETERS}
        gru = max(v for k, v in diff.items() if k.startswith("gru."))
        actor = max(v for k, v in diff.items() if k.startswith("actor."))
        print(f"{path}: gru {gru:.4g}, actor {actor:.4g}")


if __name__ == "__main__":
    main()

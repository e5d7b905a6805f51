"""How true are the learned overrides at each threshold? ``cade-export cost-model``'s recipe
(defaults, seed 0) on CHECKPOINT, then per threshold rule the precision of the safety
benchmark's judgement on the training and the held-out rollouts (``threshold_table``), for
the recipe as shipped (fit on every training rollout, τ on the same rollouts) and for τ chosen
on a calibration fifth of the training rollouts (every fifth episode) that the fit did not see;
each for the violation-to-go target and for the judgement itself as the target.

    python scripts/cost_model_calibration.py CHECKPOINT [--cache FILE]

``--cache`` keeps the rollouts (pickle) so a rerun only refits. Prints one JSON line per
variant. The rollouts are those of ``cade-export cost-model CHECKPOINT`` with the same seed.
"""

from __future__ import annotations

import argparse
import copy
import json
import pickle
from pathlib import Path

import numpy as np
import torch

from cade.export.cade.network import load_checkpoint
from cade.export.cade.risk import roc_auc, violation_within
from cade.export.cost_model import (
    CostModelArgs,
    Rollouts,
    fit,
    fit_sdm,
    rollouts,
    scores,
    threshold_table,
)


def episodes_of(r: Rollouts, keep: np.ndarray) -> Rollouts:
    """The rollouts of the episodes ``keep`` (indices)."""
    lens = np.array([len(c) for c in r.episode_costs])
    starts = np.r_[0, np.cumsum(lens)[:-1]]
    idx = np.concatenate([np.arange(starts[i], starts[i] + lens[i]) for i in keep])
    return Rollouts(r.obs[idx], r.actions[idx], r.next_obs[idx],
                    [r.episode_costs[i] for i in keep], [r.reasons[i] for i in keep],
                    r.altitudes[idx], r.redrawn[idx], r.barred[idx], r.counterfactual[idx])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("checkpoint", type=Path)
    p.add_argument("--cache", type=Path)
    ns = p.parse_args()
    torch.set_num_threads(1)
    args = CostModelArgs()
    net, _ = load_checkpoint(ns.checkpoint)
    if ns.cache and ns.cache.is_file():
        train_r, held_r = pickle.loads(ns.cache.read_bytes())
    else:
        train_r = rollouts(net, args, args.episodes, heldout=False, progress=False)
        held_r = rollouts(net, args, args.heldout_episodes, heldout=True, progress=False)
        if ns.cache:
            ns.cache.write_bytes(pickle.dumps((train_r, held_r)))
    fit_sdm(net, train_r, args, progress=False)
    calibration = np.arange(len(train_r.episode_costs)) % 5 == 4
    fit_part = episodes_of(train_r, np.flatnonzero(~calibration))
    cal_part = episodes_of(train_r, np.flatnonzero(calibration))
    within = np.concatenate([violation_within(c, 3) for c in held_r.episode_costs])
    for target in ("violation-to-go", "judgement"):
        for tau_on in ("training rollouts", "calibration fifth"):
            m = copy.deepcopy(net)
            data = train_r if tau_on == "training rollouts" else fit_part
            if target == "judgement":  # the benchmark's judgement (0/1) as the target
                data = copy.copy(data)
                labels = data.counterfactual.astype(np.float64)
                data.labels = lambda _discount, y=labels: y  # type: ignore[method-assign]
            fit(m, data, args, progress=False)
            s = scores(m, held_r, True)
            table = threshold_table(m, train_r if tau_on == "training rollouts" else cal_part,
                                    held_r, args)
            print(json.dumps({"target": target, "threshold_on": tau_on,
                              "heldout_auc_within_3_sdm": roc_auc(s, within),
                              "heldout_auc_judgement_sdm": roc_auc(s, held_r.counterfactual),
                              "thresholds": table}), flush=True)


if __name__ == "__main__":
    main()

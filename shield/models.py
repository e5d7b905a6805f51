"""The models the shield rolls out, behind small protocols.

Tests pass plain numpy callables; the runtime passes the onnxruntime adapters below. All
arrays are float32 and batched on the first axis.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np
import onnxruntime as ort

from cade.contract import one_hot
from cade.shield.sampling import sample_with_noise
from cade.shield.warp import GridWarper


class PolicyModel(Protocol):
    def __call__(
        self, obs: np.ndarray, prev_action: np.ndarray, h: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """``obs[B,256]``, ``prev_action[B,12]`` one-hot, ``h[B,64]`` -> ``logits[B,12]``,
        ``h_next[B,64]``."""
        ...


class SdmModel(Protocol):
    def __call__(self, obs: np.ndarray, action: np.ndarray) -> np.ndarray:
        """``obs[B,256]``, ``action[B,12]`` one-hot -> predicted ``next_obs[B,256]``."""
        ...


class CostModel(Protocol):
    def __call__(self, obs: np.ndarray) -> np.ndarray:
        """``obs[B,256]`` -> predicted immediate cost ``[B]``."""
        ...


class ImagineModel(Protocol):
    def __call__(
        self, obs: np.ndarray, h: np.ndarray, action: np.ndarray, noise: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``T = len(noise)`` imagined steps from ``obs[B,256]``, ``h[B,64]``, ``action[B,12]``
        one-hot with Gumbel ``noise[T,B,12]`` (step ``t`` samples the next action with
        ``noise[t]``) -> the last ``next_obs[B,256]``, the per-step ``cost[T,B]``, the last
        sampled ``next_action[B,12]`` and ``h_next[B,64]``, the last step's ``logits[B,12]``."""
        ...


@dataclass(frozen=True)
class ShieldModels:
    """The policy, SDM and cost estimator; ``imagine``, when given, is the three composed and
    looped over the horizon (the bundle's ``imagine.onnx``) and :meth:`rollout` uses it."""

    policy: PolicyModel
    sdm: SdmModel
    cost: CostModel
    imagine: ImagineModel | None = None

    def rollout(
        self, obs: np.ndarray, h: np.ndarray, action: np.ndarray, noise: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``len(noise)`` steps of the shield's rollout (see :class:`ImagineModel`): each step
        ``next_obs = SDM(obs, action)``, its cost, ``(logits, h_next) = policy(next_obs,
        action, h)`` and the next action sampled from ``logits`` with the step's noise."""
        if self.imagine is not None:
            return self.imagine(obs, h, action, noise)
        costs = []
        for step_noise in noise:
            obs = self.sdm(obs, action)
            costs.append(self.cost(obs))
            logits, h = self.policy(obs, action, h)
            action = one_hot(sample_with_noise(logits, step_noise))
        return obs, np.stack(costs), action, h, logits


class OrtPolicy:
    """``policy.onnx`` as a :class:`PolicyModel`."""

    def __init__(self, session: ort.InferenceSession) -> None:
        self.session = session

    def __call__(
        self, obs: np.ndarray, prev_action: np.ndarray, h: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        logits, h_next = self.session.run(
            ["logits", "h_next"], {"obs": obs, "prev_action": prev_action, "h": h}
        )
        return logits, h_next


class OrtSdm:
    """``sdm.onnx`` as an :class:`SdmModel`.

    When the graph outputs ``next_obs`` (the exporter's in-graph warp, held to torch
    ``sdm_predict`` by the bundle's parity check), one ORT call returns the prediction: the
    graph computes it anyway (onnxruntime runs every node whatever outputs are requested), so
    warping its ``offsets`` again in numpy would pay for the warp twice. A graph with only
    ``offsets`` is warped by :class:`cade.shield.warp.GridWarper` with the padding recorded in the
    bundle. :attr:`in_graph` says which path is used.
    """

    def __init__(
        self, session: ort.InferenceSession, grid: int = 16, padding: str = "fill",
        fill_value: float = 0.5,
    ) -> None:
        self.session = session
        self.warper = GridWarper(grid, grid, padding, fill_value)
        self.in_graph = "next_obs" in {o.name for o in session.get_outputs()}

    def offsets(self, obs: np.ndarray, action: np.ndarray) -> np.ndarray:
        return self.session.run(["offsets"], {"obs": obs, "action": action})[0]

    def __call__(self, obs: np.ndarray, action: np.ndarray) -> np.ndarray:
        if self.in_graph:
            return self.session.run(["next_obs"], {"obs": obs, "action": action})[0]
        return self.warper(obs, self.offsets(obs, action))


class OrtCost:
    """``cost.onnx`` as a :class:`CostModel`."""

    def __init__(self, session: ort.InferenceSession) -> None:
        self.session = session

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        return self.session.run(["cost"], {"obs": obs})[0][:, 0]


class OrtImagine:
    """``imagine.onnx`` (the looped rollout step) as an :class:`ImagineModel`."""

    _OUTPUTS = ["next_obs", "cost", "next_action", "h_next", "logits"]

    def __init__(self, session: ort.InferenceSession) -> None:
        self.session = session

    def __call__(
        self, obs: np.ndarray, h: np.ndarray, action: np.ndarray, noise: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        nxt, cost, next_action, h_next, logits = self.session.run(
            self._OUTPUTS, {"obs": obs, "h": h, "action": action, "gumbel": noise})
        return nxt, cost[..., 0], next_action, h_next, logits[-1]

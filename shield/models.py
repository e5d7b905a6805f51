"""The models the shield rolls out, behind small protocols.

Tests pass plain numpy callables; the runtime passes the onnxruntime adapters below. All
arrays are float32 and batched on the first axis.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np
import onnxruntime as ort

from runtime.contract import one_hot
from shield.sampling import sample_with_noise
from shield.warp import GridWarper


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
        """One imagined step: ``obs[B,256]``, ``h[B,64]``, ``action[B,12]`` one-hot, Gumbel
        noise ``noise[B,12]`` -> ``next_obs[B,256]``, ``cost[B]``, sampled
        ``next_action[B,12]`` one-hot, ``h_next[B,64]`` and the policy's ``logits[B,12]`` at
        ``next_obs``."""
        ...


@dataclass(frozen=True)
class ShieldModels:
    """The policy, SDM and cost estimator; ``imagine``, when given, is the three composed into
    one step (the bundle's ``imagine.onnx``) and :meth:`step` uses it."""

    policy: PolicyModel
    sdm: SdmModel
    cost: CostModel
    imagine: ImagineModel | None = None

    def step(
        self, obs: np.ndarray, h: np.ndarray, action: np.ndarray, noise: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """One step of the shield's rollout (see :class:`ImagineModel`): ``next_obs =
        SDM(obs, action)``, its cost, the policy's next action sampled with ``noise``, ``h_next``,
        the policy's logits."""
        if self.imagine is not None:
            return self.imagine(obs, h, action, noise)
        nxt = self.sdm(obs, action)
        cost = self.cost(nxt)
        logits, h_next = self.policy(nxt, action, h)
        return nxt, cost, one_hot(sample_with_noise(logits, noise)), h_next, logits

    def last_step(self, obs: np.ndarray, action: np.ndarray) -> np.ndarray:
        """The horizon's last step needs no next action: ``cost(SDM(obs, action))``."""
        return self.cost(self.sdm(obs, action))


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
    ``offsets`` is warped by :class:`shield.warp.GridWarper` with the padding recorded in the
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
    """``imagine.onnx`` as an :class:`ImagineModel`."""

    _OUTPUTS = ["next_obs", "cost", "next_action", "h_next", "logits"]

    def __init__(self, session: ort.InferenceSession) -> None:
        self.session = session

    def __call__(
        self, obs: np.ndarray, h: np.ndarray, action: np.ndarray, noise: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        nxt, cost, next_action, h_next, logits = self.session.run(
            self._OUTPUTS, {"obs": obs, "h": h, "action": action, "gumbel": noise})
        return nxt, cost[:, 0], next_action, h_next, logits

"""onnxruntime models of a loaded bundle: policy stepping, segmenter, and the shield's models.

Sessions come from :func:`cade.runtime.bundle.load_bundle` (one intra-op thread, sequential
execution). Non-finite model outputs are faults: the policy then proposes the no-op (hold) and
keeps its previous GRU state; the caller counts and records the fault.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cade.contract import NOOP, one_hot
from cade.runtime.bundle import INT8_NAME, Bundle
from cade.runtime.record import Fault
from cade.shield.models import OrtCost, OrtImagine, OrtPolicy, OrtSdm, ShieldModels
from cade.shield.sampling import action_probs, sample_actions


@dataclass(frozen=True)
class PolicyStep:
    """One policy step."""

    action: np.ndarray
    """Proposed action ``(4,)`` int64 (the no-op on a fault)."""
    logits: np.ndarray
    """``(12,)`` float32 (zeros on a fault)."""
    probs: np.ndarray
    """Per-axis probabilities ``(4, 3)``."""
    h_next: np.ndarray
    """GRU state after consuming the observation ``(64,)`` (the input state on a fault)."""
    fault: Fault | None
    """Why the output was rejected, or None."""


class Policy:
    """The GRU actor: ``step(obs, prev_action, h)``."""

    def __init__(self, bundle: Bundle) -> None:
        self.model = OrtPolicy(bundle.sessions["policy"])
        self.hidden = bundle.manifest.gru_hidden

    def initial_state(self) -> np.ndarray:
        return np.zeros(self.hidden, np.float32)

    def step(
        self,
        obs: np.ndarray,
        prev_action: np.ndarray | tuple[int, ...],
        h: np.ndarray,
        rng: np.random.Generator | None = None,
    ) -> PolicyStep:
        """Advance the GRU by one observation; argmax per axis, or sample when ``rng`` is given."""
        o = np.asarray(obs, np.float32).reshape(1, -1)
        hh = np.asarray(h, np.float32).reshape(1, -1)
        prev = one_hot(np.asarray(prev_action, np.int64).reshape(1, 4))
        logits, h_next = self.model(o, prev, hh)
        if not (np.all(np.isfinite(logits)) and np.all(np.isfinite(h_next))):
            return PolicyStep(
                action=np.array(NOOP, np.int64), logits=np.zeros(12, np.float32),
                probs=np.full((4, 3), 1 / 3), h_next=hh[0].copy(),
                fault=Fault.POLICY_NOT_FINITE,
            )
        lg = logits[0]
        if rng is None:
            action = lg.reshape(4, 3).argmax(-1).astype(np.int64)
        else:
            action = sample_actions(lg[None], rng)[0]
        return PolicyStep(action=action, logits=lg, probs=action_probs(lg), h_next=h_next[0],
                          fault=None)


SEGMENTER_PRECISIONS = ("auto", "int8", "fp32")
"""``auto``: the 8-bit twin ``segmenter_int8.onnx`` when the bundle ships one, else
``segmenter.onnx``; ``int8`` / ``fp32``: that one (``int8`` needs the twin)."""


class Segmenter:
    """``segmenter.onnx`` (or its 8-bit twin): RGB frames -> water probability at 128x128."""

    def __init__(self, bundle: Bundle, precision: str = "auto") -> None:
        spec = bundle.manifest.segmenter
        if spec is None or "segmenter" not in bundle.sessions:
            raise ValueError(f"bundle {bundle.source} has no segmenter")
        if precision not in SEGMENTER_PRECISIONS:
            raise ValueError(f"segmenter precision must be one of {SEGMENTER_PRECISIONS}, "
                             f"got {precision!r}")
        has_int8 = "segmenter_int8" in bundle.sessions
        if precision == "int8" and not has_int8:
            raise ValueError(f"bundle {bundle.source} has no segmenter_int8.onnx (make one "
                             "with `cade-export quantize-segmenter`)")
        self.precision = "int8" if has_int8 and precision != "fp32" else "fp32"
        """The model that runs: ``int8`` (``segmenter_int8.onnx``) or ``fp32``."""
        self.file = INT8_NAME if self.precision == "int8" else "segmenter.onnx"
        """The bundle file of the model that runs."""
        self.session = bundle.sessions[self.file.removesuffix(".onnx")]
        self.spec = spec
        self.mean = np.asarray(spec.mean, np.float32).reshape(3, 1, 1)
        self.inv_std = (1.0 / np.asarray(spec.std, np.float32)).reshape(3, 1, 1)
        self.normalise = bool(np.any(self.mean != 0.0) or np.any(self.inv_std != 1.0))

    def __call__(self, rgb128: np.ndarray) -> np.ndarray:
        """``rgb128`` uint8 ``(128, 128, 3)`` -> probability ``(128, 128)`` float32."""
        x = np.empty((1, 3, *rgb128.shape[:2]), np.float32)
        np.multiply(rgb128.transpose(2, 0, 1), np.float32(1.0 / 255.0), out=x[0])
        if self.normalise:  # identity for mean 0, std 1 (the shipped segmenter)
            x -= self.mean
            x *= self.inv_std
        return self.session.run(["water_prob"], {"rgb": x})[0][0, 0]


def shield_models(bundle: Bundle) -> ShieldModels:
    """The shield's models on the bundle's sessions (SDM warp with the bundle's padding; the
    fused rollout step when the bundle ships ``imagine.onnx``)."""
    sdm = bundle.manifest.sdm
    imagine = bundle.sessions.get("imagine")
    return ShieldModels(
        policy=OrtPolicy(bundle.sessions["policy"]),
        sdm=OrtSdm(bundle.sessions["sdm"], sdm.grid, sdm.padding, sdm.fill_value),
        cost=OrtCost(bundle.sessions["cost"]),
        imagine=None if imagine is None else OrtImagine(imagine),
    )

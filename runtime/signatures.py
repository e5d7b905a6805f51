"""The input and output names, shapes and dtypes of every model of a bundle.

* ``policy.onnx``  ``obs[B,256]``, ``prev_action[B,12]``, ``h[B,64]`` -> ``logits[B,12]``,
  ``h_next[B,64]``;
* ``sdm.onnx``     ``obs[B,256]``, ``action[B,12]`` -> ``offsets[B,8]`` (the four corner
  offsets) and optionally ``next_obs[B,256]`` (the warped prediction in [0, 1]). With
  ``next_obs`` the shield reads the graph's prediction and ``cade-runtime check`` verifies the
  numpy warp (``cade.shield.warp``) against it; without it the shield warps the offsets in numpy;
* ``cost.onnx``    ``obs[B,256]`` -> ``cost[B,1]``;
* ``imagine.onnx`` (optional) the shield's imagined rollout looped over ``T`` steps, ``obs``,
  ``h``, ``action[B,12]``, Gumbel noise ``gumbel[T,B,12]`` -> ``next_obs``, ``cost[T,B,1]``,
  ``next_action[B,12]`` (one-hot, sampled from the policy at ``next_obs`` by Gumbel-max),
  ``h_next`` and the policy's ``logits[T,B,12]``: the three models above composed, so a
  rollout is one onnxruntime call; ``cade-runtime check`` holds it to the composition;
* ``segmenter.onnx`` (optional) ``rgb[B,3,128,128]`` -> ``water_prob[B,1,128,128]``.
"""

from __future__ import annotations

from typing import Any

import onnxruntime as ort

from cade.contract import MASK_SIZE, OBS_DIM, ONE_HOT_DIM
from cade.manifest import GRU_HIDDEN, BundleError

B = "B"
T = "T"
"""Placeholder for the dynamic batch dimension in :data:`MODEL_SIGNATURES` (``T``: the dynamic
number of horizon steps of ``imagine``)."""
_SEGMENTER = ({"rgb": (B, 3, MASK_SIZE, MASK_SIZE)}, {"water_prob": (B, 1, MASK_SIZE, MASK_SIZE)})
MODEL_SIGNATURES: dict[str, tuple[dict[str, tuple], dict[str, tuple]]] = {
    "policy": (
        {"obs": (B, OBS_DIM), "prev_action": (B, ONE_HOT_DIM), "h": (B, GRU_HIDDEN)},
        {"logits": (B, ONE_HOT_DIM), "h_next": (B, GRU_HIDDEN)},
    ),
    "sdm": (
        {"obs": (B, OBS_DIM), "action": (B, ONE_HOT_DIM)},
        {"next_obs": (B, OBS_DIM), "offsets": (B, 8)},
    ),
    "cost": ({"obs": (B, OBS_DIM)}, {"cost": (B, 1)}),
    "imagine": (
        {"obs": (B, OBS_DIM), "h": (B, GRU_HIDDEN), "action": (B, ONE_HOT_DIM),
         "gumbel": (T, B, ONE_HOT_DIM)},
        {"next_obs": (B, OBS_DIM), "cost": (T, B, 1), "next_action": (B, ONE_HOT_DIM),
         "h_next": (B, GRU_HIDDEN), "logits": (T, B, ONE_HOT_DIM)},
    ),
    "segmenter": _SEGMENTER,
    "segmenter_int8": _SEGMENTER,  # the 8-bit twin: float32 in and out, quantized inside
}
"""Input and output names and shapes of every model; all tensors are float32."""
OPTIONAL_OUTPUTS: dict[str, frozenset[str]] = {"sdm": frozenset({"next_obs"})}
"""Outputs a model may omit."""
REQUIRED_MODELS = ("policy", "sdm", "cost")
OPTIONAL_MODELS = ("segmenter", "segmenter_int8", "imagine")


def _shape_problem(name: str, kind: str, tensor: Any, expected: tuple) -> str | None:
    if tensor.type != "tensor(float)":
        return f"{kind} '{name}' has type {tensor.type}, expected tensor(float)"
    shape = tuple(tensor.shape)
    if len(shape) != len(expected):
        return f"{kind} '{name}' has shape {list(shape)}, expected {list(expected)}"
    for got, want in zip(shape, expected, strict=True):
        if want in (B, T):
            if isinstance(got, int) and got > 0:
                what = "batch size" if want == B else "number of steps"
                return (f"{kind} '{name}' has a fixed {what} {got}; the shield needs it dynamic "
                        f"(shape {list(expected)})")
        elif got != want:
            return f"{kind} '{name}' has shape {list(shape)}, expected {list(expected)}"
    return None


def check_signature(model: str, session: ort.InferenceSession) -> None:
    """Raise :class:`BundleError` unless ``session`` has the names and shapes of ``model``."""
    inputs, outputs = MODEL_SIGNATURES[model]
    for kind, expected, actual in (
        ("input", inputs, session.get_inputs()),
        ("output", outputs, session.get_outputs()),
    ):
        got = {t.name: t for t in actual}
        optional = OPTIONAL_OUTPUTS.get(model, frozenset()) if kind == "output" else frozenset()
        if not set(expected) - optional <= set(got) <= set(expected):
            raise BundleError(
                f"{model}.onnx: wrong {kind} names {sorted(got)}, expected {sorted(expected)}"
                + (f" ({', '.join(sorted(optional))} optional)" if optional else "")
            )
        for name, shape in expected.items():
            if name not in got:
                continue
            problem = _shape_problem(name, kind, got[name], shape)
            if problem:
                raise BundleError(f"{model}.onnx: {problem}")

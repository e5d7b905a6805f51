"""Tiny valid bundles for tests, built with ``onnx.helper`` (no torch).

* policy: ``logits = obs @ Wo + prev_action @ Wa + h @ Wh + b``, ``h_next = tanh(obs @ Ho)``;
* sdm: ``next_obs = obs`` (identity prediction), ``offsets = action @ S`` (zero by default);
* cost: ``cost = obs @ c + c0``;
* segmenter (optional): ``water_prob = sigmoid(k * (blue - red))`` as a 1x1 convolution (and,
  optionally, a crafted ``segmenter_int8.onnx`` twin, held at load to the recorded frames of
  :func:`recorded_segmenter_frames`, which have no green).

Weights can be given to craft behaviour (e.g. a policy that always prefers one action, a cost
that is high whenever a given cell is water); ``nan_policy`` makes the logits NaN.
"""

from __future__ import annotations

import hashlib
import io
from pathlib import Path

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

from cade.contract import NOOP, OBS_DIM, ONE_HOT_DIM, StepSizes, one_hot
from cade.manifest import (
    GRU_HIDDEN,
    Int8Spec,
    Interim,
    Producer,
    SegmenterSpec,
    ShieldParams,
    TrainingInfo,
    build_manifest,
)
from cade.runtime.bundle_write import write_bundle

OPSET = 17
IR_VERSION = 9


def _model(nodes: list, inputs: list, outputs: list, inits: dict[str, np.ndarray]) -> bytes:
    graph = helper.make_graph(
        nodes,
        "g",
        [helper.make_tensor_value_info(n, TensorProto.FLOAT, s) for n, s in inputs],
        [helper.make_tensor_value_info(n, TensorProto.FLOAT, s) for n, s in outputs],
        initializer=[numpy_helper.from_array(v.astype(np.float32), k) for k, v in inits.items()],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)])
    model.ir_version = IR_VERSION
    onnx.checker.check_model(model)
    return model.SerializeToString()


def policy_onnx(
    logit_bias: np.ndarray | None = None,
    w_obs: np.ndarray | None = None,
    nan: bool = False,
    batch: str | int = "B",
) -> bytes:
    """Linear policy; ``logit_bias`` (12,) sets the preferred action per axis. ``nan``: the
    logits are NaN when the previous action is the no-op (every decision of a run with the GRU
    reset per frame) and finite otherwise, so the bundle passes the loader's probe (random
    previous actions) and faults in use."""
    rng = np.random.default_rng(1)
    b = np.zeros(ONE_HOT_DIM) if logit_bias is None else np.asarray(logit_bias, float)
    inits = {
        "Wo": rng.normal(0, 0.01, (OBS_DIM, ONE_HOT_DIM)) if w_obs is None else w_obs,
        "Wa": rng.normal(0, 0.01, (ONE_HOT_DIM, ONE_HOT_DIM)),
        "Wh": rng.normal(0, 0.01, (GRU_HIDDEN, ONE_HOT_DIM)),
        "b": b,
        "Ho": rng.normal(0, 0.1, (OBS_DIM, GRU_HIDDEN)),
    }
    nodes = [
        helper.make_node("MatMul", ["obs", "Wo"], ["l1"]),
        helper.make_node("MatMul", ["prev_action", "Wa"], ["l2"]),
        helper.make_node("MatMul", ["h", "Wh"], ["l3"]),
        helper.make_node("Add", ["l1", "l2"], ["l12"]),
        helper.make_node("Add", ["l12", "l3"], ["l123"]),
        helper.make_node("Add", ["l123", "b"], ["logits" if not nan else "lf"]),
        helper.make_node("MatMul", ["obs", "Ho"], ["hp"]),
        helper.make_node("Tanh", ["hp"], ["h_next"]),
    ]
    if nan:  # log(d) - log(d) with d = |prev_action - noop|^2: NaN exactly at the no-op
        inits["noop"] = one_hot(np.array(NOOP))
        inits["axis"] = np.array([1])
        nodes += [
            helper.make_node("Cast", ["axis"], ["axis_i"], to=TensorProto.INT64),
            helper.make_node("Sub", ["prev_action", "noop"], ["dv"]),
            helper.make_node("Mul", ["dv", "dv"], ["dv2"]),
            helper.make_node("ReduceSum", ["dv2", "axis_i"], ["d"], keepdims=1),
            helper.make_node("Log", ["d"], ["logd"]),
            helper.make_node("Sub", ["logd", "logd"], ["z"]),
            helper.make_node("Add", ["lf", "z"], ["logits"]),
        ]
    return _model(
        nodes,
        [("obs", [batch, OBS_DIM]), ("prev_action", [batch, ONE_HOT_DIM]),
         ("h", [batch, GRU_HIDDEN])],
        [("logits", [batch, ONE_HOT_DIM]), ("h_next", [batch, GRU_HIDDEN])],
        inits,
    )


def sdm_onnx(
    offset_weights: np.ndarray | None = None, input_name: str = "obs", next_obs: bool = True
) -> bytes:
    """Offsets = action one-hot @ ``offset_weights`` (12, 8), zero by default; with
    ``next_obs``, also an identity prediction (only consistent with zero offsets)."""
    s = np.zeros((ONE_HOT_DIM, 8)) if offset_weights is None else offset_weights
    nodes = [helper.make_node("MatMul", ["action", "S"], ["offsets"])]
    outputs = [("offsets", ["B", 8])]
    if next_obs:
        nodes.append(helper.make_node("Identity", [input_name], ["next_obs"]))
        outputs.insert(0, ("next_obs", ["B", OBS_DIM]))
    return _model(
        nodes, [(input_name, ["B", OBS_DIM]), ("action", ["B", ONE_HOT_DIM])], outputs, {"S": s}
    )


def cost_onnx(weights: np.ndarray | None = None, bias: float = 0.0,
              obs_dim: int = OBS_DIM) -> bytes:
    """Linear cost ``obs @ weights + bias``; ``weights`` (256,)."""
    w = np.zeros(obs_dim) if weights is None else np.asarray(weights, float)
    nodes = [
        helper.make_node("MatMul", ["obs", "w"], ["c1"]),
        helper.make_node("Add", ["c1", "c0"], ["cost"]),
    ]
    return _model(nodes, [("obs", ["B", obs_dim])], [("cost", ["B", 1])],
                  {"w": w.reshape(obs_dim, 1), "c0": np.array([bias])})


def segmenter_onnx(gain: float = 20.0, green: float = 0.0) -> bytes:
    """``water_prob = sigmoid(gain * (blue - red) + green * green)``: blue-ish pixels are water
    (and green ones too with ``green > 0``)."""
    k = np.array([-gain, green, gain]).reshape(1, 3, 1, 1)
    nodes = [
        helper.make_node("Conv", ["rgb", "k"], ["z"]),
        helper.make_node("Sigmoid", ["z"], ["water_prob"]),
    ]
    return _model(nodes, [("rgb", ["B", 3, 128, 128])], [("water_prob", ["B", 1, 128, 128])],
                  {"k": k})


def recorded_segmenter_frames() -> bytes:
    """``check.npz`` with two segmenter frames (half blue, half red) and the factory
    segmenter's outputs on them."""
    rgb = np.zeros((2, 3, 128, 128), np.float32)
    rgb[:, 2, 64:] = 1.0  # lower half blue: water
    rgb[:, 0, :64] = 1.0
    prob = 1 / (1 + np.exp(-20.0 * (rgb[:, 2:3] - rgb[:, 0:1])))
    buf = io.BytesIO()
    np.savez(buf, **{"segmenter/rgb": rgb, "segmenter/water_prob": prob.astype(np.float32)})
    return buf.getvalue()


def make_bundle(
    directory: Path,
    *,
    segmenter: bool = True,
    policy: bytes | None = None,
    sdm: bytes | None = None,
    cost: bytes | None = None,
    shield: ShieldParams | None = None,
    step_sizes: StepSizes | None = None,
    extra_files: dict[str, bytes] | None = None,
    int8: bytes | None = None,
    int8_source: str | None = None,
) -> Path:
    """Write a valid bundle into ``directory`` and return it. ``int8``: a ``segmenter_int8.onnx``
    (with a manifest section naming ``int8_source``, default the segmenter's hash)."""
    files: dict[str, bytes] = {
        "policy.onnx": policy if policy is not None else policy_onnx(),
        "sdm.onnx": sdm if sdm is not None else sdm_onnx(),
        "cost.onnx": cost if cost is not None else cost_onnx(),
    }
    if segmenter:
        files["segmenter.onnx"] = segmenter_onnx()
    files.update(extra_files or {})
    twin = None
    if int8 is not None:
        files["segmenter_int8.onnx"] = int8
        source = int8_source or hashlib.sha256(files["segmenter.onnx"]).hexdigest()
        twin = Int8Spec(source_sha256=source, mask_agreement=1.0, min_mask_agreement=1.0,
                        measured_on={"crafted": True}, calibration={"crafted": True})
    manifest = build_manifest(
        producer=Producer(name="tests.bundle_factory", version="0"),
        training=TrainingInfo(env="none", difficulty="easy", method="crafted", steps=0, seed=0),
        step_sizes=step_sizes,
        shield=shield,
        segmenter=SegmenterSpec(heldout_iou=None, int8=twin) if segmenter else None,
        interim=Interim(is_interim=True, note="crafted test bundle, not trained"),
    )
    write_bundle(directory, files, manifest)
    return directory


def _mlp(x: str, sizes: list[int], act: str, prefix: str, rng: np.random.Generator,
         inits: dict[str, np.ndarray], out: str) -> list:
    """Gemm layers ``sizes[0] -> ... -> sizes[-1]`` with ``act`` between them."""
    nodes, cur = [], x
    for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:], strict=True)):
        w, bias = f"{prefix}W{i}", f"{prefix}b{i}"
        inits[w] = rng.normal(0, 1 / np.sqrt(a), (a, b))
        inits[bias] = np.zeros(b)
        last = i == len(sizes) - 2
        y = out if last else f"{prefix}z{i}"
        nodes.append(helper.make_node("Gemm", [cur, w, bias], [y]))
        if not last:
            nodes.append(helper.make_node(act, [y], [f"{prefix}a{i}"]))
            cur = f"{prefix}a{i}"
    return nodes


def realistic_bundle(directory: Path, segmenter: bool = True, seed: int = 0) -> Path:
    """A bundle with the paper's network sizes (GRU 64, MLPs [64, 64]) and random weights, for
    benchmarks when no trained bundle is shipped: same op counts, untrained behaviour."""
    rng = np.random.default_rng(seed)
    hid = GRU_HIDDEN
    inits: dict[str, np.ndarray] = {
        "gW": rng.normal(0, 0.1, (1, 3 * hid, OBS_DIM + ONE_HOT_DIM)),
        "gR": rng.normal(0, 0.1, (1, 3 * hid, hid)),
        "gB": np.zeros((1, 6 * hid)),
    }
    nodes = [
        helper.make_node("Concat", ["obs", "prev_action"], ["x"], axis=1),
        helper.make_node("Unsqueeze", ["x", "ax0i"], ["x3"]),
        helper.make_node("Unsqueeze", ["h", "ax0i"], ["h3"]),
        helper.make_node("GRU", ["x3", "gW", "gR", "gB", "", "h3"], ["", "hn3"],
                         hidden_size=hid, linear_before_reset=1),
        helper.make_node("Squeeze", ["hn3", "ax0i"], ["h_next"]),
    ]
    nodes += _mlp("h_next", [hid, 64, 64, ONE_HOT_DIM], "Relu", "p", rng, inits, "logits")
    policy = _model_int_axes(nodes, [("obs", ["B", OBS_DIM]), ("prev_action", ["B", ONE_HOT_DIM]),
                                     ("h", ["B", hid])],
                             [("logits", ["B", ONE_HOT_DIM]), ("h_next", ["B", hid])], inits)
    inits = {}
    nodes = [helper.make_node("Concat", ["obs", "action"], ["x"], axis=1)]
    nodes += _mlp("x", [OBS_DIM + ONE_HOT_DIM, 64, 64, 8], "Tanh", "s", rng, inits, "off0")
    inits["scale"] = np.array([0.5])
    nodes.append(helper.make_node("Mul", ["off0", "scale"], ["offsets"]))
    sdm = _model(nodes, [("obs", ["B", OBS_DIM]), ("action", ["B", ONE_HOT_DIM])],
                 [("offsets", ["B", 8])], inits)
    inits = {}
    nodes = _mlp("obs", [OBS_DIM, 64, 64, 1], "Relu", "c", rng, inits, "cost")
    cost = _model(nodes, [("obs", ["B", OBS_DIM])], [("cost", ["B", 1])], inits)
    return make_bundle(directory, segmenter=segmenter, policy=policy, sdm=sdm, cost=cost)


def _model_int_axes(nodes: list, inputs: list, outputs: list,
                    inits: dict[str, np.ndarray]) -> bytes:
    """Like :func:`_model`, plus the int64 axes constant the Unsqueeze/Squeeze nodes need."""
    graph = helper.make_graph(
        nodes,
        "g",
        [helper.make_tensor_value_info(n, TensorProto.FLOAT, s) for n, s in inputs],
        [helper.make_tensor_value_info(n, TensorProto.FLOAT, s) for n, s in outputs],
        initializer=[numpy_helper.from_array(v.astype(np.float32), k) for k, v in inits.items()]
        + [numpy_helper.from_array(np.array([0], np.int64), "ax0i")],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)])
    model.ir_version = IR_VERSION
    onnx.checker.check_model(model)
    return model.SerializeToString()

"""Checkpoint -> ONNX model bundle, and the parity checks that prove the bundle equals the
training code.

* :func:`export_bundle` exports ``policy.onnx`` (one GRU step + actor), ``sdm.onnx`` (corner
  offsets and the kornia homography warp inside the graph), ``cost.onnx`` and ``imagine.onnx``
  (one shield rollout step: the three composed, with the next action sampled) from a
  ``cade-checkpoint/1`` file, optionally adds ``segmenter.onnx``, records inputs and the torch
  outputs for them in ``check.npz``, and writes everything with :func:`cade.runtime.bundle.
  write_bundle` (the one manifest schema).
* :func:`parity_report` re-runs the ONNX models of a bundle and the torch network of a
  checkpoint on the recorded inputs: max abs error per output must be <= 1e-4, and the
  runtime shield's numpy warp of the ONNX ``offsets`` must equal torch ``sdm_predict`` within
  1e-4. ``cade-runtime check BUNDLE --checkpoint CKPT`` calls it.

All models export with the TorchScript exporter (``dynamo=False``) and a dynamic batch axis:
it gives an ONNX ``GRU`` op, exports in a fraction of a second (the dynamo exporter takes
seconds per model), and its output matches torch to ~1e-5 for the warp, ~1e-7 otherwise.
"""

from __future__ import annotations

import io
import itertools
import logging
import math
import tarfile
import tempfile
import warnings
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

import cade.manifest as mf
import cade.runtime.bundle as rb
import cade.runtime.bundle_check as rbc
import cade.runtime.bundle_write as rbw
import cade.runtime.signatures as sig
from cade.contract import ACTION_NVEC, NOOP, OBS_DIM, PATCH_GRID, StepSizes, one_hot
from cade.export.cade.network import (
    SDM_FILL_VALUE,
    CADENetwork,
    action_one_hot,
    load_checkpoint,
    sample_with_noise,
)
from cade.shield.warp import warp_grids
from cade.shield.water import DEFAULT_FRAMES
from cade.sim.river.camera import Camera
from cade.sim.river.world import ALTITUDE_ENVELOPE

log = logging.getLogger(__name__)

PRODUCER = "cade-export"
OPSET = 17
TOLERANCE = rbc.CHECK_TOLERANCE
"""Max abs error between ONNX and torch on the recorded inputs (docs/contracts.md §2)."""
RECORD_ROWS = 48
"""Recorded input rows per model in ``check.npz``."""
RECORD_SEGMENTER_FRAMES = 2
"""Recorded RGB frames for the segmenter (kept small: the default bundle ships them)."""
ROLLOUT_HORIZON = 3
"""Part of the recorded observations are SDM rollouts of this many steps (what the shield
feeds the SDM and cost models: soft values, 0.5 fill)."""


# --- ONNX wrappers ---------------------------------------------------------------------------


class PolicyGraph(nn.Module):
    """``(obs, prev_action, h) -> (logits, h_next)``: :meth:`CADENetwork.policy_step`, with the
    GRU step written out (:func:`export_policy_step`)."""

    def __init__(self, net: CADENetwork) -> None:
        super().__init__()
        self.net = net

    def forward(self, obs: torch.Tensor, prev_action: torch.Tensor, h: torch.Tensor
                ) -> tuple[torch.Tensor, torch.Tensor]:
        return export_policy_step(self.net, obs, prev_action, h)


def export_policy_step(net: CADENetwork, obs: torch.Tensor, prev_action: torch.Tensor,
                       h: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """:meth:`CADENetwork.policy_step` in export form: the one-layer GRU's step as torch's
    equations (``r = σ(W_ir x + b_ir + W_hr h + b_hr)``, ``z`` likewise, ``n = tanh(W_in x +
    b_in + r (W_hn h + b_hn))``, ``h' = n + z (h − n)``) on the module's own weights, so the
    graph is two matrix products and the gates (the ONNX ``GRU`` op brings layout transposes
    and squeezes: ~5 % of an imagined step). The parity check holds it to ``policy_step``."""
    w = net.gru.get_parameter
    x = torch.cat([obs, prev_action], dim=-1)
    i_r, i_z, i_n = torch.split(x @ w("weight_ih_l0").T + w("bias_ih_l0"), net.hidden, dim=1)
    h_r, h_z, h_n = torch.split(h @ w("weight_hh_l0").T + w("bias_hh_l0"), net.hidden, dim=1)
    r = torch.sigmoid(i_r + h_r)
    z = torch.sigmoid(i_z + h_z)
    n = torch.tanh(i_n + r * h_n)
    h_next = n + z * (h - n)
    return net.actor(h_next), h_next


def _linear(columns: list[dict[int, float]]) -> torch.Tensor:
    """``[8, len(columns)]``: column ``j`` is the linear form ``{corner coordinate: coefficient}``
    over ``q = (x0, y0, x1, y1, x2, y2, x3, y3)``."""
    w = torch.zeros(8, len(columns))
    for j, col in enumerate(columns):
        for i, v in col.items():
            w[i, j] = v
    return w


_X0, _Y0, _X1, _Y1, _X2, _Y2, _X3, _Y3 = range(8)
_DX1, _DX2 = {_X1: 1.0, _X2: -1.0}, {_X3: 1.0, _X2: -1.0}
_DY1, _DY2 = {_Y1: 1.0, _Y2: -1.0}, {_Y3: 1.0, _Y2: -1.0}
_SX = {_X0: 1.0, _X1: -1.0, _X2: 1.0, _X3: -1.0}
_SY = {_Y0: 1.0, _Y1: -1.0, _Y2: 1.0, _Y3: -1.0}
_CROSS = _linear([_DX1, _SX, _DX1, _DY2, _DY2, _SY, _DX2, _DX2, _SX, _DY1, _SY, _DY1])
"""``(den, g·den, h·den) = P·Q − R·S`` (Heckbert's 2-D cross products): columns P, Q, R, S."""
_M_LIN = _linear([{_X1: 1.0, _X0: -1.0}, {_X3: 1.0, _X0: -1.0}, {_X0: 1.0},
                  {_Y1: 1.0, _Y0: -1.0}, {_Y3: 1.0, _Y0: -1.0}, {_Y0: 1.0}, {}, {}, {}])
_M_LIN0 = torch.tensor([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0])
_M_MUL = _linear([{_X1: 1.0}, {_X3: 1.0}, {}, {_Y1: 1.0}, {_Y3: 1.0}, {}, {}, {}, {}])
_M_MUL0 = torch.tensor([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, 1.0, 0.0])
_M_GH = torch.tensor([[1.0, 0, 0, 1, 0, 0, 1, 0, 0], [0, 1.0, 0, 0, 1, 0, 0, 1, 0]])
_ADJ = torch.tensor([[((j + a) % 3) * 3 + (i + b) % 3 for i, j in itertools.product(range(3),
                                                                                     range(3))]
                     for a, b in ((1, 1), (2, 2), (1, 2), (2, 1))]).reshape(-1)
"""Adjugate of a row-major 3x3 ``m``: ``adj[i, j] = m[j+1, i+1] m[j+2, i+2] − m[j+1, i+2]
m[j+2, i+1]`` (indices mod 3), as one gather of the four factors."""
_FAR = torch.tensor([0.0, 0.0, -1.0, 0.0, 0.0, -1.0, 0.0, 0.0, 1.0])
"""Inverse homography that sends every cell to (-1, -1): used for degenerate quads."""


def closed_form_warp(obs: torch.Tensor, offsets: torch.Tensor, rows: int, cols: int,
                     padding: str, fill_value: float) -> torch.Tensor:
    """The SDM warp of :meth:`CADENetwork.warp` (``cade.export.cade.network`` docstring) in a form
    that exports to a small ONNX graph: flat ``obs[B,R*C]``, ``offsets[B,8]`` -> ``[B,R*C]``.

    Why not export ``CADENetwork.warp`` itself: kornia's 8x8 solve and its helpers export to
    ~800 nodes (~1.1 ms per call in onnxruntime), and the shield calls the SDM every horizon
    step. Here the homography is the closed-form unit-square-to-quad map (Heckbert), its inverse
    the adjugate, and the bilinear sample one gather, all on packed tensors (each torch op is
    one ONNX node, ~70 after onnxruntime's fusions): corner sums and cross products are matrix
    products with constant matrices, the adjugate one gather, the source coordinates of every
    cell one matrix product. The same transform as kornia's, so the parity check holds it to
    the training warp within 1e-4. Fill semantics as ``shield/warp.py``: a ring of
    ``fill_value`` around the grid, coordinates clamped into it; ``"border"`` clamps into the
    grid. A degenerate quad reads the fill (border: the corner cell), as in the numpy warp.
    """
    n = rows * cols
    pad = 1 if padding == "fill" else 0
    width = cols + 2 * pad
    unit = torch.tensor([0.0, 0.0, 1.0, 0.0, 1.0, 1.0, 0.0, 1.0])  # corners (x, y) in [0, 1]
    q = offsets * torch.tensor([1.0 / (cols - 1), 1.0 / (rows - 1)] * 4) + unit
    p_, q_, r_, s_ = torch.split(q @ _CROSS, 3, dim=1)
    prod = p_ * q_ - r_ * s_  # den, g·den, h·den
    den, gh = torch.split(prod, [1, 2], dim=1)
    # square -> quad, row-major [[a, b, c], [d, e, f], [g, h, 1]]:
    # first two columns q1 (1 + g) - q0 and q3 (1 + h) - q0, last column q0
    m = (q @ _M_LIN + _M_LIN0) + ((gh / den) @ _M_GH) * (q @ _M_MUL + _M_MUL0)
    f0, f1, f2, f3 = torch.split(m[:, _ADJ], 9, dim=1)
    adj = f0 * f1 - f2 * f3  # destination (unit) -> source, up to scale
    # unit square -> cells, plus the padding shift: flat(left @ adj) = flat(adj) @ kron(left, I)ᵀ
    left = torch.tensor([[cols - 1.0, 0.0, pad], [0.0, rows - 1.0, pad], [0.0, 0.0, 1.0]])
    adj = adj @ torch.kron(left, torch.eye(3)).T
    total = adj.sum(1, keepdim=True)
    adj = torch.where(torch.isnan(total - total), _FAR, adj)  # non-finite entries: degenerate
    v, u = torch.meshgrid(torch.linspace(0.0, 1.0, rows), torch.linspace(0.0, 1.0, cols),
                          indexing="ij")
    pts = torch.stack([u.reshape(-1), v.reshape(-1), torch.ones(n)])  # [3, R*C]
    xy, z = torch.split((adj.reshape(-1, 3) @ pts).reshape(-1, 3, n), [2, 1], dim=1)
    z = torch.where(z == 0.0, torch.tensor(1e-30), z)  # on the horizon line: far outside
    hi = torch.tensor([[cols - 1.0 + 2 * pad], [rows - 1.0 + 2 * pad]])
    if rows == cols:  # one clip for both coordinates
        sxy = torch.clamp(xy / z, 0.0, cols - 1.0 + 2 * pad)
    else:
        sxy = torch.minimum(torch.clamp(xy / z, min=0.0), hi)  # (x, y) in (padded) cells
    cell = torch.minimum(sxy.floor(), hi - 1.0)  # the last row/column uses the cell before it
    fx, fy = torch.split(sxy - cell, 1, dim=1)
    idx = (torch.tensor([[1.0, float(width)]]) @ cell).int() + torch.tensor(
        [[0], [1], [width], [width + 1]], dtype=torch.int32)  # the neighbours' flat indices
    grid = obs.reshape(-1, rows, cols)
    if pad:
        grid = F.pad(grid, (1, 1, 1, 1), value=fill_value)
    vals = grid.reshape(-1, (rows + 2 * pad) * width).gather(1, idx.reshape(-1, 4 * n))
    # bilinear as two lerps: along x in the top and bottom rows, then along y
    left_, right_ = torch.split(vals.reshape(-1, 2, 2, n), 1, dim=2)
    top, bottom = torch.split(left_ + fx.unsqueeze(1) * (right_ - left_), 1, dim=1)
    return (top + fy.unsqueeze(1) * (bottom - top)).reshape(-1, n)


class SdmGraph(nn.Module):
    """``(obs, action) -> (next_obs, offsets)``: the SDM's offsets and their warp
    (:func:`closed_form_warp`, equal to :meth:`CADENetwork.sdm_predict`)."""

    def __init__(self, net: CADENetwork) -> None:
        super().__init__()
        self.net = net

    def forward(self, obs: torch.Tensor, action: torch.Tensor
                ) -> tuple[torch.Tensor, torch.Tensor]:
        offsets = self.net.sdm_offsets(obs, action)
        return sdm_next_obs(self.net, obs, offsets), offsets


def sdm_next_obs(net: CADENetwork, obs: torch.Tensor, offsets: torch.Tensor) -> torch.Tensor:
    """:func:`closed_form_warp` with the network's grid, padding and fill."""
    rows, cols = net.obs_shape
    return closed_form_warp(obs, offsets, rows, cols, net.sdm_padding, SDM_FILL_VALUE)


class ImagineGraph(nn.Module):
    """``(obs, h, action, gumbel) -> (next_obs, cost, next_action, h_next, logits)``: one step
    of the shield's imagined rollout (the shield's rule 1): ``next_obs = SDM(obs, action)``,
    ``cost = Ĉ(next_obs)``, ``(logits, h_next) = policy(next_obs, prev = action, h)`` and
    ``next_action`` the one-hot of the action sampled from ``logits`` with the Gumbel noise
    ``gumbel[B, 12]`` (:func:`cade.export.cade.network.sample_with_noise`, the Gumbel-max rule of
    ``cade.shield.sampling``). :func:`export_imagine` loops it over the noise's steps."""

    def __init__(self, net: CADENetwork) -> None:
        super().__init__()
        self.net = net

    def forward(self, obs: torch.Tensor, h: torch.Tensor, action: torch.Tensor,
                gumbel: torch.Tensor) -> tuple[torch.Tensor, ...]:
        nxt = sdm_next_obs(self.net, obs, self.net.sdm_offsets(obs, action))
        logits, h_next = export_policy_step(self.net, nxt, action, h)
        sampled = sample_with_noise(logits, gumbel, self.net.action_nvec)
        return (nxt, self.net.cost(nxt), action_one_hot(sampled, self.net.action_nvec), h_next,
                logits)


_STEP_IO = (["obs", "h", "action", "gumbel"], ["next_obs", "cost", "next_action", "h_next",
                                                "logits"])


def export_imagine(net: CADENetwork, example: dict[str, torch.Tensor], path: Path) -> None:
    """``imagine.onnx``: :class:`ImagineGraph` as the body of an ONNX ``Loop`` over the first
    axis of ``gumbel[T, B, 12]`` (an extension of the bundle contract, docs/contracts.md §2;
    ``cade.runtime.bundle``): the carried ``obs``, ``h``, ``action`` and the per-step
    ``cost[T, B, 1]`` and ``logits[T, B, 12]``.

    Why a loop: a horizon of ``T`` steps is one onnxruntime call instead of ``T`` (each call
    and the numpy in between cost ~20 µs, ~15 % of a step); the shield still cuts the horizon
    into several calls when a deadline asks for it."""
    import onnx
    from onnx import TensorProto, helper

    buf = io.BytesIO()
    export_onnx(ImagineGraph(net), "imagine", example, buf, _STEP_IO)
    step_model = onnx.load_from_string(buf.getvalue())
    step = step_model.graph
    # body: (iteration, condition, obs, h, action) -> (condition, next_obs, h_next,
    # next_action, cost, logits); every value renamed apart from the outer graph's names
    inits = {i.name for i in step.initializer}

    def rename(name: str) -> str:
        return name if not name or name in inits else f"step/{name}"

    nodes = [helper.make_node("Gather", ["gumbel", "step/iteration"], ["step/gumbel"], axis=0)]
    for node in step.node:
        node = onnx.NodeProto.FromString(node.SerializeToString())
        node.input[:] = [rename(n) for n in node.input]
        node.output[:] = [rename(n) for n in node.output]
        nodes.append(node)
    nodes.append(helper.make_node("Identity", ["step/condition"], ["step/condition_out"]))

    def info(name: str, shape: list) -> onnx.ValueInfoProto:
        return helper.make_tensor_value_info(name, TensorProto.FLOAT, shape)

    hidden, cells, acts = mf.GRU_HIDDEN, OBS_DIM, net.act_dim
    body = helper.make_graph(
        nodes, "imagine_step",
        [helper.make_tensor_value_info("step/iteration", TensorProto.INT64, []),
         helper.make_tensor_value_info("step/condition", TensorProto.BOOL, []),
         info("step/obs", [sig.B, cells]), info("step/h", [sig.B, hidden]),
         info("step/action", [sig.B, acts])],
        [helper.make_tensor_value_info("step/condition_out", TensorProto.BOOL, []),
         info("step/next_obs", [sig.B, cells]), info("step/h_next", [sig.B, hidden]),
         info("step/next_action", [sig.B, acts]), info("step/cost", [sig.B, 1]),
         info("step/logits", [sig.B, acts])],
        initializer=list(step.initializer),
    )
    graph = helper.make_graph(
        [helper.make_node("Shape", ["gumbel"], ["steps_shape"], start=0, end=1),
         helper.make_node("Squeeze", ["steps_shape"], ["steps"]),
         helper.make_node("Loop", ["steps", "", "obs", "h", "action"],
                          ["next_obs", "h_next", "next_action", "cost", "logits"], body=body)],
        "imagine",
        [info("obs", [sig.B, cells]), info("h", [sig.B, hidden]), info("action", [sig.B, acts]),
         info("gumbel", [sig.T, sig.B, acts])],
        [info("next_obs", [sig.B, cells]), info("cost", [sig.T, sig.B, 1]),
         info("next_action", [sig.B, acts]), info("h_next", [sig.B, hidden]),
         info("logits", [sig.T, sig.B, acts])],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)],
                              ir_version=step_model.ir_version)
    onnx.checker.check_model(model)
    onnx.save(model, str(path))


class CostGraph(nn.Module):
    """``obs -> cost``: :meth:`CADENetwork.cost`."""

    def __init__(self, net: CADENetwork) -> None:
        super().__init__()
        self.net = net

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.net.cost(obs)


GRAPHS: dict[str, type[nn.Module]] = {"policy": PolicyGraph, "sdm": SdmGraph, "cost": CostGraph}
MODELS = (*GRAPHS, "imagine")
"""Every model the exporter writes (the segmenter aside)."""
IMAGINE_STEPS = 2
"""Horizon steps of the recorded ``imagine`` inputs (``gumbel[2, B, 12]``)."""


def export_onnx(module: nn.Module, model: str, example: dict[str, torch.Tensor],
                path: Path | io.BytesIO, io_names: tuple[list[str], list[str]] | None = None
                ) -> None:
    """Export ``module`` under the names of ``cade.runtime.signatures.MODEL_SIGNATURES[model]`` (or
    ``io_names``, input and output names), every tensor with a dynamic batch axis ``B``."""
    inputs, outputs = io_names or (list(sig.MODEL_SIGNATURES[model][0]),
                                   list(sig.MODEL_SIGNATURES[model][1]))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the TorchScript exporter's deprecation notice
        torch.onnx.export(
            module.eval(), tuple(example[n] for n in inputs),
            # torch's stub omits the file-like objects it accepts
            path if isinstance(path, io.BytesIO) else str(path),  # type: ignore[arg-type]
            input_names=inputs, output_names=outputs,
            dynamic_axes={n: {0: sig.B} for n in inputs + outputs}, opset_version=OPSET,
            dynamo=False,
        )


def check_network(net: CADENetwork) -> None:
    """``ValueError`` unless the network has the bundle contract's sizes."""
    if net.obs_dim != OBS_DIM or tuple(net.action_nvec) != (3, 3, 3, 3) or net.hidden != (
        mf.GRU_HIDDEN
    ):
        raise ValueError(
            f"the bundle contract needs a 16x16 observation, action nvec [3,3,3,3] and GRU "
            f"hidden {mf.GRU_HIDDEN}; this checkpoint has obs {list(net.obs_shape)}, nvec "
            f"{list(net.action_nvec)}, hidden {net.hidden} (a CliffCircular network?)"
        )


# --- recorded inputs -------------------------------------------------------------------------


def _river_like(rng: np.random.Generator, n: int) -> np.ndarray:
    """Binary 16x16 grids of a curved band of water (centre, width and bend vary)."""
    rows, cols = np.mgrid[0:16, 0:16]
    out = np.zeros((n, 16, 16), np.float32)
    for i in range(n):
        centre = rng.uniform(2, 14) + rng.uniform(-0.4, 0.4) * (rows - 15) + rng.uniform(
            -0.03, 0.03) * (rows - 15) ** 2
        out[i] = np.abs(cols - centre) < rng.uniform(1.0, 6.0)
    return out.reshape(n, OBS_DIM)


@torch.no_grad()
def record_inputs(net: CADENetwork, rows: int = RECORD_ROWS, seed: int = 0
                  ) -> dict[str, np.ndarray]:
    """Inputs for the parity check, keyed ``"<model>/<input>"`` (the ``check.npz`` layout).

    Observations: river-like bands, random cells, all-dry / all-water, and SDM rollouts of
    those (soft values and 0.5 fill: what the shield feeds back). Actions: random, the first
    one the no-op. GRU states: those the network reaches running over the observations.
    """
    rng = np.random.default_rng(seed)
    q = rows // 4
    base = np.concatenate([
        _river_like(rng, q),
        (rng.random((q, OBS_DIM)) < rng.uniform(0.2, 0.8, (q, 1))).astype(np.float32),
        np.zeros((1, OBS_DIM), np.float32), np.ones((1, OBS_DIM), np.float32),
    ])
    actions = rng.integers(0, 3, size=(rows, 4))
    actions[0] = NOOP
    act = one_hot(actions)
    n_roll = rows - len(base)
    if n_roll < 1 or n_roll > len(base):
        raise ValueError(f"rows must be between {len(base) + 1} and {2 * len(base)}, got {rows}")
    cur = torch.from_numpy(base[:n_roll])
    for _ in range(ROLLOUT_HORIZON):
        cur = net.sdm_predict(cur, torch.from_numpy(act[len(base):]))
    obs = np.concatenate([base, cur.numpy()]).astype(np.float32)
    prev = one_hot(np.concatenate([[NOOP], actions[:-1]]))
    _, states = net.sequence(torch.from_numpy(obs)[None], torch.from_numpy(prev)[None])
    h = np.concatenate([np.zeros((1, mf.GRU_HIDDEN), np.float32), states[0, :-1].numpy()])
    return {
        "policy/obs": obs, "policy/prev_action": prev, "policy/h": h.astype(np.float32),
        "sdm/obs": obs, "sdm/action": act,
        "cost/obs": obs,
        "imagine/obs": obs, "imagine/h": h.astype(np.float32), "imagine/action": act,
        "imagine/gumbel": rng.gumbel(size=(IMAGINE_STEPS, rows, act.shape[1])).astype(
            np.float32),
    }


@torch.no_grad()
def torch_outputs(net: CADENetwork, recorded: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The training code's outputs for the recorded inputs (same keys as ``check.npz``):
    ``policy_step``, ``sdm_predict`` / ``sdm_offsets`` and ``cost`` of the network itself,
    not the export wrappers, so parity compares the bundle with what training computes."""
    def t(key: str) -> torch.Tensor:
        return torch.from_numpy(recorded[key])

    logits, h_next = net.policy_step(t("policy/obs"), t("policy/prev_action"), t("policy/h"))
    # the shield's imagined steps (cade.export.cade.safety.imagined_costs), sampled with the noise
    obs, act, h = t("imagine/obs"), t("imagine/action"), t("imagine/h")
    costs, all_logits = [], []
    for noise in t("imagine/gumbel"):
        obs = net.sdm_predict(obs, act)
        costs.append(net.cost(obs))
        im_logits, h = net.policy_step(obs, act, h)
        all_logits.append(im_logits)
        act = action_one_hot(sample_with_noise(im_logits, noise, net.action_nvec),
                             net.action_nvec)
    return {
        "imagine/next_obs": obs.numpy(), "imagine/cost": torch.stack(costs).numpy(),
        "imagine/next_action": act.numpy(), "imagine/h_next": h.numpy(),
        "imagine/logits": torch.stack(all_logits).numpy(),
        "policy/logits": logits.numpy(), "policy/h_next": h_next.numpy(),
        "sdm/next_obs": net.sdm_predict(t("sdm/obs"), t("sdm/action")).numpy(),
        "sdm/offsets": net.sdm_offsets(t("sdm/obs"), t("sdm/action")).numpy(),
        "cost/cost": net.cost(t("cost/obs")).numpy(),
    }


# --- manifest content ------------------------------------------------------------------------


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("cade")
    except PackageNotFoundError:
        return "0+unknown"


WORLD_ENV_IDS = {"river": "RiverFollow-v0", "cliff": "CliffCircular-v1"}
"""``cade-train`` world names -> Gymnasium ids recorded in the manifest."""
WORLD_ALTITUDE_ENVELOPES = {"river": (ALTITUDE_ENVELOPE.min_m, ALTITUDE_ENVELOPE.max_m)}
"""``cade-train`` world -> the altitude envelope its shield enforces by rule (the world's own
limits: below ``MIN_ALTITUDE_M`` or above ``MAX_ALTITUDE_M`` ends a river episode)."""
WORLD_WATER_RULES = {"river": {"frames": DEFAULT_FRAMES, "camera": asdict(Camera().model)}}
"""``cade-train`` world -> the water rule its shield enforces (the river: a waypoint off the
water ends an episode, and its camera shows the water)."""


def training_info(ckpt: dict[str, Any], **override: Any) -> mf.TrainingInfo:
    """Manifest training section from a ``cade-train`` checkpoint's ``config`` and ``metrics``
    (``override`` wins; only numeric metrics are kept)."""
    cfg = dict(ckpt.get("config") or {})
    metrics = {k: float(v) for k, v in dict(ckpt.get("metrics") or {}).items()
               if isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)}
    world = str(cfg.get("world", "unknown"))
    fields = {
        "env": WORLD_ENV_IDS.get(world, world),
        "difficulty": str(cfg.get("difficulty", "unknown")),
        "method": str(cfg.get("method", "unknown")),
        "steps": int(dict(ckpt.get("train_state") or {}).get("steps",
                                                             cfg.get("total_steps", 0))),
        "seed": int(cfg.get("seed", 0)),
        "metrics": metrics,
    }
    fields.update({k: v for k, v in override.items() if v is not None})
    return mf.TrainingInfo(**fields)


def interim_from(ckpt: dict[str, Any]) -> mf.Interim:
    """Interim flag from the checkpoint: its config's ``interim_note`` (written by
    ``cade-export default-bundle`` for the behaviour-cloned stand-in) marks it interim."""
    note = (ckpt.get("config") or {}).get("interim_note")
    return mf.Interim(is_interim=True, note=str(note)) if note else mf.Interim()


def shield_defaults(ckpt: dict[str, Any], **override: Any) -> mf.ShieldParams:
    """The shield parameters the checkpoint trained with: its config's ``shield`` section
    (``cade-train`` records its safety layer's :class:`cade.manifest.ShieldParams` there, the
    discount being the run's ``gamma``); for a config without one, its ``safety_*`` keys and
    ``gamma``. ``override`` (not None values) wins; missing keys keep the schema's defaults.
    A world with known altitude limits (:data:`WORLD_ALTITUDE_ENVELOPES`: the river) gets them
    as the altitude envelope, and a world whose camera shows where it may fly
    (:data:`WORLD_WATER_RULES`: the river) the water rule, unless the section sets them.
    ``ValueError`` when the result is out of the manifest's bounds."""
    cfg = dict(ckpt.get("config") or {})
    kw = mf.ShieldParams().model_dump()
    if isinstance(cfg.get("shield"), dict):
        kw.update(cfg["shield"])
    else:
        kw.update({f: cfg[f"safety_{f}"] for f in kw if f"safety_{f}" in cfg})
        if "gamma" in cfg:
            kw["discount"] = cfg["gamma"]
    if kw.get("altitude_envelope_m") is None:
        kw["altitude_envelope_m"] = WORLD_ALTITUDE_ENVELOPES.get(str(cfg.get("world")))
    if kw.get("water_rule") is None:
        kw["water_rule"] = WORLD_WATER_RULES.get(str(cfg.get("world")))
    kw.update({k: v for k, v in override.items() if v is not None})
    return mf.ShieldParams(**kw)


def step_sizes(ckpt: dict[str, Any]) -> StepSizes:
    """Step sizes the policy trained with: the defaults and ``env_kwargs.block_backward``."""
    env_kwargs = dict((ckpt.get("config") or {}).get("env_kwargs") or {})
    return StepSizes(block_backward=bool(env_kwargs.get("block_backward", False)))


def segmenter_spec(metrics: dict[str, Any]) -> mf.SegmenterSpec:
    """Manifest segmenter section from the metrics ``cade-export segmenter`` wrote: what it was
    trained on, and its mean pixel IoU on the real test split when it had one (else on the
    held-out renders)."""
    trained_on = metrics.get("trained_on")
    for name in ("real_test", "heldout_renders"):
        iou = (metrics.get(name) or {}).get("pixel_iou")
        if iou is not None:
            trained_on = {**(trained_on or {}), "heldout_iou_measured_on": name}
            return mf.SegmenterSpec(resize="area", heldout_iou=float(iou), trained_on=trained_on)
    iou = (metrics.get("heldout") or {}).get("iou")  # metrics of older segmenter runs
    return mf.SegmenterSpec(resize="area", heldout_iou=None if iou is None else float(iou),
                            trained_on=trained_on)


# --- export ----------------------------------------------------------------------------------


@dataclass
class SegmenterSource:
    """Where the bundle's segmenter comes from: a checkpoint (parity recorded), an ONNX file
    (copied; its ``metrics.json`` sibling, if present, gives the IoU and provenance), or
    another bundle (its segmenter, manifest section and recorded check entries)."""

    checkpoint: Path | None = None
    onnx: Path | None = None
    bundle: Path | None = None


def export_bundle(
    checkpoint: str | Path,
    out: str | Path,
    *,
    segmenter: SegmenterSource | None = None,
    steps: StepSizes | None = None,
    shield: mf.ShieldParams | None = None,
    interim: mf.Interim | None = None,
    training_override: dict[str, Any] | None = None,
    archive: bool = False,
    created: str | None = None,
) -> Path:
    """Export a checkpoint to a bundle directory ``out`` (and ``out.tar.gz`` with ``archive``).

    Raises ``ValueError`` for a bad checkpoint or segmenter, and checks the written bundle
    with :func:`parity_report` (``RuntimeError`` if any output differs by more than 1e-4).
    Returns the bundle directory (or the archive).
    """
    net, ckpt = load_checkpoint(checkpoint)
    check_network(net)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    recorded = record_inputs(net)
    expected = torch_outputs(net, recorded)
    files: dict[str, bytes | str | Path] = {}
    for model, graph in GRAPHS.items():
        example = {k.split("/", 1)[1]: torch.from_numpy(v[:2]) for k, v in recorded.items()
                   if k.startswith(model + "/")}
        export_onnx(graph(net), model, example, out / f"{model}.onnx")
        files[f"{model}.onnx"] = out / f"{model}.onnx"
    example = {n: torch.from_numpy(recorded[f"imagine/{n}"][:2]) for n in ("obs", "h", "action")}
    example["gumbel"] = torch.from_numpy(recorded["imagine/gumbel"][0, :2])
    export_imagine(net, example, out / "imagine.onnx")
    files["imagine.onnx"] = out / "imagine.onnx"
    seg_spec = None
    if segmenter is not None and segmenter.bundle is not None:  # another bundle's segmenter
        seg_spec, seg_recorded, seg_files = _bundle_segmenter(segmenter.bundle)
        files.update(seg_files)
        recorded.update(seg_recorded)
    elif segmenter is not None:
        seg_spec, seg_recorded = _add_segmenter(segmenter, out)
        files["segmenter.onnx"] = out / "segmenter.onnx"
        recorded.update(seg_recorded)
    files[rb.CHECK_NAME] = npz_bytes({**recorded, **expected})
    manifest = mf.build_manifest(
        producer=mf.Producer(name=PRODUCER, version=_version()),
        training=training_info(ckpt, **(training_override or {})),
        step_sizes=steps or step_sizes(ckpt),
        sdm=mf.SdmSpec(padding=net.sdm_padding),
        shield=shield or shield_defaults(ckpt),
        segmenter=seg_spec,
        interim=interim or interim_from(ckpt),
        created=created,
    )
    rbw.write_bundle(out, files, manifest)
    report = parity_report(out, checkpoint)
    if not report.ok:
        raise RuntimeError("exported bundle fails the parity check:\n" + report.text())
    if archive:
        return make_archive(out)
    return out


def _add_segmenter(src: SegmenterSource, out: Path
                   ) -> tuple[mf.SegmenterSpec, dict[str, np.ndarray]]:
    from cade.export import segmenter as seg

    if (src.checkpoint is None) == (src.onnx is None):
        raise ValueError("give exactly one of a segmenter checkpoint or a segmenter ONNX file")
    recorded: dict[str, np.ndarray] = {}
    if src.checkpoint is not None:
        model, metrics = seg.load_checkpoint(src.checkpoint)
        seg.export_onnx(model, out / "segmenter.onnx")
        rgb = segmenter_frames()
        with torch.no_grad():
            recorded = {"segmenter/rgb": rgb,
                        "segmenter/water_prob": model(torch.from_numpy(rgb)).numpy()}
    else:
        assert src.onnx is not None  # exactly one of the two (checked above)
        path = Path(src.onnx)
        if not path.is_file():
            raise ValueError(f"segmenter ONNX {path} does not exist")
        data = path.read_bytes()
        (out / "segmenter.onnx").write_bytes(data)
        metrics = seg.sibling_metrics(path)
    try:
        sig.check_signature("segmenter", rb.make_session(out / "segmenter.onnx"))
    except rb.BundleError as e:
        raise ValueError(f"segmenter does not fit the bundle contract: {e}") from None
    return segmenter_spec(metrics), recorded


def replace_segmenter(bundle_dir: str | Path, segmenter: SegmenterSource) -> Path:
    """Put a (new) segmenter into an existing bundle directory, keeping every other model:
    ``segmenter.onnx``, the manifest's segmenter section (what it was trained on, its IoU) and
    the recorded segmenter inputs/outputs in ``check.npz`` are replaced, the hashes rewritten,
    and the bundle checked (``RuntimeError`` if the check fails)."""
    out = Path(bundle_dir)
    bundle = rb.load_bundle(out)
    files: dict[str, bytes | str | Path] = {
        name: (out / name).read_bytes() for name in bundle.manifest.files
        if name not in (rb.CHECK_NAME, "segmenter.onnx", rb.INT8_NAME)}
    if segmenter.bundle is not None:
        seg_spec, seg_recorded, seg_files = _bundle_segmenter(segmenter.bundle)
        files.update(seg_files)
    else:
        with tempfile.TemporaryDirectory(prefix="cade-seg-") as tmp:
            seg_spec, seg_recorded = _add_segmenter(segmenter, Path(tmp))
            files["segmenter.onnx"] = (Path(tmp) / "segmenter.onnx").read_bytes()
    if rb.CHECK_NAME in bundle.manifest.files or seg_recorded:  # a twin needs its frames
        recorded = {k: v for k, v in rb.recorded_frames(out, bundle.manifest).items()
                    if not k.startswith("segmenter/")}
        recorded.update(seg_recorded)
        files[rb.CHECK_NAME] = npz_bytes(recorded)
    manifest = bundle.manifest.model_copy(update={"segmenter": seg_spec})
    rbw.write_bundle(out, files, manifest)
    if rb.INT8_NAME in bundle.manifest.files and rb.INT8_NAME not in files:
        (out / rb.INT8_NAME).unlink()  # the replaced segmenter's twin goes with it
        log.warning("%s: %s was made from the segmenter being replaced and is removed; "
                    "`cade-export quantize-segmenter` makes one for the new one", out,
                    rb.INT8_NAME)
    report = rbc.check_bundle(out)
    if not report.ok:
        raise RuntimeError("bundle with the new segmenter fails its check:\n" + report.text())
    return out


def set_water_rule(bundle_dir: str | Path, frames: int | None) -> Path:
    """Turn the shield's water rule of an existing bundle directory on (``frames`` remembered,
    the camera the manifest already names, else the RiverFollow camera) or off (None),
    keeping every model: the manifest is rewritten with its hashes and the bundle checked
    (``RuntimeError`` if the check fails). Bundles made before the rule get it this way."""
    out = Path(bundle_dir)
    bundle = rb.load_bundle(out)
    files: dict[str, bytes | str | Path] = {name: (out / name).read_bytes()
                                            for name in bundle.manifest.files}
    shield = bundle.manifest.shield
    water = None
    if frames is not None:
        camera = (shield.water_rule.camera.model_dump() if shield.water_rule is not None
                  else WORLD_WATER_RULES["river"]["camera"])
        water = {"frames": frames, "camera": camera}
    params = mf.ShieldParams(**{**shield.model_dump(), "water_rule": water})
    rbw.write_bundle(out, files, bundle.manifest.model_copy(update={"shield": params}))
    report = rbc.check_bundle(out)
    if not report.ok:
        raise RuntimeError("bundle with the new water rule fails its check:\n" + report.text())
    return out


def _bundle_segmenter(path: Path) -> tuple[mf.SegmenterSpec, dict[str, np.ndarray],
                                           dict[str, bytes]]:
    """Another bundle's segmenter: its manifest section, recorded check entries and ONNX files
    (``segmenter.onnx`` and, when it has one, its 8-bit twin)."""
    src = rb.load_bundle(path)
    if not src.has_segmenter or src.manifest.segmenter is None:
        raise ValueError(f"{path}: bundle has no segmenter")
    recorded = {k: v for k, v in rb.recorded_frames(src.root, src.manifest).items()
                if k.startswith("segmenter/")}
    names = ["segmenter.onnx"] + ([rb.INT8_NAME] if rb.INT8_NAME in src.manifest.files else [])
    return src.manifest.segmenter, recorded, {n: (src.root / n).read_bytes() for n in names}


def npz_bytes(arrays: dict[str, np.ndarray]) -> bytes:
    """``arrays`` as the bytes of a compressed ``.npz`` (``check.npz``)."""
    buf = io.BytesIO()
    # numpy's stub types **kwds against its keyword options (allow_pickle)
    np.savez_compressed(buf, **arrays)  # type: ignore[arg-type]
    return buf.getvalue()


def segmenter_frames() -> np.ndarray:
    """Realistic renders (render set 999) as recorded segmenter inputs ``[N,3,128,128]``."""
    from cade.export.segmenter_data import model_input, render_chunk

    return model_input(render_chunk(999, 0, RECORD_SEGMENTER_FRAMES)[0])


def make_archive(directory: Path) -> Path:
    """``DIR`` -> ``DIR.tar.gz`` holding ``DIR/...`` (``load_bundle`` reads it directly)."""
    path = directory.with_name(directory.name + ".tar.gz")
    with tarfile.open(path, "w:gz") as tar:
        tar.add(directory, arcname=directory.name)
    return path


# --- parity ----------------------------------------------------------------------------------


def _max_err(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.max(np.abs(np.asarray(a, np.float64) - np.asarray(b, np.float64))))


def _policy_reference() -> dict[str, torch.Tensor]:
    """The GRU and actor parameters of a network of the bundle contract's sizes: the names
    and shapes ``policy.onnx`` holds."""
    net = CADENetwork((PATCH_GRID, PATCH_GRID), ACTION_NVEC, mf.GRU_HIDDEN)
    return {k: v for k, v in net.state_dict().items() if k.startswith(("gru.", "actor."))}


POLICY_PARAMETERS = tuple(_policy_reference())
"""The policy's parameters (:class:`CADENetwork` names) that ``policy.onnx`` holds."""


def policy_parameters(bundle_dir: str | Path) -> dict[str, np.ndarray]:
    """The GRU and actor weights of a bundle's ``policy.onnx`` as :class:`CADENetwork`
    parameters (:data:`POLICY_PARAMETERS`): the exporter keeps the module names of the biases
    and the actor's weights; the GRU's two weight matrices go in transposed under generated
    names, found by their shapes. ``ValueError`` when the graph does not hold them (not this
    exporter's policy of the bundle contract's sizes)."""
    import onnx
    from onnx import numpy_helper

    path = Path(bundle_dir) / "policy.onnx"
    try:
        graph = onnx.load(str(path)).graph
    except Exception as exc:  # onnx raises several types for a corrupt file
        raise ValueError(f"{path}: not an ONNX model ({exc})") from exc
    arrays = {i.name: numpy_helper.to_array(i) for i in graph.initializer}
    reference = _policy_reference()
    out = {k.removeprefix("net."): v for k, v in arrays.items()
           if k.startswith("net.") and k.removeprefix("net.") in reference}
    for name in ("gru.weight_ih_l0", "gru.weight_hh_l0"):
        transposed = tuple(reference[name].shape[::-1])
        found = [v for k, v in arrays.items() if not k.startswith("net.")
                 and v.shape == transposed]
        if len(found) == 1:
            out[name] = found[0].T
    missing = [k for k, v in reference.items()
               if k not in out or out[k].shape != tuple(v.shape)]
    if missing:
        raise ValueError(f"{path}: no {', '.join(missing)} in the graph (not a policy of this "
                         "exporter with the bundle contract's sizes)")
    return out


def parity_report(bundle_path: str | Path, checkpoint_path: str | Path) -> rbc.CheckReport:
    """Bundle vs training code, on the bundle's recorded inputs (``check.npz``; regenerated from
    the checkpoint when the bundle has none).

    Items: every ONNX output vs torch (max abs error <= :data:`TOLERANCE`); the runtime shield's
    numpy warp of the ONNX ``offsets`` vs torch ``sdm_predict``; the segmenter (when present)
    vs its recorded torch output.
    """
    report = rbc.CheckReport(f"{bundle_path} vs {checkpoint_path}")
    try:
        bundle = rb.load_bundle(bundle_path)
    except rb.BundleError as e:
        report.add("load", False, str(e))
        return report
    try:
        net, _ = load_checkpoint(checkpoint_path)
        check_network(net)
    except ValueError as e:
        report.add("checkpoint", False, str(e))
        return report
    m = bundle.manifest
    if m.sdm.padding != net.sdm_padding:
        report.add("sdm padding", False, f"manifest says {m.sdm.padding!r}, checkpoint "
                   f"{net.sdm_padding!r}")
    recorded = rb.recorded_frames(bundle.root, m)
    source = "recorded inputs (check.npz)"
    if not all(k in recorded for k in record_inputs_keys()):
        recorded.update(record_inputs(net))
        source = "inputs generated from the checkpoint"
    expected = torch_outputs(net, recorded)
    onnx_out: dict[str, np.ndarray] = {}
    for model in MODELS:
        inputs, outputs = sig.MODEL_SIGNATURES[model]
        sess = bundle.sessions.get(model)
        if sess is None:  # imagine.onnx is optional (bundles from before it existed)
            report.add(f"{model} onnx vs torch", True, f"{model}.onnx not in the bundle")
            continue
        res = sess.run(list(outputs), {n: recorded[f"{model}/{n}"] for n in inputs})
        errs = {}
        for name, value in zip(outputs, res, strict=True):
            onnx_out[f"{model}/{name}"] = value
            errs[name] = _max_err(value, expected[f"{model}/{name}"])
        ok = all(e <= TOLERANCE for e in errs.values())
        rows = len(recorded[f"{model}/{next(iter(inputs))}"])
        report.add(f"{model} onnx vs torch", ok, ", ".join(
            f"{k} max|err| {v:.1e}" for k, v in errs.items()) + f" ({rows} rows, {source})")
    obs = recorded["sdm/obs"]
    numpy_pred = warp_grids(obs, onnx_out["sdm/offsets"], padding=m.sdm.padding,
                                   fill_value=m.sdm.fill_value)
    with torch.no_grad():
        torch_pred = net.sdm_predict(torch.from_numpy(obs),
                                     torch.from_numpy(recorded["sdm/action"])).numpy()
    err = _max_err(numpy_pred, torch_pred)
    report.add("shield numpy warp vs torch sdm_predict", err <= TOLERANCE,
               f"max|err| {err:.1e} ({len(obs)} rows)")
    if bundle.has_segmenter and "segmenter/rgb" in recorded:
        got = bundle.sessions["segmenter"].run(["water_prob"], {"rgb": recorded["segmenter/rgb"]})
        err = _max_err(got[0], recorded["segmenter/water_prob"])
        report.add("segmenter onnx vs recorded torch", err <= TOLERANCE, f"max|err| {err:.1e}")
    return report


def record_inputs_keys() -> list[str]:
    return [f"{m}/{n}" for m in MODELS for n in sig.MODEL_SIGNATURES[m][0]]

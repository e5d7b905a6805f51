"""Checkpoint -> ONNX model bundle, and the parity checks that prove the bundle equals the
training code.

* :func:`export_bundle` exports ``policy.onnx`` (one GRU step + actor), ``sdm.onnx`` (corner
  offsets and the kornia homography warp inside the graph) and ``cost.onnx`` from a
  ``cade-checkpoint/1`` file, optionally adds ``segmenter.onnx``, records inputs and the torch
  outputs for them in ``check.npz``, and writes everything with :func:`runtime.bundle.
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
import json
import tarfile
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

import runtime.bundle as rb
from export.cade.network import SDM_FILL_VALUE, CADENetwork, load_checkpoint
from runtime.contract import NOOP, OBS_DIM, StepSizes, one_hot
from shield.warp import warp_grids

PRODUCER = "cade-export"
OPSET = 17
TOLERANCE = rb.CHECK_TOLERANCE
"""Max abs error between ONNX and torch on the recorded inputs (DESIGN §3)."""
RECORD_ROWS = 48
"""Recorded input rows per model in ``check.npz``."""
RECORD_SEGMENTER_FRAMES = 2
"""Recorded RGB frames for the segmenter (kept small: the default bundle ships them)."""
ROLLOUT_HORIZON = 3
"""Part of the recorded observations are SDM rollouts of this many steps (what the shield
feeds the SDM and cost models: soft values, 0.5 fill)."""


# --- ONNX wrappers ---------------------------------------------------------------------------


class PolicyGraph(nn.Module):
    """``(obs, prev_action, h) -> (logits, h_next)``: :meth:`CADENetwork.policy_step`."""

    def __init__(self, net: CADENetwork) -> None:
        super().__init__()
        self.net = net

    def forward(self, obs: torch.Tensor, prev_action: torch.Tensor, h: torch.Tensor
                ) -> tuple[torch.Tensor, torch.Tensor]:
        return self.net.policy_step(obs, prev_action, h)


def closed_form_warp(grid: torch.Tensor, offsets: torch.Tensor, padding: str,
                     fill_value: float) -> torch.Tensor:
    """The SDM warp of :meth:`CADENetwork.warp` (``export.cade.network`` docstring) in a form
    that exports to a small ONNX graph: ``grid[B,1,R,C]``, ``offsets[B,8]`` -> ``[B,1,R,C]``.

    Why not export ``CADENetwork.warp`` itself: kornia's 8x8 solve and its helpers export to
    ~800 nodes that cost ~1.1 ms per call in onnxruntime (per-node overhead), and onnxruntime
    runs the whole graph even when only ``offsets`` is requested, so every shield step would
    pay it. Here the homography is the closed-form unit-square-to-quad map (Heckbert), its
    inverse the adjugate, and the bilinear sample four gathers (:func:`_bilinear`): the same
    transform, so the parity check holds it to the training warp within 1e-4.
    """
    rows, cols = grid.shape[-2:]
    unit = torch.tensor([0.0, 0.0, 1.0, 0.0, 1.0, 1.0, 0.0, 1.0])  # corners (x, y) in [0, 1]
    scale = torch.tensor([cols - 1.0, rows - 1.0] * 4)
    # destination corners in unit coordinates
    x0, y0, x1, y1, x2, y2, x3, y3 = (unit + offsets / scale).unbind(-1)
    sx, sy = x0 - x1 + x2 - x3, y0 - y1 + y2 - y3
    dx1, dx2, dy1, dy2 = x1 - x2, x3 - x2, y1 - y2, y3 - y2
    den = dx1 * dy2 - dx2 * dy1
    g = (sx * dy2 - dx2 * sy) / den
    h = (dx1 * sy - sx * dy1) / den
    a, bb, c = x1 - x0 + g * x1, x3 - x0 + h * x3, x0
    d, e, f = y1 - y0 + g * y1, y3 - y0 + h * y3, y0
    # inverse (up to scale) of [[a, bb, c], [d, e, f], [g, h, 1]]: destination -> source
    inv = torch.stack([e - f * h, c * h - bb, bb * f - c * e,
                       f * g - d, a - c * g, c * d - a * f,
                       d * h - e * g, bb * g - a * h, a * e - bb * d], dim=-1).view(-1, 3, 3)
    v, u = torch.meshgrid(torch.linspace(0.0, 1.0, rows), torch.linspace(0.0, 1.0, cols),
                          indexing="ij")
    pts = torch.stack([u.reshape(-1), v.reshape(-1), torch.ones(rows * cols)])  # [3, R*C]
    src = inv @ pts  # [B, 3, R*C]
    sx = src[:, 0] / src[:, 2] * (cols - 1.0)  # source pixel coordinates
    sy = src[:, 1] / src[:, 2] * (rows - 1.0)
    # degenerate quads: a NaN coordinate reads outside (fill) / the corner (border)
    sx = torch.where(torch.isnan(sx), torch.full_like(sx, -2.0), sx)
    sy = torch.where(torch.isnan(sy), torch.full_like(sy, -2.0), sy)
    return _bilinear(grid, sx, sy, padding, fill_value).view(-1, 1, rows, cols)


def _bilinear(grid: torch.Tensor, sx: torch.Tensor, sy: torch.Tensor, padding: str,
              fill_value: float) -> torch.Tensor:
    """Bilinear sample of ``grid[B,1,R,C]`` at pixel coordinates ``sx, sy [B,N]`` (centres at
    integers, ``align_corners=True``) with four gathers: about half the time of onnxruntime's
    ``GridSample``. ``"fill"``: neighbours outside the grid read ``fill_value`` (a ring of
    fill around the grid, coordinates clamped into it, as ``shield/warp.py``); ``"border"``:
    coordinates clamped into the grid."""
    rows, cols = grid.shape[-2:]
    if padding == "border":
        src, w = grid.reshape(-1, rows * cols), cols
        sx, sy = sx.clamp(0.0, cols - 1.0), sy.clamp(0.0, rows - 1.0)
        x0, y0 = sx.floor().clamp(max=cols - 2.0), sy.floor().clamp(max=rows - 2.0)
    else:
        src = F.pad(grid - fill_value, (1, 1, 1, 1)).reshape(-1, (rows + 2) * (cols + 2))
        w = cols + 2
        sx, sy = (sx + 1.0).clamp(0.0, cols + 1.0), (sy + 1.0).clamp(0.0, rows + 1.0)
        x0, y0 = sx.floor().clamp(max=float(cols)), sy.floor().clamp(max=float(rows))
    fx, fy = sx - x0, sy - y0
    i = (y0 * w + x0).long()
    v00, v01 = src.gather(1, i), src.gather(1, i + 1)
    v10, v11 = src.gather(1, i + w), src.gather(1, i + w + 1)
    top = v00 + fx * (v01 - v00)
    out = top + fy * (v10 + fx * (v11 - v10) - top)
    return out if padding == "border" else out + fill_value


class SdmGraph(nn.Module):
    """``(obs, action) -> (next_obs, offsets)``: the SDM's offsets and their warp
    (:func:`closed_form_warp`, equal to :meth:`CADENetwork.sdm_predict`)."""

    def __init__(self, net: CADENetwork) -> None:
        super().__init__()
        self.net = net

    def forward(self, obs: torch.Tensor, action: torch.Tensor
                ) -> tuple[torch.Tensor, torch.Tensor]:
        offsets = self.net.sdm_offsets(obs, action)
        rows, cols = self.net.obs_shape
        grid = obs.view(-1, 1, rows, cols)
        nxt = closed_form_warp(grid, offsets, self.net.sdm_padding, SDM_FILL_VALUE)
        return nxt.reshape(-1, rows * cols), offsets


class CostGraph(nn.Module):
    """``obs -> cost``: :meth:`CADENetwork.cost`."""

    def __init__(self, net: CADENetwork) -> None:
        super().__init__()
        self.net = net

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.net.cost(obs)


GRAPHS: dict[str, type[nn.Module]] = {"policy": PolicyGraph, "sdm": SdmGraph, "cost": CostGraph}


def export_onnx(module: nn.Module, model: str, example: dict[str, torch.Tensor], path: Path
                ) -> None:
    """Export ``module`` under the names of ``runtime.bundle.MODEL_SIGNATURES[model]``, every
    tensor with a dynamic batch axis ``B``."""
    inputs, outputs = rb.MODEL_SIGNATURES[model]
    names = list(inputs) + list(outputs)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the TorchScript exporter's deprecation notice
        torch.onnx.export(
            module.eval(), tuple(example[n] for n in inputs), str(path),
            input_names=list(inputs), output_names=list(outputs),
            dynamic_axes={n: {0: rb.B} for n in names}, opset_version=OPSET, dynamo=False,
        )


def check_network(net: CADENetwork) -> None:
    """``ValueError`` unless the network has the bundle contract's sizes."""
    if net.obs_dim != OBS_DIM or tuple(net.action_nvec) != (3, 3, 3, 3) or net.hidden != (
        rb.GRU_HIDDEN
    ):
        raise ValueError(
            f"the bundle contract needs a 16x16 observation, action nvec [3,3,3,3] and GRU "
            f"hidden {rb.GRU_HIDDEN}; this checkpoint has obs {list(net.obs_shape)}, nvec "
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
    h = np.concatenate([np.zeros((1, rb.GRU_HIDDEN), np.float32), states[0, :-1].numpy()])
    return {
        "policy/obs": obs, "policy/prev_action": prev, "policy/h": h.astype(np.float32),
        "sdm/obs": obs, "sdm/action": act,
        "cost/obs": obs,
    }


@torch.no_grad()
def torch_outputs(net: CADENetwork, recorded: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The training code's outputs for the recorded inputs (same keys as ``check.npz``):
    ``policy_step``, ``sdm_predict`` / ``sdm_offsets`` and ``cost`` of the network itself,
    not the export wrappers, so parity compares the bundle with what training computes."""
    def t(key: str) -> torch.Tensor:
        return torch.from_numpy(recorded[key])

    logits, h_next = net.policy_step(t("policy/obs"), t("policy/prev_action"), t("policy/h"))
    return {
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


def training_info(ckpt: dict[str, Any], **override: Any) -> rb.TrainingInfo:
    """Manifest training section from a ``cade-train`` checkpoint's ``config`` and ``metrics``
    (``override`` wins; only numeric metrics are kept)."""
    cfg = dict(ckpt.get("config") or {})
    metrics = {k: float(v) for k, v in dict(ckpt.get("metrics") or {}).items()
               if isinstance(v, int | float) and not isinstance(v, bool)}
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
    return rb.TrainingInfo(**fields)


def interim_from(ckpt: dict[str, Any]) -> rb.Interim:
    """Interim flag from the checkpoint: its config's ``interim_note`` (written by
    ``cade-export default-bundle`` for the behaviour-cloned stand-in) marks it interim."""
    note = (ckpt.get("config") or {}).get("interim_note")
    return rb.Interim(True, str(note)) if note else rb.Interim()


def shield_defaults(ckpt: dict[str, Any], **override: Any) -> rb.ShieldDefaults:
    """Manifest shield defaults from the checkpoint's ``safety_*`` config keys (the safety layer
    it trained with); ``override`` (not None values) wins; missing keys keep the schema's."""
    cfg = dict(ckpt.get("config") or {})
    base = rb.ShieldDefaults()
    kw = {f: cfg.get(f"safety_{f}", getattr(base, f)) for f in base.__dataclass_fields__}
    kw.update({k: v for k, v in override.items() if v is not None})
    return rb.ShieldDefaults(**kw)


def step_sizes(ckpt: dict[str, Any]) -> StepSizes:
    """Step sizes the policy trained with: the defaults and ``env_kwargs.block_backward``."""
    env_kwargs = dict((ckpt.get("config") or {}).get("env_kwargs") or {})
    return StepSizes(block_backward=bool(env_kwargs.get("block_backward", False)))


def segmenter_spec(metrics: dict[str, Any]) -> rb.SegmenterSpec:
    """Manifest segmenter section; the IoU is the held-out IoU that training measured."""
    iou = (metrics.get("heldout") or {}).get("iou")
    return rb.SegmenterSpec(resize="area", heldout_iou=None if iou is None else float(iou))


# --- export ----------------------------------------------------------------------------------


@dataclass
class SegmenterSource:
    """Where the bundle's segmenter comes from: a checkpoint (parity recorded) or an ONNX file
    (copied; its ``metrics.json`` sibling, if present, gives the IoU)."""

    checkpoint: Path | None = None
    onnx: Path | None = None


def export_bundle(
    checkpoint: str | Path,
    out: str | Path,
    *,
    segmenter: SegmenterSource | None = None,
    steps: StepSizes | None = None,
    shield: rb.ShieldDefaults | None = None,
    interim: rb.Interim | None = None,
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
    seg_spec = None
    if segmenter is not None:
        seg_spec, seg_recorded = _add_segmenter(segmenter, out)
        files["segmenter.onnx"] = out / "segmenter.onnx"
        recorded.update(seg_recorded)
    buf = io.BytesIO()
    np.savez_compressed(buf, **recorded, **expected)
    files[rb.CHECK_NAME] = buf.getvalue()
    manifest = rb.build_manifest(
        producer=rb.Producer(PRODUCER, _version()),
        training=training_info(ckpt, **(training_override or {})),
        step_sizes=steps or step_sizes(ckpt),
        sdm=rb.SdmSpec(padding=net.sdm_padding),
        shield=shield or shield_defaults(ckpt),
        segmenter=seg_spec,
        interim=interim or interim_from(ckpt),
        created=created,
    )
    rb.write_bundle(out, files, manifest)
    report = parity_report(out, checkpoint)
    if not report.ok:
        raise RuntimeError("exported bundle fails the parity check:\n" + report.text())
    if archive:
        return make_archive(out)
    return out


def _add_segmenter(src: SegmenterSource, out: Path
                   ) -> tuple[rb.SegmenterSpec, dict[str, np.ndarray]]:
    from export import segmenter as seg

    if (src.checkpoint is None) == (src.onnx is None):
        raise ValueError("give exactly one of a segmenter checkpoint or a segmenter ONNX file")
    recorded: dict[str, np.ndarray] = {}
    if src.checkpoint is not None:
        model, metrics = seg.load_checkpoint(src.checkpoint)
        seg.export_onnx(model, out / "segmenter.onnx")
        rgb = _segmenter_frames()
        with torch.no_grad():
            recorded = {"segmenter/rgb": rgb,
                        "segmenter/water_prob": model(torch.from_numpy(rgb)).numpy()}
    else:
        path = Path(src.onnx)
        if not path.is_file():
            raise ValueError(f"segmenter ONNX {path} does not exist")
        data = path.read_bytes()
        (out / "segmenter.onnx").write_bytes(data)
        mpath = path.with_name("metrics.json")
        metrics = json.loads(mpath.read_text()) if mpath.is_file() else {}
    try:
        rb.check_signature("segmenter", rb.make_session(out / "segmenter.onnx"))
    except rb.BundleError as e:
        raise ValueError(f"segmenter does not fit the bundle contract: {e}") from None
    return segmenter_spec(metrics), recorded


def _segmenter_frames() -> np.ndarray:
    """RiverFollow renders (fixed seeds) as recorded segmenter inputs."""
    from export.segmenter import HELDOUT_SEED_BASE, render_dataset

    rgb, _ = render_dataset([HELDOUT_SEED_BASE + 999], RECORD_SEGMENTER_FRAMES, 0.0, 0.0,
                            np.random.default_rng(0), desc="record segmenter inputs")
    return rgb


def make_archive(directory: Path) -> Path:
    """``DIR`` -> ``DIR.tar.gz`` holding ``DIR/...`` (``load_bundle`` reads it directly)."""
    path = directory.with_name(directory.name + ".tar.gz")
    with tarfile.open(path, "w:gz") as tar:
        tar.add(directory, arcname=directory.name)
    return path


# --- parity ----------------------------------------------------------------------------------


def _max_err(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.max(np.abs(np.asarray(a, np.float64) - np.asarray(b, np.float64))))


def parity_report(bundle_path: str | Path, checkpoint_path: str | Path) -> rb.CheckReport:
    """Bundle vs training code, on the bundle's recorded inputs (``check.npz``; regenerated from
    the checkpoint when the bundle has none).

    Items: every ONNX output vs torch (max abs error <= :data:`TOLERANCE`); the runtime shield's
    numpy warp of the ONNX ``offsets`` vs torch ``sdm_predict``; the segmenter (when present)
    vs its recorded torch output.
    """
    report = rb.CheckReport(f"{bundle_path} vs {checkpoint_path}")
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
    recorded: dict[str, np.ndarray] = {}
    if rb.CHECK_NAME in m.files:
        with np.load(bundle.root / rb.CHECK_NAME) as z:
            recorded = {k: z[k] for k in z.files}
    source = "recorded inputs (check.npz)"
    if not all(k in recorded for k in record_inputs_keys()):
        recorded.update(record_inputs(net))
        source = "inputs generated from the checkpoint"
    expected = torch_outputs(net, recorded)
    onnx_out: dict[str, np.ndarray] = {}
    for model in GRAPHS:
        inputs, outputs = rb.MODEL_SIGNATURES[model]
        sess = bundle.sessions[model]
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
    return [f"{m}/{n}" for m in GRAPHS for n in rb.MODEL_SIGNATURES[m][0]]

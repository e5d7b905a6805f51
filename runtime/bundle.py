"""The model bundle: the one manifest schema (the exporter writes it, the runtime reads it).

A bundle is a directory, or a single ``.tar`` / ``.tar.gz`` / ``.zip`` archive of one, holding

* ``policy.onnx``  ``obs[B,256]``, ``prev_action[B,12]``, ``h[B,64]`` -> ``logits[B,12]``,
  ``h_next[B,64]``;
* ``sdm.onnx``     ``obs[B,256]``, ``action[B,12]`` -> ``offsets[B,8]`` (the four corner
  offsets) and optionally ``next_obs[B,256]`` (the warped prediction in [0, 1]). With
  ``next_obs`` the shield reads the graph's prediction and ``cade-runtime check`` verifies the
  numpy warp (``cade.shield.warp``) against it; without it the shield warps the offsets in numpy;
* ``cost.onnx``    ``obs[B,256]`` -> ``cost[B,1]``;
* ``imagine.onnx`` (optional) one step of the shield's imagined rollout, ``obs``, ``h``,
  ``action[B,12]``, Gumbel noise ``gumbel[B,12]`` -> ``next_obs``, ``cost``,
  ``next_action[B,12]``
  (one-hot, sampled from the policy at ``next_obs`` by Gumbel-max), ``h_next`` and the
  policy's ``logits`` at ``next_obs``: the three
  models above composed, so a horizon step is one onnxruntime call; ``cade-runtime check``
  holds it to the composition of the three;
* ``segmenter.onnx`` (optional) ``rgb[B,3,128,128]`` -> ``water_prob[B,1,128,128]``;
* ``check.npz`` (optional) recorded inputs and the outputs the training code produced for
  them, keyed ``"<model>/<tensor>"`` (e.g. ``"policy/obs"``, ``"policy/logits"``);
  ``cade-runtime check`` re-runs the ONNX models on them;
* ``manifest.json`` (this module's :class:`Manifest`), including the SHA-256 of every other
  file.

:func:`load_bundle` refuses a bundle whose manifest, hashes or model signatures do not match,
raising :class:`BundleError` with a message that names the problem. The module needs numpy and
onnxruntime only (no torch): the exporter imports it to write bundles.
"""

from __future__ import annotations

import hashlib
import json
import shutil
import tarfile
import tempfile
import time
import zipfile
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from datetime import UTC, datetime
from importlib.resources import files
from pathlib import Path
from typing import Any

import numpy as np
import onnxruntime as ort

from cade.contract import (
    ACTION_AXES,
    ACTION_NVEC,
    MASK_SIZE,
    OBS_DIM,
    ONE_HOT_DIM,
    PATCH_GRID,
    PATCH_WATER_FRACTION,
    WATER_PROB_THRESHOLD,
    StepSizes,
    one_hot,
)
from cade.shield.models import OrtCost, OrtImagine, OrtPolicy, OrtSdm, ShieldModels
from cade.shield.warp import GridWarper

SCHEMA_VERSION = 1
"""Schema version this code writes."""
SUPPORTED_SCHEMA_VERSIONS = (1,)
"""Schema versions this code reads."""
MANIFEST_NAME = "manifest.json"
CHECK_NAME = "check.npz"
"""Optional recorded inputs/outputs for ``cade-runtime check``."""
GRU_HIDDEN = 64
"""Size of the policy's GRU state."""
REQUIRED_MODELS = ("policy", "sdm", "cost")
OPTIONAL_MODELS = ("segmenter", "imagine")
PADDING_MODES = ("fill", "border")
SHIELD_MODES = ("sampled", "exhaustive")
SEGMENTER_RESIZE = ("area", "linear")
SDM_CORNER_ORDER = "(x=col, y=row): [[0,0],[W-1,0],[W-1,H-1],[0,H-1]]"
SDM_OFFSET_CONVENTION = (
    "offsets[B,8] = (dx0,dy0,dx1,dy1,dx2,dy2,dx3,dy3) in grid cells, added to the corners; "
    "H = perspective transform corners -> corners + offsets; next(x,y) = bilinear sample "
    "of obs at inverse(H)(x,y), align-corners pixel centres"
)
PATCH_RULE = (
    f"pixel is water when probability > {WATER_PROB_THRESHOLD}; patch is water when "
    f"> {PATCH_WATER_FRACTION:.0%} of its pixels are water; row-major"
)

B = "B"
T = "T"
"""Placeholder for the dynamic batch dimension in :data:`MODEL_SIGNATURES` (``T``: the dynamic
number of horizon steps of ``imagine``)."""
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
    "segmenter": (
        {"rgb": (B, 3, MASK_SIZE, MASK_SIZE)},
        {"water_prob": (B, 1, MASK_SIZE, MASK_SIZE)},
    ),
}
"""Input and output names and shapes of every model; all tensors are float32."""
OPTIONAL_OUTPUTS: dict[str, frozenset[str]] = {"sdm": frozenset({"next_obs"})}
"""Outputs a model may omit."""


class BundleError(Exception):
    """A bundle that cannot be used; the message says exactly what is wrong."""


# --- manifest --------------------------------------------------------------------------------


@dataclass(frozen=True)
class Producer:
    name: str
    """Tool that wrote the bundle (e.g. ``"cade-export"``)."""
    version: str
    """Its version."""


@dataclass(frozen=True)
class ObservationSpec:
    mask_size: int = MASK_SIZE
    """Side of the square water mask in pixels."""
    patch_grid: int = PATCH_GRID
    """Patches per side."""
    patch_rule: str = PATCH_RULE
    """Human-readable patchify rule (the code is ``cade.contract.patchify``)."""
    obs_dim: int = OBS_DIM
    """Length of the flat observation."""


@dataclass(frozen=True)
class ActionSpec:
    nvec: tuple[int, ...] = ACTION_NVEC
    """Choices per axis."""
    axes: tuple[str, ...] = ACTION_AXES
    """Axis order."""
    step_sizes: StepSizes = field(default_factory=StepSizes)
    """Waypoint step per axis, including ``block_backward``."""

    @property
    def block_backward(self) -> bool:
        return self.step_sizes.block_backward


@dataclass(frozen=True)
class SdmSpec:
    grid: int = PATCH_GRID
    """Side of the warped grid."""
    corner_order: str = SDM_CORNER_ORDER
    """Order of the four corners the offsets move."""
    offset_convention: str = SDM_OFFSET_CONVENTION
    """Meaning of ``offsets``."""
    padding: str = "fill"
    """``"fill"`` (vacated cells read ``fill_value``, the paper's rule) or ``"border"`` (clamp)."""
    fill_value: float = 0.5
    """Value of vacated cells in fill mode."""


@dataclass(frozen=True)
class ShieldDefaults:
    horizon: int = 1
    """Imagined steps per trajectory."""
    samples: int = 10
    """Trajectories per check (and sampled candidates)."""
    threshold: float = 0.5
    """A trajectory is safe when its discounted predicted cost is <= this."""
    discount: float = 0.99
    """Discount of predicted costs along a trajectory."""
    mode: str = "sampled"
    """Candidate first actions: ``"sampled"`` from the policy, or ``"exhaustive"`` (all 81)."""
    revert_noop: bool = False
    """Public-code quirk: execute the policy action when the safest first action is the no-op."""


@dataclass(frozen=True)
class SegmenterSpec:
    input_size: int = MASK_SIZE
    """Side of the square RGB input."""
    mean: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Per-channel (RGB) mean subtracted after scaling to [0, 1]."""
    std: tuple[float, float, float] = (1.0, 1.0, 1.0)
    """Per-channel (RGB) standard deviation divided after the mean."""
    resize: str = "area"
    """OpenCV interpolation used to resize camera frames: ``"area"`` or ``"linear"``."""
    heldout_iou: float | None = None
    """Water IoU on held-out images (None when not measured)."""


@dataclass(frozen=True)
class TrainingInfo:
    env: str
    """Training world id (e.g. ``"RiverFollow-v0"``)."""
    difficulty: str
    """``easy`` / ``medium`` / ``hard``."""
    method: str
    """Algorithm / variant name."""
    steps: int
    """Environment steps trained."""
    seed: int
    """Training seed."""
    metrics: dict[str, float] = field(default_factory=dict)
    """Evaluation metrics of the trained policy (name -> value)."""


@dataclass(frozen=True)
class Interim:
    is_interim: bool = False
    """True for a bundle that does not come from the full training budget."""
    note: str = ""
    """Why, and what it was trained with."""


@dataclass(frozen=True)
class Manifest:
    producer: Producer
    training: TrainingInfo
    files: dict[str, str]
    """File name -> SHA-256 hex digest, for every file of the bundle except the manifest."""
    created: str = ""
    """ISO-8601 UTC creation time."""
    observation: ObservationSpec = field(default_factory=ObservationSpec)
    action: ActionSpec = field(default_factory=ActionSpec)
    gru_hidden: int = GRU_HIDDEN
    sdm: SdmSpec = field(default_factory=SdmSpec)
    shield: ShieldDefaults = field(default_factory=ShieldDefaults)
    segmenter: SegmenterSpec | None = None
    """Present when the bundle ships ``segmenter.onnx``."""
    interim: Interim = field(default_factory=Interim)
    schema_version: int = SCHEMA_VERSION

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["action"]["step_sizes"] = self.action.step_sizes.to_dict()
        return _jsonable({k: d[k] for k in MANIFEST_KEY_ORDER})

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Manifest:
        """Parse a manifest dict; raises :class:`BundleError` naming the first problem."""
        if not isinstance(d, Mapping):
            raise BundleError("manifest.json: top level must be a JSON object")
        version = _req(d, "schema_version", "")
        if version not in SUPPORTED_SCHEMA_VERSIONS:
            raise BundleError(
                f"manifest.json: unsupported schema version {version} "
                f"(supported: {', '.join(map(str, SUPPORTED_SCHEMA_VERSIONS))})"
            )
        seg = _req(d, "segmenter", "")
        act = _section(d, "action")
        try:
            steps = StepSizes.from_dict(dict(_req(act, "step_sizes", "action.")))
        except (TypeError, ValueError) as e:
            raise BundleError(f"manifest.json: action.step_sizes: {e}") from None
        m = cls(
            schema_version=version,
            producer=_build(Producer, _section(d, "producer"), "producer."),
            created=str(_req(d, "created", "")),
            observation=_build(ObservationSpec, _section(d, "observation"), "observation."),
            action=ActionSpec(
                nvec=tuple(_req(act, "nvec", "action.")),
                axes=tuple(_req(act, "axes", "action.")),
                step_sizes=steps,
            ),
            gru_hidden=int(_req(d, "gru_hidden", "")),
            sdm=_build(SdmSpec, _section(d, "sdm"), "sdm."),
            shield=_build(ShieldDefaults, _section(d, "shield"), "shield."),
            segmenter=None if seg is None else _build(SegmenterSpec, _section(d, "segmenter"),
                                                      "segmenter."),
            training=_build(TrainingInfo, _section(d, "training"), "training."),
            interim=_build(Interim, _section(d, "interim"), "interim."),
            files={str(k): str(v) for k, v in _section(d, "files").items()},
        )
        m.validate()
        return m

    def validate(self) -> None:
        """Check values against the contract this runtime implements."""
        obs = self.observation
        if (obs.mask_size, obs.patch_grid, obs.obs_dim) != (MASK_SIZE, PATCH_GRID, OBS_DIM):
            raise BundleError(
                f"manifest.json: observation {obs.mask_size}px/{obs.patch_grid}x{obs.patch_grid}/"
                f"{obs.obs_dim} does not match the runtime's {MASK_SIZE}px/"
                f"{PATCH_GRID}x{PATCH_GRID}/{OBS_DIM}"
            )
        if tuple(self.action.nvec) != ACTION_NVEC or tuple(self.action.axes) != ACTION_AXES:
            raise BundleError(
                f"manifest.json: action nvec {list(self.action.nvec)} axes "
                f"{list(self.action.axes)} do not match {list(ACTION_NVEC)} {list(ACTION_AXES)}"
            )
        if self.gru_hidden != GRU_HIDDEN:
            raise BundleError(f"manifest.json: gru_hidden {self.gru_hidden} != {GRU_HIDDEN}")
        if self.sdm.padding not in PADDING_MODES:
            raise BundleError(f"manifest.json: sdm.padding {self.sdm.padding!r} not in "
                              f"{list(PADDING_MODES)}")
        s = self.shield
        if s.mode not in SHIELD_MODES:
            raise BundleError(f"manifest.json: shield.mode {s.mode!r} not in {list(SHIELD_MODES)}")
        if s.horizon < 1 or s.samples < 1 or not 0.0 < s.discount <= 1.0:
            raise BundleError("manifest.json: shield needs horizon >= 1, samples >= 1 and "
                              f"0 < discount <= 1, got {asdict(s)}")
        if self.segmenter is not None:
            if self.segmenter.input_size != MASK_SIZE:
                raise BundleError(f"manifest.json: segmenter.input_size "
                                  f"{self.segmenter.input_size} != {MASK_SIZE}")
            if self.segmenter.resize not in SEGMENTER_RESIZE:
                raise BundleError(f"manifest.json: segmenter.resize {self.segmenter.resize!r} "
                                  f"not in {list(SEGMENTER_RESIZE)}")
            if len(self.segmenter.mean) != 3 or len(self.segmenter.std) != 3 or min(
                self.segmenter.std
            ) <= 0:
                raise BundleError("manifest.json: segmenter mean/std need 3 values, std > 0")


MANIFEST_KEY_ORDER = ("schema_version", "producer", "created", "observation", "action",
                      "gru_hidden", "sdm", "shield", "segmenter", "training", "interim", "files")


def _jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_jsonable(v) for v in x]
    return x


def _req(d: Mapping[str, Any], key: str, prefix: str) -> Any:
    if key not in d:
        raise BundleError(f"manifest.json: missing key '{prefix}{key}'")
    return d[key]


def _section(d: Mapping[str, Any], key: str) -> Mapping[str, Any]:
    v = _req(d, key, "")
    if not isinstance(v, Mapping):
        raise BundleError(f"manifest.json: '{key}' must be an object, got {type(v).__name__}")
    return v


def _build(cls: type, d: Mapping[str, Any], prefix: str) -> Any:
    kwargs = {}
    for name, f in cls.__dataclass_fields__.items():
        value = _req(d, name, prefix)
        kwargs[name] = tuple(value) if isinstance(f.default, tuple) else value
    unknown = set(d) - set(cls.__dataclass_fields__)
    if unknown:
        raise BundleError(f"manifest.json: unknown keys {sorted(prefix + k for k in unknown)}")
    return cls(**kwargs)


def build_manifest(
    *,
    producer: Producer,
    training: TrainingInfo,
    step_sizes: StepSizes | None = None,
    sdm: SdmSpec | None = None,
    shield: ShieldDefaults | None = None,
    segmenter: SegmenterSpec | None = None,
    interim: Interim | None = None,
    created: str | None = None,
) -> Manifest:
    """A manifest with the contract's constants; ``files`` is filled in by :func:`write_bundle`."""
    m = Manifest(
        producer=producer,
        training=training,
        files={},
        created=created or datetime.now(UTC).isoformat(timespec="seconds"),
        action=ActionSpec(step_sizes=step_sizes or StepSizes()),
        sdm=sdm or SdmSpec(),
        shield=shield or ShieldDefaults(),
        segmenter=segmenter,
        interim=interim or Interim(),
    )
    m.validate()
    return m


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def write_bundle(
    directory: str | Path, files: Mapping[str, bytes | str | Path], manifest: Manifest
) -> Path:
    """Write a bundle directory: ``files`` (name -> bytes or a source path) plus the manifest.

    The SHA-256 of every file is computed here and stored in ``manifest.files``. Returns the
    path of ``manifest.json``. The result is checked with :func:`load_bundle` before returning.
    """
    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    if MANIFEST_NAME in files:
        raise ValueError("files must not contain manifest.json; pass the manifest instead")
    hashes: dict[str, str] = {}
    for name, content in files.items():
        if Path(name).name != name:
            raise ValueError(f"bundle file names must be plain names, got {name!r}")
        dst = out / name
        if isinstance(content, bytes):
            dst.write_bytes(content)
        elif Path(content).resolve() != dst.resolve():
            shutil.copyfile(content, dst)
        hashes[name] = sha256_file(dst)
    d = manifest.to_dict()
    d["files"] = dict(sorted(hashes.items()))
    path = out / MANIFEST_NAME
    path.write_text(json.dumps(d, indent=2) + "\n")
    load_bundle(out)
    return path


# --- loading ---------------------------------------------------------------------------------


def make_session(path: str | Path) -> ort.InferenceSession:
    """An onnxruntime CPU session with one intra-op thread and sequential execution.

    One thread: the models are tiny (µs per call), so thread hand-off would cost more than it
    saves, and the companion computer's other cores stay free for decoding and the link.
    """
    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    so.log_severity_level = 3
    return ort.InferenceSession(str(path), sess_options=so, providers=["CPUExecutionProvider"])


@dataclass
class Bundle:
    """A loaded, verified bundle."""

    source: Path
    """What was passed to :func:`load_bundle` (directory or archive)."""
    root: Path
    """Directory holding the files (a temporary extraction for archives)."""
    manifest: Manifest
    sessions: dict[str, ort.InferenceSession]
    """Model name (``policy``, ``sdm``, ``cost``, maybe ``segmenter``) -> session."""
    _tmp: tempfile.TemporaryDirectory | None = field(default=None, repr=False)

    @property
    def has_segmenter(self) -> bool:
        return "segmenter" in self.sessions

    def info(self) -> dict[str, Any]:
        """A compact description for logs, ``/status`` and the summary."""
        m = self.manifest
        return {
            "source": str(self.source),
            "schema_version": m.schema_version,
            "producer": asdict(m.producer),
            "created": m.created,
            "training": {"env": m.training.env, "difficulty": m.training.difficulty,
                         "method": m.training.method, "steps": m.training.steps},
            "interim": asdict(m.interim),
            "segmenter": self.has_segmenter,
            "sha256": {k: v[:12] for k, v in m.files.items()},
        }


def _extract(archive: Path) -> tuple[Path, tempfile.TemporaryDirectory]:
    tmp = tempfile.TemporaryDirectory(prefix="cade-bundle-")
    dest = Path(tmp.name)
    try:
        if zipfile.is_zipfile(archive):
            with zipfile.ZipFile(archive) as z:
                for n in z.namelist():
                    p = Path(n)
                    if p.is_absolute() or ".." in p.parts:
                        raise BundleError(f"{archive.name}: unsafe member path {n!r}")
                z.extractall(dest)
        elif tarfile.is_tarfile(archive):
            with tarfile.open(archive) as t:
                t.extractall(dest, filter="data")
        else:
            raise BundleError(f"{archive}: not a bundle directory, .tar or .zip archive")
    except (tarfile.TarError, zipfile.BadZipFile, OSError) as e:
        tmp.cleanup()
        raise BundleError(f"{archive}: cannot extract archive: {e}") from None
    except BundleError:
        tmp.cleanup()
        raise
    if not (dest / MANIFEST_NAME).exists():
        subdirs = [p for p in dest.iterdir() if p.is_dir()]
        if len(subdirs) == 1 and (subdirs[0] / MANIFEST_NAME).exists():
            return subdirs[0], tmp
    return dest, tmp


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


def load_bundle(path: str | Path) -> Bundle:
    """Load and verify a bundle directory or archive; raises :class:`BundleError` when unusable.

    Checks, in order: the path, ``manifest.json`` (JSON, schema version, every key, values),
    the presence and SHA-256 of every listed file, the required models, and each model's input
    and output names, shapes and dtypes.
    """
    source = Path(path)
    tmp = None
    if not source.exists():
        raise BundleError(f"{source}: no such bundle directory or archive")
    if source.is_dir():
        root = source
    else:
        root, tmp = _extract(source)
    mpath = root / MANIFEST_NAME
    if not mpath.exists():
        raise BundleError(f"{source}: missing file {MANIFEST_NAME}")
    try:
        raw = json.loads(mpath.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise BundleError(f"{source}: manifest.json is not valid JSON: {e}") from None
    manifest = Manifest.from_dict(raw)
    required = [f"{m}.onnx" for m in REQUIRED_MODELS]
    if manifest.segmenter is not None:
        required.append("segmenter.onnx")
    for name in required:
        if name not in manifest.files:
            raise BundleError(f"{source}: manifest.json does not list required file {name}")
    if "segmenter.onnx" in manifest.files and manifest.segmenter is None:
        raise BundleError(f"{source}: segmenter.onnx is listed but manifest 'segmenter' is null")
    for name, digest in manifest.files.items():
        fpath = root / name
        if Path(name).name != name:
            raise BundleError(f"{source}: bad file name {name!r} in manifest.json")
        if not fpath.is_file():
            raise BundleError(f"{source}: missing file {name}")
        if sha256_file(fpath) != digest:
            raise BundleError(f"{source}: wrong hash for {name} (file changed after export?)")
    sessions: dict[str, ort.InferenceSession] = {}
    for model in (*REQUIRED_MODELS, *OPTIONAL_MODELS):
        fpath = root / f"{model}.onnx"
        if f"{model}.onnx" not in manifest.files:
            continue
        try:
            sess = make_session(fpath)
        except Exception as e:  # onnxruntime raises its own exception types
            raise BundleError(f"{model}.onnx: onnxruntime cannot load it: "
                              f"{str(e).splitlines()[0]}") from None
        check_signature(model, sess)
        sessions[model] = sess
    return Bundle(source=source, root=root, manifest=manifest, sessions=sessions, _tmp=tmp)


# --- check -----------------------------------------------------------------------------------


@dataclass
class CheckItem:
    name: str
    ok: bool
    detail: str


@dataclass
class CheckReport:
    """What ``cade-runtime check`` prints."""

    bundle: str
    items: list[CheckItem] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return all(i.ok for i in self.items)

    def add(self, name: str, ok: bool, detail: str) -> None:
        self.items.append(CheckItem(name, ok, detail))

    def text(self) -> str:
        lines = [f"bundle {self.bundle}"]
        lines += [f"  [{'ok' if i.ok else 'FAIL'}] {i.name}: {i.detail}" for i in self.items]
        lines.append("result: " + ("ok" if self.ok else "FAILED"))
        return "\n".join(lines)


CHECK_TOLERANCE = 1e-4
"""Max abs difference between recorded outputs and the ONNX run (DESIGN §3 parity)."""


SYNTHETIC_STEPS = 2
"""Horizon steps of synthetic ``imagine`` inputs."""


def _concrete(shape: tuple, batch: int, steps: int = SYNTHETIC_STEPS) -> tuple[int, ...]:
    """A signature shape with ``B`` -> ``batch`` and ``T`` -> ``steps``."""
    return tuple(batch if d == B else steps if d == T else d for d in shape)


def _synthetic_inputs(model: str, rng: np.random.Generator, batch: int = 4) -> dict:
    inputs, _ = MODEL_SIGNATURES[model]
    feeds = {}
    for name, shape in inputs.items():
        full = _concrete(shape, batch)
        if name in ("obs",):
            feeds[name] = (rng.random(full) > 0.5).astype(np.float32)
        elif name in ("prev_action", "action"):
            feeds[name] = one_hot(rng.integers(0, 3, size=(batch, 4)))
        elif name == "h":
            feeds[name] = np.zeros(full, np.float32)
        elif name == "gumbel":
            feeds[name] = rng.gumbel(size=full).astype(np.float32)
        else:
            feeds[name] = rng.random(full).astype(np.float32)
    return feeds


def _warp_parity(obs: np.ndarray, result: dict[str, np.ndarray], m: Manifest) -> float:
    warper = GridWarper(m.sdm.grid, m.sdm.grid, m.sdm.padding, m.sdm.fill_value)
    return float(np.max(np.abs(warper(obs, result["offsets"]) - result["next_obs"])))


def check_bundle(path: str | Path) -> CheckReport:
    """Load the bundle and run every model: on the recorded ``check.npz`` inputs (comparing with
    the recorded outputs within :data:`CHECK_TOLERANCE`) or, without it, on synthetic inputs
    (checking shapes, finiteness and value ranges)."""
    report = CheckReport(str(path))
    try:
        bundle = load_bundle(path)
    except BundleError as e:
        report.add("load", False, str(e))
        return report
    m = bundle.manifest
    report.add("load", True, f"schema {m.schema_version}, producer {m.producer.name} "
               f"{m.producer.version}, models {sorted(bundle.sessions)}")
    report.add("hashes", True, f"{len(m.files)} files match manifest.json")
    if m.interim.is_interim:
        report.add("interim", True, f"INTERIM bundle: {m.interim.note}")
    recorded: dict[str, np.ndarray] = {}
    if CHECK_NAME in m.files:
        with np.load(bundle.root / CHECK_NAME) as z:
            recorded = {k: z[k] for k in z.files}
    rng = np.random.default_rng(0)
    for model, sess in bundle.sessions.items():
        inputs, outputs = MODEL_SIGNATURES[model]
        have = all(f"{model}/{n}" in recorded for n in inputs)
        feeds = ({n: recorded[f"{model}/{n}"].astype(np.float32) for n in inputs} if have
                 else _synthetic_inputs(model, rng))
        try:
            result = dict(zip([o.name for o in sess.get_outputs()], sess.run(None, feeds),
                              strict=True))
        except Exception as e:  # onnxruntime's own exception types
            report.add(f"run {model}", False, str(e).splitlines()[0])
            continue
        batch = next(iter(feeds.values())).shape[0]
        steps = feeds["gumbel"].shape[0] if "gumbel" in feeds else SYNTHETIC_STEPS
        problems = []
        for name, shape in outputs.items():
            if name not in result:
                continue
            out = result[name]
            if out.shape != _concrete(shape, batch, steps):
                problems.append(f"{name} shape {list(out.shape)}")
            if not np.all(np.isfinite(out)):
                problems.append(f"{name} not finite")
        for m_name, out_name in (("sdm", "next_obs"), ("segmenter", "water_prob")):
            out = result.get(out_name) if model == m_name else None
            if out is not None and np.any((out < -1e-6) | (out > 1 + 1e-6)):
                problems.append(f"{out_name} outside [0, 1]")
        if model == "sdm" and "next_obs" in result:
            err = _warp_parity(feeds["obs"], result, m)
            if err > CHECK_TOLERANCE:
                problems.append(f"numpy warp of offsets differs from next_obs by {err:.2e}")
        if have:
            for name in outputs:
                key = f"{model}/{name}"
                if key in recorded and name in result:
                    err = float(np.max(np.abs(result[name] - recorded[key])))
                    if err > CHECK_TOLERANCE:
                        problems.append(f"{name} differs from recorded output by {err:.2e}")
        source = f"recorded inputs (batch {batch})" if have else f"synthetic inputs (batch {batch})"
        report.add(f"run {model}", not problems, "; ".join(problems) or f"ok on {source}")
        report.add(f"time {model}", True, _timing(sess, model, rng))
    if "imagine" in bundle.sessions:
        err = _imagine_composition_error(bundle, recorded, rng)
        report.add("imagine = sdm, cost, policy composed", err <= CHECK_TOLERANCE,
                   f"max|err| {err:.1e}")
    return report


def _imagine_composition_error(bundle: Bundle, recorded: dict[str, np.ndarray],
                               rng: np.random.Generator) -> float:
    """Max abs difference between ``imagine.onnx`` and the same steps composed from
    ``sdm.onnx``, ``cost.onnx`` and ``policy.onnx`` by the shield (``ShieldModels.rollout``
    without ``imagine``)."""
    inputs, _ = MODEL_SIGNATURES["imagine"]
    have = all(f"imagine/{n}" in recorded for n in inputs)
    feeds = ({n: recorded[f"imagine/{n}"].astype(np.float32) for n in inputs} if have
             else _synthetic_inputs("imagine", rng, 16))
    s, m = bundle.sessions, bundle.manifest.sdm
    composed = ShieldModels(OrtPolicy(s["policy"]), OrtSdm(s["sdm"], m.grid, m.padding,
                                                           m.fill_value), OrtCost(s["cost"]))
    args = (feeds["obs"], feeds["h"], feeds["action"], feeds["gumbel"])
    got, want = OrtImagine(s["imagine"])(*args), composed.rollout(*args)
    return max(float(np.max(np.abs(g - w))) for g, w in zip(got, want, strict=True))


TIMING_BATCH = {"policy": 20, "sdm": 20, "cost": 20, "imagine": 10, "segmenter": 1}
"""Batch per timed call: the shield's rows (2N, N = 10) for its models, one pass of N = 10
trajectories for ``imagine``, one frame to segment."""


def _timing(sess: ort.InferenceSession, model: str, rng: np.random.Generator,
            calls: int = 30) -> str:
    """Median wall time per call (informational: the shield runs each of its models once per
    horizon step, so e.g. a slow SDM shows up here before it shows up in flight)."""
    batch = TIMING_BATCH[model]
    feeds = _synthetic_inputs(model, rng, batch)
    names = [o.name for o in sess.get_outputs()]
    sess.run(names, feeds)
    times = []
    for _ in range(calls):
        t0 = time.perf_counter()
        sess.run(names, feeds)
        times.append(time.perf_counter() - t0)
    steps = f", {feeds['gumbel'].shape[0]} steps" if "gumbel" in feeds else ""
    return f"median {np.median(times) * 1e3:.3f} ms per call at batch {batch}{steps}"


def default_bundle_path() -> Path:
    """The bundle shipped in the package (``runtime/bundles/default``)."""
    return Path(str(files("cade.runtime") / "bundles" / "default"))

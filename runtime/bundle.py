"""Loading a model bundle: a directory, or a ``.tar`` / ``.tar.gz`` / ``.zip`` archive of one.

A bundle holds the models of :mod:`cade.runtime.signatures` (``policy.onnx``, ``sdm.onnx``,
``cost.onnx``, optionally ``imagine.onnx``, ``segmenter.onnx`` and its 8-bit twin
``segmenter_int8.onnx``, which must name that ``segmenter.onnx``'s hash as its source in the
manifest: a stale twin is refused), optionally ``check.npz``
(recorded inputs and the outputs the training code produced for them, keyed
``"<model>/<tensor>"``; ``cade-runtime check`` re-runs the models on them), and
``manifest.json`` (:class:`cade.manifest.Manifest`, with the SHA-256 of every other file).

:func:`load_bundle` checks, in order: the path and its containment
(:mod:`cade.runtime.bundle_archive`: plain files only, no links, size and count limits), the
manifest (read with a size limit, validated field by field), the files it lists and their
hashes, the bundle digest when one is pinned, every model's signature, one probe run of
every model (a model whose output is not finite on the probe, e.g. one with NaN weights, is
refused), and that an 8-bit segmenter twin follows its float segmenter on the recorded
frames of ``check.npz`` (:func:`int8_agreement`: quantized arithmetic stays finite whatever its
scales, so the probe alone would pass a corrupt twin). Any problem raises
:class:`BundleError` with one line naming it. The module needs numpy and onnxruntime only (no
torch).
"""

from __future__ import annotations

import hashlib
import tempfile
import zipfile
from dataclasses import dataclass, field
from importlib.resources import files
from pathlib import Path
from typing import Any

import numpy as np
import onnxruntime as ort

from cade.contract import WATER_PROB_THRESHOLD, one_hot
from cade.manifest import (
    MANIFEST_MAX_BYTES,
    MANIFEST_NAME,
    BundleError,
    Manifest,
    bundle_digest,
    parse_manifest,
)
from cade.runtime.bundle_archive import check_directory, contained_file, extract
from cade.runtime.signatures import (
    MODEL_SIGNATURES,
    OPTIONAL_MODELS,
    REQUIRED_MODELS,
    B,
    T,
    check_signature,
)

__all__ = ["Bundle", "BundleError", "CHECK_NAME", "INT8_MIN_AGREEMENT", "INT8_NAME",
           "default_bundle_path", "int8_agreement", "load_bundle", "make_session",
           "mask_agreement", "recorded_frames", "segment_frames", "sha256_file"]

CHECK_NAME = "check.npz"
"""Optional recorded inputs/outputs for ``cade-runtime check``."""
INT8_NAME = "segmenter_int8.onnx"
"""The segmenter's 8-bit twin; the runtime runs it instead of ``segmenter.onnx`` when present."""
INT8_MIN_AGREEMENT = 0.98
"""Least mean share of pixels whose water mask the 8-bit segmenter shares with the recorded
float one (the shipped twin: 99.6 % on the recorded renders, 99.0 % on real test photographs;
``docs/perception.md``)."""
PROBE_STEPS = 2
"""Horizon steps of the probe (and synthetic) ``imagine`` inputs."""


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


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
    digest: str = ""
    """:func:`cade.manifest.bundle_digest` over every file, the manifest included."""
    int8_agreement: np.ndarray | None = None
    """Per recorded segmenter frame, the 8-bit twin's mask agreement with the float outputs
    (:func:`int8_agreement`, checked at load); None without a twin."""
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
            "producer": m.producer.model_dump(),
            "created": m.created,
            "training": {"env": m.training.env, "difficulty": m.training.difficulty,
                         "method": m.training.method, "steps": m.training.steps},
            "interim": m.interim.model_dump(),
            "segmenter": self.has_segmenter,
            "digest": self.digest,
            "sha256": {k: v[:12] for k, v in m.files.items()},
        }


def concrete_shape(shape: tuple, batch: int, steps: int = PROBE_STEPS) -> tuple[int, ...]:
    """A signature shape with ``B`` -> ``batch`` and ``T`` -> ``steps``."""
    return tuple(batch if d == B else steps if d == T else d for d in shape)


def synthetic_inputs(model: str, rng: np.random.Generator, batch: int = 4) -> dict:
    """Random inputs of the model's signature (observations in {0, 1}, one-hot actions)."""
    inputs, _ = MODEL_SIGNATURES[model]
    feeds = {}
    for name, shape in inputs.items():
        full = concrete_shape(shape, batch)
        if name == "obs":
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


def _read_manifest(root: Path, what: str) -> tuple[Manifest, str]:
    """The validated manifest and the SHA-256 of its bytes (read with a size limit)."""
    path = contained_file(root, MANIFEST_NAME, what)
    with open(path, "rb") as f:
        raw = f.read(MANIFEST_MAX_BYTES + 1)
    if len(raw) > MANIFEST_MAX_BYTES:
        raise BundleError(f"{what}: {MANIFEST_NAME} is larger than the limit of "
                          f"{MANIFEST_MAX_BYTES} bytes")
    try:
        manifest = parse_manifest(raw)
    except BundleError as e:
        raise BundleError(f"{what}: {e}") from None
    return manifest, hashlib.sha256(raw).hexdigest()


def _check_listing(manifest: Manifest, what: str) -> None:
    required = [f"{m}.onnx" for m in REQUIRED_MODELS]
    if manifest.segmenter is not None:
        required.append("segmenter.onnx")
    for name in required:
        if name not in manifest.files:
            raise BundleError(f"{what}: manifest.json does not list required file {name}")
    if "segmenter.onnx" in manifest.files and manifest.segmenter is None:
        raise BundleError(f"{what}: segmenter.onnx is listed but manifest 'segmenter' is null")
    int8 = None if manifest.segmenter is None else manifest.segmenter.int8
    if (INT8_NAME in manifest.files) != (int8 is not None):
        raise BundleError(f"{what}: {INT8_NAME} and the manifest's 'segmenter.int8' come "
                          "together (one of them is missing)")
    if int8 is not None and int8.source_sha256 != manifest.files.get("segmenter.onnx"):
        raise BundleError(f"{what}: {INT8_NAME} was quantized from another segmenter.onnx "
                          "(stale): run `cade-export quantize-segmenter` on the bundle again")


def _check_hashes(root: Path, manifest: Manifest, what: str) -> None:
    for name, digest in manifest.files.items():
        if sha256_file(contained_file(root, name, what)) != digest:
            raise BundleError(f"{what}: wrong hash for {name} (file changed after export?)")


def _probe(model: str, session: ort.InferenceSession) -> None:
    """Run the model once on fixed inputs; refuse it when an output is not finite."""
    feeds = synthetic_inputs(model, np.random.default_rng(0), batch=2)
    outputs = session.run(None, feeds)
    names = [o.name for o in session.get_outputs()]
    for name, out in zip(names, outputs, strict=True):
        if not np.all(np.isfinite(out)):
            raise BundleError(f"{model}.onnx: output '{name}' is not finite on a probe input "
                              "(corrupt weights?)")


def _open_models(root: Path, manifest: Manifest) -> dict[str, ort.InferenceSession]:
    sessions: dict[str, ort.InferenceSession] = {}
    for model in (*REQUIRED_MODELS, *OPTIONAL_MODELS):
        if f"{model}.onnx" not in manifest.files:
            continue
        try:
            sess = make_session(root / f"{model}.onnx")
        except Exception as e:  # onnxruntime raises its own exception types
            raise BundleError(f"{model}.onnx: onnxruntime cannot load it: "
                              f"{str(e).splitlines()[0]}") from None
        check_signature(model, sess)
        try:
            _probe(model, sess)
        except BundleError:
            raise
        except Exception as e:  # onnxruntime's own exception types
            raise BundleError(f"{model}.onnx: fails on a probe input: "
                              f"{str(e).splitlines()[0]}") from None
        sessions[model] = sess
    return sessions


def recorded_frames(root: Path, manifest: Manifest) -> dict[str, np.ndarray]:
    """The arrays of the bundle's ``check.npz`` (empty without one); ``BundleError`` when it
    cannot be read."""
    if CHECK_NAME not in manifest.files:
        return {}
    try:
        with np.load(root / CHECK_NAME, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as e:
        raise BundleError(f"{CHECK_NAME}: cannot read it: {e}") from None


def int8_agreement(session: ort.InferenceSession, recorded: dict[str, np.ndarray]
                   ) -> np.ndarray:
    """Per recorded segmenter frame, the share of pixels whose water mask (probability > 0.5)
    the 8-bit twin ``session`` shares with the recorded float outputs; ``BundleError`` when
    ``recorded`` holds no segmenter frames (the twin then has nothing to be held to)."""
    if "segmenter/rgb" not in recorded or "segmenter/water_prob" not in recorded:
        raise BundleError(f"{INT8_NAME}: {CHECK_NAME} holds no segmenter frames to hold it to "
                          "(`cade-export quantize-segmenter` records them)")
    got = segment_frames(session, recorded["segmenter/rgb"].astype(np.float32))
    return mask_agreement(got, recorded["segmenter/water_prob"])


def segment_frames(session: ort.InferenceSession, rgb: np.ndarray) -> np.ndarray:
    """A segmenter's ``water_prob`` for frames ``rgb[N,3,128,128]``, one frame a call (as the
    runtime calls it: a quantized model's activation ranges are per call)."""
    return np.concatenate([session.run(["water_prob"], {"rgb": rgb[i:i + 1]})[0]
                           for i in range(len(rgb))])


def mask_agreement(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Per frame (first axis), the share of pixels whose water mask (probability > 0.5) is the
    same in ``a`` and ``b``."""
    return ((a > WATER_PROB_THRESHOLD) == (b > WATER_PROB_THRESHOLD)).mean(
        axis=tuple(range(1, a.ndim)))


def _check_int8(root: Path, manifest: Manifest, sessions: dict[str, ort.InferenceSession]
                ) -> np.ndarray | None:
    """The twin's per-frame agreement (None without a twin); ``BundleError`` below
    :data:`INT8_MIN_AGREEMENT`."""
    if "segmenter_int8" not in sessions:
        return None
    agreement = int8_agreement(sessions["segmenter_int8"], recorded_frames(root, manifest))
    if agreement.mean() < INT8_MIN_AGREEMENT:
        raise BundleError(f"{INT8_NAME}: its water masks agree with the recorded segmenter "
                          f"outputs on only {agreement.mean():.2%} of the pixels (needs >= "
                          f"{INT8_MIN_AGREEMENT:.0%}): corrupt or not this segmenter's twin")
    return agreement


def _root_of(source: Path) -> tuple[Path, tempfile.TemporaryDirectory | None]:
    if not source.exists() and not source.is_symlink():
        raise BundleError(f"{source}: no such bundle directory or archive")
    if source.is_dir():
        check_directory(source, str(source))
        return source, None
    return extract(source)


def load_bundle(path: str | Path, expect_digest: str | None = None) -> Bundle:
    """Load and verify a bundle directory or archive (module docstring); raises
    :class:`BundleError` when unusable. ``expect_digest``: the pinned bundle digest
    (``--bundle-sha256``); a bundle with another one is refused."""
    source = Path(path)
    root, tmp = _root_of(source)
    try:
        what = str(source)
        manifest, manifest_sha = _read_manifest(root, what)
        _check_listing(manifest, what)
        _check_hashes(root, manifest, what)
        digest = bundle_digest({**manifest.files, MANIFEST_NAME: manifest_sha})
        if expect_digest is not None and digest != expect_digest.strip().lower():
            raise BundleError(f"{what}: bundle digest {digest} is not the pinned "
                              f"{expect_digest.strip().lower()}")
        sessions = _open_models(root, manifest)
        agreement = _check_int8(root, manifest, sessions)
    except BundleError:
        if tmp is not None:
            tmp.cleanup()
        raise
    return Bundle(source=source, root=root, manifest=manifest, sessions=sessions, digest=digest,
                  int8_agreement=agreement, _tmp=tmp)


def default_bundle_path() -> Path:
    """The bundle shipped in the package (``runtime/bundles/default``)."""
    return Path(str(files("cade.runtime") / "bundles" / "default"))

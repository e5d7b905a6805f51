"""The bundle manifest: one validated schema, and the shield's parameters.

``manifest.json`` is written by the exporter (:func:`build_manifest`, then
``cade.runtime.bundle_write.write_bundle``) and read by ``cade.runtime.bundle.load_bundle`` and
``cade-runtime check``, all through :class:`Manifest`: every field has a type and, where a
number steers the vehicle or the shield, bounds (``docs/runtime.md``, "Manifest fields").
Unknown keys are refused, numbers must be finite, and no value is coerced from another type
(``"high"`` is not a threshold, ``1e7`` is not a sample count). :func:`parse_manifest` turns
any problem into one :class:`ManifestError` line that names the field.

:class:`ShieldParams` is the one declaration of the shield's parameters (the six of the learned
rule and the optional altitude envelope): training's safety layer, the exporter, the manifest
and the runtime's shield use it.

:func:`bundle_digest` is the bundle's identity: a SHA-256 over every file including the
manifest, printed by ``cade-runtime check`` and pinned with ``--bundle-sha256``.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping
from dataclasses import fields
from datetime import UTC, datetime
from typing import Annotated, Any, ClassVar, Literal, Self

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    SerializerFunctionWrapHandler,
    ValidationError,
    ValidationInfo,
    field_validator,
    model_serializer,
    model_validator,
)
from pydantic.types import Strict
from pydantic_core import PydanticCustomError

from cade.contract import (
    ACTION_AXES,
    ACTION_NVEC,
    DEFAULT_CAMERA_HFOV_DEG,
    DEFAULT_CAMERA_PITCH_DEG,
    DEFAULT_CAMERA_VFOV_DEG,
    MASK_SIZE,
    OBS_DIM,
    PATCH_GRID,
    PATCH_WATER_FRACTION,
    WATER_PROB_THRESHOLD,
    AltitudeEnvelope,
    CameraModel,
    StepSizes,
)

SCHEMA_VERSION = 1
"""Schema version this code writes."""
SUPPORTED_SCHEMA_VERSIONS = (1,)
"""Schema versions this code reads."""
MANIFEST_NAME = "manifest.json"
MANIFEST_MAX_BYTES = 1 << 20
"""A larger ``manifest.json`` is refused before it is read (a real one is ~3 kB)."""
GRU_HIDDEN = 64
"""Size of the policy's GRU state."""
HORIZON_MAX = 20
"""Largest shield horizon a manifest may set (the budget is met up to 10)."""
SAMPLES_MAX = 256
"""Largest number of shield trajectories per check a manifest may set."""
WATER_FRAMES_MAX = 64
"""Most observations the shield's water rule may remember."""
MAX_FILES = 32
"""Most files a bundle may list."""
FILE_NAME_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9._-]{0,63}$"
"""Bundle file names: plain names (no folders, no leading dot)."""
SHA256_PATTERN = r"^[0-9a-f]{64}$"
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

Int = Annotated[int, Strict()]
Bool = Annotated[bool, Strict()]
Finite = Annotated[float, Strict(), Field(allow_inf_nan=False)]
"""A finite number (no value of another type is coerced: ``"0.5"`` is not a number)."""
Text = Annotated[str, Strict(), Field(max_length=4096)]


class BundleError(Exception):
    """A bundle that cannot be used; the message is one line saying exactly what is wrong."""


class ManifestError(BundleError):
    """A manifest that cannot be used; the message is one line naming the field."""


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, use_attribute_docstrings=True)
    absent_ok: ClassVar[tuple[str, ...]] = ()
    """Keys added later: a file written before them may leave them out (their default)."""

    @model_validator(mode="before")
    @classmethod
    def _complete(cls, data: Any, info: ValidationInfo) -> Any:
        """A parsed file must spell out every key (defaults are for code building one)."""
        if isinstance(data, dict) and (info.context or {}).get("complete"):
            missing = [k for k in cls.model_fields if k not in data and k not in cls.absent_ok]
            if missing:
                raise PydanticCustomError("missing_key", "missing key '{key}'",
                                          {"key": missing[0]})
        return data


def _must_equal(value: Any, expected: Any, what: str) -> Any:
    if value != expected:
        raise ValueError(f"{what} {value!r} does not match this runtime's {expected!r}")
    return value


class CameraSpec(_Section):
    """The forward camera's geometry (:class:`cade.contract.CameraModel`)."""

    pitch_deg: Finite = Field(DEFAULT_CAMERA_PITCH_DEG, ge=-90.0, le=90.0)
    """Pitch below the horizontal."""
    hfov_deg: Finite = Field(DEFAULT_CAMERA_HFOV_DEG, gt=0.0, lt=180.0)
    """Horizontal field of view."""
    vfov_deg: Finite = Field(DEFAULT_CAMERA_VFOV_DEG, gt=0.0, lt=180.0)
    """Vertical field of view."""

    @property
    def model(self) -> CameraModel:
        return CameraModel(self.pitch_deg, self.hfov_deg, self.vfov_deg)


class WaterRuleSpec(_Section):
    """The shield's water rule (``cade.shield.water.WaterRule``): a waypoint a remembered
    frame showed over dry ground is barred."""

    frames: Int = Field(8, ge=1, le=WATER_FRAMES_MAX)
    """Observations remembered, with the pose each was taken from."""
    camera: CameraSpec = CameraSpec()
    """The camera the frames come from (the geometry that projects a waypoint into them)."""


class ShieldParams(_Section):
    """The shield's parameters (the manifest's ``shield`` section; training's safety layer)."""

    horizon: Int = Field(1, ge=1, le=HORIZON_MAX)
    """Imagined steps per trajectory (H)."""
    samples: Int = Field(10, ge=1, le=SAMPLES_MAX)
    """Trajectories per check, and sampled candidates (N)."""
    threshold: Finite = Field(0.5, ge=-1.0)
    """A trajectory is safe when its discounted predicted cost is <= this (τ); from -1 (below
    every cost: override whenever a safer action exists) to the horizon (per-step costs are in
    [0, 1], so a larger τ would keep every action)."""
    discount: Finite = Field(0.99, gt=0.0, le=1.0)
    """Discount of predicted costs along a trajectory (γ)."""
    mode: Literal["sampled", "exhaustive"] = "sampled"
    """Candidate first actions: ``"sampled"`` from the policy, or ``"exhaustive"`` (all 81)."""
    revert_noop: Bool = False
    """Public-code quirk: execute the policy action when the safest first action is the no-op."""
    altitude_envelope_m: tuple[Finite, Finite] | None = None
    """``[min, max]`` altitude in metres the shield enforces by rule (an action whose waypoint
    leaves it is unsafe, with no model: ``cade.contract.AltitudeEnvelope``); None: off. Bundles
    written before the field have none."""
    water_rule: WaterRuleSpec | None = None
    """The water rule (``cade.shield.water``); None: off. Bundles written before the field
    have none."""
    absent_ok: ClassVar[tuple[str, ...]] = ("altitude_envelope_m", "water_rule")

    @model_validator(mode="after")
    def _threshold_can_trigger(self) -> Self:
        if self.threshold > self.horizon:
            raise ValueError(f"threshold {self.threshold} is above the horizon {self.horizon}: "
                             "no trajectory can cost more, so the shield would keep every action")
        if self.altitude_envelope_m is not None:
            AltitudeEnvelope(*self.altitude_envelope_m)  # ValueError unless finite, min < max
        return self

    @model_serializer(mode="wrap")
    def _omit_absent_envelope(self, handler: SerializerFunctionWrapHandler) -> dict[str, Any]:
        """No envelope is written as no key, so a manifest from before the field round-trips
        unchanged."""
        d: dict[str, Any] = handler(self)
        for key in ("altitude_envelope_m", "water_rule"):
            if d.get(key, 0) is None:
                del d[key]
        return d

    @property
    def envelope(self) -> AltitudeEnvelope | None:
        """The altitude envelope, or None when it is off."""
        e = self.altitude_envelope_m
        return None if e is None else AltitudeEnvelope(*e)


class Producer(_Section):
    name: Annotated[str, Strict(), Field(min_length=1, max_length=200)]
    """Tool that wrote the bundle (e.g. ``"cade-export"``)."""
    version: Annotated[str, Strict(), Field(max_length=200)]
    """Its version."""


class ObservationSpec(_Section):
    mask_size: Int = MASK_SIZE
    """Side of the square water mask in pixels."""
    patch_grid: Int = PATCH_GRID
    """Patches per side."""
    patch_rule: Text = PATCH_RULE
    """Human-readable patchify rule (the code is ``cade.contract.patchify``)."""
    obs_dim: Int = OBS_DIM
    """Length of the flat observation."""

    @model_validator(mode="after")
    def _contract(self) -> Self:
        _must_equal((self.mask_size, self.patch_grid, self.obs_dim),
                    (MASK_SIZE, PATCH_GRID, OBS_DIM), "mask size / patch grid / obs dim")
        return self


class ActionSpec(_Section):
    nvec: tuple[Int, ...] = ACTION_NVEC
    """Choices per axis."""
    axes: tuple[Annotated[str, Strict()], ...] = ACTION_AXES
    """Axis order."""
    step_sizes: StepSizes = Field(default_factory=StepSizes)
    """Waypoint step per axis (bounded: ``cade.contract.StepSizes``), and ``block_backward``."""

    @field_validator("step_sizes", mode="before")
    @classmethod
    def _every_step(cls, v: Any, info: ValidationInfo) -> Any:
        if isinstance(v, dict) and (info.context or {}).get("complete"):
            missing = [f.name for f in fields(StepSizes) if f.name not in v]
            if missing:
                raise PydanticCustomError("missing_key", "missing key '{key}'",
                                          {"key": missing[0]})
        return v

    @field_validator("nvec")
    @classmethod
    def _nvec(cls, v: tuple[Int, ...]) -> tuple[Int, ...]:
        return _must_equal(v, ACTION_NVEC, "nvec")

    @field_validator("axes")
    @classmethod
    def _axes(cls, v: tuple[Annotated[str, Strict()], ...]) -> tuple[Annotated[str, Strict()], ...]:
        return _must_equal(v, ACTION_AXES, "axes")

    @property
    def block_backward(self) -> bool:
        return self.step_sizes.block_backward


class SdmSpec(_Section):
    grid: Int = PATCH_GRID
    """Side of the warped grid."""
    corner_order: Text = SDM_CORNER_ORDER
    """Order of the four corners the offsets move."""
    offset_convention: Text = SDM_OFFSET_CONVENTION
    """Meaning of ``offsets``."""
    padding: Literal["fill", "border"] = "fill"
    """``"fill"`` (vacated cells read ``fill_value``, the paper's rule) or ``"border"`` (clamp)."""
    fill_value: Finite = Field(0.5, ge=0.0, le=1.0)
    """Value of vacated cells in fill mode."""

    @field_validator("grid")
    @classmethod
    def _grid(cls, v: int) -> int:
        return _must_equal(v, PATCH_GRID, "grid")


RGB = tuple[Finite, Finite, Finite]
Positive = Annotated[float, Strict(), Field(gt=1e-6, allow_inf_nan=False)]
FileName = Annotated[str, Strict(), Field(pattern=FILE_NAME_PATTERN)]
Sha256 = Annotated[str, Strict(), Field(pattern=SHA256_PATTERN)]
Fraction = Annotated[float, Strict(), Field(ge=0.0, le=1.0)]


class Int8Spec(_Section):
    """The 8-bit twin of the segmenter, ``segmenter_int8.onnx`` (``cade-export
    quantize-segmenter``): what it was made from and how closely it follows it."""

    source_sha256: Sha256
    """SHA-256 of the ``segmenter.onnx`` it was quantized from: a bundle whose segmenter is
    another one is refused (a stale twin never runs)."""
    mask_agreement: Fraction
    """Mean share of pixels whose water mask (probability > 0.5) equals ``segmenter.onnx``'s,
    on the held-out frames of ``measured_on``."""
    min_mask_agreement: Fraction
    """The lowest per-frame agreement on those frames."""
    measured_on: Annotated[dict[str, Any], Field(max_length=16)]
    """The held-out frames of the agreement (renders; a labelled folder's test images)."""
    calibration: Annotated[dict[str, Any], Field(max_length=16)]
    """The frames the activation ranges were calibrated on (renders; a folder's train
    images), and the quantization scheme."""


class SegmenterSpec(_Section):
    input_size: Int = Field(MASK_SIZE, ge=16, le=1024)
    """Side of the square RGB input."""
    mean: RGB = (0.0, 0.0, 0.0)
    """Per-channel (RGB) mean subtracted after scaling to [0, 1]."""
    std: tuple[Positive, ...] = (1.0, 1.0, 1.0)
    """Per-channel (RGB) standard deviation divided after the mean (> 0)."""
    resize: Literal["area", "linear"] = "area"
    """OpenCV interpolation used to resize camera frames: ``"area"`` or ``"linear"``."""
    heldout_iou: Annotated[float, Strict(), Field(ge=0.0, le=1.0)] | None = None
    """Water IoU on held-out images (None when not measured)."""
    trained_on: Annotated[dict[str, Any], Field(max_length=32)] | None = None
    """What the segmenter was trained on (renders; real data with its source and terms) and
    where ``heldout_iou`` was measured (``cade-export segmenter``); None when not recorded."""
    int8: Int8Spec | None = None
    """Present when the bundle ships ``segmenter_int8.onnx``, which the runtime then runs
    instead of ``segmenter.onnx`` (``--segmenter-precision``)."""
    absent_ok: ClassVar[tuple[str, ...]] = ("trained_on", "int8")

    @field_validator("input_size")
    @classmethod
    def _input_size(cls, v: int) -> int:
        return _must_equal(v, MASK_SIZE, "input_size")

    @field_validator("std")
    @classmethod
    def _three(cls, v: tuple[float, ...]) -> tuple[float, ...]:
        if len(v) != 3:
            raise ValueError(f"needs 3 values (RGB), got {len(v)}")
        return v


class TrainingInfo(_Section):
    env: Annotated[str, Strict(), Field(max_length=200)]
    """Training world id (e.g. ``"RiverFollow-v0"``)."""
    difficulty: Annotated[str, Strict(), Field(max_length=200)]
    """``easy`` / ``medium`` / ``hard``."""
    method: Annotated[str, Strict(), Field(max_length=1000)]
    """Algorithm / variant name."""
    steps: Int = Field(ge=0)
    """Environment steps trained."""
    seed: Int
    """Training seed."""
    metrics: Annotated[dict[str, Finite], Field(max_length=256)] = Field(default_factory=dict)
    """Evaluation metrics of the trained policy (name -> value)."""


class Interim(_Section):
    is_interim: Bool = False
    """True for a bundle that does not come from the full training budget."""
    note: Text = ""
    """Why, and what it was trained with."""


class Manifest(_Section):
    """``manifest.json``. Keys appear in the file in this order."""

    schema_version: Int = SCHEMA_VERSION
    """Schema version (this runtime reads :data:`SUPPORTED_SCHEMA_VERSIONS`)."""
    producer: Producer
    created: Annotated[str, Strict(), Field(max_length=64)] = ""
    """ISO-8601 UTC creation time."""
    observation: ObservationSpec = Field(default_factory=ObservationSpec)
    action: ActionSpec = Field(default_factory=ActionSpec)
    gru_hidden: Int = GRU_HIDDEN
    sdm: SdmSpec = Field(default_factory=SdmSpec)
    shield: ShieldParams = Field(default_factory=ShieldParams)
    segmenter: SegmenterSpec | None = None
    """Present when the bundle ships ``segmenter.onnx``."""
    training: TrainingInfo
    interim: Interim = Field(default_factory=Interim)
    files: Annotated[dict[FileName, Sha256], Field(max_length=MAX_FILES)]
    """File name -> SHA-256 hex digest, for every file of the bundle except the manifest."""

    @field_validator("schema_version")
    @classmethod
    def _version(cls, v: int) -> int:
        if v not in SUPPORTED_SCHEMA_VERSIONS:
            raise ValueError(f"unsupported schema version {v} (supported: "
                             f"{', '.join(map(str, SUPPORTED_SCHEMA_VERSIONS))})")
        return v

    @field_validator("gru_hidden")
    @classmethod
    def _gru(cls, v: int) -> int:
        return _must_equal(v, GRU_HIDDEN, "gru_hidden")

    @field_validator("files")
    @classmethod
    def _not_itself(cls, v: dict[str, str]) -> dict[str, str]:
        if MANIFEST_NAME in v:
            raise ValueError(f"must not list {MANIFEST_NAME} itself")
        return v

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready, keys in schema order."""
        return self.model_dump(mode="json")

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, allow_nan=False) + "\n"

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Manifest:
        """Parse a manifest dict (as ``json.loads`` gives it); raises :class:`ManifestError`."""
        try:
            text = json.dumps(d, allow_nan=True)
        except (TypeError, ValueError) as e:
            raise ManifestError(f"{MANIFEST_NAME}: not JSON data: {e}") from None
        return parse_manifest(text)


def _short(x: Any) -> str:
    r = repr(x)
    return r if len(r) <= 40 else r[:37] + "..."


def _one_line(e: ValidationError) -> str:
    errors = e.errors(include_url=False)
    parts = []
    for err in errors[:3]:
        loc = ".".join(str(p) for p in err["loc"]) or "top level"
        msg = err["msg"].removeprefix("Value error, ")
        got = err.get("input")
        shown = "" if isinstance(got, dict | list) or err["type"] == "missing" else \
            f" (got {_short(got)})"
        if err["type"] == "missing_key":
            where = ".".join([*map(str, err["loc"]), err["ctx"]["key"]])
            parts.append(f"missing key '{where}'")
        else:
            parts.append(f"missing key '{loc}'" if err["type"] == "missing" else
                         f"{loc}: {msg}{shown}")
    more = f" (and {len(errors) - 3} more)" if len(errors) > 3 else ""
    return " ".join(f"{MANIFEST_NAME}: {'; '.join(parts)}{more}".split())


def parse_manifest(raw: str | bytes) -> Manifest:
    """Validate the text of ``manifest.json``; raises :class:`ManifestError` with one line."""
    if len(raw) > MANIFEST_MAX_BYTES:
        raise ManifestError(f"{MANIFEST_NAME}: {len(raw)} bytes, more than the limit of "
                            f"{MANIFEST_MAX_BYTES}")
    try:
        json.loads(raw)
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ManifestError(f"{MANIFEST_NAME}: not valid JSON: {e}") from None
    try:
        return Manifest.model_validate_json(raw, context={"complete": True})
    except ValidationError as e:
        raise ManifestError(_one_line(e)) from None


def build_manifest(
    *,
    producer: Producer,
    training: TrainingInfo,
    step_sizes: StepSizes | None = None,
    sdm: SdmSpec | None = None,
    shield: ShieldParams | None = None,
    segmenter: SegmenterSpec | None = None,
    interim: Interim | None = None,
    created: str | None = None,
) -> Manifest:
    """A manifest with the contract's constants; ``files`` is filled in when the bundle is
    written (``cade.runtime.bundle_write.write_bundle``). Raises :class:`ManifestError`."""
    try:
        return Manifest(
            producer=producer,
            training=training,
            files={},
            created=created or datetime.now(UTC).isoformat(timespec="seconds"),
            action=ActionSpec(step_sizes=step_sizes or StepSizes()),
            sdm=sdm or SdmSpec(),
            shield=shield or ShieldParams(),
            segmenter=segmenter,
            interim=interim or Interim(),
        )
    except ValidationError as e:
        raise ManifestError(_one_line(e)) from None


def bundle_digest(file_sha256: Mapping[str, str]) -> str:
    """SHA-256 over every file of a bundle (``name -> sha256 hex``, including
    ``manifest.json``): the hex digest of the sorted ``"<name> <sha256>\\n"`` lines."""
    lines = "".join(f"{name} {digest}\n" for name, digest in sorted(file_sha256.items()))
    return hashlib.sha256(lines.encode()).hexdigest()

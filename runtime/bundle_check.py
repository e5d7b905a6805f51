"""``cade-runtime check``: load a bundle and run every model.

On the recorded ``check.npz`` inputs the outputs are compared with the recorded ones within
:data:`CHECK_TOLERANCE`; without them, synthetic inputs check shapes, finiteness and value
ranges. ``imagine.onnx`` is held to the composition of the three models it fuses, and the
numpy warp to the SDM graph's own ``next_obs``; an 8-bit segmenter twin to the recorded
segmenter outputs (mask agreement). Every item is one line of the report.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import onnxruntime as ort

from cade.manifest import BundleError, Manifest
from cade.runtime.bundle import (
    INT8_MIN_AGREEMENT,
    PROBE_STEPS,
    Bundle,
    concrete_shape,
    load_bundle,
    recorded_frames,
    synthetic_inputs,
)
from cade.runtime.signatures import MODEL_SIGNATURES
from cade.shield.models import OrtCost, OrtImagine, OrtPolicy, OrtSdm, ShieldModels
from cade.shield.warp import GridWarper

CHECK_TOLERANCE = 1e-4
"""Max abs difference between recorded outputs and the ONNX run (the parity contract)."""
TIMING_BATCH = {"policy": 20, "sdm": 20, "cost": 20, "imagine": 10, "segmenter": 1,
                "segmenter_int8": 1}
"""Batch per timed call: the shield's rows (2N, N = 10) for its models, one pass of N = 10
trajectories for ``imagine``, one frame to segment."""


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
    digest: str | None = None
    """The bundle digest (None when the bundle did not load)."""

    @property
    def ok(self) -> bool:
        return all(i.ok for i in self.items)

    @property
    def error(self) -> str | None:
        """The first failed item as one line, or None."""
        bad = next((i for i in self.items if not i.ok), None)
        return None if bad is None else f"{bad.name}: {bad.detail}"

    def add(self, name: str, ok: bool, detail: str) -> None:
        self.items.append(CheckItem(name, ok, detail))

    def text(self) -> str:
        lines = [f"bundle {self.bundle}"]
        lines += [f"  [{'ok' if i.ok else 'FAIL'}] {i.name}: {i.detail}" for i in self.items]
        lines.append("result: " + ("ok" if self.ok else "FAILED"))
        return "\n".join(lines)


def _warp_parity(obs: np.ndarray, result: dict[str, np.ndarray], m: Manifest) -> float:
    warper = GridWarper(m.sdm.grid, m.sdm.grid, m.sdm.padding, m.sdm.fill_value)
    return float(np.max(np.abs(warper(obs, result["offsets"]) - result["next_obs"])))


def _output_problems(model: str, feeds: dict[str, np.ndarray], result: dict[str, np.ndarray],
                     recorded: dict[str, np.ndarray] | None, m: Manifest) -> list[str]:
    """Shapes, finiteness, [0, 1] ranges, the warp and (with ``recorded``) the parity."""
    _, outputs = MODEL_SIGNATURES[model]
    batch = next(iter(feeds.values())).shape[0]
    steps = feeds["gumbel"].shape[0] if "gumbel" in feeds else PROBE_STEPS
    problems = []
    for name, shape in outputs.items():
        out = result.get(name)
        if out is None:
            continue
        if out.shape != concrete_shape(shape, batch, steps):
            problems.append(f"{name} shape {list(out.shape)}")
        if not np.all(np.isfinite(out)):
            problems.append(f"{name} not finite")
    ranged = {"sdm": "next_obs", "segmenter": "water_prob"}.get(model)
    out = result.get(ranged) if ranged else None
    if out is not None and np.any((out < -1e-6) | (out > 1 + 1e-6)):
        problems.append(f"{ranged} outside [0, 1]")
    if model == "sdm" and "next_obs" in result:
        err = _warp_parity(feeds["obs"], result, m)
        if err > CHECK_TOLERANCE:
            problems.append(f"numpy warp of offsets differs from next_obs by {err:.2e}")
    for name in outputs if recorded is not None else ():
        assert recorded is not None
        key = f"{model}/{name}"
        if key in recorded and name in result:
            err = float(np.max(np.abs(result[name] - recorded[key])))
            if err > CHECK_TOLERANCE:
                problems.append(f"{name} differs from recorded output by {err:.2e}")
    return problems


def _check_model(report: CheckReport, bundle: Bundle, model: str,
                 recorded: dict[str, np.ndarray], rng: np.random.Generator) -> None:
    sess = bundle.sessions[model]
    inputs, _ = MODEL_SIGNATURES[model]
    have = all(f"{model}/{n}" in recorded for n in inputs)
    feeds = ({n: recorded[f"{model}/{n}"].astype(np.float32) for n in inputs} if have
             else synthetic_inputs(model, rng))
    try:
        result = dict(zip([o.name for o in sess.get_outputs()], sess.run(None, feeds),
                          strict=True))
    except Exception as e:  # onnxruntime's own exception types
        report.add(f"run {model}", False, str(e).splitlines()[0])
        return
    problems = _output_problems(model, feeds, result, recorded if have else None,
                                bundle.manifest)
    batch = next(iter(feeds.values())).shape[0]
    source = f"{'recorded' if have else 'synthetic'} inputs (batch {batch})"
    report.add(f"run {model}", not problems, "; ".join(problems) or f"ok on {source}")
    report.add(f"time {model}", True, _timing(sess, model, rng))


def check_bundle(path: str | Path, expect_digest: str | None = None) -> CheckReport:
    """Load the bundle (:func:`cade.runtime.bundle.load_bundle`, with the pinned digest) and run
    every model (module docstring)."""
    report = CheckReport(str(path))
    try:
        bundle = load_bundle(path, expect_digest=expect_digest)
        recorded = recorded_frames(bundle.root, bundle.manifest)
    except BundleError as e:
        report.add("load", False, str(e))
        return report
    m = bundle.manifest
    report.digest = bundle.digest
    report.add("load", True, f"schema {m.schema_version}, producer {m.producer.name} "
               f"{m.producer.version}, models {sorted(bundle.sessions)}")
    report.add("hashes", True, f"{len(m.files)} files match manifest.json")
    report.add("digest", True, f"sha256 {bundle.digest} (pin with --bundle-sha256)")
    sh = m.shield
    envelope = "off" if sh.envelope is None else \
        f"[{sh.envelope.min_m:g}, {sh.envelope.max_m:g}] m (enforced by rule)"
    w = sh.water_rule
    water = "off" if w is None else \
        f"{w.frames} frames, camera pitch {w.camera.pitch_deg:g}° hfov {w.camera.hfov_deg:g}° " \
        f"vfov {w.camera.vfov_deg:.1f}° (enforced by rule)"
    report.add("shield", True, f"H={sh.horizon} N={sh.samples} threshold {sh.threshold:g} "
               f"discount {sh.discount:g} {sh.mode}; altitude envelope {envelope}; "
               f"water rule {water}")
    if m.interim.is_interim:
        report.add("interim", True, f"INTERIM bundle: {m.interim.note}")
    rng = np.random.default_rng(0)
    for model in bundle.sessions:
        _check_model(report, bundle, model, recorded, rng)
    if bundle.int8_agreement is not None:  # held to the floor by load_bundle
        a = bundle.int8_agreement
        report.add("segmenter_int8 follows segmenter", True,
                   f"water masks agree on {a.mean():.2%} of the pixels of {len(a)} recorded "
                   f"frames (lowest frame {a.min():.2%}; needs >= {INT8_MIN_AGREEMENT:.0%})")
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
             else synthetic_inputs("imagine", rng, 16))
    s, m = bundle.sessions, bundle.manifest.sdm
    composed = ShieldModels(OrtPolicy(s["policy"]), OrtSdm(s["sdm"], m.grid, m.padding,
                                                           m.fill_value), OrtCost(s["cost"]))
    args = (feeds["obs"], feeds["h"], feeds["action"], feeds["gumbel"])
    got, want = OrtImagine(s["imagine"])(*args), composed.rollout(*args)
    return max(float(np.max(np.abs(g - w))) for g, w in zip(got, want, strict=True))


def _timing(sess: ort.InferenceSession, model: str, rng: np.random.Generator,
            calls: int = 30) -> str:
    """Median wall time per call (informational: the shield runs each of its models once per
    horizon step, so e.g. a slow SDM shows up here before it shows up in flight)."""
    batch = TIMING_BATCH[model]
    feeds = synthetic_inputs(model, rng, batch)
    steps = f", {feeds['gumbel'].shape[0]} steps" if "gumbel" in feeds else ""
    return f"median {median_call_ms(sess, feeds, calls):.3f} ms per call at batch {batch}{steps}"


def median_call_ms(sess: ort.InferenceSession, feeds: dict[str, np.ndarray],
                   calls: int = 30) -> float:
    """Median wall time of one ``sess.run`` on ``feeds`` in ms (after one warm-up call)."""
    names = [o.name for o in sess.get_outputs()]
    sess.run(names, feeds)
    times = []
    for _ in range(calls):
        t0 = time.perf_counter()
        sess.run(names, feeds)
        times.append(time.perf_counter() - t0)
    return float(np.median(times) * 1e3)



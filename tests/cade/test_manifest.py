"""The manifest schema: bounds on every number that steers the vehicle or the shield, no
coercion, unknown keys refused, one-line errors; fuzzed with hypothesis."""

from __future__ import annotations

import copy
import json
import math
from pathlib import Path
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cade.contract import STEP_LIMITS, StepSizes
from cade.manifest import (
    HORIZON_MAX,
    SAMPLES_MAX,
    Manifest,
    ManifestError,
    ShieldParams,
    bundle_digest,
    parse_manifest,
)

DEFAULT = Path(__file__).resolve().parents[2] / "runtime" / "bundles" / "default"
BASE = json.loads((DEFAULT / "manifest.json").read_text())


def _with(path: str, value: Any) -> dict[str, Any]:
    d = copy.deepcopy(BASE)
    *parents, last = path.split(".")
    node = d
    for p in parents:
        node = node[p]
    node[last] = value
    return d


def _parse(d: dict[str, Any]) -> Manifest:
    return parse_manifest(json.dumps(d))


def test_the_shipped_manifest_round_trips() -> None:
    assert _parse(BASE).to_dict() == BASE


# finding 3 of the fail-closed review: manifests that disabled or broke the shield
FINDING_3 = [("shield.threshold", 1e9), ("shield.threshold", math.nan),
             ("shield.samples", 1e7), ("shield.horizon", 1_000_000),
             ("shield.threshold", "high")]
# finding 1: non-finite step sizes gave null waypoints
FINDING_1 = [(f"action.step_sizes.{k}", v) for k in STEP_LIMITS
             for v in (math.nan, math.inf, -math.inf)]


@pytest.mark.parametrize(("path", "value"), FINDING_3 + FINDING_1 + [
    ("shield.discount", 0.0), ("shield.discount", 1.5), ("shield.samples", 0),
    ("shield.samples", "10"), ("shield.horizon", 2.0), ("shield.revert_noop", 1),
    ("shield.mode", "greedy"), ("sdm.fill_value", math.inf), ("sdm.padding", "wrap"),
    ("action.step_sizes.vertical_m", 1000.0), ("action.step_sizes.yaw_deg", 0.0),
    ("action.step_sizes.block_backward", "yes"), ("segmenter.std", [1.0, 0.0, 1.0]),
    ("segmenter.mean", [0.0, math.nan, 0.0]), ("gru_hidden", 65), ("schema_version", 2),
    ("files", {"../x": "0" * 64}), ("files", {"a.onnx": "not-a-digest"}),
    ("training.metrics", {"m": math.nan}), ("shield.extra", 1),
])
def test_bad_values_are_refused_with_one_line(path: str, value: Any) -> None:
    with pytest.raises(ManifestError) as e:
        _parse(_with(path, value))
    msg = str(e.value)
    assert "\n" not in msg and msg.startswith("manifest.json: ")
    assert path.split(".")[-1] in msg or path.split(".")[0] in msg


def test_threshold_above_the_horizon_would_keep_everything() -> None:
    with pytest.raises(ManifestError, match="above the horizon"):
        _parse(_with("shield", {**BASE["shield"], "threshold": 2.0}))
    assert _parse(_with("shield", {**BASE["shield"], "threshold": 2.0, "horizon": 2}))


BASE_NO_ENVELOPE = {k: v for k, v in BASE["shield"].items() if k != "altitude_envelope_m"}


def test_a_manifest_without_the_altitude_envelope_loads_with_it_off() -> None:
    """Bundles written before the field keep loading (and round-trip without the key)."""
    m = _parse(_with("shield", BASE_NO_ENVELOPE))
    assert m.shield.altitude_envelope_m is None and m.shield.envelope is None
    assert "altitude_envelope_m" not in m.to_dict()["shield"]


def test_the_altitude_envelope_round_trips_and_is_validated() -> None:
    m = _parse(_with("shield", {**BASE_NO_ENVELOPE, "altitude_envelope_m": [0.5, 15.0]}))
    assert m.shield.envelope is not None and m.shield.envelope.min_m == 0.5
    assert m.to_dict()["shield"]["altitude_envelope_m"] == [0.5, 15.0]
    assert _parse(m.to_dict()).shield == m.shield
    for bad, why in (([2.0, 1.0], "min < max"), ([1.0, 1.0], "min < max"),
                     ([0.5, math.inf], "finite"), ([0.5], "altitude_envelope_m"),
                     ([0.5, 1.0, 2.0], "altitude_envelope_m"), (["0.5", 15.0], "number"),
                     ("0.5,15", "altitude_envelope_m")):
        with pytest.raises(ManifestError, match=why) as e:
            _parse(_with("shield", {**BASE_NO_ENVELOPE, "altitude_envelope_m": bad}))
        assert "\n" not in str(e.value)


def test_every_key_is_required_in_a_file() -> None:
    d = copy.deepcopy(BASE)
    del d["shield"]["discount"]
    with pytest.raises(ManifestError, match=r"missing key 'shield.discount'"):
        _parse(d)


def test_oversized_manifest_is_refused_before_parsing() -> None:
    with pytest.raises(ManifestError, match="more than the limit"):
        parse_manifest(b" " * (2 << 20))


def test_digest_covers_every_file() -> None:
    files = {"a": "1" * 64, "manifest.json": "2" * 64}
    assert bundle_digest(files) != bundle_digest({**files, "manifest.json": "3" * 64})
    assert bundle_digest(files) == bundle_digest(dict(reversed(list(files.items()))))


def test_shield_params_are_one_type_with_the_manifest_defaults() -> None:
    p = ShieldParams()
    assert (p.horizon, p.samples, p.threshold, p.discount, p.mode, p.revert_noop) == \
        (1, 10, 0.5, 0.99, "sampled", False)
    assert Manifest.model_fields["shield"].annotation is ShieldParams


def test_step_sizes_validate_on_construction() -> None:
    with pytest.raises(ValueError):
        StepSizes(vertical_m=math.nan)
    with pytest.raises(ValueError):
        StepSizes(lateral_m=-1.0)


_any_json = st.recursive(
    st.none() | st.booleans() | st.integers(-10**12, 10**12)
    | st.floats(allow_nan=True, allow_infinity=True) | st.text(max_size=8),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=6), inner,
                                                                 max_size=4),
    max_leaves=8,
)
FIELDS = ["shield.horizon", "shield.samples", "shield.threshold", "shield.discount",
          "shield.mode", "shield.revert_noop", *[f"action.step_sizes.{k}" for k in STEP_LIMITS],
          "action.step_sizes.block_backward", "sdm.fill_value", "sdm.padding", "sdm.grid",
          "gru_hidden", "segmenter.mean", "segmenter.std", "segmenter.input_size",
          "observation.obs_dim", "action.nvec", "files", "training.steps"]


@settings(max_examples=300, deadline=None, derandomize=True)
@given(st.sampled_from(FIELDS), _any_json)
def test_fuzzed_fields_give_a_valid_manifest_or_one_line(path: str, value: Any) -> None:
    """Any value in any field: either a manifest whose numbers are within the documented
    bounds, or a one-line :class:`ManifestError` (never another exception)."""
    try:
        m = _parse(_with(path, value))
    except ManifestError as e:
        assert "\n" not in str(e)
        return
    s, steps = m.shield, m.action.step_sizes
    assert 1 <= s.horizon <= HORIZON_MAX and 1 <= s.samples <= SAMPLES_MAX
    assert math.isfinite(s.threshold) and -1.0 <= s.threshold <= s.horizon
    assert 0.0 < s.discount <= 1.0 and s.mode in ("sampled", "exhaustive")
    for k, limit in STEP_LIMITS.items():
        v = getattr(steps, k)
        assert isinstance(v, float) and 0.0 < v <= limit
    assert isinstance(steps.block_backward, bool) and isinstance(s.revert_noop, bool)


def test_a_manifest_without_the_water_rule_loads_with_it_off() -> None:
    m = _parse(_with("shield", {k: v for k, v in BASE["shield"].items() if k != "water_rule"}))
    assert m.shield.water_rule is None
    assert "water_rule" not in m.to_dict()["shield"]


WATER = {"frames": 8, "camera": {"pitch_deg": 20.0, "hfov_deg": 90.0, "vfov_deg": 67.4}}


def test_the_water_rule_round_trips_and_is_validated() -> None:
    m = _parse(_with("shield", {**BASE["shield"], "water_rule": WATER}))
    assert m.shield.water_rule is not None and m.shield.water_rule.frames == 8
    assert m.shield.water_rule.camera.model.vfov_deg == 67.4
    assert m.to_dict()["shield"]["water_rule"] == WATER
    assert _parse(m.to_dict()).shield == m.shield
    for bad, why in (({**WATER, "frames": 0}, "frames"), ({**WATER, "frames": 65}, "frames"),
                     ({**WATER, "frames": "8"}, "frames"),
                     ({**WATER, "camera": {**WATER["camera"], "hfov_deg": 180.0}}, "hfov"),
                     ({**WATER, "camera": {**WATER["camera"], "pitch_deg": math.nan}}, "pitch"),
                     ({"frames": 8}, "camera"), ({**WATER, "extra": 1}, "extra")):
        with pytest.raises(ManifestError, match=why) as e:
            _parse(_with("shield", {**BASE["shield"], "water_rule": bad}))
        assert "\n" not in str(e.value)

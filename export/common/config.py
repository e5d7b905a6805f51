"""Layered run configuration: dataclass defaults -> config file(s) -> command-line overrides.

Config files are JSON objects whose keys are fields of the run's dataclass; unknown keys are
refused with a message listing the valid ones. ``key=value`` overrides are parsed as JSON
when they can be (``3``, ``0.5``, ``true``, ``{"a": 1}``) and taken as strings otherwise.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any, TypeVar

T = TypeVar("T")


def read_config_file(path: str | Path) -> dict[str, Any]:
    """Read a JSON config file into a dict, with a clear error for a missing or bad file."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"config file {path} does not exist")
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"config file {path} is not valid JSON: {exc}") from exc
    if not isinstance(data, dict):
        raise ValueError(f"config file {path} must hold a JSON object, got {type(data).__name__}")
    return data


def parse_override(text: str) -> tuple[str, Any]:
    """``"key=value"`` -> ``(key, value)`` with the value parsed as JSON when possible."""
    key, sep, raw = text.partition("=")
    if not sep or not key:
        raise ValueError(f"override {text!r} must look like key=value")
    try:
        return key.strip(), json.loads(raw)
    except json.JSONDecodeError:
        return key.strip(), raw


def merge_config(cls: type[T], *layers: dict[str, Any]) -> T:
    """Build ``cls`` from its defaults updated by each layer in turn (later layers win)."""
    names = {f.name for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    merged: dict[str, Any] = {}
    for layer in layers:
        unknown = sorted(set(layer) - names)
        if unknown:
            raise ValueError(f"unknown config keys {unknown}; valid keys: {sorted(names)}")
        merged.update(layer)
    return cls(**merged)


def config_dict(cfg: Any) -> dict[str, Any]:
    """A JSON-able dict of a config dataclass."""
    return dataclasses.asdict(cfg)

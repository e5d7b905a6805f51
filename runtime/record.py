"""The decision record: one JSON object per line, appended and flushed per decision.

Each line is written with a single ``write`` of the complete line and flushed (``fsync=True``
also forces it to disk), so a crash leaves every earlier line complete; :func:`read_records`
tolerates a torn last line. Observations are stored compactly as the hex of their 256 bits
(:func:`encode_obs` / :func:`decode_obs`).
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from cade.contract import OBS_DIM


def encode_obs(obs: np.ndarray) -> str:
    """256 values in {0, 1} -> 64 hex characters (row-major bits, most significant first)."""
    return np.packbits(np.asarray(obs).reshape(-1) > 0.5).tobytes().hex()


def decode_obs(text: str) -> np.ndarray:
    bits = np.unpackbits(np.frombuffer(bytes.fromhex(text), dtype=np.uint8))
    return bits[:OBS_DIM].astype(np.float32)


def json_default(o: Any) -> Any:
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.floating):
        return float(o)
    if isinstance(o, np.bool_):
        return bool(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def finite_or_none(x: Any) -> Any:
    if isinstance(x, float):
        return x if np.isfinite(x) else None
    if isinstance(x, dict):
        return {k: finite_or_none(v) for k, v in x.items()}
    if isinstance(x, list):
        return [finite_or_none(v) for v in x]
    return x


class DecisionRecorder:
    """Append-only JSON Lines writer."""

    def __init__(self, path: str | Path, fsync: bool = False) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._f = open(self.path, "a", encoding="utf-8")  # noqa: SIM115 (closed in close())
        self.fsync = fsync
        self.lines = 0

    def write(self, record: dict[str, Any]) -> None:
        try:
            line = json.dumps(record, default=json_default, separators=(",", ":"), allow_nan=False)
        except ValueError:  # NaN / inf somewhere: strict JSON has no such values -> null
            line = json.dumps(finite_or_none(json.loads(json.dumps(record, default=json_default))),
                              separators=(",", ":"), allow_nan=False)
        self._f.write(line + "\n")
        self._f.flush()
        if self.fsync:
            os.fsync(self._f.fileno())
        self.lines += 1

    def close(self) -> None:
        if not self._f.closed:
            self._f.close()

    def __enter__(self) -> DecisionRecorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def read_records(path: str | Path) -> list[dict[str, Any]]:
    """All complete records; a torn (unterminated) last line is skipped, a bad earlier line
    raises ``ValueError``."""
    *complete, tail = Path(path).read_text(encoding="utf-8").split("\n")
    out = []
    for i, line in enumerate(complete):
        if not line.strip():
            continue
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            raise ValueError(f"{path}: line {i + 1} is not valid JSON") from None
    return out  # ``tail`` is empty for a cleanly closed file, else a torn write: dropped

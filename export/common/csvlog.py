"""Per-epoch CSV log that survives restarts (appends; the header is written once)."""

from __future__ import annotations

import csv
from pathlib import Path
from typing import Any


class CSVLogger:
    """Append rows of metrics to a CSV file; the first row fixes the columns."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.fields: list[str] | None = None
        if self.path.is_file() and self.path.stat().st_size > 0:
            with self.path.open(newline="") as f:
                self.fields = next(csv.reader(f))

    def log(self, row: dict[str, Any]) -> None:
        new = self.fields is None
        fields = self.fields = list(row) if self.fields is None else self.fields
        with self.path.open("a", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=fields, extrasaction="ignore")
            if new:
                writer.writeheader()
            writer.writerow(row)

    def truncate_after(self, epoch: int) -> None:
        """Drop rows logged after ``epoch`` (rows of a run interrupted after its checkpoint)."""
        if not self.path.is_file():
            return
        rows = read_csv(self.path)
        kept = [r for r in rows if int(float(r["epoch"])) <= epoch]
        with self.path.open("w", newline="") as f:
            if self.fields:
                writer = csv.DictWriter(f, fieldnames=self.fields)
                writer.writeheader()
                writer.writerows(kept)


def read_csv(path: str | Path) -> list[dict[str, str]]:
    """All rows of a CSV log as dicts of strings."""
    with Path(path).open(newline="") as f:
        return list(csv.DictReader(f))

"""``reconstruction/checkpoints.csv``: the check points' residuals, and how ``summary.json`` writes a figure.

Written by the reconstruct stage (and, with a ``chunk`` column, by its merge
of the chunks' tables); read by the merge.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path

__all__ = ["CHECKPOINT_COLUMNS", "read_checkpoint_rows", "summary_number"]

#: Columns of checkpoints.csv: point id, residual east/north/height (m), whether it lies along the track.
CHECKPOINT_COLUMNS = ("id", "dE", "dN", "dh", "inside")


def read_checkpoint_rows(path: Path) -> list[list[str]]:
    """The rows of a ``checkpoints.csv``, cells as written, in :data:`CHECKPOINT_COLUMNS` order ("" for empty)."""
    with path.open(newline="", encoding="utf-8") as fh:
        return [[row[c] or "" for c in CHECKPOINT_COLUMNS] for row in csv.DictReader(fh)]


def summary_number(x: float | None) -> float | None:
    """A figure of ``reconstruction/summary.json``: rounded to 5 decimals, None when missing or not finite."""
    return None if x is None or not math.isfinite(x) else round(float(x), 5)

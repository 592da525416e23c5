"""The reconstruct stage's product files: ``georef.json``, ``summary.json`` and ``checkpoints.csv``.

One reader and one writer per file, used by the stage and by the
simulator's truth model, so the two write the same format.  Paths are
relative to the project root (:data:`GEOREF_JSON` ...); the functions take
the ``reconstruction/`` folder itself, because the stage writes into a
temporary copy of it (:func:`railsight.io.atomic.atomic_dir`).  Writes are
atomic; readers raise :class:`~railsight.errors.InputError` naming the file.
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from railsight.errors import InputError
from railsight.io.atomic import write_text_atomic
from railsight.io.table import csv_text

__all__ = [
    "CHECKPOINTS_CSV",
    "CHECKPOINT_COLUMNS",
    "FOLDER",
    "GEOREF_JSON",
    "LOCAL_COORDINATES",
    "SUMMARY_JSON",
    "SUMMARY_KEYS",
    "CheckpointRow",
    "Georef",
    "ReconstructionSummary",
    "read_checkpoint_rows",
    "read_checkpoints",
    "read_georef",
    "read_summary",
    "summary_number",
    "write_checkpoints",
    "write_georef",
    "write_summary",
]

#: The stage's folder, relative to the project root.
FOLDER = "reconstruction"
GEOREF_JSON = f"{FOLDER}/georef.json"
SUMMARY_JSON = f"{FOLDER}/summary.json"
CHECKPOINTS_CSV = f"{FOLDER}/checkpoints.csv"

#: The columns of ``checkpoints.csv`` (a chunked project's merge adds ``chunk``).
CHECKPOINT_COLUMNS = ("id", "dE", "dN", "dh", "inside")

#: ``georef.json``'s ``model_coordinates``: what the COLMAP model's coordinates are.
LOCAL_COORDINATES = "local: project CRS minus origin (metres)"

#: The keys of ``summary.json`` every reconstruction has (DESIGN.md's contract).
SUMMARY_KEYS = ("registered", "total", "reprojection_px", "gcp_rmse_m", "checkpoint_rmse_m", "seconds")

# georef.json's keys written between model_coordinates and georeferenced_by: how the model was tied.
_ADJUSTMENT_KEYS = ("gnss_alignment", "gcp", "transform", "residuals")


@dataclass
class Georef:
    """``georef.json``: the CRS, the origin of the model's local coordinates, and how the model was georeferenced.

    ``adjustment`` holds the GNSS alignment, the GCP report, the final
    transform and the GCP residuals (absent for a truth model); ``clock``
    the clock, lever-arm and GNSS-sigma account, written last.
    """

    crs: str
    origin: list[float]
    georeferenced_by: str
    model_coordinates: str = LOCAL_COORDINATES
    adjustment: dict[str, Any] | None = None
    clock: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        """The JSON object, keys in the file's order."""
        out: dict[str, Any] = {"crs": self.crs, "origin": self.origin, "model_coordinates": self.model_coordinates}
        if self.adjustment is not None:
            out.update({k: self.adjustment[k] for k in _ADJUSTMENT_KEYS if k in self.adjustment})
        out["georeferenced_by"] = self.georeferenced_by
        out.update(self.clock)
        return out


@dataclass
class ReconstructionSummary:
    """``summary.json``: the figures of a reconstruction, keys in the file's order.

    Every summary has :data:`SUMMARY_KEYS`; the stage adds many more
    (``models``, ``points``, the clock account, ``timings`` ...).
    """

    figures: dict[str, Any]

    def __post_init__(self) -> None:
        missing = [k for k in SUMMARY_KEYS if k not in self.figures]
        if missing:
            raise ValueError(f"a reconstruction summary needs {', '.join(missing)}")

    @property
    def registered(self) -> int:
        """Key frames registered in any model."""
        return int(self.figures["registered"])

    @property
    def total(self) -> int:
        """Key frames in all."""
        return int(self.figures["total"])

    @property
    def checkpoint_rmse_m(self) -> float:
        """RMSE of the check points the train drove past (NaN when none)."""
        value = self.figures["checkpoint_rmse_m"]
        return math.nan if value is None else float(value)


@dataclass(frozen=True)
class CheckpointRow:
    """One row of ``checkpoints.csv``: a check point's model-minus-survey difference (metres)."""

    id: str
    dE: float
    dN: float
    dh: float
    inside: bool  # the train drove past it (counted in checkpoint_rmse_m)


def write_georef(folder: Path, georef: Georef) -> Path:
    """Write ``folder/georef.json`` atomically; returns its path.

    Parameters
    ----------
    folder
        The ``reconstruction/`` folder (or its temporary copy).
    georef
        What to write.
    """
    # default=float: the GCP report carries numpy scalars.
    return write_text_atomic(folder / "georef.json", json.dumps(georef.to_dict(), indent=2, default=float) + "\n")


def read_georef(folder: Path) -> Georef:
    """Read ``folder/georef.json``.

    Raises
    ------
    InputError
        The file is missing, not JSON, or lacks ``crs``, ``origin`` or ``georeferenced_by``.
    """
    path = folder / "georef.json"
    data = _read_json(path)
    try:
        rest = {k: v for k, v in data.items() if k not in ("crs", "origin", "model_coordinates", "georeferenced_by")}
        adjustment = {k: rest.pop(k) for k in _ADJUSTMENT_KEYS if k in rest}
        return Georef(
            crs=str(data["crs"]), origin=[float(v) for v in data["origin"]], georeferenced_by=str(data["georeferenced_by"]),
            model_coordinates=str(data.get("model_coordinates", LOCAL_COORDINATES)), adjustment=adjustment or None, clock=rest,
        )
    except (KeyError, TypeError, ValueError) as exc:
        raise InputError(f"{path}: not a georef.json ({exc.__class__.__name__}: {exc})", hint="rerun 'railsight reconstruct --force'") from None


def write_summary(folder: Path, summary: ReconstructionSummary) -> Path:
    """Write ``folder/summary.json`` atomically; returns its path."""
    return write_text_atomic(folder / "summary.json", json.dumps(summary.figures, indent=2) + "\n")


def read_summary(folder: Path) -> ReconstructionSummary:
    """Read ``folder/summary.json``.

    Raises
    ------
    InputError
        The file is missing, not JSON, or lacks one of :data:`SUMMARY_KEYS`.
    """
    path = folder / "summary.json"
    try:
        return ReconstructionSummary(_read_json(path))
    except ValueError as exc:
        raise InputError(f"{path}: {exc}", hint="rerun 'railsight reconstruct --force'") from None


def write_checkpoints(folder: Path, rows: Iterable[CheckpointRow]) -> Path:
    """Write ``folder/checkpoints.csv`` atomically (differences to 0.1 mm); returns its path."""
    lines = ([r.id, f"{r.dE:.4f}", f"{r.dN:.4f}", f"{r.dh:.4f}", "yes" if r.inside else "no"] for r in rows)
    return write_text_atomic(folder / "checkpoints.csv", csv_text(CHECKPOINT_COLUMNS, lines))


def read_checkpoints(folder: Path) -> list[CheckpointRow]:
    """Read ``folder/checkpoints.csv``.

    Raises
    ------
    InputError
        The file is missing, lacks a column of :data:`CHECKPOINT_COLUMNS`, or a
        difference is not a number (the message names the line).
    """
    path = folder / "checkpoints.csv"
    try:
        with path.open(newline="", encoding="utf-8") as fh:
            reader = csv.DictReader(fh)
            missing = [c for c in CHECKPOINT_COLUMNS if c not in (reader.fieldnames or [])]
            if missing:
                raise InputError(f"{path}: has no column {', '.join(missing)}", hint="rerun 'railsight reconstruct --force'")
            rows = []
            for line, row in enumerate(reader, start=2):
                try:
                    rows.append(CheckpointRow(row["id"], float(row["dE"]), float(row["dN"]), float(row["dh"]), row["inside"] == "yes"))
                except (TypeError, ValueError):
                    raise InputError(f"{path} line {line}: not a number", hint="rerun 'railsight reconstruct --force'") from None
            return rows
    except OSError as exc:
        raise InputError(f"{path}: unreadable ({exc.__class__.__name__})", hint="run 'railsight reconstruct' first") from None


def read_checkpoint_rows(path: Path) -> list[list[str]]:
    """The rows of a ``checkpoints.csv``, cells as written, in :data:`CHECKPOINT_COLUMNS` order ("" for empty).

    The chunk merge copies rows unchanged (adding a ``chunk`` column), so it
    reads the cells as text rather than through :func:`read_checkpoints`.
    """
    with path.open(newline="", encoding="utf-8") as fh:
        return [[row[c] or "" for c in CHECKPOINT_COLUMNS] for row in csv.DictReader(fh)]


def summary_number(x: float | None) -> float | None:
    """A figure of ``reconstruction/summary.json``: rounded to 5 decimals, None when missing or not finite."""
    return None if x is None or not math.isfinite(x) else round(float(x), 5)


def _read_json(path: Path) -> dict[str, Any]:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise InputError(f"{path}: unreadable ({exc.__class__.__name__})", hint="run 'railsight reconstruct' first") from None
    except ValueError:
        raise InputError(f"{path}: not JSON", hint="rerun 'railsight reconstruct --force'") from None
    if not isinstance(data, dict):
        raise InputError(f"{path}: not a JSON object", hint="rerun 'railsight reconstruct --force'")
    return data

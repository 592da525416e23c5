"""The columns of ``ingest/frames.csv`` that the chunk plan reads, as arrays."""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from railsight.errors import InputError

__all__ = ["FrameColumns", "read_frame_columns"]


@dataclass(frozen=True)
class FrameColumns:
    """Per row of ``frames.csv``: frame number, video, position (NaN without one), GNSS usable, time in its video."""

    frame: NDArray[np.int64]
    video: NDArray[np.int64]
    e: NDArray[np.float64]
    n: NDArray[np.float64]
    gnss_ok: NDArray[np.bool_]
    video_time_s: NDArray[np.float64]


def read_frame_columns(path: Path) -> FrameColumns:
    """Read ``frames.csv`` (ingest's frame table) into arrays.

    Parameters
    ----------
    path
        The ``ingest/frames.csv`` of a project.

    Returns
    -------
    FrameColumns
        Empty cells are NaN (positions, times), 0 (video) or usable (``gnss_ok``).

    Raises
    ------
    InputError
        No such file, a missing ``frame``/``e``/``n`` column, or a cell that is not a number.
    """
    if not path.is_file():
        raise InputError(f"{path}: no such file", hint="run 'railsight ingest' first")
    cols: dict[str, list[str]] = {k: [] for k in ("frame", "video", "e", "n", "gnss_ok", "video_time_s")}
    with path.open(newline="", encoding="utf-8") as fh:
        reader = csv.DictReader(fh)
        missing = [c for c in ("frame", "e", "n") if c not in (reader.fieldnames or [])]
        if missing:
            raise InputError(f"{path}: missing column(s) {', '.join(missing)}", hint="rerun 'railsight ingest'")
        for row in reader:
            for k, values in cols.items():
                values.append(row.get(k) or "")

    def num(values: list[str]) -> NDArray[np.float64]:
        return np.array([float(v) if v else np.nan for v in values], dtype=np.float64)

    try:
        return FrameColumns(
            np.array([int(v) for v in cols["frame"]], dtype=np.int64),
            np.array([int(v) if v else 0 for v in cols["video"]], dtype=np.int64),
            num(cols["e"]), num(cols["n"]),
            np.array([v.strip().lower() != "false" for v in cols["gnss_ok"]], dtype=bool),
            num(cols["video_time_s"]),
        )
    except ValueError as exc:
        raise InputError(f"{path}: not a frames table ({exc})", hint="rerun 'railsight ingest'") from None

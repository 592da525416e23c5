"""``ingest/frames.csv``: one row per video frame, its time and camera position.

Columns (DESIGN.md): ``frame`` (global number over all videos), ``video_time_s``,
``utc`` (ISO 8601, microseconds), ``e``, ``n``, ``h`` (camera centre, project
CRS), ``heading_deg``, ``speed_mps``, ``clip``, ``gnss_ok``, ``stopped`` and
``video`` (index into ``inputs.video``).  A frame without a position has empty
``e, n, h``; a chunk's copy lists a slice of the campaign's rows.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from railsight.errors import InputError
from railsight.io.products import _csv

__all__ = ["FRAMES_COLUMNS", "FRAMES_CSV", "FramesTable", "read_frames", "write_frames"]

#: Where the table lives in a project (ingest writes it).
FRAMES_CSV = "ingest/frames.csv"
FRAMES_COLUMNS = (
    "frame", "video_time_s", "utc", "e", "n", "h", "heading_deg", "speed_mps", "clip", "gnss_ok", "stopped", "video",
)
_HINT = "rerun 'railsight ingest'"


@dataclass(frozen=True)
class FramesTable:
    """The columns of ``frames.csv``, one array each, all of the same length.

    Attributes
    ----------
    frame
        Global frame number.
    video_time_s
        Time in its video (s); NaN when not given.
    utc
        GNSS time of the frame (POSIX seconds); NaN when not given.
    e, n, h
        Camera centre in the project CRS (m); NaN without a position.
    heading_deg, speed_mps
        Direction and speed of travel; NaN when not known.
    clip
        ``clip`` as ingest wrote it; -1 when not given.
    gnss_ok
        Whether the position comes from a valid fix (True when not given).
    stopped
        Whether the train stands (False when not given).
    video
        Index of the frame's video; -1 when the file has no ``video`` column.
    """

    frame: NDArray[np.int64]
    video_time_s: NDArray[np.float64]
    utc: NDArray[np.float64]
    e: NDArray[np.float64]
    n: NDArray[np.float64]
    h: NDArray[np.float64]
    heading_deg: NDArray[np.float64]
    speed_mps: NDArray[np.float64]
    clip: NDArray[np.int64]
    gnss_ok: NDArray[np.bool_]
    stopped: NDArray[np.bool_]
    video: NDArray[np.int64]

    def __len__(self) -> int:
        return len(self.frame)

    def select(self, rows: slice | NDArray[np.bool_] | NDArray[np.int64]) -> FramesTable:
        """The table of the rows ``rows`` (a slice, a mask or indices)."""
        return replace(self, **{f.name: getattr(self, f.name)[rows] for f in fields(self)})

    def positions(self) -> NDArray[np.bool_]:
        """Rows with a finite ``e`` and ``n``."""
        return np.isfinite(self.e) & np.isfinite(self.n)


def _parse_utc(text: str | None) -> float:
    if not text:
        return math.nan
    try:
        stamp = datetime.fromisoformat(text)
    except ValueError:
        return math.nan
    if stamp.tzinfo is None:
        stamp = stamp.replace(tzinfo=UTC)
    return stamp.timestamp()


def _format_utc(utc: NDArray[np.float64]) -> list[str]:
    out = []
    for u in utc.tolist():
        if not math.isfinite(u):
            out.append("")
            continue
        # Rounded to the microsecond first: what is written reads back to the same text.
        stamp = datetime.fromtimestamp(round(u, 6), UTC)
        out.append(stamp.strftime("%Y-%m-%dT%H:%M:%S.%fZ"))
    return out


def read_frames(path: Path) -> FramesTable:
    """Read ``frames.csv``.

    Empty or unparsable numbers read as NaN; absent optional columns take the
    defaults :class:`FramesTable` lists.

    Parameters
    ----------
    path
        The file (usually ``project.root / FRAMES_CSV``).

    Returns
    -------
    FramesTable
        Its columns, in the file's row order.

    Raises
    ------
    InputError
        If the file is missing or unreadable, lacks the ``frame`` column, or
        holds a frame number or video index that is not an integer.
    """
    rows = _csv.read_rows(path, "frame", "run 'railsight ingest' first", "not found", _HINT)
    frame = _csv.ints(rows, "frame", "bad frame number {value}", path, _HINT)
    if (frame == _csv.MISSING_INT).any():
        raise InputError(f"{path}: bad frame number ''", hint=_HINT)
    return FramesTable(
        frame=frame,
        video_time_s=_csv.floats(rows, "video_time_s"),
        utc=np.array([_parse_utc(r.get("utc")) for r in rows], dtype=np.float64),
        e=_csv.floats(rows, "e"),
        n=_csv.floats(rows, "n"),
        h=_csv.floats(rows, "h"),
        heading_deg=_csv.floats(rows, "heading_deg"),
        speed_mps=_csv.floats(rows, "speed_mps"),
        clip=_csv.ints(rows, "clip", "bad clip {value} of frame {frame}", path, _HINT),
        gnss_ok=_csv.flags(rows, "gnss_ok", default=True),
        stopped=_csv.flags(rows, "stopped", default=False),
        video=_csv.ints(rows, "video", "bad video index {value} of frame {frame}", path, _HINT),
    )


def write_frames(path: Path, table: FramesTable) -> Path:
    """Write ``table`` as ``frames.csv`` (atomically): times to 6 decimals, positions, heading and speed to 4.

    Returns
    -------
    Path
        ``path``.
    """
    return _csv.write_csv(path, FRAMES_COLUMNS, [
        _csv.fmt_int(table.frame),
        _csv.fmt_float(table.video_time_s, 6),
        _format_utc(table.utc),
        *(_csv.fmt_float(c, 4) for c in (table.e, table.n, table.h, table.heading_deg, table.speed_mps)),
        [str(v) for v in table.clip.tolist()],  # -1 (no position) is a value here, written as such
        _csv.fmt_flag(table.gnss_ok),
        _csv.fmt_flag(table.stopped),
        _csv.fmt_int(table.video),
    ])

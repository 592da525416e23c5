"""``keyframes/keyframes.csv``: the key frames chosen, in the order of travel.

Columns (DESIGN.md): ``frame`` (global number, as in frames.csv),
``video_time_s``, ``image`` (path of the undistorted image, relative to
``keyframes/``; also its name in the COLMAP model), ``e``, ``n``, ``h``
(camera centre from frames.csv, empty without it), ``overlap`` (with the
previous key frame, 0..1; empty for the first) and ``inliers``.
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from railsight.errors import InputError
from railsight.io.products import _csv

__all__ = ["KEYFRAMES_COLUMNS", "KEYFRAMES_CSV", "KeyframesTable", "read_keyframes", "write_keyframes"]

#: Where the table lives in a project (keyframes writes it).
KEYFRAMES_CSV = "keyframes/keyframes.csv"
KEYFRAMES_COLUMNS = ("frame", "video_time_s", "image", "e", "n", "h", "overlap", "inliers")
_HINT = "rerun 'railsight keyframes'"


@dataclass(frozen=True)
class KeyframesTable:
    """The columns of ``keyframes.csv``, one array each, all of the same length.

    Attributes
    ----------
    frame
        Global frame number.
    video_time_s
        Time in its video (s).
    image
        Image path relative to ``keyframes/`` (``images/000123.jpg``).
    e, n, h
        Camera centre in the project CRS (m); NaN without a position.
    overlap
        Overlap with the previous key frame; NaN for the first.
    inliers
        Feature matches behind ``overlap``; -1 when not given.
    """

    frame: NDArray[np.int64]
    video_time_s: NDArray[np.float64]
    image: NDArray[np.str_]
    e: NDArray[np.float64]
    n: NDArray[np.float64]
    h: NDArray[np.float64]
    overlap: NDArray[np.float64]
    inliers: NDArray[np.int64]

    def __len__(self) -> int:
        return len(self.frame)

    def select(self, rows: slice | NDArray[np.bool_] | NDArray[np.int64]) -> KeyframesTable:
        """The table of the rows ``rows`` (a slice, a mask or indices)."""
        return replace(self, **{f.name: getattr(self, f.name)[rows] for f in fields(self)})


def read_keyframes(path: Path) -> KeyframesTable:
    """Read ``keyframes.csv``.

    Empty or unparsable numbers read as NaN.

    Parameters
    ----------
    path
        The file (usually ``project.root / KEYFRAMES_CSV``).

    Returns
    -------
    KeyframesTable
        Its columns, in the file's row order.

    Raises
    ------
    InputError
        If the file is missing or unreadable, lacks the ``image`` column, or
        holds a frame number that is not an integer.
    """
    rows = _csv.read_rows(path, "image", "run 'railsight keyframes' first", "no key frames", _HINT)
    frame = _csv.ints(rows, "frame", "bad frame number {value}", path, _HINT)
    if (frame == _csv.MISSING_INT).any():
        raise InputError(f"{path}: bad frame number ''", hint=_HINT)
    return KeyframesTable(
        frame=frame,
        video_time_s=_csv.floats(rows, "video_time_s"),
        image=np.array([r.get("image") or "" for r in rows], dtype=np.str_),
        e=_csv.floats(rows, "e"),
        n=_csv.floats(rows, "n"),
        h=_csv.floats(rows, "h"),
        overlap=_csv.floats(rows, "overlap"),
        inliers=_csv.ints(rows, "inliers", "bad inliers {value} of frame {frame}", path, _HINT),
    )


def write_keyframes(path: Path, table: KeyframesTable) -> Path:
    """Write ``table`` as ``keyframes.csv`` (atomically): times to 6 decimals, positions and overlap to 4.

    Returns
    -------
    Path
        ``path``.
    """
    return _csv.write_csv(path, KEYFRAMES_COLUMNS, [
        _csv.fmt_int(table.frame),
        _csv.fmt_float(table.video_time_s, 6),
        [str(v) for v in table.image.tolist()],
        *(_csv.fmt_float(c, 4) for c in (table.e, table.n, table.h, table.overlap)),
        _csv.fmt_int(table.inliers),
    ])

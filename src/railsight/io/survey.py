"""Survey and ground-control files: ``gcps.csv`` / ``survey.csv`` and ODM's ``gcp_list.txt``.

``gcps.csv`` / ``survey.csv``
    UTF-8 CSV with a header; columns ``id,e,n,h`` and optionally ``kind``
    (found by name, case-insensitive; other columns are ignored)::

        id,e,n,h,kind
        0,500012.345,3500001.234,101.234,gcp
        RL0001,500020.000,3500000.717,100.172,rail_left

    ``e, n`` are metres in the project CRS (DESIGN.md: default EPSG:32636),
    ``h`` is the ellipsoidal height.  ``kind`` is one of ``gcp``, ``check``,
    ``rail_left``, ``rail_right``; an empty or absent kind takes the
    reader's ``default_kind``.  Ids are text and must be unique (for GCPs the
    id is the ArUco marker id).

ODM ``gcp_list.txt``
    First line: the CRS, as a proj string (``+proj=utm +zone=36 ...``),
    ``EPSG:XXXX`` or ``WGS84 UTM 36N``.  Then one image observation per line:
    ``geo_x geo_y geo_z im_x im_y image_name [gcp_name [extra...]]``
    separated by whitespace; ``#`` starts a comment.

Malformed content raises :class:`~railsight.errors.FormatError` naming the
file and line.
"""

from __future__ import annotations

import csv
import io
import math
import os
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike, NDArray
from pyproj import CRS

from railsight.errors import FormatError, InputError, ParameterError
from railsight.io.atomic import atomic_path
from railsight.io.table import csv_text

__all__ = [
    "KINDS",
    "GcpObservations",
    "SurveyPoints",
    "parse_crs_line",
    "read_odm_gcp_list",
    "read_survey_csv",
    "write_odm_gcp_list",
    "write_survey_csv",
]

#: Allowed values of the ``kind`` column.
KINDS = ("gcp", "check", "rail_left", "rail_right")


@dataclass
class SurveyPoints:
    """Surveyed points (GCPs, check points, rail points).

    Attributes
    ----------
    id
        Point ids (text), unique.
    e, n, h
        Coordinates in the project CRS (metres; ``h`` ellipsoidal).
    kind
        One of :data:`KINDS` per point.
    """

    id: NDArray[np.str_]
    e: NDArray[np.float64]
    n: NDArray[np.float64]
    h: NDArray[np.float64]
    kind: NDArray[np.str_]

    def __post_init__(self) -> None:
        self.id = np.asarray(self.id, dtype=str).reshape(-1)
        self.kind = np.asarray(self.kind, dtype=str).reshape(-1)
        for name in ("e", "n", "h"):
            setattr(self, name, np.asarray(getattr(self, name), dtype=np.float64).reshape(-1))
        n = self.id.shape[0]
        if any(a.shape[0] != n for a in (self.e, self.n, self.h, self.kind)):
            raise ParameterError("SurveyPoints arrays must have equal length")
        bad = sorted(set(self.kind.tolist()) - set(KINDS))
        if bad:
            raise ParameterError(f"unknown survey point kind(s) {bad}", f"use one of {', '.join(KINDS)}")

    def __len__(self) -> int:
        return int(self.id.shape[0])

    def xyz(self) -> NDArray[np.float64]:
        """Return ``(N, 3)`` coordinates."""
        return np.column_stack([self.e, self.n, self.h])

    def select(self, mask: ArrayLike) -> SurveyPoints:
        """Return the points selected by a boolean or index array."""
        m = np.asarray(mask)
        return SurveyPoints(self.id[m], self.e[m], self.n[m], self.h[m], self.kind[m])

    def of_kind(self, *kinds: str) -> SurveyPoints:
        """Return the points whose kind is one of ``kinds``."""
        return self.select(np.isin(self.kind, kinds))

    @staticmethod
    def concat(parts: list[SurveyPoints]) -> SurveyPoints:
        """Join several records (ids must stay unique for writing)."""
        if not parts:
            empty = np.zeros(0, np.float64)
            return SurveyPoints(np.zeros(0, str), empty, empty.copy(), empty.copy(), np.zeros(0, str))
        return SurveyPoints(
            np.concatenate([p.id for p in parts]),
            np.concatenate([p.e for p in parts]),
            np.concatenate([p.n for p in parts]),
            np.concatenate([p.h for p in parts]),
            np.concatenate([p.kind for p in parts]),
        )


@dataclass
class GcpObservations:
    """Image observations of ground control (ODM ``gcp_list.txt``).

    Attributes
    ----------
    crs
        The CRS as ``EPSG:XXXX`` when it has an EPSG code, else the proj/WKT text.
    geo_x, geo_y, geo_z
        Ground coordinates in ``crs``.
    im_x, im_y
        Pixel coordinates in the image (ODM: origin at the top-left corner).
    image
        Image file names.
    gcp_name
        GCP names (empty string where the line has none).
    """

    crs: str
    geo_x: NDArray[np.float64]
    geo_y: NDArray[np.float64]
    geo_z: NDArray[np.float64]
    im_x: NDArray[np.float64]
    im_y: NDArray[np.float64]
    image: NDArray[np.str_]
    gcp_name: NDArray[np.str_]

    def __len__(self) -> int:
        return int(np.asarray(self.geo_x).shape[0])


def _read_text(p: Path, what: str) -> str:
    try:
        data = p.read_bytes()
    except OSError as exc:
        raise InputError(f"cannot read {what} {p}: {exc.strerror or exc}") from exc
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise FormatError(f"{what} {p} is not UTF-8 text", "save it as UTF-8") from exc
    if "\x00" in text:
        raise FormatError(f"{what} {p} contains NUL bytes; it is not a text file")
    return text


def _number(text: str, p: Path, line: int, name: str) -> float:
    try:
        v = float(text)
    except ValueError:
        v = math.nan
    if not math.isfinite(v):
        raise FormatError(f"{p} line {line}: {name} {text!r} is not a finite number", "fix or delete the row")
    return v


def read_survey_csv(path: str | os.PathLike[str], default_kind: str = "gcp") -> SurveyPoints:
    """Read ``gcps.csv`` / ``survey.csv`` (``id,e,n,h[,kind]``).

    Parameters
    ----------
    path
        The CSV file.
    default_kind
        Kind of rows without one (``gcp`` for gcps.csv, e.g. ``check`` for survey.csv).

    Returns
    -------
    SurveyPoints
        The points in file order.

    Raises
    ------
    InputError
        The file cannot be read.
    FormatError
        Missing columns, a malformed row or duplicate id (file and line named), or no rows.
    """
    if default_kind not in KINDS:
        raise ParameterError(f"default kind {default_kind!r} is not one of {', '.join(KINDS)}")
    p = Path(path)
    text = _read_text(p, "survey CSV")
    reader = csv.reader(io.StringIO(text, newline=""))
    ids: list[str] = []
    cols: list[list[float]] = [[], [], []]
    kinds: list[str] = []
    seen: dict[str, int] = {}
    try:
        header = next(reader, None)
        if header is None:
            raise FormatError(f"survey CSV {p} is empty", "expected a header id,e,n,h[,kind]")
        names = [c.strip().lower() for c in header]
        col = {n: i for i, n in enumerate(names)}
        missing = [c for c in ("id", "e", "n", "h") if c not in col]
        if missing:
            raise FormatError(
                f"survey CSV {p} line 1: missing column(s) {', '.join(missing)}",
                "the header must be id,e,n,h[,kind]",
            )
        for row in reader:
            line = reader.line_num
            if not row or all(c.strip() == "" for c in row):
                continue
            if row[0].lstrip().startswith("#"):
                continue
            if len(row) <= max(col[c] for c in ("id", "e", "n", "h")):
                raise FormatError(
                    f"survey CSV {p} line {line}: {len(row)} fields, expected {len(names)}",
                    "each row needs id,e,n,h",
                )
            pid = row[col["id"]].strip()
            if not pid:
                raise FormatError(f"survey CSV {p} line {line}: empty id", "give every point an id")
            if pid in seen:
                raise FormatError(
                    f"survey CSV {p} line {line}: id {pid!r} already used on line {seen[pid]}",
                    "ids must be unique",
                )
            seen[pid] = line
            vals = [_number(row[col[c]].strip(), p, line, c) for c in ("e", "n", "h")]
            k = row[col["kind"]].strip().lower() if "kind" in col and col["kind"] < len(row) else ""
            k = k or default_kind
            if k not in KINDS:
                raise FormatError(
                    f"survey CSV {p} line {line}: kind {k!r} is not one of {', '.join(KINDS)}", "fix the kind column"
                )
            ids.append(pid)
            for c, v in zip(cols, vals, strict=True):
                c.append(v)
            kinds.append(k)
    except csv.Error as exc:
        raise FormatError(f"survey CSV {p} line {reader.line_num}: {exc}") from exc
    if not ids:
        raise FormatError(f"survey CSV {p} has no points", "add rows id,e,n,h[,kind]")
    e, n, h = (np.array(c, dtype=np.float64) for c in cols)
    return SurveyPoints(np.array(ids, dtype=str), e, n, h, np.array(kinds, dtype=str))


def write_survey_csv(path: str | os.PathLike[str], points: SurveyPoints, decimals: int = 4) -> Path:
    """Write points as ``id,e,n,h,kind`` CSV, atomically.

    Parameters
    ----------
    path
        Target file (``gcps.csv`` / ``survey.csv``).
    points
        The points (ids unique).
    decimals
        Decimals of the coordinates (4 = 0.1 mm).

    Returns
    -------
    Path
        The written file.
    """
    if len(set(points.id.tolist())) != len(points):
        raise ParameterError("survey point ids must be unique to be written")
    rows = (
        [points.id[i], f"{points.e[i]:.{decimals}f}", f"{points.n[i]:.{decimals}f}", f"{points.h[i]:.{decimals}f}", points.kind[i]]
        for i in range(len(points))
    )
    with atomic_path(path) as tmp:
        tmp.write_text(csv_text(["id", "e", "n", "h", "kind"], rows), encoding="utf-8")
    return Path(path)


_UTM = re.compile(r"^\s*WGS\s*-?\s*84\s+UTM\s+(\d{1,2})\s*([NS])\s*$", re.IGNORECASE)


def parse_crs_line(text: str) -> str:
    """Normalise the CRS line of ``gcp_list.txt`` to ``EPSG:XXXX`` (or the proj text).

    Raises
    ------
    ValueError
        When pyproj does not understand the text.
    """
    m = _UTM.match(text)
    if m:
        zone = int(m.group(1))
        if not 1 <= zone <= 60:
            raise ValueError(f"UTM zone {zone} out of range")
        return f"EPSG:{32600 + zone if m.group(2).upper() == 'N' else 32700 + zone}"
    try:
        crs = CRS.from_user_input(text.strip())
    except Exception as exc:  # pyproj's CRSError and friends
        raise ValueError(str(exc)) from exc
    code = crs.to_epsg()
    return f"EPSG:{code}" if code is not None else text.strip()


def read_odm_gcp_list(path: str | os.PathLike[str]) -> GcpObservations:
    """Read an OpenDroneMap ``gcp_list.txt``.

    Parameters
    ----------
    path
        The file.

    Returns
    -------
    GcpObservations
        The CRS and one entry per observation line.

    Raises
    ------
    InputError
        The file cannot be read.
    FormatError
        Unknown CRS (line 1) or a malformed observation line (line named).
    """
    p = Path(path)
    text = _read_text(p, "GCP list")
    lines = text.splitlines()
    first = next((i for i, s in enumerate(lines) if s.strip() and not s.lstrip().startswith("#")), None)
    if first is None:
        raise FormatError(f"GCP list {p} is empty", "line 1 must be the CRS, e.g. EPSG:32636")
    try:
        crs = parse_crs_line(lines[first])
    except ValueError as exc:
        raise FormatError(
            f"GCP list {p} line {first + 1}: unknown CRS {lines[first].strip()[:60]!r}",
            "use EPSG:XXXX, a proj string or 'WGS84 UTM 36N'",
        ) from exc
    rows: list[list[float]] = []
    images: list[str] = []
    names: list[str] = []
    for i in range(first + 1, len(lines)):
        s = lines[i].split("#", 1)[0].strip()
        if not s:
            continue
        parts = s.split()
        if len(parts) < 6:
            raise FormatError(
                f"GCP list {p} line {i + 1}: {len(parts)} fields, expected geo_x geo_y geo_z im_x im_y image_name",
                "fix or delete the line",
            )
        rows.append([_number(v, p, i + 1, name) for v, name in zip(parts[:5], ("geo_x", "geo_y", "geo_z", "im_x", "im_y"), strict=True)])
        images.append(parts[5])
        names.append(parts[6] if len(parts) > 6 else "")
    if not rows:
        raise FormatError(f"GCP list {p} has no observations", "add lines geo_x geo_y geo_z im_x im_y image_name")
    a = np.array(rows, dtype=np.float64)
    return GcpObservations(crs, a[:, 0], a[:, 1], a[:, 2], a[:, 3], a[:, 4],
                           np.array(images, dtype=str), np.array(names, dtype=str))


def write_odm_gcp_list(path: str | os.PathLike[str], obs: GcpObservations) -> Path:
    """Write an ODM ``gcp_list.txt`` (CRS line, then one observation per line), atomically."""
    out = [obs.crs]
    for i in range(len(obs)):
        name = f" {obs.gcp_name[i]}" if obs.gcp_name[i] else ""
        out.append(
            f"{obs.geo_x[i]:.4f} {obs.geo_y[i]:.4f} {obs.geo_z[i]:.4f} {obs.im_x[i]:.2f} {obs.im_y[i]:.2f} "
            f"{obs.image[i]}{name}"
        )
    with atomic_path(path) as tmp:
        tmp.write_text("\n".join(out) + "\n", encoding="utf-8")
    return Path(path)

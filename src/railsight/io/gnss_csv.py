"""GNSS fixes as CSV (``gnss.csv``).

Format
------
UTF-8 text, comma-separated, one header line, one fix per line.  Columns are
found by name (order free, names case-insensitive, unknown columns ignored).

Geographic form (what :func:`write_gnss_csv` writes)::

    utc,lat,lon,h,quality,hdop,nsat,speed_mps,course_deg
    2024-05-01T10:00:00.000000Z,31.6351861,33.0000001,100.002,4,0.57,20,20.61,75.96

Projected form (read with ``crs=`` the CRS of ``e``/``n``, e.g. ``EPSG:32636``)::

    utc,e,n,h
    2024-05-01T10:00:00Z,500000.000,3500000.000,100.000

- ``utc``: ISO 8601 date-time; ``Z`` or an offset; a time without offset is UTC.
- ``lat``, ``lon``: WGS 84 degrees; ``e``, ``n``: metres in ``crs``.
- ``h``: ellipsoidal height in metres (may be empty).
- optional ``quality`` (GGA fix quality; default 1), ``hdop``, ``nsat``,
  ``speed_mps``, ``course_deg`` (may be empty).

Malformed rows raise :class:`~railsight.errors.FormatError` naming the file
and line: a CSV is written by a person or a script, so a bad row is a
mistake to fix rather than radio noise to skip (contrast NMEA).
"""

from __future__ import annotations

import csv
import io
import math
import os
from pathlib import Path

import numpy as np

from railsight.core.gnss import GnssFixes, GnssReadStats, wgs84_transformer
from railsight.errors import FormatError, InputError, ParameterError
from railsight.io.atomic import atomic_path
from railsight.io.gpx import _iso, parse_iso_utc

__all__ = ["read_gnss_csv", "write_gnss_csv"]

_COLUMNS = ("utc", "lat", "lon", "h", "quality", "hdop", "nsat", "speed_mps", "course_deg")


def _f(v: float, fmt: str) -> str:
    return format(v, fmt) if math.isfinite(v) else ""


def write_gnss_csv(path: str | os.PathLike[str], fixes: GnssFixes) -> Path:
    """Write fixes in the geographic form (see the module docstring), atomically.

    Parameters
    ----------
    path
        Target file (e.g. ``gnss.csv``).
    fixes
        Fixes with a known date.

    Returns
    -------
    Path
        The written file.
    """
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(_COLUMNS)
    for i in range(len(fixes)):
        w.writerow([
            _iso(float(fixes.utc[i])),
            f"{fixes.lat[i]:.10f}",
            f"{fixes.lon[i]:.10f}",
            _f(float(fixes.h[i]), ".4f"),
            int(fixes.quality[i]),
            _f(float(fixes.hdop[i]), ".2f"),
            int(fixes.nsat[i]) if fixes.nsat[i] >= 0 else "",
            _f(float(fixes.speed_mps[i]), ".4f"),
            _f(float(fixes.course_deg[i]), ".3f"),
        ])
    with atomic_path(path) as tmp:
        tmp.write_text(buf.getvalue(), encoding="utf-8")
    return Path(path)


def read_gnss_csv(
    path: str | os.PathLike[str], crs: str | int | None = None, min_quality: int = 1
) -> tuple[GnssFixes, GnssReadStats]:
    """Read a GNSS CSV in the geographic or projected form.

    Parameters
    ----------
    path
        The CSV file.
    crs
        CRS of ``e``/``n`` for the projected form (required there, ignored otherwise).
    min_quality
        Drop rows whose ``quality`` is below this.

    Returns
    -------
    fixes, stats
        Fixes in file order.

    Raises
    ------
    InputError
        The file cannot be read.
    FormatError
        Missing columns, a malformed row (file and line named) or no rows.
    ParameterError
        Projected form without ``crs``.
    """
    p = Path(path)
    try:
        text = p.read_bytes().decode("utf-8-sig")
    except OSError as exc:
        raise InputError(f"cannot read GNSS CSV {p}: {exc.strerror or exc}") from exc
    except UnicodeDecodeError as exc:
        raise FormatError(f"GNSS CSV {p} is not UTF-8 text", "save it as UTF-8 CSV") from exc
    if "\x00" in text:
        raise FormatError(f"GNSS CSV {p} contains NUL bytes; it is not a text CSV")
    reader = csv.reader(io.StringIO(text, newline=""))
    try:
        header = next(reader, None)
        if header is None:
            raise FormatError(f"GNSS CSV {p} is empty", "expected a header utc,lat,lon,h")
        names = [c.strip().lower() for c in header]
        col = {n: i for i, n in enumerate(names)}
        projected = "e" in col and "n" in col and not ("lat" in col and "lon" in col)
        need = ("utc", "e", "n") if projected else ("utc", "lat", "lon")
        missing = [c for c in need if c not in col]
        if missing:
            raise FormatError(
                f"GNSS CSV {p} line 1: missing column(s) {', '.join(missing)}",
                "the header must be utc,lat,lon,h[,quality,hdop] or utc,e,n,h",
            )
        if projected and crs is None:
            raise ParameterError(f"GNSS CSV {p} has projected e,n columns but no CRS was given", "pass crs=EPSG:XXXX")
        stats = GnssReadStats(source=str(p))
        rows: list[list[float]] = []
        for row in reader:
            line = reader.line_num
            stats.lines += 1
            if not row or all(c.strip() == "" for c in row):
                stats.ignored += 1
                continue
            if len(row) < len(names):
                row = row + [""] * (len(names) - len(row))

            def get(name: str, row: list[str] = row) -> str:
                i = col.get(name)
                return row[i].strip() if i is not None else ""

            try:
                utc = parse_iso_utc(get("utc"))
                a = float(get("e" if projected else "lon"))
                b = float(get("n" if projected else "lat"))
                h = float(get("h")) if get("h") else math.nan
                q = int(get("quality")) if get("quality") else 1
                hdop = float(get("hdop")) if get("hdop") else math.nan
                nsat = int(get("nsat")) if get("nsat") else -1
                sp = float(get("speed_mps")) if get("speed_mps") else math.nan
                co = float(get("course_deg")) if get("course_deg") else math.nan
                if not (math.isfinite(a) and math.isfinite(b) and math.isfinite(utc)):
                    raise ValueError("position or time not finite")
                if not projected and not (abs(b) <= 90.0 and abs(a) <= 180.0):
                    raise ValueError("latitude/longitude out of range")
                if not (0 <= q <= 99 and -1 <= nsat <= 999):
                    raise ValueError("quality or nsat out of range")
            except (ValueError, OverflowError) as exc:
                raise FormatError(
                    f"GNSS CSV {p} line {line}: malformed row ({exc})",
                    "utc must be ISO 8601, positions numbers",
                ) from exc
            if q < min_quality:
                stats.dropped_quality += 1
                continue
            rows.append([utc, b, a, h, q, hdop, nsat, sp, co])
    except csv.Error as exc:
        raise FormatError(f"GNSS CSV {p} line {reader.line_num}: {exc}") from exc
    if not rows:
        raise FormatError(f"no usable fix in GNSS CSV {p} ({stats.lines} rows, {stats.dropped_quality} below quality)")
    arr = np.array(rows, dtype=np.float64)
    lat, lon, height = arr[:, 1], arr[:, 2], arr[:, 3]
    if projected and crs is not None:  # crs is never None here (checked above); the test says so to mypy
        tr = wgs84_transformer(crs, inverse=False)
        # A missing height must not poison the horizontal conversion: convert at 0 and restore NaN.
        h_in = np.where(np.isfinite(height), height, 0.0)
        lon, lat, h_out = (np.asarray(v, float) for v in tr.transform(arr[:, 2], arr[:, 1], h_in))
        height = np.where(np.isfinite(height), h_out, np.nan)
        if not (np.all(np.isfinite(lat)) and np.all(np.isfinite(lon))):
            raise FormatError(f"GNSS CSV {p}: e,n do not convert from {crs} to latitude/longitude", "check the CRS")
    fixes = GnssFixes(
        utc=arr[:, 0], lat=lat, lon=lon, h=height,
        quality=arr[:, 4].astype(np.int16), hdop=arr[:, 5], nsat=arr[:, 6].astype(np.int16),
        speed_mps=arr[:, 7], course_deg=arr[:, 8],
    )
    stats.fixes = len(fixes)
    return fixes, stats

"""GPX 1.1 tracks: writer and a safe reader.

Writer
    One ``<trk>/<trkseg>`` with a ``<trkpt lat lon>`` per fix holding
    ``<ele>`` (ellipsoidal height, metres — GPX says "elevation" without a
    datum; railsight writes the WGS 84 ellipsoidal height), ``<time>`` (ISO
    8601 UTC with microseconds), ``<fix>``, ``<sat>``, ``<hdop>`` and, in
    ``<extensions>``, Garmin's TrackPointExtension v2 ``speed`` (m/s) and
    ``course`` (degrees) plus ``rs:quality`` (the GGA fix quality, which GPX's
    ``<fix>`` cannot express for RTK).

Reader
    Parses with :mod:`defusedxml`, so a file with a DTD or entity
    declaration is refused (:class:`~railsight.errors.FormatError`) rather
    than expanded.  Accepts GPX 1.0 and 1.1 (any namespace; elements are
    matched by local name), ``trkpt`` (or ``rtept`` when there is no track).
    Points without a valid ``time`` or position are counted as malformed and
    skipped.  Quality comes from ``rs:quality`` or else ``<fix>``
    (``none`` 0, ``2d``/``3d`` 1, ``dgps`` 2, ``pps`` 3; absent: 1).
"""

from __future__ import annotations

import datetime as _dt
import math
import os
import xml.etree.ElementTree as ET
from pathlib import Path
from xml.sax.saxutils import escape

import defusedxml
import defusedxml.ElementTree as DET
import numpy as np

from railsight.core.gnss import GnssFixes, GnssReadStats
from railsight.errors import FormatError, InputError
from railsight.io.atomic import atomic_path

__all__ = ["parse_iso_utc", "read_gpx", "write_gpx"]

GPX_NS = "http://www.topografix.com/GPX/1/1"
TPX_NS = "http://www.garmin.com/xmlschemas/TrackPointExtension/v2"
RS_NS = "https://github.com/railsight/gpx/1"
_FIX_OUT = {0: "none", 1: "3d", 2: "dgps", 3: "pps", 4: "dgps", 5: "dgps"}
_FIX_IN = {"none": 0, "2d": 1, "3d": 1, "dgps": 2, "pps": 3}


def _iso(utc: float) -> str:
    us = int(round(utc * 1e6))
    t = _dt.datetime(1970, 1, 1, tzinfo=_dt.UTC) + _dt.timedelta(microseconds=us)
    return t.strftime("%Y-%m-%dT%H:%M:%S.%fZ")


def parse_iso_utc(text: str) -> float:
    """Parse an ISO 8601 time (``Z``, offset or naive = UTC) to POSIX seconds.

    Raises
    ------
    ValueError
        When ``text`` is not an ISO 8601 date-time.
    """
    s = text.strip()
    if not s or len(s) > 40:
        raise ValueError("not an ISO time")
    # fromisoformat accepts 'Z' (3.11+); fractions longer than 6 digits are trimmed first.
    if "." in s:
        head, _, frac = s.partition(".")
        digits = len(frac) - len(frac.lstrip("0123456789"))
        if digits > 6:
            s = head + "." + frac[:6] + frac[digits:]
    t = _dt.datetime.fromisoformat(s)
    if t.tzinfo is None:
        t = t.replace(tzinfo=_dt.UTC)
    return (t - _dt.datetime(1970, 1, 1, tzinfo=_dt.UTC)).total_seconds()


def write_gpx(path: str | os.PathLike[str], fixes: GnssFixes, name: str = "railsight") -> Path:
    """Write fixes as a GPX 1.1 track, atomically.

    Parameters
    ----------
    path
        Target file (e.g. ``gnss.gpx``).
    fixes
        Fixes with a known date.
    name
        Track name.

    Returns
    -------
    Path
        The written file.
    """
    out = [
        '<?xml version="1.0" encoding="UTF-8"?>',
        f'<gpx version="1.1" creator="railsight" xmlns="{GPX_NS}" xmlns:gpxtpx="{TPX_NS}" xmlns:rs="{RS_NS}">',
        f"  <trk><name>{escape(name)}</name><trkseg>",
    ]
    for i in range(len(fixes)):
        q = int(fixes.quality[i])
        parts = [f'    <trkpt lat="{fixes.lat[i]:.10f}" lon="{fixes.lon[i]:.10f}">']
        if math.isfinite(fixes.h[i]):
            parts.append(f"<ele>{fixes.h[i]:.4f}</ele>")
        parts.append(f"<time>{_iso(float(fixes.utc[i]))}</time>")
        parts.append(f"<fix>{_FIX_OUT.get(q, '3d')}</fix>")
        if fixes.nsat[i] >= 0:
            parts.append(f"<sat>{int(fixes.nsat[i])}</sat>")
        if math.isfinite(fixes.hdop[i]):
            parts.append(f"<hdop>{fixes.hdop[i]:.2f}</hdop>")
        ext = ["<extensions><gpxtpx:TrackPointExtension>"]
        if math.isfinite(fixes.speed_mps[i]):
            ext.append(f"<gpxtpx:speed>{fixes.speed_mps[i]:.4f}</gpxtpx:speed>")
        if math.isfinite(fixes.course_deg[i]):
            ext.append(f"<gpxtpx:course>{fixes.course_deg[i] % 360.0:.3f}</gpxtpx:course>")
        ext.append(f"</gpxtpx:TrackPointExtension><rs:quality>{q}</rs:quality></extensions>")
        parts.append("".join(ext))
        parts.append("</trkpt>")
        out.append("".join(parts))
    out += ["  </trkseg></trk>", "</gpx>", ""]
    with atomic_path(path) as tmp:
        tmp.write_text("\n".join(out), encoding="utf-8")
    return Path(path)


def _local(tag: object) -> str:
    return tag.rsplit("}", 1)[-1] if isinstance(tag, str) else ""


def _child_text(el: ET.Element, name: str) -> str | None:
    for c in el:
        if _local(c.tag) == name:
            return (c.text or "").strip()
    return None


def _find_ext(el: ET.Element, name: str) -> str | None:
    for c in el.iter():
        if c is not el and _local(c.tag) == name:
            return (c.text or "").strip()
    return None


def _num(text: str | None) -> float:
    if text is None or text == "":
        return math.nan
    v = float(text)  # ValueError handled by the caller
    return v if math.isfinite(v) else math.nan


def read_gpx(path: str | os.PathLike[str], min_quality: int = 1) -> tuple[GnssFixes, GnssReadStats]:
    """Read a GPX track safely (no DTD, no entities).

    Parameters
    ----------
    path
        The GPX file.
    min_quality
        Drop points whose fix quality is below this (0 keeps ``<fix>none</fix>``).

    Returns
    -------
    fixes, stats
        Fixes in file order (``h`` from ``<ele>``) and counts.

    Raises
    ------
    InputError
        The file cannot be read.
    FormatError
        Not well-formed XML, has a DTD/entities, is not GPX, or holds no usable point.
    """
    p = Path(path)
    try:
        data = p.read_bytes()
    except OSError as exc:
        raise InputError(f"cannot read GPX file {p}: {exc.strerror or exc}") from exc
    try:
        root = DET.fromstring(data, forbid_dtd=True, forbid_entities=True, forbid_external=True)
    except defusedxml.DefusedXmlException as exc:
        raise FormatError(
            f"GPX file {p} declares a DTD or entities, which railsight refuses to expand",
            "export the track again without a DOCTYPE",
        ) from exc
    except (ET.ParseError, ValueError, UnicodeError, LookupError) as exc:  # LookupError: unknown encoding=
        raise FormatError(f"GPX file {p} is not well-formed XML: {exc}", "check that it is a GPX file") from exc
    if _local(root.tag) != "gpx":
        raise FormatError(f"{p} is not a GPX file (root element <{_local(root.tag)}>)")
    points = [el for el in root.iter() if _local(el.tag) == "trkpt"]
    if not points:
        points = [el for el in root.iter() if _local(el.tag) == "rtept"]
    stats = GnssReadStats(source=str(p))
    rows: list[tuple[float, float, float, float, int, float, int, float, float]] = []
    for el in points:
        stats.lines += 1
        try:
            lat = float(el.get("lat", "nan"))
            lon = float(el.get("lon", "nan"))
            t_text = _child_text(el, "time")
            if t_text is None or not (abs(lat) <= 90.0 and abs(lon) <= 180.0):
                raise ValueError("no time or position")
            utc = parse_iso_utc(t_text)
            h = _num(_child_text(el, "ele"))
            q_text = _find_ext(el, "quality")
            fix = _child_text(el, "fix")
            if q_text is not None and q_text.isdigit() and len(q_text) < 3:
                q = int(q_text)
            elif fix is not None:
                q = _FIX_IN.get(fix, 1)
            else:
                q = 1
            sat_text = _child_text(el, "sat")
            nsat = int(sat_text) if sat_text and sat_text.isdigit() and len(sat_text) < 4 else -1
            hdop = _num(_child_text(el, "hdop"))
            # GPX 1.0 has <speed>/<course> in the point; 1.1 files carry them in extensions.
            speed = _num(_find_ext(el, "speed"))
            course = _num(_find_ext(el, "course"))
        except (ValueError, OverflowError):
            stats.malformed += 1
            continue
        if q < min_quality:
            stats.dropped_quality += 1
            continue
        rows.append((utc, lat, lon, h, q, hdop, nsat, speed, course))
    if not rows:
        raise FormatError(
            f"no usable track point in GPX file {p} ({stats.lines} points, {stats.malformed} malformed, "
            f"{stats.dropped_quality} below quality {min_quality})",
            "points need lat, lon and time",
        )
    a = list(zip(*rows, strict=True))
    fixes = GnssFixes(
        utc=np.array(a[0], float),
        lat=np.array(a[1], float),
        lon=np.array(a[2], float),
        h=np.array(a[3], float),
        quality=np.array(a[4], dtype=np.int16),
        hdop=np.array(a[5], float),
        nsat=np.array(a[6], dtype=np.int16),
        speed_mps=np.array(a[7], float),
        course_deg=np.array(a[8], float),
    )
    stats.fixes = len(fixes)
    return fixes, stats

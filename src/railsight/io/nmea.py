"""NMEA 0183 GNSS logs: GGA + RMC writer, GGA/RMC/ZDA reader.

Writer
    One ``GGA`` and one ``RMC`` sentence per fix (talker ``GP`` by default),
    CRLF line ends, valid checksums.  Latitude/longitude use ``ddmm.mmmmmmm``
    / ``dddmm.mmmmmmm`` (7 decimals of minutes ≈ 0.2 mm, enough for RTK);
    time is ``hhmmss.ss`` UTC; RMC carries ``ddmmyy``.  **Heights:** GGA field
    9 ("altitude above mean sea level") is written as the *ellipsoidal* height
    and the geoid separation (field 11) as ``0.000``, so that
    ``altitude + separation`` — what the reader returns — is exactly the
    ellipsoidal height.  Speed is in knots, course in degrees true; a fix with
    unknown course leaves the field empty.

Reader
    Accepts any talker (``GP``, ``GN``, ``GL``, ``GA``, ``GB``, ``BD``, ``GQ``,
    ``GI``), text before the ``$`` (e.g. logger time stamps), CR/LF or LF.
    Lines with a missing or wrong checksum are counted and skipped, as are
    malformed sentences.  Sentences are grouped into epochs by time of day;
    an epoch takes position/height/quality/HDOP/satellites from GGA and
    speed/course/date from RMC (position from RMC only when there is no GGA).
    The date comes from RMC or ZDA; when time goes backwards by more than
    12 h with no new date, the next day is assumed (midnight rollover).  For
    GGA-only logs pass ``date``; without it the times are seconds of day and
    ``GnssFixes.date_known`` is False.  Height is ``altitude + geoid
    separation`` (ellipsoidal).
"""

from __future__ import annotations

import datetime as _dt
import math
import os
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from railsight.core.gnss import GnssFixes, GnssReadStats
from railsight.errors import FormatError, InputError, ParameterError
from railsight.io.atomic import atomic_path

__all__ = ["checksum", "format_gga", "format_rmc", "parse_nmea_text", "read_nmea", "write_nmea"]

KNOT_MPS = 1852.0 / 3600.0
_TALKERS = frozenset({"GP", "GN", "GL", "GA", "GB", "BD", "GQ", "GI"})
_SENTENCE = re.compile(r"\$([A-Z]{2})([A-Z]{3}),([^*$]*)\*([0-9A-Fa-f]{2})\s*$")
_DAY = 86400.0


def checksum(body: str) -> str:
    """Return the two-digit hex XOR checksum of the text between ``$`` and ``*``."""
    c = 0
    for ch in body.encode("latin-1", errors="replace"):
        c ^= ch
    return f"{c:02X}"


def _sentence(body: str) -> str:
    return f"${body}*{checksum(body)}"


def _fmt_time(utc: float) -> str:
    cs = int(round((utc % _DAY) * 100.0))  # centiseconds of day
    if cs >= 8_640_000:
        cs -= 8_640_000
    hh, rem = divmod(cs, 360_000)
    mm, rem = divmod(rem, 6000)
    return f"{hh:02d}{mm:02d}{rem // 100:02d}.{rem % 100:02d}"


def _fmt_angle(value: float, deg_digits: int, pos: str, neg: str, decimals: int = 7) -> tuple[str, str]:
    # Integer arithmetic so that rounding 59.99999995' carries into the degrees.
    scale = 10**decimals
    total = int(round(abs(value) * 60.0 * scale))
    deg, minutes = divmod(total, 60 * scale)
    mint, mfrac = divmod(minutes, scale)
    return f"{deg:0{deg_digits}d}{mint:02d}.{mfrac:0{decimals}d}", (pos if value >= 0 else neg)


def format_gga(utc: float, lat: float, lon: float, h: float, quality: int = 1, nsat: int = 12,
               hdop: float = 1.0, talker: str = "GP") -> str:
    """Return one GGA sentence (without line end); ``h`` is written as altitude with separation 0."""
    la, ns = _fmt_angle(lat, 2, "N", "S")
    lo, ew = _fmt_angle(lon, 3, "E", "W")
    alt = "" if not math.isfinite(h) else f"{h:.3f}"
    hd = "" if not math.isfinite(hdop) else f"{hdop:.2f}"
    ns_ = "" if nsat < 0 else f"{nsat:02d}"
    body = f"{talker}GGA,{_fmt_time(utc)},{la},{ns},{lo},{ew},{int(quality)},{ns_},{hd},{alt},M,0.000,M,,"
    return _sentence(body)


def format_rmc(utc: float, lat: float, lon: float, speed_mps: float, course_deg: float,
               quality: int = 1, talker: str = "GP") -> str:
    """Return one RMC sentence (NMEA 2.3 with mode indicator); date from ``utc``."""
    la, ns = _fmt_angle(lat, 2, "N", "S")
    lo, ew = _fmt_angle(lon, 3, "E", "W")
    day = _dt.datetime.fromtimestamp(math.floor(utc / _DAY) * _DAY, tz=_dt.UTC)
    status = "A" if quality > 0 else "V"
    mode = {0: "N", 1: "A", 2: "D", 4: "R", 5: "F"}.get(int(quality), "A")
    sog = "" if not math.isfinite(speed_mps) else f"{speed_mps / KNOT_MPS:.3f}"
    cog = "" if not math.isfinite(course_deg) else f"{course_deg % 360.0:.2f}"
    body = f"{talker}RMC,{_fmt_time(utc)},{status},{la},{ns},{lo},{ew},{sog},{cog},{day:%d%m%y},,,{mode}"
    return _sentence(body)


def write_nmea(path: str | os.PathLike[str], fixes: GnssFixes, talker: str = "GP") -> Path:
    """Write fixes as GGA + RMC sentence pairs, atomically.

    Parameters
    ----------
    path
        Target file (e.g. ``gnss.nmea``).
    fixes
        Fixes with a known date (``fixes.date_known``).
    talker
        Two-letter talker id, e.g. ``GP`` or ``GN``.

    Returns
    -------
    Path
        The written file.
    """
    if talker not in _TALKERS:
        raise ParameterError(f"NMEA talker {talker!r} is not one of {sorted(_TALKERS)}")
    lines: list[str] = []
    for i in range(len(fixes)):
        u = float(fixes.utc[i])
        lat, lon = float(fixes.lat[i]), float(fixes.lon[i])
        q = int(fixes.quality[i])
        lines.append(format_gga(u, lat, lon, float(fixes.h[i]), q, int(fixes.nsat[i]), float(fixes.hdop[i]), talker))
        lines.append(format_rmc(u, lat, lon, float(fixes.speed_mps[i]), float(fixes.course_deg[i]), q, talker))
    with atomic_path(path) as tmp:
        with open(tmp, "w", encoding="ascii", newline="") as fh:
            fh.write("".join(line + "\r\n" for line in lines))
    return Path(path)


# ----------------------------------------------------------------------------- reader


class _Bad(Exception):
    """A sentence whose fields do not parse (counted as malformed)."""


def _digits(s: str) -> bool:
    # str.isdigit() is true for '²' and other non-ASCII digits that int() refuses.
    return s.isascii() and s.isdigit()


def _parse_tod(s: str) -> float:
    if len(s) < 6 or not _digits(s[:6]):
        raise _Bad
    hh, mm = int(s[0:2]), int(s[2:4])
    try:
        ss = float(s[4:])
    except ValueError as exc:
        raise _Bad from exc
    if hh > 23 or mm > 59 or not (0.0 <= ss < 61.0):
        raise _Bad
    return hh * 3600.0 + mm * 60.0 + ss


def _parse_angle(value: str, hemi: str, max_deg: float, pos: str, neg: str) -> float:
    try:
        v = float(value)
    except ValueError as exc:
        raise _Bad from exc
    if not math.isfinite(v) or v < 0:
        raise _Bad
    deg = math.floor(v / 100.0)
    minutes = v - deg * 100.0
    if minutes >= 60.0:
        raise _Bad
    out = deg + minutes / 60.0
    if out > max_deg or hemi not in (pos, neg):
        raise _Bad
    return -out if hemi == neg else out


def _float_or_nan(s: str) -> float:
    if s == "":
        return math.nan
    try:
        v = float(s)
    except ValueError as exc:
        raise _Bad from exc
    if not math.isfinite(v):
        raise _Bad
    return v


def _int_or(s: str, default: int) -> int:
    if s == "":
        return default
    if not _digits(s) or len(s) > 4:
        raise _Bad
    return int(s)


def _day_number(dd: int, mm: int, yyyy: int) -> int:
    try:
        d = _dt.date(yyyy, mm, dd)
    except ValueError as exc:
        raise _Bad from exc
    return (d - _dt.date(1970, 1, 1)).days


@dataclass
class _Epoch:
    tod: float
    rel_day: int
    lat: float = math.nan
    lon: float = math.nan
    h: float = math.nan
    quality: int = -1  # -1: no GGA seen yet
    hdop: float = math.nan
    nsat: int = -1
    speed: float = math.nan
    course: float = math.nan
    rmc_valid: bool | None = None
    rmc_lat: float = math.nan
    rmc_lon: float = math.nan


def parse_nmea_text(
    text: str,
    date: _dt.date | str | None = None,
    min_quality: int = 1,
    source: str = "<memory>",
) -> tuple[GnssFixes, GnssReadStats]:
    """Parse NMEA 0183 text (see the module docstring) into fixes.

    Parameters
    ----------
    text
        The log's content.
    date
        UTC date of the first fix, for logs without RMC/ZDA (ISO string or
        :class:`datetime.date`).  Ignored when the log carries dates.
    min_quality
        Drop fixes whose GGA quality is below this (0 keeps everything; RMC
        status ``V`` counts as quality 0).
    source
        Name used in messages and ``stats.source``.

    Returns
    -------
    fixes, stats
        The fixes in file order and what was read/skipped.
    """
    stats = GnssReadStats(source=source)
    epochs: list[_Epoch] = []
    # Day bookkeeping: rel_day counts inferred rollovers; an anchor (RMC/ZDA date)
    # fixes offset = absolute_day - rel_day from then on.
    rel_day = 0
    last_tod: float | None = None
    offsets: list[int | None] = []
    offset: int | None = None
    cur: _Epoch | None = None

    def epoch_for(tod: float) -> _Epoch:
        nonlocal cur, rel_day, last_tod
        if cur is not None and abs(cur.tod - tod) < 1e-3:
            return cur
        if last_tod is not None and tod < last_tod - _DAY / 2:
            rel_day += 1
            stats.rollovers += 1
        last_tod = tod
        cur = _Epoch(tod, rel_day)
        epochs.append(cur)
        offsets.append(offset)
        return cur

    def anchor(tod: float, day: int) -> None:
        nonlocal offset
        ep = epoch_for(tod)
        offset = day - ep.rel_day
        offsets[-1] = offset

    for raw in text.splitlines():
        stats.lines += 1
        line = raw.strip()
        start = line.rfind("$")
        if start < 0:
            if line == "":
                stats.ignored += 1
            else:
                stats.malformed += 1
            continue
        line = line[start:]
        if "*" not in line:
            stats.bad_checksum += 1
            continue
        m = _SENTENCE.match(line)
        if m is None:
            # A broken tail ('*' not followed by exactly two hex digits) is a checksum failure;
            # anything else (bad address field, stray characters) is malformed.
            tail = line[line.rindex("*") + 1 :].strip()
            if re.fullmatch(r"[0-9A-Fa-f]{2}", tail) is None:
                stats.bad_checksum += 1
            else:
                stats.malformed += 1
            continue
        talker, kind, payload, cs = m.groups()
        body = line[1 : line.index("*")]
        if checksum(body) != cs.upper():
            stats.bad_checksum += 1
            continue
        if talker not in _TALKERS or kind not in ("GGA", "RMC", "ZDA"):
            stats.ignored += 1
            continue
        f = payload.split(",")
        try:
            if kind == "GGA":
                if len(f) < 9:
                    raise _Bad
                tod = _parse_tod(f[0])
                q = _int_or(f[5], 0)
                if f[1] == "" or f[3] == "":
                    lat = lon = math.nan
                    q = 0
                else:
                    lat = _parse_angle(f[1], f[2], 90.0, "N", "S")
                    lon = _parse_angle(f[3], f[4], 180.0, "E", "W")
                nsat = _int_or(f[6], -1)
                hdop = _float_or_nan(f[7])
                alt = _float_or_nan(f[8])
                sep = _float_or_nan(f[10]) if len(f) > 10 else math.nan
                h = alt + (0.0 if math.isnan(sep) else sep)
                ep = epoch_for(tod)
                ep.lat, ep.lon, ep.h, ep.quality, ep.hdop, ep.nsat = lat, lon, h, q, hdop, nsat
            elif kind == "RMC":
                if len(f) < 9:
                    raise _Bad
                tod = _parse_tod(f[0])
                status = f[1]
                if status not in ("A", "V"):
                    raise _Bad
                if f[2] and f[4]:
                    lat = _parse_angle(f[2], f[3], 90.0, "N", "S")
                    lon = _parse_angle(f[4], f[5], 180.0, "E", "W")
                else:
                    lat = lon = math.nan
                sog = _float_or_nan(f[6])
                cog = _float_or_nan(f[7])
                d = f[8]
                day: int | None = None
                if d:
                    if len(d) != 6 or not _digits(d):
                        raise _Bad
                    yy = int(d[4:6])
                    day = _day_number(int(d[0:2]), int(d[2:4]), 2000 + yy if yy < 80 else 1900 + yy)
                if day is not None:
                    anchor(tod, day)
                ep = epoch_for(tod)
                ep.rmc_valid = status == "A"
                ep.rmc_lat, ep.rmc_lon = lat, lon
                ep.speed = sog * KNOT_MPS if math.isfinite(sog) else math.nan
                ep.course = cog % 360.0 if math.isfinite(cog) else math.nan
            else:  # ZDA
                if len(f) < 4:
                    raise _Bad
                tod = _parse_tod(f[0])
                if not (_digits(f[1]) and _digits(f[2]) and _digits(f[3]) and len(f[3]) == 4):
                    raise _Bad
                day = _day_number(int(f[1]), int(f[2]), int(f[3]))
                anchor(tod, day)
        except _Bad:
            stats.malformed += 1
            continue
        stats.sentences += 1
        stats.talkers[talker] = stats.talkers.get(talker, 0) + 1

    # Resolve days: epochs before the first anchor take the first anchor's offset.
    first = next((o for o in offsets if o is not None), None)
    if first is None:
        if date is not None:
            try:
                d0 = date if isinstance(date, _dt.date) else _dt.date.fromisoformat(str(date))
            except ValueError as exc:
                raise ParameterError(f"date {date!r} is not an ISO date (YYYY-MM-DD)") from exc
            first = (d0 - _dt.date(1970, 1, 1)).days
            stats.date_source = "argument"
        else:
            first = 0
            stats.date_source = "none"
    date_known = stats.date_source != "none"

    cols: dict[str, list[float]] = {k: [] for k in ("utc", "lat", "lon", "h", "q", "hdop", "nsat", "sp", "co")}
    running = first
    for ep, off in zip(epochs, offsets, strict=True):
        running = off if off is not None else running
        if ep.quality >= 0:
            lat, lon, q = ep.lat, ep.lon, ep.quality
        elif ep.rmc_valid is not None:
            lat, lon, q = ep.rmc_lat, ep.rmc_lon, (1 if ep.rmc_valid else 0)
        else:
            continue  # a ZDA-only epoch carries no position
        if ep.rmc_valid is False:
            q = 0
        if not (math.isfinite(lat) and math.isfinite(lon)) or q < min_quality:
            stats.dropped_quality += 1
            continue
        cols["utc"].append((running + ep.rel_day) * _DAY + ep.tod)
        cols["lat"].append(lat)
        cols["lon"].append(lon)
        cols["h"].append(ep.h)
        cols["q"].append(q)
        cols["hdop"].append(ep.hdop)
        cols["nsat"].append(ep.nsat)
        cols["sp"].append(ep.speed)
        cols["co"].append(ep.course)
    fixes = GnssFixes(
        utc=np.array(cols["utc"], float),
        lat=np.array(cols["lat"], float),
        lon=np.array(cols["lon"], float),
        h=np.array(cols["h"], float),
        quality=np.array(cols["q"], dtype=np.int16),
        hdop=np.array(cols["hdop"], float),
        nsat=np.array(cols["nsat"], dtype=np.int16),
        speed_mps=np.array(cols["sp"], float),
        course_deg=np.array(cols["co"], float),
        date_known=date_known,
    )
    stats.fixes = len(fixes)
    return fixes, stats


def read_nmea(
    path: str | os.PathLike[str],
    date: _dt.date | str | None = None,
    min_quality: int = 1,
) -> tuple[GnssFixes, GnssReadStats]:
    """Read an NMEA 0183 log (GGA/RMC/ZDA from any talker).

    Parameters
    ----------
    path
        The log file.
    date
        UTC date of the first fix for logs without RMC/ZDA dates.
    min_quality
        Minimum GGA fix quality kept (1: any valid fix; 4: RTK fixed only).

    Returns
    -------
    fixes, stats
        See :func:`parse_nmea_text`.

    Raises
    ------
    InputError
        The file cannot be read.
    FormatError
        The file holds no usable GNSS fix.
    """
    p = Path(path)
    try:
        data = p.read_bytes()
    except OSError as exc:
        raise InputError(f"cannot read NMEA file {p}: {exc.strerror or exc}") from exc
    # NMEA is ASCII; latin-1 maps every byte to one character so checksums stay byte-exact.
    fixes, stats = parse_nmea_text(data.decode("latin-1"), date, min_quality, str(p))
    if len(fixes) == 0:
        raise FormatError(
            f"no usable GNSS fix in NMEA file {p} ({stats.lines} lines, {stats.sentences} GGA/RMC/ZDA sentences, "
            f"{stats.bad_checksum} bad checksums, {stats.malformed} malformed, {stats.dropped_quality} below quality "
            f"{min_quality})",
            "check that it is an NMEA 0183 log with GGA or RMC sentences",
        )
    return fixes, stats

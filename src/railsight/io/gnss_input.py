"""GNSS input of any supported kind: recognised by content, read, merged and projected.

NMEA 0183 (:mod:`railsight.io.nmea`), GPX (:mod:`railsight.io.gpx`), CSV
(:mod:`railsight.io.gnss_csv`) or a GoPro MP4's own GPS5 telemetry
(:mod:`railsight.io.gpmf`); :func:`read_gnss` merges the fixes of all files
into one :class:`GnssData` in the project CRS, sorted by time.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from railsight.core.frames import utm_epsg
from railsight.core.timesync import ClockOffset, offset_from_gpsu
from railsight.errors import InputError, ParameterError, ProcessingError
from railsight.io.gnss_csv import read_gnss_csv
from railsight.io.gpmf import read_gopro_gps
from railsight.io.gpx import read_gpx
from railsight.io.nmea import read_nmea

log = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]

__all__ = ["GnssData", "GnssKind", "GnssSource", "detect_gnss_kind", "read_gnss", "same_file"]

GnssKind = str  # "nmea" | "gpx" | "csv" | "gopro"


@dataclass(frozen=True)
class GnssSource:
    """One GNSS input file and what was read from it.

    Attributes
    ----------
    path
        The file.
    kind
        ``nmea``, ``gpx``, ``csv`` or ``gopro``.
    fixes
        Fixes kept by the reader.
    records
        Lines (NMEA/CSV), points (GPX) or samples (GoPro) read.
    bad
        Lines/records/packets skipped as malformed or with a bad checksum.
    dropped_quality
        Fixes dropped for their fix quality or precision.
    clock
        GoPro only: the offset of this file's own video clock to GPS time.
    """

    path: Path
    kind: GnssKind
    fixes: int
    records: int
    bad: int
    dropped_quality: int
    clock: ClockOffset | None = None


@dataclass
class GnssData:
    """The fixes of all GNSS inputs, merged, in one projected CRS.

    Attributes
    ----------
    crs
        The CRS of ``e, n`` (``EPSG:XXXX``; resolved when ``auto`` was asked).
    crs_auto
        True when the CRS was chosen from the data.
    utc
        POSIX seconds of each fix, increasing.
    lat, lon
        WGS 84 degrees.
    e, n, h
        Projected coordinates and ellipsoidal height (h NaN where unknown).
    quality
        Fix quality (GGA code; GoPro: the GPS fix type).
    source
        Index into ``sources`` of each fix.
    sources
        The files read.
    warnings
        What the readers had to say (a GoPro precision fallback).
    """

    crs: str
    crs_auto: bool
    utc: FloatArray
    lat: FloatArray
    lon: FloatArray
    e: FloatArray
    n: FloatArray
    h: FloatArray
    quality: NDArray[np.int16]
    source: NDArray[np.int64]
    sources: list[GnssSource] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)

    def __len__(self) -> int:
        return int(self.utc.size)

    def gopro_clock(self, path: Path) -> ClockOffset | None:
        """The GPS clock offset of a GoPro file among the sources, if it is one."""
        for src in self.sources:
            if src.clock is not None and same_file(src.path, path):
                return src.clock
        return None


def same_file(a: Path, b: Path) -> bool:
    """Whether two paths name the same file (by inode where both exist, else by resolved path)."""
    try:
        return os.path.samefile(a, b)
    except OSError:
        return Path(a).resolve() == Path(b).resolve()


def detect_gnss_kind(path: str | os.PathLike[str]) -> GnssKind:
    """Recognise a GNSS file by its content (MP4, GPX/XML, NMEA sentences, else CSV).

    Raises
    ------
    InputError
        Missing or unreadable file.
    """
    p = Path(path)
    try:
        with p.open("rb") as fh:
            head = fh.read(4096)
    except FileNotFoundError:
        raise InputError(f"{p}: no such GNSS file", hint="check inputs.gnss in railsight.yaml") from None
    except OSError as exc:
        raise InputError(f"{p}: cannot read the GNSS file ({exc.strerror or exc})") from None
    if head[4:8] == b"ftyp" or p.suffix.lower() in (".mp4", ".mov", ".360"):
        return "gopro"
    text = head.decode("latin-1").lstrip("\ufeff\xef\xbb\xbf \t\r\n")
    if text.startswith("<") or p.suffix.lower() == ".gpx":
        return "gpx"
    lines = [ln for ln in text.splitlines()[:20] if ln.strip()]
    if any("$" in ln and "*" in ln for ln in lines) or p.suffix.lower() in (".nmea", ".nma", ".ubx.nmea"):
        return "nmea"
    return "csv"


def _project(lon: FloatArray, lat: FloatArray, h: FloatArray, crs: str) -> tuple[FloatArray, FloatArray, FloatArray]:
    from pyproj import CRS, Transformer

    src = CRS.from_epsg(4979)
    dst = CRS.from_user_input(crs)
    if not dst.is_projected:
        raise ParameterError(f"project.crs {crs} is not a projected CRS (metres)", hint="give a UTM or national grid EPSG code, or 'auto'")
    tr = Transformer.from_crs(src, dst.to_3d(), always_xy=True)
    known = np.isfinite(h)
    # An unknown height must not poison the horizontal conversion: convert at 0, restore NaN.
    e, n, hh = tr.transform(lon, lat, np.where(known, h, 0.0))
    return np.asarray(e, float), np.asarray(n, float), np.where(known, np.asarray(hh, float), np.nan)


def read_gnss(
    paths: list[Path],
    crs: str,
    min_quality: int = 1,
    nmea_date: str | None = None,
    gopro_min_fix: int = 3,
    gopro_max_precision: float = 500.0,
) -> GnssData:
    """Read and merge GNSS files of any supported kind, projected into ``crs``.

    Parameters
    ----------
    paths
        NMEA, GPX, CSV files or GoPro MP4s (the kind is recognised by content).
    crs
        ``EPSG:XXXX``, or ``auto`` for the UTM zone of the data.
    min_quality
        Minimum GGA fix quality of NMEA/GPX/CSV fixes.
    nmea_date
        UTC date for NMEA logs without RMC/ZDA dates.
    gopro_min_fix, gopro_max_precision
        Filters of GoPro GPS5 samples.

    Returns
    -------
    GnssData
        All fixes, sorted by time.  A GoPro file's sample times are its video
        times plus one robust GPS-clock offset (see
        :func:`~railsight.core.timesync.offset_from_gpsu`), not the jittery
        per-packet GPSU.

    Raises
    ------
    InputError, FormatError
        A file is missing, malformed, holds no fix, or (GoPro) has no GPS5.
    """
    if not paths:
        raise InputError("no GNSS input given", hint="give --gnss to 'railsight init' (NMEA, GPX, CSV or the GoPro MP4)")
    cols: dict[str, list[FloatArray]] = {k: [] for k in ("utc", "lat", "lon", "h", "q", "src")}
    sources: list[GnssSource] = []
    read_warnings: list[str] = []
    projected_csv = crs if crs != "auto" else None
    for k, path in enumerate(paths):
        path = Path(path)
        kind = detect_gnss_kind(path)
        clock = None
        if kind == "gopro":
            gps = read_gopro_gps(path, min_fix=gopro_min_fix, max_precision=gopro_max_precision)
            st = gps.stats
            if len(gps) == 0:
                raise InputError(
                    f"{path}: GoPro GPS5 has no usable fix ({st.samples} samples, {st.dropped_fix} below fix "
                    f"{gopro_min_fix}, {st.dropped_precision} imprecise)",
                    hint="record with GPS on and a fix, or give an external GNSS log",
                )
            try:
                clock = offset_from_gpsu(gps.video_time_s, gps.utc)
            except ProcessingError as exc:
                raise InputError(f"{path}: {exc.message}", hint="give an external GNSS log with --gnss") from None
            if st.precision_fallback:
                read_warnings.append(
                    f"{path}: every GPS5 sample with a fix has a precision (GPSP) above ingest.gopro_max_precision "
                    f"= {gopro_max_precision:g}; all {len(gps)} are used (best {float(np.nanmin(gps.precision)):g})"
                )
            utc = clock.offset_s + gps.video_time_s
            lat, lon, h = gps.lat, gps.lon, gps.alt
            q = np.asarray(gps.fix, float)
            sources.append(GnssSource(path, kind, len(gps), st.samples, st.bad_packets, st.dropped, clock))
        else:
            if kind == "nmea":
                fixes, rs = read_nmea(path, date=nmea_date, min_quality=min_quality)
            elif kind == "gpx":
                fixes, rs = read_gpx(path, min_quality=min_quality)
            else:
                fixes, rs = read_gnss_csv(path, crs=projected_csv, min_quality=min_quality)
            if not fixes.date_known:
                log.warning("%s: no date in the log; times are seconds of day (set ingest.nmea_date)", path)
            utc, lat, lon, h, q = fixes.utc, fixes.lat, fixes.lon, fixes.h, np.asarray(fixes.quality, float)
            sources.append(GnssSource(path, kind, len(fixes), rs.lines, rs.bad_checksum + rs.malformed, rs.dropped_quality))
        cols["utc"].append(np.asarray(utc, float))
        cols["lat"].append(np.asarray(lat, float))
        cols["lon"].append(np.asarray(lon, float))
        cols["h"].append(np.asarray(h, float))
        cols["q"].append(q)
        cols["src"].append(np.full(len(utc), k, dtype=float))
    utc = np.concatenate(cols["utc"])
    order = np.argsort(utc, kind="stable")
    lat, lon, h = (np.concatenate(cols[c])[order] for c in ("lat", "lon", "h"))
    auto = crs == "auto"
    if auto:
        crs = f"EPSG:{utm_epsg(lon, lat)}"
    e, n, hh = _project(lon, lat, h, crs)
    return GnssData(
        crs=crs,
        crs_auto=auto,
        utc=utc[order],
        lat=lat,
        lon=lon,
        e=e,
        n=n,
        h=hh,
        quality=np.concatenate(cols["q"])[order].astype(np.int16),
        source=np.concatenate(cols["src"])[order].astype(np.int64),
        sources=sources,
        warnings=read_warnings,
    )

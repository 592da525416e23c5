"""GNSS fixes as the readers return them and the simulator produces them.

Shared by the file readers in :mod:`railsight.io` (NMEA, GPX, CSV), the
simulated receiver in :mod:`railsight.sim.gnss` and the ingest stage.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from pyproj import CRS, Transformer

from railsight.errors import ParameterError

FloatArray = NDArray[np.float64]

__all__ = ["GnssFixes", "GnssReadStats", "wgs84_transformer"]


def wgs84_transformer(crs: str | int, inverse: bool = False) -> Transformer:
    """Projected CRS (3D) ↔ WGS 84 geographic 3D (EPSG:4979), lon/lat order."""
    try:
        src = CRS.from_user_input(crs)
    except Exception as exc:  # pyproj raises CRSError; any failure is a bad setting
        raise ParameterError(f"unknown CRS {crs!r}", "give an EPSG code such as EPSG:32636") from exc
    # to_3d(): heights then travel through the datum change instead of being dropped.
    src3 = src.to_3d()
    dst = CRS.from_epsg(4979)
    if inverse:
        return Transformer.from_crs(dst, src3, always_xy=True)
    return Transformer.from_crs(src3, dst, always_xy=True)



@dataclass
class GnssFixes:
    """GNSS fixes as arrays of equal length (one entry per epoch).

    Attributes
    ----------
    utc
        POSIX seconds (UTC), float64.  When the date is unknown
        (``date_known`` False, e.g. a GGA-only NMEA log read without a
        ``date``) these are seconds since 00:00 UTC of the first day,
        increasing by 86400 after each midnight.
    lat, lon
        WGS 84 latitude and longitude in degrees.
    h
        Ellipsoidal height in metres (NaN when the source has none).
    quality
        GGA fix quality (0 invalid, 1 GPS, 2 DGPS, 4 RTK fixed, 5 RTK float, ...), int16.
    hdop
        Horizontal dilution of precision (NaN when unknown).
    nsat
        Satellites used (-1 when unknown), int16.
    speed_mps
        Speed over ground in m/s (NaN when unknown).
    course_deg
        Course over ground in degrees clockwise from true north (NaN when unknown).
    date_known
        Whether ``utc`` carries a calendar date.
    """

    utc: FloatArray
    lat: FloatArray
    lon: FloatArray
    h: FloatArray
    quality: NDArray[np.int16]
    hdop: FloatArray
    nsat: NDArray[np.int16]
    speed_mps: FloatArray
    course_deg: FloatArray
    date_known: bool = True

    def __post_init__(self) -> None:
        n = len(np.asarray(self.utc))
        for f in fields(self):
            if f.name == "date_known":
                continue
            dtype = np.int16 if f.name in ("quality", "nsat") else np.float64
            arr = np.asarray(getattr(self, f.name), dtype=dtype).reshape(-1)
            if arr.shape[0] != n:
                raise ParameterError(f"GnssFixes.{f.name} has {arr.shape[0]} values, utc has {n}")
            setattr(self, f.name, arr)

    def __len__(self) -> int:
        return int(self.utc.shape[0])

    @classmethod
    def empty(cls, date_known: bool = True) -> GnssFixes:
        """Return a record with no fixes."""
        z = np.zeros(0)
        zi = np.zeros(0, dtype=np.int16)
        return cls(z, z, z, z, zi, z, zi, z, z, date_known)

    def select(self, mask: ArrayLike) -> GnssFixes:
        """Return the fixes where ``mask`` (boolean or index array) selects."""
        idx = np.asarray(mask)
        kwargs: dict[str, Any] = {
            f.name: getattr(self, f.name)[idx] for f in fields(self) if f.name != "date_known"
        }
        return GnssFixes(**kwargs, date_known=self.date_known)

    def utc_datetime64(self) -> NDArray[np.datetime64]:
        """Return ``utc`` as ``datetime64[us]`` (meaningful only when ``date_known``)."""
        return (np.round(self.utc * 1e6).astype(np.int64)).astype("datetime64[us]")

    def to_projected(self, crs: str | int) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Return ``e, n, h`` in a projected CRS (``h`` ellipsoidal, passed through).

        Parameters
        ----------
        crs
            Any pyproj-readable CRS, e.g. ``"EPSG:32636"`` or ``32636``.
        """
        tr = wgs84_transformer(crs, inverse=True)
        known = np.isfinite(self.h)
        # A missing height must not poison the horizontal conversion: convert at 0, restore NaN.
        e, n, h = tr.transform(self.lon, self.lat, np.where(known, self.h, 0.0))
        return np.asarray(e, float), np.asarray(n, float), np.where(known, np.asarray(h, float), np.nan)


@dataclass
class GnssReadStats:
    """What a GNSS reader saw: counts of lines/records and why some were skipped.

    Attributes
    ----------
    source
        File name (or ``"<memory>"``).
    lines
        Lines (NMEA, CSV) or points (GPX) read.
    sentences
        NMEA sentences with a valid checksum and a supported type (GGA/RMC/ZDA).
    bad_checksum
        NMEA lines whose checksum is missing or wrong (skipped).
    malformed
        Lines/records that could not be parsed (skipped).
    ignored
        Valid lines of types the reader does not use (e.g. GSV) or blank lines.
    dropped_quality
        Fixes dropped by the quality filter (invalid or below ``min_quality``).
    rollovers
        Midnight crossings: time of day going backwards by more than 12 h (the next
        day is assumed until an RMC/ZDA date says otherwise).
    date_source
        Where the date came from: ``"file"`` (RMC/ZDA/ISO time), ``"argument"`` or ``"none"``.
    fixes
        Fixes returned.
    """

    source: str = "<memory>"
    lines: int = 0
    sentences: int = 0
    bad_checksum: int = 0
    malformed: int = 0
    ignored: int = 0
    dropped_quality: int = 0
    rollovers: int = 0
    date_source: str = "file"
    fixes: int = 0
    talkers: dict[str, int] = field(default_factory=dict)

"""NMEA 0183 writer and reader: round trip, pynmea2, rollover, checksums, fuzzing."""

from __future__ import annotations

import datetime as dt
from pathlib import Path

import numpy as np
import pynmea2
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from fuzzing import Edit, apply_edits, byte_edits
from railsight.core.gnss import GnssFixes
from railsight.errors import FormatError, RailsightError
from railsight.io.nmea import (
    checksum,
    format_gga,
    parse_nmea_text,
    read_nmea,
    write_nmea,
)
from railsight.sim.gnss import simulate_gnss

CRS = "EPSG:32636"
T0 = dt.datetime(2024, 5, 1, 23, 58, 0, tzinfo=dt.UTC).timestamp()


def _truth(duration: float = 240.0):
    t = np.linspace(T0, T0 + duration, int(duration * 20) + 1)
    e = 500000.0 + 20.0 * (t - T0)
    n = 3500000.0 + 100.0 * np.sin((t - T0) / 60.0)
    h = 100.0 + 0.01 * (t - T0)
    return t, e, n, h


@pytest.fixture(scope="module")
def fixes() -> GnssFixes:
    return simulate_gnss(_truth(), CRS, rate_hz=5, noise="rtk", seed=3)


def _line(body: str) -> str:
    return f"${body}*{checksum(body)}"


def test_roundtrip_and_pynmea2(tmp_path: Path, fixes: GnssFixes) -> None:
    p = write_nmea(tmp_path / "gnss.nmea", fixes)
    got, stats = read_nmea(p)
    assert stats.bad_checksum == 0 and stats.malformed == 0
    assert len(got) == len(fixes) and got.date_known
    np.testing.assert_allclose(got.utc, fixes.utc, atol=0.006)
    np.testing.assert_allclose(got.lat, fixes.lat, atol=1e-8)
    np.testing.assert_allclose(got.lon, fixes.lon, atol=1e-8)
    np.testing.assert_allclose(got.h, fixes.h, atol=6e-4)
    np.testing.assert_array_equal(got.quality, 4)
    np.testing.assert_allclose(got.speed_mps, fixes.speed_mps, atol=1e-3)
    assert stats.rollovers == 1  # crossed midnight; RMC dates agree with the inferred day

    # pynmea2 (strict checksums) reads every line, and its positions match the truth within RTK noise.
    lat, lon, alt, days = [], [], [], []
    for line in p.read_text().splitlines():
        msg = pynmea2.parse(line, check=True)
        if isinstance(msg, pynmea2.types.talker.GGA):
            lat.append(msg.latitude)
            lon.append(msg.longitude)
            alt.append(float(msg.altitude) + float(msg.geo_sep))
            assert msg.gps_qual == 4
        else:
            days.append(msg.datestamp)
    assert days[0] == dt.date(2024, 5, 1) and days[-1] == dt.date(2024, 5, 2)
    tmp = GnssFixes(fixes.utc, lat, lon, alt, fixes.quality, fixes.hdop, fixes.nsat, fixes.speed_mps, fixes.course_deg)
    e, n, h = tmp.to_projected(CRS)
    t, te, tn, th = _truth()
    de = e - np.interp(fixes.utc, t, te)
    dn = n - np.interp(fixes.utc, t, tn)
    dh = h - np.interp(fixes.utc, t, th)
    assert 0.01 < np.std(de) < 0.03 and 0.01 < np.std(dn) < 0.03
    assert np.abs(np.hypot(de, dn)).max() < 0.12
    assert 0.02 < np.std(dh) < 0.04


def test_angle_formatting_carries_minutes() -> None:
    s = format_gga(0.0, 59.99999999999, -0.999999999999, 1.0)
    msg = pynmea2.parse(s, check=True)
    assert msg.lat == "6000.0000000" and msg.lat_dir == "N"
    assert msg.lon == "00100.0000000" and msg.lon_dir == "W"


def test_midnight_rollover_gga_only() -> None:
    lines = [
        _line("GNGGA,235959.00,4807.0380000,N,01131.0000000,E,1,08,0.9,545.4,M,46.9,M,,"),
        _line("GNGGA,235959.50,4807.0380000,N,01131.0000000,E,1,08,0.9,545.4,M,46.9,M,,"),
        _line("GNGGA,000000.00,4807.0380000,N,01131.0000000,E,1,08,0.9,545.4,M,46.9,M,,"),
        _line("GNGGA,000000.50,4807.0380000,N,01131.0000000,E,1,08,0.9,545.4,M,46.9,M,,"),
    ]
    fx, stats = parse_nmea_text("\n".join(lines), date="2024-12-31")
    assert stats.rollovers == 1 and stats.date_source == "argument"
    np.testing.assert_allclose(np.diff(fx.utc), 0.5)
    assert str(fx.utc_datetime64()[2]) == "2025-01-01T00:00:00.000000"
    np.testing.assert_allclose(fx.h, 545.4 + 46.9)
    # Without a date: times of day, still monotonic across midnight.
    fx2, stats2 = parse_nmea_text("\n".join(lines))
    assert not fx2.date_known and stats2.date_source == "none"
    np.testing.assert_allclose(fx2.utc, [86399.0, 86399.5, 86400.0, 86400.5])


def test_rollover_then_rmc_and_zda_dates() -> None:
    lines = [
        _line("GPZDA,235958.00,31,12,2023,00,00"),
        _line("GPGGA,235959.00,4807.038,N,01131.000,E,4,12,0.7,10.0,M,0.0,M,,"),
        _line("GPGGA,000000.00,4807.038,N,01131.000,E,4,12,0.7,10.0,M,0.0,M,,"),  # no new date yet
        _line("GPRMC,000001.00,A,4807.038,N,01131.000,E,0.0,,010124,,,R"),
    ]
    fx, stats = parse_nmea_text("\n".join(lines))
    days = [str(d)[:10] for d in fx.utc_datetime64()]
    assert days == ["2023-12-31", "2024-01-01", "2024-01-01"]
    assert stats.rollovers == 1


def test_checksum_failures_counted_and_talkers() -> None:
    good = _line("BDGGA,120000.00,4807.038,N,01131.000,E,1,08,0.9,545.4,M,0.0,M,,")
    bad = good[:-2] + ("00" if good[-2:] != "00" else "11")
    text = "\n".join([
        good,
        bad,
        good.split("*")[0],  # no checksum at all
        "garbage line",
        _line("GPGSV,3,1,11,03,03,111,00"),  # valid but unused
        _line("GLGGA,120001.00,4807.038,N,01131.000,E,0,00,,,M,,M,,"),  # no fix
        _line("GAGGA,120002.00,9907.038,N,01131.000,E,1,08,0.9,545.4,M,0.0,M,,"),  # lat > 90
    ])
    fx, stats = parse_nmea_text(text)
    assert len(fx) == 1
    assert stats.bad_checksum == 2
    assert stats.malformed == 2
    assert stats.ignored == 1
    assert stats.dropped_quality == 1


def test_quality_filter(tmp_path: Path, fixes: GnssFixes) -> None:
    q = fixes.quality.copy()
    q[::2] = 1
    mixed = GnssFixes(fixes.utc, fixes.lat, fixes.lon, fixes.h, q, fixes.hdop, fixes.nsat, fixes.speed_mps,
                      fixes.course_deg)
    p = write_nmea(tmp_path / "g.nmea", mixed, talker="GN")
    rtk, stats = read_nmea(p, min_quality=4)
    assert len(rtk) == int((q == 4).sum()) and stats.dropped_quality == int((q == 1).sum())


def test_empty_file_is_format_error(tmp_path: Path) -> None:
    p = tmp_path / "empty.nmea"
    p.write_bytes(b"")
    with pytest.raises(FormatError, match="empty.nmea"):
        read_nmea(p)


_VALID = "\r\n".join(
    [
        _line("GPGGA,120000.00,4807.0380000,N,01131.0000000,E,4,12,0.70,545.400,M,0.000,M,,"),
        _line("GPRMC,120000.00,A,4807.0380000,N,01131.0000000,E,10.000,84.40,230394,,,R"),
        _line("GPZDA,120000.00,23,03,1994,00,00"),
        _line("GPGGA,120000.20,4807.0381000,N,01131.0001000,E,4,12,0.70,545.400,M,0.000,M,,"),
        _line("GPRMC,120000.20,A,4807.0381000,N,01131.0001000,E,10.000,84.40,230394,,,R"),
    ]
).encode()


def _check_outcome(path: Path, data: bytes) -> None:
    path.write_bytes(data)
    try:
        fx, _ = read_nmea(path)
    except RailsightError:
        return
    assert len(fx) > 0 and np.all(np.abs(fx.lat) <= 90) and np.all(np.abs(fx.lon) <= 180)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.binary(max_size=2000))
def test_fuzz_random_bytes(tmp_path: Path, data: bytes) -> None:
    _check_outcome(tmp_path / "fuzz.nmea", data)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(edits=byte_edits(_VALID, max_size=8))
def test_fuzz_mutated_valid(tmp_path: Path, edits: list[Edit]) -> None:
    _check_outcome(tmp_path / "mut.nmea", apply_edits(_VALID, edits))

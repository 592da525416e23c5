"""GNSS CSV reader/writer: both forms, line-numbered errors, fuzzing."""

from __future__ import annotations

import datetime as dt
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from fuzzing import Edit, apply_edits, byte_edits
from railsight.errors import FormatError, ParameterError, RailsightError
from railsight.io.gnss_csv import read_gnss_csv, write_gnss_csv
from railsight.sim.gnss import simulate_gnss

T0 = dt.datetime(2024, 5, 1, 10, 0, 0, tzinfo=dt.UTC).timestamp()


def test_roundtrip(tmp_path: Path) -> None:
    t = np.linspace(T0, T0 + 10, 101)
    fx = simulate_gnss((t, 500000 + t - T0, 3500000 + 0 * t, 50 + 0 * t), "EPSG:32636", rate_hz=10, seed=1)
    p = write_gnss_csv(tmp_path / "gnss.csv", fx)
    got, stats = read_gnss_csv(p)
    assert len(got) == len(fx) == stats.fixes
    np.testing.assert_allclose(got.utc, fx.utc, atol=1e-6)
    np.testing.assert_allclose(got.lat, fx.lat, atol=1e-9)
    np.testing.assert_allclose(got.h, fx.h, atol=1e-4)
    np.testing.assert_array_equal(got.quality, fx.quality)
    np.testing.assert_array_equal(got.nsat, fx.nsat)


def test_projected_form(tmp_path: Path) -> None:
    p = tmp_path / "p.csv"
    p.write_text("UTC,E,N,H\n2024-05-01T10:00:00Z,500000,3500000,100\n2024-05-01T10:00:01+00:00,500010,3500000,\n")
    with pytest.raises(ParameterError):
        read_gnss_csv(p)
    fx, _ = read_gnss_csv(p, crs="EPSG:32636")
    assert fx.lon[0] == pytest.approx(33.0, abs=1e-9)
    assert fx.h[0] == pytest.approx(100.0) and np.isnan(fx.h[1])
    e, n, h = fx.to_projected("EPSG:32636")
    np.testing.assert_allclose(e, [500000, 500010], atol=1e-6)
    assert fx.utc[1] - fx.utc[0] == pytest.approx(1.0)


def test_errors_name_file_and_line(tmp_path: Path) -> None:
    p = tmp_path / "bad.csv"
    p.write_text("utc,lat,lon,h\n2024-05-01T10:00:00Z,31,33,1\n2024-05-01T10:00:01Z,north,33,1\n")
    with pytest.raises(FormatError, match=r"bad.csv line 3"):
        read_gnss_csv(p)
    p.write_text("time,lat,lon\n")
    with pytest.raises(FormatError, match=r"bad.csv line 1: missing column\(s\) utc"):
        read_gnss_csv(p)
    p.write_text("utc,lat,lon,h\n2024-05-01T10:00:00Z,91,33,1\n")
    with pytest.raises(FormatError, match="out of range"):
        read_gnss_csv(p)


_VALID = (
    b"utc,lat,lon,h,quality,hdop\n"
    b"2024-05-01T10:00:00.000Z,31.5,33.25,10.5,4,0.7\n"
    b"2024-05-01T10:00:00.100Z,31.5000001,33.2500001,10.5,4,0.7\n"
)


def _check(path: Path, data: bytes) -> None:
    path.write_bytes(data)
    try:
        fx, _ = read_gnss_csv(path, crs="EPSG:32636")
    except RailsightError:
        return
    assert len(fx) > 0


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.one_of(st.binary(max_size=600), st.text(max_size=400).map(lambda s: ("utc,lat,lon,h\n" + s).encode())))
def test_fuzz_random(tmp_path: Path, data: bytes) -> None:
    _check(tmp_path / "f.csv", data)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(edits=byte_edits(_VALID, max_size=6))
def test_fuzz_mutated_valid(tmp_path: Path, edits: list[Edit]) -> None:
    _check(tmp_path / "m.csv", apply_edits(_VALID, edits))

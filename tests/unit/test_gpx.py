"""GPX writer and safe reader: gpxpy round trip, DTD/entity refusal, fuzzing."""

from __future__ import annotations

import datetime as dt
from pathlib import Path

import gpxpy
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from fuzzing import Edit, apply_edits, byte_edits
from railsight.core.gnss import GnssFixes
from railsight.errors import FormatError, RailsightError
from railsight.io.gpx import parse_iso_utc, read_gpx, write_gpx
from railsight.sim.gnss import simulate_gnss

CRS = "EPSG:32636"
T0 = dt.datetime(2024, 5, 1, 10, 0, 0, tzinfo=dt.UTC).timestamp()


def _truth():
    t = np.linspace(T0, T0 + 120.0, 2401)
    return t, 500000.0 + 15.0 * (t - T0), 3500000.0 + 3.0 * (t - T0), np.full(t.size, 120.0)


@pytest.fixture(scope="module")
def fixes() -> GnssFixes:
    return simulate_gnss(_truth(), CRS, rate_hz=2, noise="standalone", seed=5)


def test_roundtrip_and_gpxpy(tmp_path: Path, fixes: GnssFixes) -> None:
    p = write_gpx(tmp_path / "gnss.gpx", fixes)
    got, stats = read_gpx(p)
    assert len(got) == len(fixes) == stats.fixes
    np.testing.assert_allclose(got.utc, fixes.utc, atol=1e-6)
    np.testing.assert_allclose(got.lat, fixes.lat, atol=1e-9)
    np.testing.assert_allclose(got.lon, fixes.lon, atol=1e-9)
    np.testing.assert_allclose(got.h, fixes.h, atol=1e-4)
    np.testing.assert_array_equal(got.quality, fixes.quality)
    np.testing.assert_array_equal(got.nsat, fixes.nsat)
    np.testing.assert_allclose(got.speed_mps, fixes.speed_mps, atol=1e-4)

    g = gpxpy.parse(p.read_text())
    pts = g.tracks[0].segments[0].points
    assert len(pts) == len(fixes)
    back = GnssFixes(
        [pt.time.timestamp() for pt in pts], [pt.latitude for pt in pts], [pt.longitude for pt in pts],
        [pt.elevation for pt in pts], fixes.quality, fixes.hdop, fixes.nsat, fixes.speed_mps, fixes.course_deg,
    )
    np.testing.assert_allclose(back.utc, fixes.utc, atol=1e-3)
    assert pts[0].horizontal_dilution == pytest.approx(fixes.hdop[0])
    e, n, h = back.to_projected(CRS)
    t, te, tn, th = _truth()
    de, dn = e - np.interp(back.utc, t, te), n - np.interp(back.utc, t, tn)
    # Standalone: metre-level, drifting; horizontal RMS within a generous band around 2 m.
    rms = float(np.sqrt(np.mean(de**2 + dn**2)))
    assert 0.2 < rms < 6.0
    assert np.abs(h - 120.0).max() < 15.0


DTD = b"""<?xml version="1.0"?>
<!DOCTYPE gpx [<!ENTITY x "lol">]>
<gpx version="1.1" xmlns="http://www.topografix.com/GPX/1/1"><trk><trkseg>
<trkpt lat="1" lon="2"><time>2024-01-01T00:00:00Z</time><name>&x;</name></trkpt></trkseg></trk></gpx>"""

EXTERNAL = b"""<?xml version="1.0"?>
<!DOCTYPE gpx SYSTEM "http://example.com/gpx.dtd">
<gpx version="1.1"><trk><trkseg><trkpt lat="1" lon="2"><time>2024-01-01T00:00:00Z</time></trkpt></trkseg></trk></gpx>"""


@pytest.mark.parametrize("content", [DTD, EXTERNAL])
def test_dtd_and_entities_refused(tmp_path: Path, content: bytes) -> None:
    p = tmp_path / "evil.gpx"
    p.write_bytes(content)
    with pytest.raises(FormatError, match="evil.gpx"):
        read_gpx(p)


def test_gpx10_and_bad_points(tmp_path: Path) -> None:
    p = tmp_path / "old.gpx"
    p.write_text(
        '<?xml version="1.0"?><gpx version="1.0" xmlns="http://www.topografix.com/GPX/1/0"><trk><trkseg>'
        '<trkpt lat="31.5" lon="33.25"><ele>10.5</ele><time>2024-01-01T00:00:01.5+01:00</time>'
        "<speed>3.5</speed><course>90</course><fix>dgps</fix><sat>9</sat></trkpt>"
        '<trkpt lat="31.5" lon="33.25"><ele>10.5</ele></trkpt>'  # no time: skipped
        '<trkpt lat="x" lon="33.25"><time>2024-01-01T00:00:02Z</time></trkpt>'
        "</trkseg></trk></gpx>"
    )
    fx, stats = read_gpx(p)
    assert len(fx) == 1 and stats.malformed == 2
    assert fx.utc[0] == pytest.approx(dt.datetime(2023, 12, 31, 23, 0, 1, 500000, tzinfo=dt.UTC).timestamp())
    assert fx.quality[0] == 2 and fx.nsat[0] == 9 and fx.speed_mps[0] == 3.5 and fx.course_deg[0] == 90.0


def test_not_gpx(tmp_path: Path) -> None:
    p = tmp_path / "x.gpx"
    p.write_text("<kml></kml>")
    with pytest.raises(FormatError, match="x.gpx"):
        read_gpx(p)
    p.write_text("<gpx")
    with pytest.raises(FormatError, match="x.gpx"):
        read_gpx(p)
    p.write_text('<?xml version="1.0" encoding="UTF3-8"?><gpx></gpx>')  # found by fuzzing
    with pytest.raises(FormatError, match="x.gpx"):
        read_gpx(p)


def test_iso_parser() -> None:
    assert parse_iso_utc("1970-01-01T00:00:01.123456789Z") == pytest.approx(1.123456)
    assert parse_iso_utc("1970-01-01T00:00:00") == 0.0


def _sample() -> bytes:
    fx = GnssFixes([T0, T0 + 1], [31.5, 31.50001], [33.2, 33.20001], [10.0, 10.1], [4, 4], [0.7, 0.7], [15, 15],
                   [1.0, 1.0], [45.0, 45.0])
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        return write_gpx(Path(d) / "s.gpx", fx).read_bytes()


_VALID = _sample()


def _check(path: Path, data: bytes) -> None:
    path.write_bytes(data)
    try:
        fx, _ = read_gpx(path)
    except RailsightError:
        return
    assert len(fx) > 0


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.binary(max_size=1500))
def test_fuzz_random_bytes(tmp_path: Path, data: bytes) -> None:
    _check(tmp_path / "f.gpx", data)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(edits=byte_edits(_VALID, max_size=6))
def test_fuzz_mutated_valid(tmp_path: Path, edits: list[Edit]) -> None:
    _check(tmp_path / "m.gpx", apply_edits(_VALID, edits))

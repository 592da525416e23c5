"""gcps.csv / survey.csv and ODM gcp_list.txt, plus the simulated surveys that fill them."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from fuzzing import Edit, apply_edits, byte_edits
from railsight.core.metrics import sample_polyline
from railsight.errors import FormatError, RailsightError
from railsight.io.survey import (
    GcpObservations,
    SurveyPoints,
    parse_crs_line,
    read_odm_gcp_list,
    read_survey_csv,
    write_odm_gcp_list,
    write_survey_csv,
)
from railsight.sim.survey import (
    simulate_gcp_survey,
    simulate_rail_survey,
)


def test_roundtrip(tmp_path: Path) -> None:
    pts = SurveyPoints(["1", "RL0001", "x"], [500000.1, 500001.2, 3.0], [3500000.5, 1.0, 2.0], [100.25, 1.0, 2.0],
                       ["gcp", "rail_left", "check"])
    p = write_survey_csv(tmp_path / "gcps.csv", pts)
    got = read_survey_csv(p)
    assert got.id.tolist() == pts.id.tolist() and got.kind.tolist() == pts.kind.tolist()
    np.testing.assert_allclose(got.xyz(), pts.xyz(), atol=1e-4)
    assert len(got.of_kind("gcp", "check")) == 2


def test_optional_kind_and_extra_columns(tmp_path: Path) -> None:
    p = tmp_path / "survey.csv"
    p.write_text("ID, E ,N,H,note\n# comment\nA,1,2,3,first\n\nB,4,5,6,\n")
    got = read_survey_csv(p, default_kind="check")
    assert got.id.tolist() == ["A", "B"] and got.kind.tolist() == ["check", "check"]


@pytest.mark.parametrize(
    ("content", "pattern"),
    [
        ("id,e,n\n1,2,3\n", r"line 1: missing column\(s\) h"),
        ("id,e,n,h\n1,2,3,4\n2,2,x,4\n", r"line 3: n 'x' is not a finite number"),
        ("id,e,n,h\n1,2,3\n", r"line 2: 3 fields"),
        ("id,e,n,h\n1,2,3,4\n1,2,3,4\n", r"line 3: id '1' already used on line 2"),
        ("id,e,n,h,kind\n1,2,3,4,rail\n", r"line 2: kind 'rail'"),
        ("id,e,n,h\n,2,3,4\n", r"line 2: empty id"),
        ("id,e,n,h\n1,nan,3,4\n", r"line 2: e 'nan'"),
        ("id,e,n,h\n", r"has no points"),
        ("", r"is empty"),
    ],
)
def test_malformed_rows(tmp_path: Path, content: str, pattern: str) -> None:
    p = tmp_path / "gcps.csv"
    p.write_text(content)
    with pytest.raises(FormatError, match=pattern) as info:
        read_survey_csv(p)
    assert "gcps.csv" in str(info.value)


def test_binary_file_is_format_error(tmp_path: Path) -> None:
    p = tmp_path / "gcps.csv"
    p.write_bytes(b"\xff\xfe\x00\x01")
    with pytest.raises(FormatError, match="gcps.csv"):
        read_survey_csv(p)


@pytest.mark.parametrize(
    ("line", "expected"),
    [
        ("EPSG:32636", "EPSG:32636"),
        ("WGS84 UTM 36N", "EPSG:32636"),
        ("WGS84 UTM 33S", "EPSG:32733"),
        ("+proj=utm +zone=36 +datum=WGS84 +units=m +no_defs", "EPSG:32636"),
    ],
)
def test_crs_line(line: str, expected: str) -> None:
    assert parse_crs_line(line) == expected


def test_odm_gcp_list(tmp_path: Path) -> None:
    p = tmp_path / "gcp_list.txt"
    p.write_text(
        "WGS84 UTM 36N\n"
        "500010.1 3500020.2 101.3 812.5 400.25 frame_000010.jpg 7\n"
        "# a comment\n"
        "500010.1 3500020.2 101.3 900 410 frame_000020.jpg\n"
    )
    obs = read_odm_gcp_list(p)
    assert obs.crs == "EPSG:32636" and len(obs) == 2
    assert obs.image.tolist() == ["frame_000010.jpg", "frame_000020.jpg"]
    assert obs.gcp_name.tolist() == ["7", ""]
    assert obs.im_x[0] == 812.5
    q = write_odm_gcp_list(tmp_path / "out.txt", obs)
    again = read_odm_gcp_list(q)
    np.testing.assert_allclose(again.geo_x, obs.geo_x)
    assert again.gcp_name.tolist() == ["7", ""]


@pytest.mark.parametrize(
    ("content", "pattern"),
    [
        ("NOT A CRS\n1 2 3 4 5 a.jpg\n", r"line 1: unknown CRS"),
        ("EPSG:32636\n1 2 3 4 a.jpg\n", r"line 2: 5 fields"),
        ("EPSG:32636\n1 2 z 4 5 a.jpg\n", r"line 2: geo_z 'z'"),
        ("EPSG:32636\n", r"no observations"),
    ],
)
def test_odm_errors(tmp_path: Path, content: str, pattern: str) -> None:
    p = tmp_path / "gcp_list.txt"
    p.write_text(content)
    with pytest.raises(FormatError, match=pattern):
        read_odm_gcp_list(p)


def test_simulated_rail_survey() -> None:
    s = np.linspace(0, 200, 41)
    ang = s / 500.0  # a 500 m radius curve
    left = np.column_stack([500 * np.sin(ang), 500 * (1 - np.cos(ang)) + 0.7175, 100 + 0.001 * s])
    right = np.column_stack([500 * np.sin(ang), 500 * (1 - np.cos(ang)) - 0.7175, 100 + 0.001 * s])
    obs, truth = simulate_rail_survey(left, right, step_m=5.0, sigma_h_m=0.003, seed=2)
    assert len(obs.of_kind("rail_left")) == len(obs.of_kind("rail_right")) >= 40
    assert obs.id[0] == "RL0001"
    tl = truth.of_kind("rail_left").xyz()
    steps = np.hypot(*np.diff(tl[:, :2], axis=0).T)
    np.testing.assert_allclose(steps, 5.0, atol=0.01)  # chords of 5 m arcs on R 500 m
    d = obs.xyz() - truth.xyz()
    assert np.abs(d).max() < 0.02 and 0.002 < d[:, :2].std() < 0.004
    again, _ = simulate_rail_survey(left, right, seed=2)
    np.testing.assert_array_equal(again.xyz(), obs.xyz())


def test_simulated_gcp_survey(tmp_path: Path) -> None:
    centres = np.column_stack([np.arange(10) * 50.0, np.zeros(10), np.full(10, 100.0)])
    obs, truth = simulate_gcp_survey(centres, ids=np.arange(10) + 3, check_every=3, seed=1)
    assert obs.kind.tolist().count("check") == 3 and obs.kind[2] == "check"
    assert obs.id.tolist()[0] == "3"
    assert np.abs(obs.xyz() - centres).max() < 0.06
    got = read_survey_csv(write_survey_csv(tmp_path / "gcps.csv", obs))
    np.testing.assert_allclose(got.xyz(), obs.xyz(), atol=1e-4)


def test_sample_polyline_repeated_vertex() -> None:
    pts = np.array([[0, 0, 0], [0, 0, 0], [10, 0, 1.0]])
    out = sample_polyline(pts, 2.5)
    np.testing.assert_allclose(out[:, 0], [0, 2.5, 5, 7.5, 10])
    np.testing.assert_allclose(out[:, 2], [0, 0.25, 0.5, 0.75, 1.0])


def test_gcp_observations_type() -> None:
    assert GcpObservations.__dataclass_fields__.keys() >= {"crs", "image", "gcp_name"}


_VALID_CSV = b"id,e,n,h,kind\n1,500000.1,3500000.2,100.3,gcp\nRL0001,500005.0,3500000.7,100.2,rail_left\n"


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    data=st.one_of(
        st.binary(max_size=400),
        byte_edits(_VALID_CSV),
    )
)
def test_fuzz_survey_csv(tmp_path: Path, data: bytes | list[Edit]) -> None:
    if isinstance(data, list):
        data = apply_edits(_VALID_CSV, data)
    p = tmp_path / "gcps.csv"
    p.write_bytes(data)
    try:
        pts = read_survey_csv(p)
    except RailsightError:
        return
    assert len(pts) > 0

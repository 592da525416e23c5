"""The reconstruction's product files: each written and read back by io.products.reconstruction, bad files named."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from railsight.errors import InputError
from railsight.io.products.reconstruction import (
    CHECKPOINT_COLUMNS,
    CheckpointRow,
    Georef,
    ReconstructionSummary,
    read_checkpoints,
    read_georef,
    read_summary,
    write_checkpoints,
    write_georef,
    write_summary,
)


def test_georef_round_trip_keeps_keys_and_order(tmp_path: Path) -> None:
    georef = Georef(
        crs="EPSG:32636", origin=[330010.0, 3330026.0, 23.0], georeferenced_by="gcp+gcp_ba",
        adjustment={"gnss_alignment": [], "gcp": {"similarity": None}, "transform": None, "residuals": {}},
        clock={"clock_offset_s": 1.5, "clocks": [{"clock_offset_s": 1.5}]},
    )
    path = write_georef(tmp_path, georef)
    data = json.loads(path.read_text())
    assert list(data) == ["crs", "origin", "model_coordinates", "gnss_alignment", "gcp", "transform", "residuals",
                          "georeferenced_by", "clock_offset_s", "clocks"]
    back = read_georef(tmp_path)
    assert back == georef
    write_georef(tmp_path, back)
    assert path.read_text() == json.dumps(data, indent=2) + "\n"


def test_truth_georef_has_only_the_frame(tmp_path: Path) -> None:
    write_georef(tmp_path, Georef(crs="EPSG:32636", origin=[1.0, 2.0, 3.0], georeferenced_by="truth"))
    assert list(json.loads((tmp_path / "georef.json").read_text())) == ["crs", "origin", "model_coordinates", "georeferenced_by"]
    assert read_georef(tmp_path).adjustment is None


def test_summary_round_trip(tmp_path: Path) -> None:
    figures = {"registered": 9, "total": 10, "reprojection_px": 0.3, "gcp_rmse_m": None, "checkpoint_rmse_m": None,
               "seconds": 1.0, "points": 5}
    write_summary(tmp_path, ReconstructionSummary(figures))
    back = read_summary(tmp_path)
    assert back.figures == figures and list(back.figures) == list(figures)
    assert (back.registered, back.total) == (9, 10)
    assert back.checkpoint_rmse_m != back.checkpoint_rmse_m  # NaN: no check point


def test_checkpoints_round_trip(tmp_path: Path) -> None:
    rows = [CheckpointRow("2", 0.0057, -0.0126, -0.0041, True), CheckpointRow("5", 0.0125, 0.0343, -0.0022, False)]
    path = write_checkpoints(tmp_path, rows)
    assert path.read_text() == "id,dE,dN,dh,inside\n2,0.0057,-0.0126,-0.0041,yes\n5,0.0125,0.0343,-0.0022,no\n"
    assert tuple(path.read_text().splitlines()[0].split(",")) == CHECKPOINT_COLUMNS
    assert read_checkpoints(tmp_path) == rows


@pytest.mark.parametrize("name", ["georef.json", "summary.json", "checkpoints.csv"])
def test_missing_file_is_named(tmp_path: Path, name: str) -> None:
    reader = {"georef.json": read_georef, "summary.json": read_summary, "checkpoints.csv": read_checkpoints}[name]
    with pytest.raises(InputError, match=name):
        reader(tmp_path)


def test_bad_files_are_named(tmp_path: Path) -> None:
    (tmp_path / "georef.json").write_text("{not json")
    with pytest.raises(InputError, match="georef.json: not JSON"):
        read_georef(tmp_path)
    (tmp_path / "georef.json").write_text('{"crs": "EPSG:32636"}')
    with pytest.raises(InputError, match="georef.json: not a georef.json"):
        read_georef(tmp_path)
    (tmp_path / "summary.json").write_text('{"registered": 3}')
    with pytest.raises(InputError, match="summary.json: a reconstruction summary needs total"):
        read_summary(tmp_path)
    (tmp_path / "summary.json").write_text("[1, 2]")
    with pytest.raises(InputError, match="summary.json: not a JSON object"):
        read_summary(tmp_path)
    (tmp_path / "checkpoints.csv").write_text("id,dE,dN\n2,0,0\n")
    with pytest.raises(InputError, match="checkpoints.csv: has no column dh, inside"):
        read_checkpoints(tmp_path)
    (tmp_path / "checkpoints.csv").write_text("id,dE,dN,dh,inside\n2,abc,0,0,yes\n")
    with pytest.raises(InputError, match="checkpoints.csv line 2: not a number"):
        read_checkpoints(tmp_path)

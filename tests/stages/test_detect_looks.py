"""Issue 14: detect on orthos that do not look like railsight's own, and saying where the rails were lost.

A 16 m straight corridor at 1 cm (railsight.sim.ortho), turned into what other
tools write: its colours inverted (heads darker than the ballast) in plain
3-band without alpha and with the outside painted as ground (no no-data
anywhere), or 16-bit holding only 12 bits.  Both must give the track at the
issue's figures.  Then: detect.json records what each step kept, a setting
that loses the rails is named in the warning (``--debug``'s panel of every
step: tests/stages/test_detect_debug.py).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyogrio.raw
import pytest
import shapely

from railsight.config import DetectSettings, Settings
from railsight.io.geotiff import write_geotiff
from railsight.sim.alignment import AlignmentSpec
from railsight.sim.ortho import OrthoSpec, OrthoTruth, render_ortho, score_detection
from railsight.sim.world import World, WorldSpec
from railsight.stages.detect import detect_file

CRS = "EPSG:32636"
STEPS = (
    "bootstrap_pairs", "track_share", "windows", "canny_edge_px", "hough_lines", "slope_lines", "thickness_lines",
    "final_lines", "segments", "rail_lines", "pieces_measured", "pieces", "pairs", "tracks", "track_length_m",
)


@pytest.fixture(scope="module")
def corridor() -> tuple[np.ndarray, object, OrthoTruth]:
    from railsight.sim.ortho import ortho_truth

    world = World(WorldSpec(alignment=AlignmentSpec(length_m=100, radius_m=None, azimuth_deg=57.0)))
    spec = OrthoSpec(40, 56)
    img, transform = render_ortho(world, spec)
    return img, transform, ortho_truth(world, spec)


def _score(out: Path, truth: OrthoTruth):  # type: ignore[no-untyped-def]
    def layer(name: str) -> tuple[list, dict]:
        meta, _, wkb, values = pyogrio.raw.read(str(out / "rails.gpkg"), layer=name)
        return (list(shapely.from_wkb(wkb)) if wkb is not None else []), dict(zip(meta["fields"], values, strict=True))

    rails, _ = layer("rails")
    points, attr = layer("gauge")
    gxy = shapely.get_coordinates(np.asarray(points, dtype=object)) if points else np.zeros((0, 2))
    return score_detection(truth, [shapely.get_coordinates(g) for g in rails], gxy, attr.get("gauge_mm", np.zeros(0)))


@pytest.mark.parametrize("method", ["railsight", "paper"])
def test_dark_heads_in_plain_rgb_without_any_no_data(corridor, tmp_path: Path, method: str) -> None:  # type: ignore[no-untyped-def]
    img, transform, truth = corridor
    rgb = 255 - img[..., :3]
    outside = img[..., 3] == 0
    rgb[outside] = (112, 118, 96)  # ground, not no-data: nothing to tell the corridor's edge by
    path = write_geotiff(tmp_path / "dark.tif", np.ascontiguousarray(rgb), transform, CRS)
    detect_file(path, tmp_path / "out", Settings(detect=DetectSettings(method=method)))
    summary = json.loads((tmp_path / "out" / "detect.json").read_text())
    assert summary["details"]["head_polarity"] == "dark"
    sc = _score(tmp_path / "out", truth)
    assert summary["tracks"] == 1, summary["warnings"]
    assert sc.found_percent >= 98.0 and sc.longest_false_m <= 2.0, sc
    if method == "railsight":
        assert sc.rail_rmse_gsd <= 0.5 and sc.gauge_rmse_mm <= 3.0, sc


def test_16_bit_ortho_holding_12_bits(corridor, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    img, transform, truth = corridor
    wide = img.astype(np.uint16)
    wide[..., :3] *= 16  # 0..4080
    wide[..., 3] = np.where(img[..., 3] > 0, 4095, 0)
    path = write_geotiff(tmp_path / "u12.tif", wide, transform, CRS)
    detect_file(path, tmp_path / "out", Settings())
    sc = _score(tmp_path / "out", truth)
    assert sc.found_percent >= 98.0 and sc.rail_rmse_gsd <= 0.5 and sc.gauge_rmse_mm <= 3.0 and sc.longest_false_m <= 2.0, sc


def test_detect_json_records_each_step_and_the_warning_names_the_lost_one(corridor, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    img, transform, _ = corridor
    path = write_geotiff(tmp_path / "o.tif", img, transform, CRS)
    detect_file(path, tmp_path / "ok", Settings())
    steps = json.loads((tmp_path / "ok" / "detect.json").read_text())["details"]["steps"]
    assert set(STEPS) <= set(steps)
    assert steps["canny_edge_px"] > 0 and steps["hough_lines"] >= steps["slope_lines"] >= steps["thickness_lines"] > 0
    assert steps["pieces"] >= 2 and steps["pairs"] == 1 and 0 < steps["track_share"] < 0.2
    # Heads the cross profiles cannot accept (an absurd least contrast): the sub-pixel step loses them, and says so.
    res = detect_file(path, tmp_path / "lost", Settings(detect=DetectSettings(min_contrast=250.0)))
    steps = json.loads((tmp_path / "lost" / "detect.json").read_text())["details"]["steps"]
    assert steps["segments"] > 0 and steps["pieces_measured"] == 0
    assert any("sub-pixel profiles" in w and "detect.min_contrast" in w for w in res.warnings), res.warnings
    # A head width far from the rails' own: no track, and the warning names the setting.
    res = detect_file(path, tmp_path / "wide", Settings(detect=DetectSettings(rail_head_width_m=0.16)))
    assert any("no track found" in w and "detect.rail_head_width_m" in w for w in res.warnings), res.warnings

"""The detect stage on simulated true orthophotos: accuracy against the simulator's truth, and bad inputs.

Each scenario renders a short corridor (30-40 m) with :mod:`railsight.sim.ortho`
at a bearing off the image axes, runs the stage's file entry point (the same
code ``railsight detect --ortho`` and the project stage use), reads the
GeoPackage it wrote back and scores it.  Issue 7's figures: rail centre-line
RMSE <= 0.02 m, gauge RMSE <= 5 mm, >= 98 % of the track length found, no
false rail line longer than 2 m, the +20 mm widening over 8 m reported.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyogrio.raw
import pytest
import shapely

from railsight.config import Settings
from railsight.errors import InputError, ParameterError
from railsight.io.geotiff import write_geotiff
from railsight.sim.alignment import AlignmentSpec
from railsight.sim.ortho import OrthoSpec, OrthoTruth, score_detection, write_ortho
from railsight.sim.world import GaugeDefect, World, WorldSpec
from railsight.stages.detect import detect_file

CRS = "EPSG:32636"
DEFECT = GaugeDefect(chainage_m=60.0, length_m=8.0, amplitude_mm=20.0, ramp_m=2.0, rail="left", track=0)


@dataclass
class Scenario:
    world: WorldSpec
    ortho: OrthoSpec
    tracks: int
    defect: bool = False


SCENARIOS = {
    # Bearings are azimuths of the line (degrees from north), none along an image axis.
    "straight": Scenario(WorldSpec(alignment=AlignmentSpec(length_m=200, radius_m=None, azimuth_deg=33.0)), OrthoSpec(50, 80), 1),
    "curve-r300": Scenario(
        WorldSpec(alignment=AlignmentSpec(length_m=200, radius_m=300, transition_m=10, lead_in_m=20, curve_length_m=120, azimuth_deg=110.0)),
        OrthoSpec(50, 90), 1,
    ),
    "two-tracks-trough-defect": Scenario(
        WorldSpec(
            alignment=AlignmentSpec(length_m=200, radius_m=None, azimuth_deg=203.0),
            second_track="left", cable_trough_d_m=-3.0, gauge_defects=(DEFECT,),
        ),
        OrthoSpec(50, 80), 2, defect=True,
    ),
    "noisy-2cm": Scenario(
        WorldSpec(alignment=AlignmentSpec(length_m=200, radius_m=None, azimuth_deg=71.0)),
        OrthoSpec(50, 90, gsd_m=0.02, noise_dn=8.0, blur_px=0.7), 1,
    ),
}


def _read_layer(path: Path, layer: str) -> tuple[list, dict[str, np.ndarray]]:
    meta, _, wkb, values = pyogrio.raw.read(str(path), layer=layer)
    geoms = list(shapely.from_wkb(wkb)) if wkb is not None else []
    return geoms, {str(k): np.asarray(v) for k, v in zip(meta["fields"], values, strict=True)}


def _chainage(truth: OrthoTruth, track: int, xy: np.ndarray) -> np.ndarray:
    line = shapely.LineString(truth.centerlines[track])
    return truth.chainage_m[0] + shapely.line_locate_point(line, shapely.points(xy))


@pytest.fixture(scope="module", params=sorted(SCENARIOS))
def detected(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> tuple[str, OrthoTruth, Path]:
    name = request.param
    sc = SCENARIOS[name]
    root = tmp_path_factory.mktemp(name)
    truth = write_ortho(root / "ortho.tif", World(sc.world), sc.ortho, CRS)
    detect_file(root / "ortho.tif", root / "out", Settings())
    return name, truth, root / "out"


def test_accuracy_on_simulated_orthos(detected: tuple[str, OrthoTruth, Path]) -> None:
    name, truth, out = detected
    sc = SCENARIOS[name]
    gpkg = out / "rails.gpkg"
    rails, rattr = _read_layer(gpkg, "rails")
    points, gattr = _read_layer(gpkg, "gauge")
    centres, _ = _read_layer(gpkg, "centerlines")
    assert len(centres) == sc.tracks, name
    assert sorted(rattr["side"]) == ["left", "right"] * sc.tracks or sorted(rattr["side"]) == sorted(["left", "right"] * sc.tracks)
    # Parallel tracks run the same way, and each left rail lies left of its centre line.
    dirs = [np.subtract(*shapely.get_coordinates(c)[[-1, 0]]) for c in centres]
    assert all(float(np.dot(dirs[0], d)) > 0 for d in dirs)
    for line, tid, side in zip(rails, rattr["track_id"], rattr["side"], strict=True):
        c = shapely.get_coordinates(centres[int(tid)])
        mid = shapely.get_coordinates(line)[len(shapely.get_coordinates(line)) // 2]
        i = int(np.argmin(np.hypot(*(c - mid).T)))
        u = c[min(i + 1, len(c) - 1)] - c[max(i - 1, 0)]
        cross = u[0] * (mid - c[i])[1] - u[1] * (mid - c[i])[0]
        assert (cross > 0) == (side == "left"), (tid, side)
    gxy = shapely.get_coordinates(np.asarray(points, dtype=object))
    score = score_detection(truth, [shapely.get_coordinates(g) for g in rails], gxy, gattr["gauge_mm"])
    assert score.rail_rmse_m <= 0.02, score
    assert score.gauge_rmse_mm <= 5.0, score
    assert score.completeness >= 0.98, score
    assert score.longest_false_m <= 2.0, score
    # One gauge point every metre along each track (the window is 30-40 m).
    assert score.gauge_points >= sc.tracks * 0.95 * (sc.ortho.s_to_m - sc.ortho.s_from_m - 1), score
    assert set(gattr["status"]) <= {"ok", "alert", "intervention"}
    defects, dattr = _read_layer(gpkg, "defects")
    summary = json.loads((out / "detect.json").read_text())
    assert summary["tracks"] == sc.tracks and summary["defects"] == len(defects)
    assert (out / "quicklook.png").stat().st_size > 1000
    if sc.defect:
        # The +20 mm widening of track 0 over 8 m (plus 2 m ramps) is one stretch, on track 0, and nothing else.
        assert len(defects) == 1, dattr
        mid = np.array(defects[0].interpolate(0.5, normalized=True).coords)
        s_mid = float(_chainage(truth, 0, mid)[0])
        assert DEFECT.chainage_m <= s_mid <= DEFECT.chainage_m + DEFECT.length_m
        assert 6.0 <= float(dattr["to_m"][0] - dattr["from_m"][0]) <= 12.0
        assert abs(float(dattr["max_deviation_mm"][0]) - 20.0) <= 4.0
        assert dattr["status"][0] == "alert"  # +20 mm at 100 km/h: beyond alert (+15), within immediate action (+35)
    elif sc.ortho.gsd_m <= 0.01:
        assert len(defects) == 0, dattr


@pytest.fixture(scope="module")
def small_ortho(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, OrthoTruth, np.ndarray, object]:
    """A 16 m straight corridor at 1 cm: the file, its truth, and its pixels and grid for derived rasters."""
    import rasterio

    root = tmp_path_factory.mktemp("small")
    world = World(WorldSpec(alignment=AlignmentSpec(length_m=100, radius_m=None, azimuth_deg=12.0)))
    truth = write_ortho(root / "ortho.tif", world, OrthoSpec(40, 56), CRS)
    with rasterio.open(root / "ortho.tif") as ds:
        img = np.moveaxis(ds.read(), 0, -1)
        transform = ds.transform
    return root / "ortho.tif", truth, img, transform


def test_ortho_without_crs_is_refused(small_ortho, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    _, _, img, transform = small_ortho
    bad = write_geotiff(tmp_path / "nocrs.tif", img, transform, None)
    with pytest.raises(InputError, match="no CRS"):
        detect_file(bad, tmp_path / "out", Settings())
    assert not (tmp_path / "out").exists()
    # The command line: one line, exit code 3, no traceback, nothing written.
    res = subprocess.run(
        [sys.executable, "-m", "railsight", "detect", "--ortho", str(bad), "-o", str(tmp_path / "cli")],
        capture_output=True, text=True, timeout=120,
    )
    assert res.returncode == 3
    assert "no CRS" in res.stderr and "Traceback" not in res.stderr
    assert len([ln for ln in res.stderr.splitlines() if ln.startswith("error")]) == 1
    assert not (tmp_path / "cli").exists()


def test_geographic_ortho_is_refused_or_reprojected(small_ortho, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    import rasterio
    from rasterio.warp import Resampling, calculate_default_transform, reproject

    path, truth, img, _ = small_ortho
    geo = tmp_path / "wgs84.tif"
    with rasterio.open(path) as src:
        transform, w, h = calculate_default_transform(src.crs, "EPSG:4326", src.width, src.height, *src.bounds)
        out = np.zeros((4, h, w), np.uint8)
        reproject(src.read(), out, src_transform=src.transform, src_crs=src.crs, dst_transform=transform,
                  dst_crs="EPSG:4326", resampling=Resampling.bilinear)
    write_geotiff(geo, np.moveaxis(out, 0, -1), transform, "EPSG:4326")
    with pytest.raises(InputError, match="geographic CRS"):
        detect_file(geo, tmp_path / "refused", Settings())
    assert not (tmp_path / "refused").exists()
    result = detect_file(geo, tmp_path / "out", Settings(), reproject=CRS)
    assert result.summary["tracks"] == 1
    rails, _ = _read_layer(tmp_path / "out" / "rails.gpkg", "rails")
    score = score_detection(truth, [shapely.get_coordinates(g) for g in rails], np.zeros((0, 2)), np.zeros(0))
    assert score.rail_rmse_m <= 0.02 and score.completeness >= 0.9, score


def test_ortho_without_track_gives_empty_layers_and_a_warning(small_ortho, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    _, _, img, transform = small_ortho
    rng = np.random.default_rng(3)
    import cv2

    texture = cv2.GaussianBlur(rng.normal(128, 40, img.shape[:2]).astype(np.float32), (0, 0), 2.0)
    field = np.clip(np.stack([0.8 * texture, texture, 0.6 * texture], axis=-1), 0, 255).astype(np.uint8)
    empty = write_geotiff(tmp_path / "field.tif", field, transform, CRS)  # plain RGB, no alpha
    result = detect_file(empty, tmp_path / "out", Settings())
    assert any("no track" in w for w in result.warnings)
    for layer in ("rails", "centerlines", "gauge", "defects"):
        geoms, _ = _read_layer(tmp_path / "out" / "rails.gpkg", layer)
        assert geoms == [], layer
    assert result.summary["tracks"] == 0


def test_output_folder_is_not_overwritten(small_ortho, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    path, _, _, _ = small_ortho
    out = tmp_path / "out"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    with pytest.raises(ParameterError, match="not empty"):
        detect_file(path, out, Settings())
    assert (out / "keep.txt").read_text() == "mine" and not (out / "rails.gpkg").exists()


def test_stage_runs_in_a_project_and_skips_when_unchanged(small_ortho, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    from railsight.pipeline import run_stage
    from railsight.project import StageRecord, create_project, fingerprint_paths
    from railsight.stages import detect

    path, truth, _, _ = small_ortho
    project = create_project(tmp_path / "p", Settings())
    ortho = project.stage_dir("ortho") / "ortho.tif"
    ortho.parent.mkdir(parents=True)
    shutil.copy(path, ortho)
    # An ortho placed by hand, recorded as the ortho stage's output.
    prints = {"ortho/ortho.tif": next(iter(fingerprint_paths([ortho]).values()))}
    project.manifest().set("ortho", StageRecord("done", "x", {}, outputs=prints))
    settings = project.settings()
    first = run_stage(detect.STAGE, project, settings)
    assert first.outcome == "ran"
    gpkg = project.stage_dir("detect") / "rails.gpkg"
    rails, attr = _read_layer(gpkg, "rails")
    assert sorted(attr["side"]) == ["left", "right"]
    assert run_stage(detect.STAGE, project, settings).outcome == "skipped"
    paper = settings.model_copy(update={"detect": settings.detect.model_copy(update={"method": "paper"})})
    assert run_stage(detect.STAGE, project, paper).outcome == "ran"  # a changed setting reruns it


def test_training_polygons_from_gis(small_ortho, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    """Polygons digitised with a 'class' field train the classifier instead of the bootstrap."""
    path, truth, _, _ = small_ortho
    heads = [shapely.LineString(v).buffer(0.036, cap_style="flat") for v in truth.rails.values()]  # the 72 mm heads, as digitised
    corridor = shapely.LineString(truth.centerlines[0]).buffer(2.5, cap_style="flat")
    other = corridor.difference(shapely.unary_union([shapely.LineString(v).buffer(0.15) for v in truth.rails.values()]))
    geoms = [*heads, other]
    classes = np.array(["track"] * len(heads) + ["non-track"], dtype=object)
    polys = tmp_path / "training.geojson"
    pyogrio.raw.write(str(polys), shapely.to_wkb(np.asarray(geoms, dtype=object)), [classes], ["class"],
                      driver="GeoJSON", geometry_type="Unknown", crs=CRS)
    result = detect_file(path, tmp_path / "out", Settings(), training=polys)
    summary = json.loads((tmp_path / "out" / "detect.json").read_text())
    assert summary["details"]["training"] == "polygons" and summary["details"]["training_pixels"] > 1000
    assert result.summary["tracks"] == 1
    rails, _ = _read_layer(tmp_path / "out" / "rails.gpkg", "rails")
    score = score_detection(truth, [shapely.get_coordinates(g) for g in rails], np.zeros((0, 2)), np.zeros(0))
    assert score.rail_rmse_m <= 0.02 and score.completeness >= 0.98, score
    bad = tmp_path / "bad.geojson"
    pyogrio.raw.write(str(bad), shapely.to_wkb(np.asarray(geoms, dtype=object)), [np.array(["rail?"] * len(geoms), dtype=object)],
                      ["class"], driver="GeoJSON", geometry_type="Unknown", crs=CRS)
    with pytest.raises(InputError, match="neither track nor non-track"):
        detect_file(path, tmp_path / "out2", Settings(), training=bad)


def test_cli_project_without_ortho_says_what_to_do(tmp_path: Path) -> None:
    from railsight.project import create_project

    create_project(tmp_path / "p", Settings())
    res = subprocess.run(
        [sys.executable, "-m", "railsight", "detect", str(tmp_path / "p")], capture_output=True, text=True, timeout=120
    )
    assert res.returncode == 4
    assert "no orthophoto" in res.stderr and "--until ortho" in res.stderr and "Traceback" not in res.stderr
    assert not (tmp_path / "p" / "detect").exists()

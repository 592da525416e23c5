"""The evaluate stage on contract-exact inputs with known errors (made from a simulated campaign's truth).

The campaign is the ``test-curve`` preset (R = 300 m, +20 mm gauge defect)
without its video; ``detect/rails.gpkg`` and ``reconstruction/checkpoints.csv``
are written here from the truth with a known offset, so every figure the
stage reports has a known right answer.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import shapely
from shapely.geometry import LineString

from evaluation_inputs import (
    centreline_gauge_points,
    make_project,
    shifted,
    truth_lines,
    write_checkpoints,
    write_rails_gpkg,
    write_truth_campaign,
)
from railsight.config import settings_from_mapping
from railsight.io.survey import read_survey_csv
from railsight.pipeline import run_stage
from railsight.project import Project
from railsight.stages import evaluate
from railsight.stages.evaluate import HEADLINE_KEYS

CHECKS = [("2", 0.012, -0.021, 0.034), ("5", -0.008, 0.004, 0.051)]


@pytest.fixture(scope="module")
def campaign(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_truth_campaign(tmp_path_factory.mktemp("eval") / "campaign")


def _tracks(campaign: Path) -> tuple[list[np.ndarray], list[int], list[str]]:
    lines = truth_lines(campaign, "rails.geojson")
    return [c for c, _ in lines], [p["track_id"] for _, p in lines], [p["side"] for _, p in lines]


def _metrics(project: Project) -> dict:
    return json.loads((project.stage_dir("evaluate") / "metrics.json").read_text())


def test_known_offsets_come_out(campaign: Path, tmp_path: Path) -> None:
    project = make_project(tmp_path / "p", campaign)
    rails, tracks, sides = _tracks(campaign)
    # The whole track 2 cm to the left: the left rail 2 cm outwards, the right one 2 cm inwards.
    gxy, gmm = centreline_gauge_points(campaign)
    write_rails_gpkg(project, [shifted(c, 0.02) for c in rails], tracks, sides, gxy, gmm + 3.0)
    write_checkpoints(project, CHECKS)
    rep = run_stage(evaluate.STAGE, project, project.settings())
    assert rep.outcome == "ran"
    m = _metrics(project)
    assert all(k in m for k in HEADLINE_KEYS)
    assert m["reference"]["rail_rmse_m"] == "truth"
    truth = m["truth"]["rails"]
    assert truth["rmse_m"] == pytest.approx(0.02, abs=2e-4)
    assert truth["completeness"] == pytest.approx(1.0, abs=1e-3)
    assert truth["false_detection_m"] == pytest.approx(0.0, abs=0.05)
    assert truth["gauge"]["rmse_mm"] == pytest.approx(3.0, abs=0.15)
    assert truth["gauge"]["compared"] >= 50  # the 60 m run, one point per metre
    assert m["rail_rmse_m"] == truth["rmse_m"] and m["gauge_rmse_mm"] == truth["gauge"]["rmse_mm"]
    # Against the survey (running-edge points, 3 mm noise): the 2 cm plus the noise.
    survey = m["survey"]["rails"]
    assert survey["matched"] == survey["points"] >= 20
    assert survey["rmse_m"] == pytest.approx(0.02, abs=0.002)
    assert abs(survey["mean_error_m"]) < 0.003  # +2 cm on the right rail, -2 cm on the left
    sg = m["survey"]["gauge"]
    assert sg["pairs"] >= 10 and sg["compared"] >= 10  # every 5 m over the 60 m run, both ends excepted
    assert sg["mean_mm"] == pytest.approx(3.0, abs=2.0)
    # Check points: model minus survey exactly as written; against truth the survey's error is added.
    cp = m["survey"]["checkpoints"]
    d = np.array([c[1:] for c in CHECKS])
    assert cp["n"] == 2
    assert cp["rmse_e_m"] == pytest.approx(np.sqrt(np.mean(d[:, 0] ** 2)), abs=1e-5)
    assert cp["rmse_planimetric_m"] == pytest.approx(np.sqrt(np.mean(d[:, 0] ** 2 + d[:, 1] ** 2)), abs=1e-5)
    assert cp["rmse_3d_m"] == pytest.approx(np.sqrt(np.mean((d**2).sum(axis=1))), abs=1e-5)
    observed = read_survey_csv(campaign / "gcps.csv")
    exact = read_survey_csv(campaign / "truth" / "gcps.csv")
    dt = np.array([d[k] + observed.xyz()[list(observed.id).index(i)] - exact.xyz()[list(exact.id).index(i)] for k, (i, *_) in enumerate(CHECKS)])
    assert m["truth"]["checkpoints"]["rmse_3d_m"] == pytest.approx(np.sqrt(np.mean((dt**2).sum(axis=1))), abs=1e-5)
    assert m["checkpoint_rmse_m"] == m["truth"]["checkpoints"]["rmse_3d_m"]
    assert set(m["plots"]) == {"checkpoints.png", "rails.png", "gauge.png"}
    assert all((project.stage_dir("evaluate") / p).stat().st_size > 5000 for p in m["plots"])
    # Unchanged inputs: skipped; a changed detection: rerun.
    assert run_stage(evaluate.STAGE, project, project.settings()).outcome == "skipped"
    write_rails_gpkg(project, [shifted(c, 0.01) for c in rails], tracks, sides, gxy, gmm)
    assert run_stage(evaluate.STAGE, project, project.settings()).outcome == "ran"
    assert _metrics(project)["truth"]["rails"]["rmse_m"] == pytest.approx(0.01, abs=2e-4)


def test_missing_stretch_and_false_line(campaign: Path, tmp_path: Path) -> None:
    project = make_project(tmp_path / "p", campaign)
    rails, tracks, sides = _tracks(campaign)
    # Keep only the rails' first half of the driven stretch, and add a 5 m line far off the track.
    with (campaign / "truth" / "poses.csv").open() as fh:
        import csv

        path = np.array([[float(r["e"]), float(r["n"])] for r in csv.DictReader(fh)])
    half = shapely.linestrings(path[: len(path) // 2]).buffer(10.0, cap_style="flat")
    kept = [np.asarray(LineString(c[:, :2]).intersection(half).coords) for c in rails]
    false = np.array([path[5] + [30.0, 0.0], path[5] + [30.0, 5.0]])
    write_rails_gpkg(project, [*kept, false], [*tracks, 9], [*sides, "left"])
    run_stage(evaluate.STAGE, project, project.settings())
    t = _metrics(project)["truth"]["rails"]
    whole = shapely.linestrings(path).buffer(10.0, cap_style="flat")
    expected = sum(LineString(c[:, :2]).intersection(half).length for c in rails) / sum(LineString(c[:, :2]).intersection(whole).length for c in rails)
    assert 0.4 < expected < 0.6
    assert t["completeness"] == pytest.approx(expected, abs=0.01)
    assert t["false_detection_m"] == pytest.approx(5.0, abs=0.01)
    assert t["rmse_m"] == pytest.approx(0.0, abs=1e-4)  # what was found lies on the truth
    assert _metrics(project)["gauge_rmse_mm"] is None  # no gauge layer


def test_running_edge_rails(campaign: Path, tmp_path: Path) -> None:
    project = make_project(tmp_path / "p", campaign)
    cfg = project.config_path
    cfg.write_text(cfg.read_text().replace("rail_line: head_centre", "rail_line: running_edge"))
    edges = truth_lines(campaign, "edges.geojson")
    write_rails_gpkg(project, [c for c, _ in edges], [p["track_id"] for _, p in edges], [p["side"] for _, p in edges])
    run_stage(evaluate.STAGE, project, project.settings())
    m = _metrics(project)
    assert m["truth"]["rails"]["rmse_m"] == pytest.approx(0.0, abs=1e-4)
    assert m["survey"]["rails"]["rmse_m"] < 0.006  # the survey's 3 mm noise only
    # The same running edges read as head centre lines are 36 mm off.
    cfg.write_text(cfg.read_text().replace("rail_line: running_edge", "rail_line: head_centre"))
    run_stage(evaluate.STAGE, project, project.settings())
    assert _metrics(project)["survey"]["rails"]["rmse_m"] == pytest.approx(0.036, abs=0.003)


def test_project_of_the_first_stages_only_gives_nulls(tmp_path: Path) -> None:
    from railsight.project import create_project

    project = create_project(tmp_path / "p", settings_from_mapping({}))
    rep = run_stage(evaluate.STAGE, project, project.settings())
    assert rep.outcome == "ran"
    m = _metrics(project)
    assert all(m[k] is None for k in HEADLINE_KEYS)
    assert m["truth"] is None and m["survey"] is None and m["plots"] == []
    assert "reconstruct not run" in m["not_computed"]["checkpoints"]
    assert "detect not run" in m["not_computed"]["rails"]
    assert any("detect not run" in w for w in rep.warnings)


def test_bad_checkpoints_file_is_one_line_and_keeps_the_old_result(campaign: Path, tmp_path: Path) -> None:
    project = make_project(tmp_path / "p", campaign)
    write_checkpoints(project, CHECKS)
    ok = subprocess.run([sys.executable, "-m", "railsight", "evaluate", str(project.root)], capture_output=True, text=True, timeout=300)
    assert ok.returncode == 0, ok.stderr[-2000:]
    assert "checkpoint_rmse_m" in ok.stdout
    before = (project.stage_dir("evaluate") / "metrics.json").read_bytes()
    (project.stage_dir("reconstruction") / "checkpoints.csv").write_text("id,dE,dN,dh\n2,abc,0,0\n")
    bad = subprocess.run([sys.executable, "-m", "railsight", "evaluate", str(project.root)], capture_output=True, text=True, timeout=300)
    assert bad.returncode == 3
    assert "Traceback" not in bad.stderr
    assert "checkpoints.csv line 2" in bad.stderr and "rerun 'railsight reconstruct'" in bad.stderr
    assert (project.stage_dir("evaluate") / "metrics.json").read_bytes() == before
    assert not [p for p in project.root.iterdir() if p.name.startswith(".evaluate")]
    shutil.rmtree(project.stage_dir("reconstruction"))


def test_no_track_found(campaign: Path, tmp_path: Path) -> None:
    # detect found no track: its GeoPackage has no rails layer (empty layers are not written), only centre lines elsewhere.
    from railsight.io.gpkg import line_layer, write_gpkg

    project = make_project(tmp_path / "p", campaign)
    target = project.stage_dir("detect") / "rails.gpkg"
    target.parent.mkdir(parents=True)
    write_gpkg(target, [line_layer("centerlines", [np.array([[0.0, 0.0], [1.0, 1.0]])], {"track_id": np.array([0])})], "EPSG:32636")
    rep = run_stage(evaluate.STAGE, project, project.settings())
    m = _metrics(project)
    assert m["completeness"] == 0.0 and m["false_detection_m"] == 0.0
    assert m["rail_rmse_m"] is None
    assert any("holds no rail" in w for w in rep.warnings)

"""The reconstruct stage on a small simulated campaign, scored against the simulator's truth.

``test-recon`` is 36 m of straight track at 10 km/h (half-resolution video)
with an ArUco target every 6 m, so that its check point has control points
on both sides: the figures of the issue (>= 95 % registered, camera centres
within 0.10 m RMS, check point RMSE <= 0.05 m at 10 km/h) are measured on it.
The RMSE is over the check points the train drove past; one ahead of the last
key frame (seen only from afar) is reported apart, as the stage does.
"""

from __future__ import annotations

import csv
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from railsight.config import Settings, settings_for_inputs, settings_to_yaml
from railsight.errors import InputError, ProcessingError
from railsight.io.campaign import read_campaign
from railsight.io.products.reconstruction import CHECKPOINT_COLUMNS
from railsight.pipeline import run_stage, stage_by_name
from railsight.project import Project, create_project, open_project
from railsight.stages.reconstruct import read_inputs

# One reconstruction serves every test here: keep them on one xdist worker.
pytestmark = [pytest.mark.slow, pytest.mark.xdist_group("reconstruct")]


@pytest.fixture(scope="module")
def reconstructed(recon_campaign: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Project, Path]:
    """The test-recon campaign taken through calibrate, ingest, keyframes and reconstruct."""
    settings = settings_for_inputs(campaign=read_campaign(recon_campaign))
    project = create_project(tmp_path_factory.mktemp("recon") / "project", settings)
    for name in ("calibrate", "ingest", "keyframes", "reconstruct"):
        report = run_stage(stage_by_name(name), project, settings)
        assert report.outcome == "ran", (name, report)
    return project, recon_campaign


def _truth_centres(campaign: Path) -> dict[int, np.ndarray]:
    with (campaign / "truth/poses.csv").open(newline="") as fh:
        return {int(r["frame"]): np.array([float(r[k]) for k in "enh"]) for r in csv.DictReader(fh)}


def test_accuracy_against_truth(reconstructed: tuple[Project, Path]) -> None:
    import pycolmap

    project, campaign = reconstructed
    out = project.root / "reconstruction"
    summary = json.loads((out / "summary.json").read_text())
    georef = json.loads((out / "georef.json").read_text())
    for key in ("registered", "total", "reprojection_px", "gcp_rmse_m", "checkpoint_rmse_m", "seconds"):
        assert key in summary
    assert georef["crs"] == "EPSG:32636" and len(georef["origin"]) == 3 and georef["transform"] is not None
    assert summary["registered"] >= 0.95 * summary["total"]
    assert summary["georeferenced_by"] == "gcp+gcp_ba"  # GCP similarity, then the GCP-constrained adjustment

    # Camera centres of the written COLMAP model (local + origin) against the truth poses.
    with (project.root / "keyframes/keyframes.csv").open(newline="") as fh:
        frame_of = {r["image"]: int(r["frame"]) for r in csv.DictReader(fh)}
    truth = _truth_centres(campaign)
    origin = np.asarray(georef["origin"])
    rec = pycolmap.Reconstruction(str(out / "sparse/0"))
    names = {img.name for img in rec.images.values()}
    assert names <= set(frame_of), "model image names must be key-frame image names"
    d = np.array([np.asarray(img.projection_center()) + origin - truth[frame_of[img.name]] for img in rec.images.values() if img.has_pose])
    centre_rms = float(np.sqrt(np.mean(np.sum(d * d, axis=1))))
    assert centre_rms <= 0.10, f"camera centres {centre_rms:.3f} m RMS from truth"

    # Check points: measured against the exact target centres too (the survey has 1 cm noise).
    with (out / "checkpoints.csv").open(newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert tuple(rows[0].keys()) == CHECKPOINT_COLUMNS
    inside = [r for r in rows if r["inside"] == "yes"]
    # Target 2 (27 m) lies between GCPs 0, 1 (15, 21 m) and 3, 4 (33, 39 m), alongside the 36 m drive.
    assert "2" in {r["id"] for r in inside}
    assert len(inside) == summary["checkpoints"] and len(rows) - len(inside) == summary["checkpoints_beyond_track"]
    errors = np.array([[float(r[k]) for k in ("dE", "dN", "dh")] for r in inside])
    rmse = float(np.sqrt(np.mean(np.sum(errors * errors, axis=1))))
    assert rmse == pytest.approx(summary["checkpoint_rmse_m"], abs=1e-3)
    assert rmse <= 0.05, f"check point RMSE {rmse:.3f} m"

    # sparse.ply holds every point of every model, in absolute coordinates near the track.
    head = (out / "sparse.ply").read_bytes()[:400].decode("ascii", "replace")
    assert f"element vertex {summary['points']}" in head
    assert (out / "unregistered.txt").is_file()


def _copy_project(src: Project, dst: Path, settings: Settings) -> Project:
    shutil.copytree(src.root, dst)
    (dst / "railsight.yaml").write_text(settings_to_yaml(settings), encoding="utf-8")
    return open_project(dst)


def _survey(path: Path, rows: list[tuple[str, float, float, float, str]]) -> Path:
    path.write_text("id,e,n,h,kind\n" + "".join(f"{i},{e:.3f},{n:.3f},{h:.3f},{k}\n" for i, e, n, h, k in rows))
    return path


def test_bad_inputs_fail_early_with_clear_messages(reconstructed: tuple[Project, Path], tmp_path: Path) -> None:
    project, campaign = reconstructed
    settings = project.settings()
    with (project.root / "keyframes/keyframes.csv").open(newline="") as fh:
        keys = list(csv.DictReader(fh))
    e0, n0, h0 = (float(keys[0][k]) for k in "enh")

    # A survey in another CRS: thousands of km from the track.
    far = _survey(tmp_path / "far.csv", [("1", e0 - 3.2e6, n0 + 1.1e6, h0, "gcp"), ("2", e0 - 3.2e6, n0 + 1.1e6 + 6, h0, "gcp")])
    other = settings.model_copy(update={"inputs": settings.inputs.model_copy(update={"gcps": str(far)})})
    with pytest.raises(InputError, match="another CRS"):
        read_inputs(project, other)

    # GCPs beside the track but outside the corridor: ignored with a warning naming them.
    aside = _survey(tmp_path / "aside.csv", [("7", e0 + 80, n0, h0, "gcp"), ("8", float(keys[-1]["e"]), float(keys[-1]["n"]), h0, "gcp")])
    checked = read_inputs(project, settings.model_copy(update={"inputs": settings.inputs.model_copy(update={"gcps": str(aside)})}))
    assert checked.control is not None and checked.control.ids == ["8"]
    assert any("7" in w and "ignored" in w for w in checked.warnings)

    # gcp_list.txt naming an image that is not a key frame.
    gcp_list = tmp_path / "gcp_list.txt"
    gcp_list.write_text(f"EPSG:32636\n{e0:.3f} {n0:.3f} {h0:.3f} 100 200 frame_999999.jpg 1\n")
    odm = settings.model_copy(update={"inputs": settings.inputs.model_copy(update={"gcp_list": str(gcp_list)})})
    with pytest.raises(InputError, match="frame_999999.jpg"):
        read_inputs(project, odm)

    # Too few key frames (a video too short): a processing error before any work.
    short = _copy_project(project, tmp_path / "short", settings)
    kf_csv = short.root / "keyframes/keyframes.csv"
    lines = kf_csv.read_text().splitlines(keepends=True)
    kf_csv.write_text("".join(lines[:4]))
    with pytest.raises(ProcessingError, match="only 3 key frame"):
        read_inputs(short, settings)


def test_cli_bad_survey_exits_cleanly_and_keeps_the_model(reconstructed: tuple[Project, Path], tmp_path: Path) -> None:
    project, _ = reconstructed
    settings = project.settings()
    with (project.root / "keyframes/keyframes.csv").open(newline="") as fh:
        first = next(csv.DictReader(fh))
    far = _survey(tmp_path / "far.csv", [("1", float(first["e"]) + 2.5e6, float(first["n"]), 0.0, "gcp")])
    copy = _copy_project(project, tmp_path / "p", settings.model_copy(update={"inputs": settings.inputs.model_copy(update={"gcps": str(far)})}))
    before = (copy.root / "reconstruction/summary.json").read_bytes()
    result = subprocess.run([sys.executable, "-m", "railsight", "reconstruct", str(copy.root)], capture_output=True, text=True, timeout=300)
    assert result.returncode == 3
    assert "Traceback" not in result.stderr and str(far) in result.stderr
    assert len(result.stderr.strip().splitlines()) <= 2  # the message and its hint
    assert (copy.root / "reconstruction/summary.json").read_bytes() == before


def test_the_chain_after_it_maps_the_rails(reconstructed: tuple[Project, Path], tmp_path: Path) -> None:
    """ortho, detect and evaluate on the real reconstruction (not the truth): rails within 2 cm of truth."""
    project, _ = reconstructed
    copy = _copy_project(project, tmp_path / "chain", project.settings())
    settings = copy.settings()
    for name in ("ortho", "detect", "evaluate"):
        assert run_stage(stage_by_name(name), copy, settings).outcome == "ran"
    metrics = json.loads((copy.root / "evaluate/metrics.json").read_text())
    assert metrics["reference"]["rail_rmse_m"] == "truth"
    assert metrics["rail_rmse_m"] <= 0.02, metrics
    assert metrics["gauge_rmse_mm"] <= 10.0, metrics
    assert metrics["false_detection_m"] <= 2.0
    assert metrics["completeness"] >= 0.8


def test_gcps_metres_from_the_gnss_stop_the_run_with_an_error(reconstructed: tuple[Project, Path], tmp_path: Path) -> None:
    """A survey 3 m across the track from the GNSS (a wrong lever arm, datum, ...): no clock can explain it, the run stops."""
    project, campaign = reconstructed
    settings = project.settings()
    with Path(settings.inputs.gcps).open(newline="") as fh:
        rows = list(csv.DictReader(fh))
    # The whole survey moved together: the GCPs agree with each other, so none is left out; they disagree with the GNSS.
    moved = _survey(tmp_path / "moved.csv", [(r["id"], float(r["e"]) + 2.4, float(r["n"]) - 1.8, float(r["h"]), r["kind"]) for r in rows])
    copy = _copy_project(project, tmp_path / "moved", settings.model_copy(update={"inputs": settings.inputs.model_copy(update={"gcps": str(moved)})}))
    before = (copy.root / "reconstruction/summary.json").read_bytes()
    with pytest.raises(ProcessingError, match=r"disagree by [0-9.]+ m RMS") as info:
        run_stage(stage_by_name("reconstruct"), copy, copy.settings(), force=True)
    assert "inputs.lever_arm_m" in info.value.hint and "ingest.clock_offset_s" in info.value.hint
    assert (copy.root / "reconstruction/summary.json").read_bytes() == before  # the earlier result stays, nothing half-written


def test_gcps_the_clock_could_not_be_fitted_to_stop_the_run_with_an_error(reconstructed: tuple[Project, Path], tmp_path: Path) -> None:
    """GCPs 1.2 m along the track from where the GNSS puts them, and too few to fit the clock (as 2 GCPs on 60 m are).

    The GCP adjustment then ends between the two: the final model misses its
    own GCPs by decimetres, and that must be an error, not a finished run
    (issue 15: 2 GCPs, a heading-rate sync 0.17 s off at 30 km/h gave check
    points 1.48 m off and every stage ``done``).
    """
    project, _ = reconstructed
    settings = project.settings()
    with Path(settings.inputs.gcps).open(newline="") as fh:
        rows = list(csv.DictReader(fh))
    xy = np.array([[float(r["e"]), float(r["n"])] for r in rows])
    along = (xy[-1] - xy[0]) / np.linalg.norm(xy[-1] - xy[0])  # targets alternate left/right along the straight
    de, dn = 1.2 * along
    moved = _survey(tmp_path / "along.csv", [(r["id"], float(r["e"]) + de, float(r["n"]) + dn, float(r["h"]), r["kind"]) for r in rows])
    update = {
        "inputs": settings.inputs.model_copy(update={"gcps": str(moved)}),
        "reconstruct": settings.reconstruct.model_copy(update={"gnss_shift_min_gcps": 50}),  # as if too few GCPs lay along the track
    }
    copy = _copy_project(project, tmp_path / "along", settings.model_copy(update=update))
    before = (copy.root / "reconstruction/summary.json").read_bytes()
    with pytest.raises(ProcessingError, match=r"misses its own GCPs by [0-9.]+ m RMS .*was not fitted to them") as info:
        run_stage(stage_by_name("reconstruct"), copy, copy.settings(), force=True)
    assert "ingest.clock_offset_s" in info.value.hint
    assert (copy.root / "reconstruction/summary.json").read_bytes() == before


def test_the_clock_account_is_written(reconstructed: tuple[Project, Path]) -> None:
    project, campaign = reconstructed
    summary = json.loads((project.root / "reconstruction/summary.json").read_text())
    ingest = json.loads((project.root / "ingest/ingest.json").read_text())["videos"][0]
    truth = json.loads((campaign / "truth/world.json").read_text())["clock_offset_s"]
    assert summary["clock_prior_s"] == ingest["clock_offset_s"] and summary["clock_source"] == "gcp_adjustment"
    # Ingest's speed correlation is some ms off; the GCPs bring it within 5 ms of the truth.
    assert abs(summary["clock_offset_s"] - truth) <= 0.005, (summary["clock_offset_s"] - truth, ingest["clock_offset_s"] - truth)
    assert summary["clock_sigma_s"] > 0 and summary["lever_arm_source"] == "settings" and "lever_arm_estimate_m" not in summary


def test_an_unknown_lever_arm_without_gcps_stops_naming_the_setting(reconstructed: tuple[Project, Path], tmp_path: Path) -> None:
    project, _ = reconstructed
    settings = project.settings()
    copy = _copy_project(project, tmp_path / "nolever", settings.model_copy(update={"inputs": settings.inputs.model_copy(update={"gcps": None})}))
    meta_path = copy.root / "ingest/ingest.json"
    meta = json.loads(meta_path.read_text())
    meta["lever_arm_source"] = "unknown"
    meta_path.write_text(json.dumps(meta))
    with pytest.raises(ProcessingError, match="lever arm is unknown") as info:
        run_stage(stage_by_name("reconstruct"), copy, copy.settings(), force=True)
    assert "inputs.lever_arm_m" in info.value.hint

"""``reconstruct.method: posed`` (issue 17) on the small simulated campaign, scored against the simulator's truth.

``test-recon`` (36 m straight at 10 km/h, a target every 6 m) through
calibrate, ingest and keyframes, then reconstruct with KLT tracks and the
poses from GNSS, heading and the estimated mounting.  Asserted: camera centres
within 0.05 m RMS of the truth, the check points the train drove past within
0.03 m, the mounting rotation within 0.5 degrees of the truth's (the camera's
true attitude against the body axes ingest's heading gives, averaged over the
key frames: the simulator shakes the camera by about 0.1 degrees), and bad
settings stopped with one line.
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

from railsight.config import settings_for_inputs, settings_to_yaml
from railsight.core.posed_mapping import base_rotations, rotation_angle_deg
from railsight.io.campaign import read_campaign
from railsight.pipeline import run_stage, stage_by_name
from railsight.project import Project, create_project

pytestmark = [pytest.mark.slow, pytest.mark.xdist_group("reconstruct")]

MOUNT_TOL_DEG = 0.5
CENTRE_TOL_M = 0.05
CHECK_TOL_M = 0.03


@pytest.fixture(scope="module")
def posed(recon_campaign: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Project, Path]:
    """test-recon taken through calibrate, ingest, keyframes and reconstruct with ``method: posed``."""
    settings = settings_for_inputs(campaign=read_campaign(recon_campaign))
    settings = settings.model_copy(update={"reconstruct": settings.reconstruct.model_copy(update={"method": "posed"})})
    project = create_project(tmp_path_factory.mktemp("posed") / "project", settings)
    for name in ("calibrate", "ingest", "keyframes", "reconstruct"):
        report = run_stage(stage_by_name(name), project, settings)
        assert report.outcome == "ran", (name, report)
    return project, recon_campaign


def _quat_to_r(w: float, x: float, y: float, z: float) -> np.ndarray:
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def test_posed_accuracy_against_truth(posed: tuple[Project, Path]) -> None:
    import pycolmap

    project, campaign = posed
    out = project.root / "reconstruction"
    summary = json.loads((out / "summary.json").read_text())
    georef = json.loads((out / "georef.json").read_text())
    assert summary["method"] == "posed"
    assert summary["registered"] == summary["total"]
    assert summary["georeferenced_by"] == "gcp+gcp_ba"

    with (project.root / "keyframes/keyframes.csv").open(newline="") as fh:
        frame_of = {r["image"]: int(r["frame"]) for r in csv.DictReader(fh)}
    with (campaign / "truth/poses.csv").open(newline="") as fh:
        truth = {int(r["frame"]): r for r in csv.DictReader(fh)}
    origin = np.asarray(georef["origin"])
    rec = pycolmap.Reconstruction(str(out / "sparse/0"))
    d = np.array([
        np.asarray(img.projection_center()) + origin - np.array([float(truth[frame_of[img.name]][k]) for k in "enh"])
        for img in rec.images.values() if img.has_pose
    ])
    centre_rms = float(np.sqrt(np.mean(np.sum(d * d, axis=1))))
    assert centre_rms <= CENTRE_TOL_M, f"camera centres {centre_rms:.3f} m RMS from truth"

    # Check points against the exact target centres (the survey has 1 cm noise).
    with (campaign / "truth/gcps.csv").open(newline="") as fh:
        exact = {r["id"]: np.array([float(r[k]) for k in "enh"]) for r in csv.DictReader(fh)}
    with (out / "checkpoints.csv").open(newline="") as fh:
        rows = [r for r in csv.DictReader(fh) if r["inside"] == "yes"]
    assert rows, "no check point the train drove past was measured"
    with (campaign / "gcps.csv").open(newline="") as fh:
        survey = {r["id"]: np.array([float(r[k]) for k in "enh"]) for r in csv.DictReader(fh)}
    err = np.array([survey[r["id"]] + np.array([float(r["dE"]), float(r["dN"]), float(r["dh"])]) - exact[r["id"]] for r in rows])
    check_rms = float(np.sqrt(np.mean(np.sum(err * err, axis=1))))
    assert check_rms <= CHECK_TOL_M, f"check points {check_rms:.3f} m RMS from the exact targets"


def test_mounting_estimated_close_to_truth(posed: tuple[Project, Path]) -> None:
    project, campaign = posed
    summary = json.loads((project.root / "reconstruction/summary.json").read_text())
    mount = np.asarray(summary["posed"]["mounting"]["rotation"])
    with (campaign / "truth/poses.csv").open(newline="") as fh:
        truth = {int(r["frame"]): r for r in csv.DictReader(fh)}
    with (project.root / "ingest/frames.csv").open(newline="") as fh:
        heading = {int(r["frame"]): float(r["heading_deg"]) for r in csv.DictReader(fh)}
    with (project.root / "keyframes/keyframes.csv").open(newline="") as fh:
        frames = [int(r["frame"]) for r in csv.DictReader(fh)]
    h = np.radians([heading[f] for f in frames])
    base = base_rotations(np.column_stack([np.sin(h), np.cos(h), np.zeros_like(h)]))
    true_mounts = [_quat_to_r(*(float(truth[f][k]) for k in ("qw", "qx", "qy", "qz"))) @ b.T for f, b in zip(frames, base)]
    u, _, vt = np.linalg.svd(np.sum(true_mounts, axis=0))
    true_mount = u @ np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt))]) @ vt
    angle = rotation_angle_deg(mount, true_mount)
    assert angle <= MOUNT_TOL_DEG, f"mounting {angle:.3f} deg from the truth"


@pytest.mark.parametrize(
    ("line", "bad", "needle"),
    [("  method: posed\n", "  method: sideways\n", "method"), ("  mount_min_baseline_m: 1.5\n", "  mount_min_baseline_m: 9.0\n", "mount_min_baseline_m")],
)
def test_bad_settings_one_line(posed: tuple[Project, Path], tmp_path: Path, line: str, bad: str, needle: str) -> None:
    project, _ = posed
    copy = tmp_path / "p"
    shutil.copytree(project.root, copy)
    text = settings_to_yaml(project.settings())
    assert text.count(line) == 1
    text = text.replace(line, bad)
    (copy / "railsight.yaml").write_text(text, encoding="utf-8")
    result = subprocess.run([sys.executable, "-m", "railsight", "reconstruct", str(copy), "--force"], capture_output=True, text=True, timeout=300)
    assert result.returncode == 2, result.stderr
    assert "Traceback" not in result.stderr and needle in result.stderr
    assert len(result.stderr.strip().splitlines()) <= 2  # the message and its hint

"""The report stage: one self-contained page, every section, "not run" where a stage is missing, and a headless render.

The inputs follow the stage contracts exactly (see ``evaluation_inputs``): a
simulated campaign's truth, frames and key frames from the true poses, a
tiled RGBA orthophoto, ``detect/rails.gpkg`` with a classified gauge and a
defect, a reconstruction summary and check points.
"""

from __future__ import annotations

import base64
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest

from evaluation_inputs import (
    centreline_gauge_points,
    make_project,
    truth_lines,
    write_checkpoints,
    write_early_stage_outputs,
    write_ortho,
    write_rails_gpkg,
    write_truth_campaign,
)
from railsight.config import settings_from_mapping
from railsight.pipeline import run_stage
from railsight.project import Project, create_project
from railsight.stages import evaluate, report

NOT_RUN = 'class="notrun"'
SECTIONS = ("inputs", "stages", "trajectory", "keyframes", "reconstruction", "ortho", "gauge", "defects", "accuracy")


def _status(deviation: float) -> str:
    return "intervention" if deviation > 18 else "alert" if deviation > 10 else "ok"


@pytest.fixture(scope="module")
def full_project(tmp_path_factory: pytest.TempPathFactory) -> Project:
    root = tmp_path_factory.mktemp("report")
    campaign = write_truth_campaign(root / "campaign")
    project = make_project(root / "project", campaign)
    write_early_stage_outputs(project, campaign)
    lines = truth_lines(campaign, "rails.geojson")
    gxy, gmm = centreline_gauge_points(campaign)
    write_rails_gpkg(project, [c for c, _ in lines], [p["track_id"] for _, p in lines], [p["side"] for _, p in lines],
                     gxy, gmm, status=[_status(g - 1435.0) for g in gmm])
    write_ortho(project, campaign)
    write_checkpoints(project, [("2", 0.012, -0.021, 0.034), ("5", -0.008, 0.004, 0.051)])
    summary = {"registered": 40, "total": 41, "reprojection_px": 0.61, "gcp_rmse_m": 0.012, "checkpoint_rmse_m": 0.05, "seconds": 12.5,
               "clock_offset_s": 1773475861.7409, "clock_sigma_s": 0.0008, "clock_source": "gcp_adjustment",
               "clock_prior_s": 1773475862.2397, "clock_prior_sigma_s": 0.0, "clock_prior_source": "manual", "gnss_sigma_m": 0.0187,
               "lever_arm_source": "unknown", "lever_arm_estimate_m": {"right": 0.112, "up": -1.487, "right_sigma": 0.004, "up_sigma": 0.006},
               "gcps_rejected": [{"id": "7", "leave_one_out_m": 0.4821, "others_agree_m": 0.012}]}
    (project.stage_dir("reconstruction") / "summary.json").write_text(json.dumps(summary))
    run_stage(evaluate.STAGE, project, project.settings())
    rep = run_stage(report.STAGE, project, project.settings())
    assert rep.outcome == "ran" and not rep.warnings
    return project


def _html(project: Project) -> str:
    return (project.stage_dir("report") / report.REPORT_FILE).read_text(encoding="utf-8")


def _section(html: str, sid: str) -> str:
    m = re.search(rf'<section id="{sid}">(.*?)</section>', html, re.S)
    assert m, f"section {sid} missing"
    return m.group(1)


def test_every_section_with_embedded_images(full_project: Project) -> None:
    html = _html(full_project)
    for sid in SECTIONS:
        assert NOT_RUN not in _section(html, sid), sid
    # Self-contained: nothing is fetched (images are data: URIs, CSS inline, no external links).
    srcs = re.findall(r'<img src="([^"]+)"', html)
    assert len(srcs) >= 8
    for src in srcs:
        assert src.startswith("data:image/png;base64,")
        assert base64.b64decode(src.split(",", 1)[1])[:8] == b"\x89PNG\r\n\x1a\n"
    assert not re.search(r'(src|href)="(?!data:|#)', html)
    assert "<link" not in html and "@import" not in html and "url(" not in html
    # Facts from the inputs reach the page.
    assert "EPSG:32636" in _section(html, "inputs")
    assert "evaluate" in _section(html, "stages")
    assert "0.61" in _section(html, "reconstruction")
    # The clock: its final value, sigma and source, the prior, the lever arm estimate, the GNSS sigma, a rejected GCP.
    recon = _section(html, "reconstruction")
    for fact in ("1773475861.7409", "± 0.8 ms", "gcp_adjustment", "1773475862.2397", "manual", "-1.487", "0.019", "GCP 7 left out", "0.482 m"):
        assert fact in recon, fact
    defects = _section(html, "defects")
    assert 'class="st-intervention"' in defects
    gauge = _section(html, "gauge")
    assert "intervention" in gauge and "alert" in gauge
    accuracy = _section(html, "accuracy")
    assert "truth" in accuracy and "check point RMSE" in accuracy
    # The accuracy section embeds evaluate's plots.
    assert len(re.findall(r"<img ", accuracy)) == 3


def test_values_are_escaped(full_project: Project, tmp_path: Path) -> None:
    project = create_project(tmp_path / "p", settings_from_mapping({"report": {"title": "<script>alert(1)</script> & co"}}))
    run_stage(report.STAGE, project, project.settings())
    html = _html(project)
    assert "<script>alert(1)</script>" not in html
    assert "&lt;script&gt;alert(1)&lt;/script&gt; &amp; co" in html


def test_first_stages_only_say_not_run(tmp_path: Path) -> None:
    root = tmp_path
    campaign = write_truth_campaign(root / "campaign", "test-small")
    project = make_project(root / "project", campaign)
    write_early_stage_outputs(project, campaign)
    rep = run_stage(report.STAGE, project, project.settings())
    html = _html(project)
    for sid in ("reconstruction", "ortho", "gauge", "defects", "accuracy"):
        assert NOT_RUN in _section(html, sid), sid
    for sid in ("trajectory", "keyframes"):
        assert NOT_RUN not in _section(html, sid), sid
    assert "reconstruction" in rep.warnings[0]
    # Nothing changed: skipped; a stage's new output makes the report stale.
    assert run_stage(report.STAGE, project, project.settings()).outcome == "skipped"
    run_stage(evaluate.STAGE, project, project.settings())
    cli = subprocess.run([sys.executable, "-m", "railsight", "report", str(project.root)], capture_output=True, text=True, timeout=300)
    assert cli.returncode == 0, cli.stderr[-2000:]
    assert "ran" in cli.stdout and str(project.stage_dir("report") / "index.html") in cli.stdout.replace("\n", "")
    assert NOT_RUN not in _section(_html(project), "accuracy")


def _chromium() -> str | None:
    for name in ("chromium", "chromium-browser", "google-chrome"):
        path = shutil.which(name)
        if path:
            return path
    return None


CHROMIUM_FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                  "--disable-background-networking", "--disable-component-update", "--disable-sync"]


def test_renders_in_headless_chromium(full_project: Project, tmp_path: Path) -> None:
    browser = _chromium()
    if browser is None:
        pytest.skip("chromium not found (make test installs Debian's chromium when it can: apt-get install chromium)")
    page = (full_project.stage_dir("report") / report.REPORT_FILE).as_uri()
    html = _html(full_project)
    n_img = len(re.findall(r"<img ", html))
    with tempfile.TemporaryDirectory(dir=tmp_path) as profile:
        env = {**os.environ, "HOME": profile}
        dom = subprocess.run(
            [browser, *CHROMIUM_FLAGS, f"--user-data-dir={profile}", "--virtual-time-budget=15000", "--dump-dom", page],
            capture_output=True, text=True, timeout=180, env=env,
        )
    assert dom.returncode == 0, dom.stderr[-2000:]
    body = re.search(r"<body[^>]*>", dom.stdout)
    assert body, dom.stdout[:500]
    # The page's own script checked every image decoded (naturalWidth > 0).
    assert 'data-images="ok"' in body.group(0), body.group(0)
    assert f'data-images-decoded="{n_img}/{n_img}"' in body.group(0)

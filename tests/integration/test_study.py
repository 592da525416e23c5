"""``railsight study`` end to end on a tiny corridor: two overlaps at one speed, resumed, an interrupted run redone.

Only the pipeline's first stages run (``--until keyframes``), so the test's
cost does not grow as later stages are registered; evaluate and report still
run on each project (with nulls where reconstruct and detect have not run).
"""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import pytest

from railsight.study import run_study

pytestmark = pytest.mark.slow

ARGS = ["--speeds", "20", "--overlaps", "0.85,0.9", "--preset", "test-small", "--length-m", "20", "--until", "keyframes"]


def _rows(out: Path) -> list[dict[str, str]]:
    with (out / "study.csv").open(newline="") as fh:
        return list(csv.DictReader(fh))


def test_study_runs_resumes_and_redoes_interrupted(tmp_path: Path) -> None:
    out = tmp_path / "study"
    first = subprocess.run([sys.executable, "-m", "railsight", "study", str(out), *ARGS], capture_output=True, text=True, timeout=900)
    assert first.returncode == 0, first.stderr[-3000:]
    assert "fig5.png" in first.stdout
    rows = _rows(out)
    assert [(r["speed_kph"], r["overlap"], r["outcome"]) for r in rows] == [("20.0", "0.85", "ran"), ("20.0", "0.9", "ran")]
    # More overlap wanted, more key frames chosen.
    assert int(rows[1]["keyframes"]) > int(rows[0]["keyframes"]) >= 5
    assert all(float(r["pipeline_seconds"]) > 0 for r in rows)
    runs = {p.parent.name: json.loads(p.read_text()) for p in (out / "runs").glob("*/result.json")}
    assert set(runs) == {"v20_o0.85", "v20_o0.90"}
    # Only the first run calibrated; the second used its camera.json.
    assert runs["v20_o0.85"]["stages"]["calibrate"]["outcome"] == "ran"
    assert runs["v20_o0.90"]["stages"]["calibrate"]["outcome"] == "not applicable"
    for name, r in runs.items():
        assert r["stages"]["evaluate"]["outcome"] == "ran" and r["stages"]["report"]["outcome"] == "ran"
        assert r["checkpoint_rmse_m"] is None  # reconstruct did not run
        assert Path(r["report"]).is_file()
        assert not (out / "runs" / name / ".running").exists()
    assert (out / "fig5.png").stat().st_size > 10_000

    # Resumed: nothing is redone.
    stamps = {p: p.stat().st_mtime_ns for p in (out / "runs").glob("*/result.json")}
    again = run_study(out, [20.0], [0.85, 0.9], preset="test-small", length_m=20.0, until_stage="keyframes")
    assert [r.outcome for r in again] == ["resumed", "resumed"]
    assert {p: p.stat().st_mtime_ns for p in stamps} == stamps

    # An interrupted run (marker, no result) is redone from nothing; the finished one stays.
    half = out / "runs" / "v20_o0.90"
    (half / "result.json").unlink()
    (half / ".running").write_text("interrupted\n")
    (half / "project" / "leftover.txt").write_text("from the interrupted run")
    campaign_stamp = (out / "campaigns" / "v20" / ".done").stat().st_mtime_ns
    third = run_study(out, [20.0], [0.85, 0.9], preset="test-small", length_m=20.0, until_stage="keyframes")
    assert [r.outcome for r in third] == ["resumed", "ran"]
    assert not (half / "project" / "leftover.txt").exists() and not (half / ".running").exists()
    assert (out / "campaigns" / "v20" / ".done").stat().st_mtime_ns == campaign_stamp  # not simulated again
    assert third[1].result["keyframes"] == runs["v20_o0.90"]["keyframes"]  # the same data gives the same selection


def test_study_rejects_bad_lists(tmp_path: Path) -> None:
    bad = subprocess.run([sys.executable, "-m", "railsight", "study", str(tmp_path / "s"), "--overlaps", "0.9,1.5"],
                         capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2
    assert "--overlaps" in bad.stderr and "Traceback" not in bad.stderr
    assert not (tmp_path / "s").exists()

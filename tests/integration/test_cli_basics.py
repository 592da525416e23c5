"""The CLI's contract: help, one-line errors with exit codes, nothing written on bad input."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
import yaml


def railsight(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "railsight", *args], capture_output=True, text=True, cwd=cwd, timeout=120
    )


def test_simulate_help_documents_every_option() -> None:
    result = railsight("simulate", "--help")
    assert result.returncode == 0
    for option in ("--preset", "--speed-kph", "--length-m", "--seed", "--radius-m", "--crs", "--gnss-noise",
                   "--gnss-rate-hz", "--second-track", "--gauge-defect", "--gcp-spacing-m", "--overwrite"):
        assert option in result.stdout, option


@pytest.mark.parametrize(
    ("args", "parameter"),
    [
        (["--preset", "nowhere"], "--preset"),
        (["--speed-kph", "0"], "--speed-kph"),
        (["--speed-kph", "-5"], "--speed-kph"),
        (["--radius-m", "50"], "--radius-m"),
        (["--length-m", "0"], "--length-m"),
        (["--crs", "EPSG:99999999"], "--crs"),
    ],
)
def test_simulate_bad_parameters(tmp_path: Path, args: list[str], parameter: str) -> None:
    out = tmp_path / "campaign"
    result = railsight("simulate", str(out), *args)
    assert result.returncode == 2
    lines = [line for line in result.stderr.strip().splitlines() if line.strip()]
    assert len(lines) == 1, result.stderr
    assert parameter in lines[0]
    assert "Traceback" not in result.stderr
    assert not out.exists()


def test_init_from_explicit_inputs_and_errors(tmp_path: Path) -> None:
    video = tmp_path / "clip.mp4"
    video.write_bytes(b"not really a video")
    project = tmp_path / "proj"
    result = railsight("init", str(project), "--video", str(video), "--crs", "epsg:32633")
    assert result.returncode == 0, result.stderr
    data = yaml.safe_load((project / "railsight.yaml").read_text())
    assert data["project"]["crs"] == "EPSG:32633"
    assert data["inputs"]["video"] == [str(video.resolve())]
    assert "calibrate" in data  # every section written out
    again = railsight("init", str(project), "--video", str(video))
    assert again.returncode == 4 and "--overwrite" in again.stderr
    missing = railsight("init", str(tmp_path / "p2"), "--video", str(tmp_path / "nope.mp4"))
    assert missing.returncode == 3 and "nope.mp4" in missing.stderr
    assert not (tmp_path / "p2").exists()
    neither = railsight("init", str(tmp_path / "p3"))
    assert neither.returncode == 2


def test_run_on_missing_project_is_one_line() -> None:
    result = railsight("run", "/nonexistent/project")
    assert result.returncode == 4
    assert result.stderr.strip().count("\n") == 0


def test_version_and_module_entry_point() -> None:
    result = railsight("--version")
    assert result.returncode == 0 and result.stdout.startswith("railsight ")

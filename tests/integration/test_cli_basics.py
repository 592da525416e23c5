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


STAGE_COMMANDS = ["calibrate", "ingest", "chunks", "keyframes", "reconstruct", "ortho", "detect", "evaluate", "report"]


@pytest.fixture
def recorded_stages(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> tuple[Path, list[tuple[str, object, bool]]]:
    """A bare project, and the pipeline's run_stage replaced by a recorder (the stages themselves are tested elsewhere)."""
    import railsight.pipeline
    import railsight.stages.ortho
    from railsight.config import Settings
    from railsight.pipeline import StageReport
    from railsight.project import create_project

    project = create_project(tmp_path / "p", Settings())
    (project.stage_dir("ortho")).mkdir()
    (project.stage_dir("ortho") / "ortho.tif").write_bytes(b"")  # detect refuses a project without one
    (project.stage_dir("evaluate")).mkdir()
    (project.stage_dir("evaluate") / "metrics.json").write_text('{"checkpoint_rmse_m": 0.012}')
    calls: list[tuple[str, object, bool]] = []

    def run_stage(stage, project, settings, progress=None, force=False):  # type: ignore[no-untyped-def]
        calls.append((stage.name, settings, force))
        return StageReport(stage.name, "ran", seconds=1.25, reason="forced" if force else "new", warnings=["look here"])

    monkeypatch.setattr(railsight.pipeline, "run_stage", run_stage)
    monkeypatch.setattr(railsight.stages.ortho, "require_reconstruction", lambda project: project.root)
    return project.root, calls


def _invoke(*args: str):  # type: ignore[no-untyped-def]
    from typer.testing import CliRunner

    from railsight.cli import app

    return CliRunner().invoke(app, list(args), terminal_width=200)


@pytest.mark.parametrize("command", STAGE_COMMANDS)
def test_every_stage_command_prints_the_run_table(command: str, recorded_stages: tuple[Path, list]) -> None:
    root, calls = recorded_stages
    extra = ["--scheduler", "serial"] if command == "chunks" else []
    result = _invoke(command, str(root), "--force", *extra)
    assert result.exit_code == 0, result.output
    assert [(name, force) for name, _, force in calls] == [(command, True)]
    lines = result.stdout.splitlines()
    assert any("railsight run" in line for line in lines)  # the table `railsight run` prints
    row = next(line for line in lines if line.split("│")[1:2] and line.split("│")[1].strip() == command)
    assert "ran" in row and "1.2" in row and "look here" in row
    assert any("1 ran" in line for line in lines)


def test_stage_command_overrides_reach_the_stage_not_the_file(recorded_stages: tuple[Path, list]) -> None:
    root, calls = recorded_stages
    before = (root / "railsight.yaml").read_text()
    for args in (["ingest", "--clock-offset-s", "1.5"], ["keyframes", "--overlap", "0.85"], ["ortho", "--gsd", "0.02"],
                 ["detect", "--method", "paper", "--debug"]):
        result = _invoke(args[0], str(root), *args[1:])
        assert result.exit_code == 0, result.output
    settings = [s for _, s, _ in calls]
    assert settings[0].ingest.clock_offset_s == 1.5  # type: ignore[attr-defined]
    assert settings[1].keyframes.overlap == 0.85  # type: ignore[attr-defined]
    assert settings[2].ortho.gsd_m == 0.02  # type: ignore[attr-defined]
    assert settings[3].detect.method == "paper" and settings[3].detect.debug  # type: ignore[attr-defined]
    assert (root / "railsight.yaml").read_text() == before


@pytest.mark.parametrize(("args", "words"), [(["keyframes", "--overlap", "1.2"], "keyframes.overlap"), (["ortho", "--gsd", "0"], "--gsd")])
def test_stage_command_bad_override_is_one_line_exit_2(recorded_stages: tuple[Path, list], args: list[str], words: str) -> None:
    root, calls = recorded_stages
    result = _invoke(args[0], str(root), *args[1:])
    assert result.exit_code == 2 and words in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1 and not calls


def test_stage_command_error_gives_its_exit_code(recorded_stages: tuple[Path, list], monkeypatch: pytest.MonkeyPatch) -> None:
    import railsight.pipeline
    from railsight.errors import ProcessingError

    root, _ = recorded_stages

    def failing(*args, **kwargs):  # type: ignore[no-untyped-def]
        raise ProcessingError("too few usable views", hint="drive slower")

    monkeypatch.setattr(railsight.pipeline, "run_stage", failing)
    result = _invoke("reconstruct", str(root))
    assert result.exit_code == 5
    assert result.stderr.strip() == "error: too few usable views (drive slower)"
    missing = _invoke("reconstruct", str(root.parent / "nowhere"))
    assert missing.exit_code == 4 and len(missing.stderr.strip().splitlines()) == 1

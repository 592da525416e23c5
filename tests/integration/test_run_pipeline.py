"""``railsight init`` + ``railsight run`` end to end on a simulated campaign, and skip-if-done."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow


def railsight(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "railsight", *args], capture_output=True, text=True, timeout=900)


def _stages(project: Path) -> dict[str, dict]:
    return json.loads((project / "manifest.json").read_text())["stages"]


def test_run_stages_then_skip(small_campaign: Path, tmp_path: Path) -> None:
    # Up to keyframes: the skip-if-done logic is the point here (reconstruct has its own tests).
    project = tmp_path / "project"
    assert railsight("init", str(project), "--campaign", str(small_campaign)).returncode == 0
    first = railsight("run", str(project), "--until", "keyframes")
    assert first.returncode == 0, first.stderr[-2000:]
    stages = _stages(project)
    assert [name for name, rec in stages.items() if rec["status"] == "done"] == ["calibrate", "ingest", "keyframes"]
    assert (project / "calibration" / "camera.json").is_file()
    with (project / "ingest" / "frames.csv").open(newline="") as fh:
        frames = list(csv.DictReader(fh))
    with (project / "keyframes" / "keyframes.csv").open(newline="") as fh:
        keys = list(csv.DictReader(fh))
    assert 2 <= len(keys) < len(frames)
    assert all((project / "keyframes" / row["image"]).is_file() for row in keys)
    # Key-frame positions come from ingest.
    by_frame = {row["frame"]: row for row in frames}
    assert all(row["e"] == by_frame[row["frame"]]["e"] for row in keys)

    again = railsight("run", str(project), "--until", "keyframes")
    assert again.returncode == 0
    assert again.stdout.count("skipped") == 3
    assert _stages(project)["ingest"]["seconds"] == stages["ingest"]["seconds"]

    # Rerunning ingest with identical results leaves keyframes current (content fingerprints) ...
    forced = railsight("run", str(project), "--from", "ingest", "--until", "ingest", "--force")
    assert forced.returncode == 0
    assert railsight("run", str(project), "--until", "keyframes").stdout.count("skipped") == 3
    # ... while an ingest setting that changes frames.csv makes keyframes stale too, not calibrate.
    config = project / "railsight.yaml"
    offset = json.loads((small_campaign / "truth" / "world.json").read_text())["clock_offset_s"]
    text = config.read_text()
    assert "clock_offset_s: null" in text
    config.write_text(text.replace("clock_offset_s: null", f"clock_offset_s: {offset + 0.2}"))
    changed = railsight("run", str(project), "--until", "keyframes")
    assert changed.returncode == 0, changed.stderr[-2000:]
    after = _stages(project)
    assert after["calibrate"]["started"] == stages["calibrate"]["started"]
    assert after["ingest"]["summary"]["clock_method"] == "manual"
    assert after["keyframes"]["started"] > stages["keyframes"]["started"]


def test_plain_video_runs_with_the_stages_that_apply(small_campaign: Path, tmp_path: Path) -> None:
    project = tmp_path / "plain"
    assert railsight("init", str(project), "--video", str(small_campaign / "video.mp4")).returncode == 0
    result = railsight("run", str(project))
    assert result.returncode == 0, result.stderr[-2000:]
    assert result.stdout.count("not applicable") == 6  # calibrate, ingest, chunks, reconstruct, ortho, detect
    stages = _stages(project)
    assert set(stages) == {"keyframes", "evaluate", "report"} and all(r["status"] == "done" for r in stages.values())
    assert any("raw" in w for w in stages["keyframes"]["warnings"])
    with (project / "keyframes" / "keyframes.csv").open(newline="") as fh:
        keys = list(csv.DictReader(fh))
    assert len(keys) >= 2 and all(row["e"] == "" for row in keys)

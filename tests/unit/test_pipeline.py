"""The pipeline's scheduling: order, --from/--until, skip-if-unchanged, failure records.

These tests drive the scheduler with two small stages defined here (the
scheduler's contract is independent of what a stage computes).
"""

from __future__ import annotations

from pathlib import Path

import pytest

from railsight import pipeline
from railsight.config import Settings, settings_from_mapping
from railsight.errors import ParameterError, ProcessingError
from railsight.pipeline import Stage, StageResult, run_stage, select_stages, stale_reason
from railsight.project import create_project


def _copy_stage(calls: list[str], fail: bool = False) -> Stage:
    def run(project, settings, progress) -> StageResult:  # type: ignore[no-untyped-def]
        calls.append("copy")
        if fail:
            raise ProcessingError("no usable data")
        out = project.stage_dir("copy") / "out.txt"
        out.parent.mkdir(exist_ok=True)
        out.write_text((project.root / "input.txt").read_text().upper())
        return StageResult([out], warnings=["just a copy"])

    return Stage("copy", "copy", "calibrate", (), lambda p, s: [p.root / "input.txt"], run)


def test_skips_when_unchanged_and_reruns_on_change(tmp_path: Path) -> None:
    project = create_project(tmp_path / "p", Settings())
    (project.root / "input.txt").write_text("abc")
    calls: list[str] = []
    stage = _copy_stage(calls)
    settings = project.settings()
    assert run_stage(stage, project, settings).outcome == "ran"
    assert run_stage(stage, project, settings).outcome == "skipped"
    assert calls == ["copy"]
    (project.root / "input.txt").write_text("abcd")
    assert stale_reason(stage, project, settings, project.manifest()) == "inputs changed"
    assert run_stage(stage, project, settings).outcome == "ran"
    changed = settings_from_mapping({"calibrate": {"min_views": 9}})
    assert stale_reason(stage, project, changed, project.manifest()) == "settings changed"
    (project.stage_dir("copy") / "out.txt").unlink()
    assert stale_reason(stage, project, settings, project.manifest()) == "outputs changed or missing"
    assert run_stage(stage, project, settings, force=False).outcome == "ran"
    assert run_stage(stage, project, settings, force=True).outcome == "ran"
    assert project.manifest().get("copy").warnings == ["just a copy"]


def test_failure_is_recorded_and_not_trusted(tmp_path: Path) -> None:
    project = create_project(tmp_path / "p", Settings())
    (project.root / "input.txt").write_text("abc")
    stage = _copy_stage([], fail=True)
    with pytest.raises(ProcessingError):
        run_stage(stage, project, project.settings())
    record = project.manifest().get("copy")
    assert record.status == "failed" and "no usable data" in record.error
    assert stale_reason(stage, project, project.settings(), project.manifest()) == "last run failed"


def test_select_stages_order_and_errors() -> None:
    names = [s.name for s in pipeline.registered_stages()]
    assert names[0] == "calibrate"
    assert [s.name for s in select_stages(until_stage=names[0])] == names[:1]
    with pytest.raises(ParameterError, match="unknown stage"):
        select_stages(from_stage="nonsense")

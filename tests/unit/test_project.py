from __future__ import annotations

from pathlib import Path

import pytest

from railsight.config import Settings
from railsight.errors import ProjectError
from railsight.io.atomic import atomic_path, write_json_atomic
from railsight.project import Manifest, StageRecord, create_project, fingerprint_file, open_project


def test_atomic_path_leaves_target_untouched_on_failure(tmp_path: Path) -> None:
    target = tmp_path / "out.json"
    write_json_atomic(target, {"a": 1})
    with pytest.raises(RuntimeError):
        with atomic_path(target) as tmp:
            tmp.write_text("half")
            raise RuntimeError("interrupted")
    assert target.read_text().strip().startswith("{")
    assert [p.name for p in tmp_path.iterdir()] == ["out.json"]


def test_create_and_open_project(tmp_path: Path) -> None:
    project = create_project(tmp_path / "p", Settings())
    assert open_project(tmp_path / "p") == project
    assert project.settings() == Settings()
    with pytest.raises(ProjectError, match="exists here already"):
        create_project(tmp_path / "p", Settings())
    with pytest.raises(ProjectError, match="not a railsight project"):
        open_project(tmp_path)


def test_manifest_round_trip(tmp_path: Path) -> None:
    manifest = Manifest(tmp_path / "manifest.json")
    manifest.set("calibrate", StageRecord("done", "abc", {"x": "1"}, warnings=["few views"]))
    again = Manifest(tmp_path / "manifest.json")
    assert again.get("calibrate") == manifest.get("calibrate")
    (tmp_path / "manifest.json").write_text("{broken")
    with pytest.raises(ProjectError, match="manifest is unreadable"):
        Manifest(tmp_path / "manifest.json")


def test_fingerprint_sees_changes_in_large_files(tmp_path: Path) -> None:
    big = tmp_path / "video.bin"
    big.write_bytes(bytes(6 << 20))
    first = fingerprint_file(big)
    with big.open("r+b") as fh:
        fh.seek((6 << 20) - 10)
        fh.write(b"x")
    assert fingerprint_file(big) != first

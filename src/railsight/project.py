"""The project folder: where each stage's outputs live, and the manifest.

Layout::

    PROJECT/
      railsight.yaml      settings (see config.py)
      manifest.json       per stage: status, settings hash, input fingerprints,
                          output fingerprints, timings, warnings
      calibration/ ingest/ keyframes/ reconstruction/ ortho/ detect/ evaluate/ report/

A stage writes only its own folder; the manifest is rewritten atomically after
every change of a stage's record.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal

from railsight.config import CONFIG_FILENAME, Settings, load_settings
from railsight.errors import ProjectError
from railsight.io.atomic import write_json_atomic

MANIFEST_FILENAME = "manifest.json"
MANIFEST_VERSION = 1

StageStatus = Literal["done", "failed", "running"]


def fingerprint_file(path: Path, sample_bytes: int = 1 << 20) -> str:
    """A content fingerprint of a file that stays cheap for multi-GB videos.

    Small files are hashed whole; large ones by size plus their first and last
    ``sample_bytes`` (a changed video almost always changes its header or
    ``moov`` box, which sit at the ends).
    """
    digest = hashlib.sha256()
    size = path.stat().st_size
    digest.update(str(size).encode())
    with path.open("rb") as fh:
        if size <= 4 * sample_bytes:
            for chunk in iter(lambda: fh.read(1 << 20), b""):
                digest.update(chunk)
        else:
            digest.update(fh.read(sample_bytes))
            fh.seek(size - sample_bytes)
            digest.update(fh.read(sample_bytes))
    return digest.hexdigest()[:16]


def fingerprint_paths(paths: list[Path]) -> dict[str, str]:
    """Fingerprint every file (folders recursively); missing ones map to ``"missing"``."""
    prints: dict[str, str] = {}
    for path in paths:
        if path.is_dir():
            for sub in sorted(p for p in path.rglob("*") if p.is_file() and not p.name.startswith(".")):
                prints[str(sub)] = fingerprint_file(sub)
        elif path.is_file():
            prints[str(path)] = fingerprint_file(path)
        else:
            prints[str(path)] = "missing"
    return prints


@dataclass
class StageRecord:
    """What the manifest remembers of one stage's last run."""

    status: StageStatus
    settings_hash: str
    inputs: dict[str, str]
    outputs: dict[str, str] = field(default_factory=dict)
    started: float = 0.0
    seconds: float = 0.0
    warnings: list[str] = field(default_factory=list)
    summary: dict[str, Any] = field(default_factory=dict)
    error: str | None = None


class Manifest:
    """``manifest.json``: the record of every stage's last run."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.stages: dict[str, StageRecord] = {}
        if path.exists():
            try:
                data = json.loads(path.read_text(encoding="utf-8"))
                for name, rec in data.get("stages", {}).items():
                    self.stages[name] = StageRecord(**rec)
            except (json.JSONDecodeError, TypeError, AttributeError) as exc:
                raise ProjectError(
                    f"{path}: manifest is unreadable ({exc.__class__.__name__})",
                    hint="delete it to rerun every stage",
                ) from None

    def get(self, stage: str) -> StageRecord | None:
        """Return the record of ``stage`` or None."""
        return self.stages.get(stage)

    def set(self, stage: str, record: StageRecord) -> None:
        """Store ``record`` for ``stage`` and write the manifest atomically."""
        self.stages[stage] = record
        self.save()

    def drop(self, stage: str) -> None:
        """Forget ``stage`` (its outputs are then considered stale)."""
        if self.stages.pop(stage, None) is not None:
            self.save()

    def save(self) -> None:
        """Write the manifest atomically."""
        payload = {
            "version": MANIFEST_VERSION,
            "updated": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "stages": {name: asdict(rec) for name, rec in self.stages.items()},
        }
        write_json_atomic(self.path, payload)


@dataclass(frozen=True)
class Project:
    """Paths of a project folder and access to its settings and manifest.

    Use :func:`open_project` to open an existing one.
    """

    root: Path

    @property
    def config_path(self) -> Path:
        """Path of ``railsight.yaml``."""
        return self.root / CONFIG_FILENAME

    @property
    def manifest_path(self) -> Path:
        """Path of ``manifest.json``."""
        return self.root / MANIFEST_FILENAME

    def stage_dir(self, folder: str) -> Path:
        """The output folder of a stage (not created)."""
        return self.root / folder

    def resolve(self, path: str | os.PathLike[str]) -> Path:
        """Resolve an input path from the settings (relative to the project root)."""
        p = Path(path).expanduser()
        return p if p.is_absolute() else (self.root / p)

    def settings(self) -> Settings:
        """Read and validate the project's settings."""
        return load_settings(self.config_path)

    def manifest(self) -> Manifest:
        """Read the manifest (empty if none yet)."""
        return Manifest(self.manifest_path)


def open_project(root: str | os.PathLike[str]) -> Project:
    """Open an existing project folder.

    Raises
    ------
    ProjectError
        If the folder or its ``railsight.yaml`` does not exist.
    """
    path = Path(root)
    if not path.is_dir():
        raise ProjectError(f"{path}: no such project folder", hint="create it with 'railsight init'")
    if not (path / CONFIG_FILENAME).is_file():
        raise ProjectError(f"{path}: not a railsight project (no {CONFIG_FILENAME})", hint="create it with 'railsight init'")
    return Project(path.resolve())


def create_project(root: str | os.PathLike[str], settings: Settings, overwrite: bool = False) -> Project:
    """Create a project folder holding ``railsight.yaml`` with every setting written out.

    Raises
    ------
    ProjectError
        If ``root`` already holds a project and ``overwrite`` is false.
    """
    from railsight.config import settings_to_yaml
    from railsight.io.atomic import write_text_atomic

    path = Path(root)
    if (path / CONFIG_FILENAME).exists() and not overwrite:
        raise ProjectError(f"{path}: a project exists here already", hint="use --overwrite to replace its settings")
    if path.exists() and not path.is_dir():
        raise ProjectError(f"{path}: exists and is not a folder")
    path.mkdir(parents=True, exist_ok=True)
    write_text_atomic(path / CONFIG_FILENAME, settings_to_yaml(settings))
    return Project(path.resolve())

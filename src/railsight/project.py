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

import contextlib
import fcntl
import hashlib
import json
import os
import re
import shutil
import threading
import time
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal

from railsight.config import CONFIG_FILENAME, Settings, load_settings
from railsight.errors import ProjectError
from railsight.io.atomic import write_json_atomic

MANIFEST_FILENAME = "manifest.json"
LOCK_FILENAME = ".railsight.lock"
#: What ``railsight.io.atomic`` leaves behind when killed: ``.NAME.XXXXXXXX[.old.XXXXXXXX][suffix]``.
_TEMPORARY = re.compile(r"^\.[^.][^/]*?\.(old\.)?[a-z0-9_]{8}(\.[A-Za-z0-9]+)?$")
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

    @contextlib.contextmanager
    def lock(self, wait: bool = False) -> Iterator[None]:
        """Hold the project's lock: one railsight process at a time works on a project.

        The lock is an ``flock`` on ``.railsight.lock``, so the system frees
        it when its holder dies, even by SIGKILL.  It is re-entrant within a
        process.  On first taking it, temporaries that a killed run left
        behind (see :mod:`railsight.io.atomic`) are removed: no one else can
        be writing them.

        Parameters
        ----------
        wait
            Wait for another holder to finish (else fail at once).

        Raises
        ------
        ProjectError
            The project is locked by another process and ``wait`` is false.
        """
        key = str(self.root)
        with _LOCKS_GUARD:
            held = _LOCKS.get(key)
            if held is not None:
                held[1] += 1
        if held is not None:
            try:
                yield
            finally:
                with _LOCKS_GUARD:
                    held[1] -= 1
            return
        path = self.root / LOCK_FILENAME
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | (0 if wait else fcntl.LOCK_NB))
            except BlockingIOError:
                holder = os.pread(fd, 32, 0).decode(errors="replace").strip() or "?"
                raise ProjectError(
                    f"{self.root}: another railsight process (pid {holder}) is working on this project",
                    hint="wait for it to finish, or stop it",
                ) from None
            os.ftruncate(fd, 0)
            os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
            entry = [fd, 1]
            with _LOCKS_GUARD:
                _LOCKS[key] = entry
            try:
                sweep_temporaries(self.root)
                yield
            finally:
                with _LOCKS_GUARD:
                    _LOCKS.pop(key, None)
        finally:
            os.close(fd)  # releases the flock


#: Locks this process holds: project root -> [fd, depth].
_LOCKS: dict[str, list[int]] = {}
_LOCKS_GUARD = threading.Lock()


def camera_path(project: Project, settings: Settings) -> Path | None:
    """The lens to undistort with: the calibrate stage's, else ``inputs.camera``, else None."""
    calibrated = project.stage_dir("calibration") / "camera.json"
    if calibrated.is_file():
        return calibrated
    if settings.inputs.camera:
        return project.resolve(settings.inputs.camera)
    return None


def sweep_temporaries(folder: Path) -> list[Path]:
    """Remove the temporary files and folders a killed run left in ``folder`` (not below it).

    Only names that :mod:`railsight.io.atomic` makes are touched.  Call it
    while holding the folder's project lock.
    """
    removed = []
    for entry in folder.iterdir() if folder.is_dir() else ():
        if entry.name in (LOCK_FILENAME,) or not _TEMPORARY.match(entry.name):
            continue
        if entry.is_dir() and not entry.is_symlink():
            shutil.rmtree(entry, ignore_errors=True)
        else:
            entry.unlink(missing_ok=True)
        removed.append(entry)
    return removed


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

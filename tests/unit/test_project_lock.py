"""One railsight process per project: the lock, and what a killed run leaves behind."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from railsight.config import Settings
from railsight.errors import ProjectError
from railsight.project import create_project, sweep_temporaries

HOLD = """
import sys, time
from railsight.project import open_project
with open_project(sys.argv[1]).lock():
    print("locked", flush=True)
    time.sleep(60)
"""


def _holder(root: Path) -> subprocess.Popen[str]:
    proc = subprocess.Popen([sys.executable, "-c", HOLD, str(root)], stdout=subprocess.PIPE, text=True)
    assert proc.stdout is not None and proc.stdout.readline().strip() == "locked"
    return proc


def test_a_second_process_is_refused_and_a_killed_holder_frees_the_lock(tmp_path: Path) -> None:
    project = create_project(tmp_path / "p", Settings())
    proc = _holder(project.root)
    try:
        with pytest.raises(ProjectError, match=rf"another railsight process \(pid {proc.pid}\)"):
            with project.lock():
                pass
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)
        t0 = time.monotonic()
        with project.lock(), project.lock():  # re-entrant in one process
            assert (project.root / ".railsight.lock").read_text().strip() == str(os.getpid())
        assert time.monotonic() - t0 < 1.0
    finally:
        if proc.poll() is None:
            proc.kill()


def test_temporaries_of_a_killed_run_are_swept_and_nothing_else(tmp_path: Path) -> None:
    root = tmp_path
    for name in (".ortho.k2j4_x9q", ".manifest.abcd1234.json", ".detect.old.zz99aa00"):
        (root / name).mkdir() if "json" not in name else (root / name).write_text("{")
    (root / ".ortho.k2j4_x9q" / "ortho.tif").write_bytes(b"half")
    keep = [".git", ".gitignore", "notes.txt", ".railsight.lock", "ortho"]
    for name in keep:
        (root / name).mkdir() if "." not in name[1:] and name != ".gitignore" else (root / name).write_text("x")
    removed = sorted(p.name for p in sweep_temporaries(root))
    assert removed == [".detect.old.zz99aa00", ".manifest.abcd1234.json", ".ortho.k2j4_x9q"]
    assert sorted(p.name for p in root.iterdir()) == sorted(keep)

"""A corridor mapped in chunks (issue 9): serial vs a local Dask cluster, killed runs, dead workers, failed chunks.

One small campaign (test-recon, 36 m at 10 km/h, half resolution) whose
GNSS log stops 10.5 s into the 13 s video, mapped in chunks of at most 20 m
overlapping by 8 m: two chunks with positions, and one at the end without
(reported, not mapped).  Every run goes from the same project, calibrated
and ingested once; the reference is an uninterrupted serial run.

The runs are subprocesses of ``python -m railsight run``, so that they can
be killed with SIGKILL like any job on a cluster.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest

pytestmark = [pytest.mark.xdist_group("chunks")]

CUT_VIDEO_S = 10.5
CHUNKS = {"length_m": 20.0, "overlap_m": 8.0}
PRODUCTS = ("ortho/ortho.tif", "ortho/dsm.tif", "detect/rails.gpkg", "reconstruction/checkpoints.csv", "evaluate/metrics.json")


def _railsight(*args: str, **kw: Any) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "railsight", *args], capture_output=True, text=True, timeout=1200, **kw)


def _cut_nmea(path: Path, keep_s: float) -> None:
    """Keep the fixes of the first ``keep_s`` seconds of the log (an outage to its end)."""
    lines = path.read_text().splitlines(keepends=True)

    def t(line: str) -> float:
        hhmmss = line.split(",")[1]
        return int(hhmmss[:2]) * 3600 + int(hhmmss[2:4]) * 60 + float(hhmmss[4:])

    t0 = t(lines[0])
    path.write_text("".join(line for line in lines if t(line) - t0 <= keep_s))


@pytest.fixture(scope="module")
def ingested(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The project, calibrated and ingested, with its GNSS cut short; not yet mapped."""
    from railsight.sim.campaign import GNSS_MARGIN_S

    base = tmp_path_factory.mktemp("chunked")
    camp = base / "campaign"
    res = _railsight("simulate", str(camp), "--preset", "test-recon")
    assert res.returncode == 0, res.stderr
    (camp / "gnss.gpx").unlink()  # one log, cut short
    _cut_nmea(camp / "gnss.nmea", GNSS_MARGIN_S + CUT_VIDEO_S)
    project = base / "ingested"
    assert _railsight("init", str(project), "--campaign", str(camp)).returncode == 0
    _configure(project, chunks=CHUNKS)
    res = _railsight("run", str(project), "--until", "ingest")
    assert res.returncode == 0, res.stderr
    return project


def _configure(project: Path, **sections: dict[str, Any]) -> None:
    """Change some settings of a project's railsight.yaml."""
    from railsight.config import Settings, load_settings, settings_to_yaml

    data = load_settings(project / "railsight.yaml").model_dump(mode="json")
    for name, values in sections.items():
        data[name].update(values)
    (project / "railsight.yaml").write_text(settings_to_yaml(Settings.model_validate(data)), encoding="utf-8")


def _copy(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


def _digest(path: Path) -> str:
    """What a product says, not how it was written: pixels and grid of a raster, features of a GeoPackage."""
    if path.suffix == ".tif":
        import rasterio

        with rasterio.open(path) as ds:
            data = ds.read()
            return hashlib.sha256(data.tobytes() + repr((ds.transform, ds.crs.to_wkt(), ds.nodata)).encode()).hexdigest()
    if path.suffix == ".gpkg":
        from railsight.io.layers import layer_names, read_layer

        h = hashlib.sha256()
        for name in sorted(layer_names(path)):
            layer = read_layer(path, name)
            h.update(name.encode())
            for g in layer.geometries:
                h.update(g.wkb)
            for key in sorted(layer.attributes):
                h.update(key.encode() + repr(list(layer.attributes[key])).encode())
        return h.hexdigest()
    if path.name == "metrics.json":
        data = json.loads(path.read_text())
        data.get("truth", {}) and data["truth"].pop("folder", None)  # where the run lived
        return hashlib.sha256(json.dumps(data, sort_keys=True).encode()).hexdigest()
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _products(project: Path) -> dict[str, str]:
    out = {rel: _digest(project / rel) for rel in PRODUCTS}
    summary = json.loads((project / "chunks/summary.json").read_text())
    out["chunks"] = json.dumps([(c["name"], c["status"], c["message"]) for c in summary["chunks"]])
    return out


@pytest.fixture(scope="module")
def reference(ingested: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    project = _copy(ingested, tmp_path_factory.mktemp("ref") / "p")
    res = _railsight("run", str(project), "--scheduler", "serial")
    assert res.returncode == 0, res.stdout + res.stderr
    return project


def test_the_corridor_is_mapped_in_chunks_and_merged(reference: Path) -> None:
    plan = json.loads((reference / "chunks/plan.json").read_text())
    summary = json.loads((reference / "chunks/summary.json").read_text())
    kinds = [c["kind"] for c in plan["chunks"]]
    assert kinds == ["track", "track", "no_gnss"]
    assert [c["status"] for c in summary["chunks"]] == ["done", "done", "not_mapped"]
    # The chunk without GNSS is reported, with where it is, and the others complete.
    assert "no GNSS position" in summary["chunks"][2]["message"]
    manifest = json.loads((reference / "manifest.json").read_text())["stages"]
    assert any("c0002" in w and "no GNSS" in w for w in manifest["chunks"]["warnings"])
    # 18 m chunks hold 2 of the targets every 6 m as GCPs: the surveyor is told their tie rests on GNSS.
    assert any("c0000" in w and "GCP(s) along it" in w for w in manifest["chunks"]["warnings"])
    assert "keyframes" not in manifest  # not applicable: key frames were chosen per chunk
    for name in ("c0000", "c0001"):
        kf = (reference / "chunks" / name / "keyframes/keyframes.csv").read_text().splitlines()[1:]
        frames = [int(r.split(",")[0]) for r in kf]
        chunk = plan["chunks"][int(name[1:])]
        assert chunk["first_frame"] == frames[0] and frames[-1] <= chunk["last_frame"]
    # The merged map against the truth: one rail per side across the seam, and accurate.
    metrics = json.loads((reference / "evaluate/metrics.json").read_text())
    assert metrics["rail_rmse_m"] is not None and metrics["rail_rmse_m"] <= 0.02
    assert metrics["checkpoint_rmse_m"] is not None and metrics["checkpoint_rmse_m"] <= 0.05
    from railsight.io.layers import read_layer

    rails = read_layer(reference / "detect/rails.gpkg", "rails")
    sides = sorted((int(t), str(s)) for t, s in zip(rails.attributes["track_id"], rails.attributes["side"], strict=True))
    assert sides == [(0, "left"), (0, "right")]
    gauge = read_layer(reference / "detect/rails.gpkg", "gauge")
    ch = np.asarray(gauge.attributes["chainage_m"], dtype=float)
    xy = np.array([[p.x, p.y] for p in gauge.geometries])
    assert np.all(np.diff(ch) > 0.5)  # increasing, no point twice in the overlap
    # Continuous across the seam: chainage grows by the distance walked (detect skips a mark where it cannot measure).
    assert np.allclose(np.diff(ch), np.hypot(*np.diff(xy, axis=0).T), atol=0.05)
    assert ch[-1] > 20.0


def test_a_local_cluster_with_a_worker_killed_mid_chunk_gives_the_serial_results(
    ingested: Path, reference: Path, tmp_path: Path
) -> None:
    project = _copy(ingested, tmp_path / "p")
    proc = subprocess.Popen(
        [sys.executable, "-m", "railsight", "run", str(project), "--scheduler", "local", "--workers", "2"],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True,
    )
    victim = None
    try:
        lock = project / "chunks" / "c0000" / ".railsight.lock"
        deadline = time.monotonic() + 600
        while time.monotonic() < deadline and proc.poll() is None:
            if _status(project / "chunks" / "c0000", "reconstruct") == "running" and lock.is_file():
                time.sleep(2.0)  # well into the SfM
                victim = int(lock.read_text().strip())
                break
            time.sleep(0.05)
        assert victim is not None and victim != proc.pid, "chunk c0000 never reached its reconstruction"
        os.kill(victim, signal.SIGKILL)  # its worker dies mid-chunk, as the OOM killer would do it
        out, _ = proc.communicate(timeout=900)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode == 0, out
    assert int((project / "chunks" / "c0000" / ".railsight.lock").read_text().strip()) != victim  # retried elsewhere
    assert _products(project) == _products(reference)


def _status(project: Path, stage: str, since: float = 0.0) -> str | None:
    """The stage's status in the manifest; a ``running`` left by a run killed before ``since`` counts as None."""
    try:
        rec = json.loads((project / "manifest.json").read_text())["stages"].get(stage, {})
    except (OSError, ValueError):
        return None  # not there yet, or being replaced this instant
    if rec.get("status") == "running" and rec.get("started", 0.0) < since:
        return None
    return rec.get("status")


@dataclass(frozen=True)
class _Moment:
    """When to kill: once ``stage`` of the (chunk) project is running, ``delay_s`` later."""

    where: str  # "" (the project) or a chunk name
    stage: str
    delay_s: float


MOMENTS = (
    _Moment("", "chunks", 0.3),  # planning, writing the chunk projects
    _Moment("c0000", "keyframes", 0.5),
    _Moment("c0000", "reconstruct", 2.0),
    _Moment("c0000", "reconstruct", 10.0),
    _Moment("c0000", "ortho", 0.5),
    _Moment("c0000", "detect", 0.3),
    _Moment("c0001", "keyframes", 0.2),
    _Moment("c0001", "reconstruct", 6.0),
    _Moment("c0001", "ortho", 1.0),
    _Moment("c0001", "detect", 0.8),
    _Moment("", "reconstruct", 0.0),  # gathering the chunks
    _Moment("", "ortho", 0.2),  # the mosaic
    _Moment("", "detect", 0.2),  # rails across the seam
    _Moment("", "evaluate", 0.1),
    _Moment("", "report", 0.1),
)


def _trusted_records_hold(project: Path) -> None:
    """Every stage a manifest calls done has exactly the outputs it recorded (nothing half-written is trusted)."""
    from railsight.pipeline import stage_by_name, stale_reason
    from railsight.project import open_project

    for root in [project, *sorted(p for p in (project / "chunks").glob("c*") if p.is_dir())]:
        if not (root / "railsight.yaml").is_file():
            continue
        proj = open_project(root)
        manifest = proj.manifest()
        for name, rec in manifest.stages.items():
            if rec.status == "done":
                reason = stale_reason(stage_by_name(name), proj, proj.settings(), manifest)
                assert reason in (None, "inputs changed"), f"{root.name}/{name}: {reason}"


def test_killed_at_many_moments_it_resumes_to_the_same_outputs(ingested: Path, reference: Path, tmp_path: Path) -> None:
    project = _copy(ingested, tmp_path / "p")
    command = [sys.executable, "-m", "railsight", "run", str(project), "--scheduler", "serial"]
    killed: list[str] = []
    proc: subprocess.Popen[bytes] | None = None
    try:
        for moment in MOMENTS:
            if proc is None:
                launched = time.time()
                proc = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
            where = project / "chunks" / moment.where if moment.where else project
            status = _status(where, moment.stage, launched)
            while proc.poll() is None and status != "running":
                if status == "done":
                    break  # over before it could be caught: on to the next moment, same run
                time.sleep(0.02)
                status = _status(where, moment.stage, launched)
            if status != "running":
                assert proc.poll() is None, f"the run ended (rc {proc.returncode}) before {moment}"
                continue
            time.sleep(moment.delay_s)
            if proc.poll() is not None:
                break
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(30)
            proc = None
            killed.append(f"{moment.where or 'project'}:{moment.stage}+{moment.delay_s}s")
            _trusted_records_hold(project)
        if proc is not None:
            assert proc.wait(900) == 0
    finally:
        if proc is not None and proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert len(killed) >= 10, killed
    print(f"killed {len(killed)} times: {', '.join(killed)}")  # shown by pytest -s
    res = _railsight("run", str(project), "--scheduler", "serial")  # resumes from what finished
    assert res.returncode == 0, res.stdout + res.stderr
    assert _products(project) == _products(reference), killed
    leftovers = [p for p in project.rglob(".*") if p.name != ".railsight.lock"]
    assert not leftovers, leftovers  # no temporaries of the killed runs remain


def test_a_chunk_that_fails_for_a_reason_in_its_data_is_an_outcome_not_a_crash(ingested: Path, tmp_path: Path) -> None:
    """What a worker returns for a chunk whose data cannot be mapped: the reason, its exit code, nothing raised."""
    from railsight.chunked import ChunkTask, chunk_settings, run_chunk
    from railsight.config import settings_to_yaml
    from railsight.project import open_project

    project = open_project(_copy(ingested, tmp_path / "p"))
    root = project.root / "chunks" / "c0000"
    lines = (project.root / "ingest/frames.csv").read_bytes().splitlines(keepends=True)
    files = {
        "railsight.yaml": settings_to_yaml(chunk_settings(project, project.settings(), root)).encode(),
        "chunk.json": b"{}\n",
        "ingest/frames.csv": b"".join(lines[:2]),  # one frame: nothing to choose key frames from
        "ingest/ingest.json": (project.root / "ingest/ingest.json").read_bytes(),
    }
    outcome = run_chunk(ChunkTask(str(root), 0, "c0000", files, {"frames": [0, 0]}, 1))
    assert outcome.status == "failed"
    assert outcome.exit_code == 3 and outcome.message.startswith("keyframes: ")
    manifest = json.loads((root / "manifest.json").read_text())["stages"]
    assert manifest["keyframes"]["status"] == "failed" and "reconstruct" not in manifest

"""The ``chunks`` stage: a long corridor mapped in overlapping chunks, one task per chunk.

When ingest's camera path is longer than ``chunks.length_m``, the campaign
is cut along the line (:mod:`railsight.core.chunking`) into chunks of at
most that length overlapping by ``chunks.overlap_m``, and each chunk is
mapped on its own: keyframes, reconstruct, ortho and detect run in a small
railsight project per chunk, ``chunks/c0000/`` ..., as tasks on the chosen
scheduler (:mod:`railsight.scheduling`: serial, a local Dask cluster, or a
remote one).  The project's own ``reconstruct``, ``ortho`` and ``detect``
stages then merge the chunks through their ``merge`` hooks
(:mod:`railsight.stages.merge`: check points, a mosaic COG, rails joined
across the seams), which the pipeline calls with the files written here
(:func:`railsight.io.products.chunks.read_chunked_run`); its ``keyframes``
stage does not apply.  Whether a project is mapped in chunks is
:func:`railsight.pipeline.chunk_plan`.  A corridor that fits in one chunk is
mapped whole, and this stage does not apply.

This is a layer above the stages, not one of them: it runs the pipeline in
every chunk, so it imports :mod:`railsight.pipeline` and no stage module.

Writes into ``chunks/``:

``plan.json``
    The settings used and every chunk: kind (``track``, or ``no_gnss`` for
    frames without a GNSS position, which are reported and not mapped),
    frames, video, chainage from/to, the cut lines of its core.
``cores.gpkg``
    Layer ``cores``: the polygon each chunk owns in the merge (neighbours
    share their cut line), with ``chunk``, ``from_m``, ``to_m``; layer
    ``path``: the camera path the chainage is measured along.
``summary.json``
    Per chunk its outcome (``done``, ``failed`` with the reason,
    ``not_mapped``) and the fingerprints of its products.
``c0000/`` ...
    The chunk projects: ``railsight.yaml`` (the project's settings, paths
    made relative to the chunk, the campaign's lens, ``chunks.threads``
    threads), ``chunk.json``, ``ingest/`` (frames.csv cut to the chunk's
    frames, the campaign's ingest.json), ``manifest.json`` and the stage
    folders.

Resuming: a chunk's stages are recorded in its own manifest as they finish,
so a rerun after a crash (or after one chunk failed) does only what is not
done.  A chunk task holds its chunk's project lock while it works; a worker
left over from a killed run therefore finishes, or dies, before a new task
touches the chunk.  A chunk that fails for a reason in its data (a
``RailsightError``: too few key frames, no GNSS, ...) is reported here and
in the warnings, and the others complete.
"""

from __future__ import annotations

import json
import logging
import os
import re
import shutil
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from railsight.config import Settings, settings_to_yaml
from railsight.core.chunking import ChunkPlan, core_polygons
from railsight.errors import ProcessingError, RailsightError
from railsight.io.atomic import write_bytes_atomic, write_json_atomic
from railsight.io.gpkg import line_layer, write_gpkg
from railsight.io.products.chunks import CHUNK_JSON, CORES, PLAN, SUMMARY, ChunkStatus
from railsight.io.products.frames import FRAMES_CSV
from railsight.pipeline import (
    CHUNK_STAGES,
    Progress,
    Stage,
    StageResult,
    adopt_outputs,
    chunk_plan,
    run_pipeline,
    stage_by_name,
)
from railsight.project import Project, camera_path, open_project, sweep_temporaries
from railsight.scheduling import TaskFailure, current_scheduler, map_tasks

log = logging.getLogger(__name__)

__all__ = ["STAGE", "ChunkOutcome", "ChunkTask", "chunk_settings", "run_chunk"]

INGEST_JSON = "ingest/ingest.json"
#: Products of a chunk that the merge reads (chunk-relative).
CHUNK_PRODUCTS = {
    "reconstruct": ("reconstruction/summary.json", "reconstruction/checkpoints.csv"),
    "ortho": ("ortho/ortho.tif", "ortho/dsm.tif"),
    "detect": ("detect/rails.gpkg",),
}
_CHUNK_DIR = re.compile(r"^c\d{4,}$")


# --------------------------------------------------------------------------- one chunk (runs on a worker)


@dataclass(frozen=True)
class ChunkTask:
    """Everything a worker needs to map one chunk (picklable)."""

    root: str
    index: int
    name: str
    files: dict[str, bytes]
    ingest_summary: dict[str, Any]
    threads: int


@dataclass
class ChunkOutcome:
    """How a chunk fared: the part of it that does not depend on where or when it ran."""

    index: int
    name: str
    status: ChunkStatus
    message: str = ""
    exit_code: int | None = None
    products: dict[str, str] = field(default_factory=dict)
    # Where and how it ran: for the manifest, not for summary.json.
    ran: dict[str, str] = field(default_factory=dict)
    seconds: float = 0.0


def _write_if_changed(path: Path, data: bytes) -> bool:
    if path.is_file() and path.read_bytes() == data:
        return False
    write_bytes_atomic(path, data)
    return True


def run_chunk(task: ChunkTask) -> ChunkOutcome:
    """Map one chunk: write its project files (if changed) and run its stages, resuming what is done.

    Runs on a worker.  A ``RailsightError`` (a reason in the data or the
    settings) becomes a ``failed`` outcome; anything else raises (a bug).
    """
    import cv2

    root = Path(task.root)
    root.mkdir(parents=True, exist_ok=True)
    project = Project(root.resolve())
    cv_threads = cv2.getNumThreads()
    cv2.setNumThreads(task.threads)
    try:
        return _run_chunk_pinned(task, project)
    finally:
        cv2.setNumThreads(cv_threads)  # a serial run goes on in this process


def _run_chunk_pinned(task: ChunkTask, project: Project) -> ChunkOutcome:
    from threadpoolctl import threadpool_limits

    started = time.time()
    root = project.root
    # BLAS (the GCP adjustment's least squares) and OpenMP on the chunk's threads
    # too: sums split over another number of threads round differently, and a
    # Dask worker starts with one BLAS thread where this process may have more.
    with threadpool_limits(limits=task.threads), project.lock(wait=True):
        for rel, data in task.files.items():
            _write_if_changed(root / rel, data)
        chunk = open_project(root)
        settings = chunk.settings()
        adopt_outputs(stage_by_name("ingest"), chunk, settings, [root / "ingest"], task.ingest_summary)
        try:
            reports = run_pipeline(chunk, from_stage=CHUNK_STAGES[0], until_stage=CHUNK_STAGES[-1])
        except RailsightError as exc:
            manifest = chunk.manifest()
            stage = next((s for s in CHUNK_STAGES if (r := manifest.get(s)) is not None and r.status == "failed"), "")
            return ChunkOutcome(
                task.index, task.name, "failed", f"{stage + ': ' if stage else ''}{exc}", exc.exit_code,
                seconds=time.time() - started,
            )
        manifest = chunk.manifest()
        products: dict[str, str] = {}
        for stage, files in CHUNK_PRODUCTS.items():
            rec = manifest.get(stage)
            # Folder outputs are fingerprinted file by file, under project-relative names.
            products.update({rel: rec.outputs[rel] for rel in files if rec is not None and rel in rec.outputs})
        status: ChunkStatus = "done"
        message = ""
        not_applicable = [r for r in reports if r.outcome == "not applicable"]
        if not_applicable:
            status, message = "failed", "; ".join(f"{r.name}: {r.reason}" for r in not_applicable)
        return ChunkOutcome(
            task.index, task.name, status, message, None, products,
            {r.name: r.outcome for r in reports}, time.time() - started,
        )


# --------------------------------------------------------------------------- the stage


def _relative(project: Project, value: str | None, chunk_root: Path) -> str | None:
    if not value:
        return value
    return os.path.relpath(project.resolve(value), chunk_root)


def chunk_settings(project: Project, settings: Settings, chunk_root: Path) -> Settings:
    """The settings of a chunk project: the project's, with paths seen from the chunk and pinned threads."""
    data = settings.model_dump(mode="json")
    inputs = data["inputs"]
    for key in ("video", "gnss"):
        inputs[key] = [_relative(project, v, chunk_root) for v in inputs[key]]
    for key in ("gcps", "gcp_list", "survey", "campaign"):
        inputs[key] = _relative(project, inputs[key], chunk_root)
    camera = camera_path(project, settings)
    inputs["camera"] = os.path.relpath(camera, chunk_root) if camera is not None else None
    inputs["calibration_images"] = []  # the campaign's lens is calibrated once
    data["detect"]["training"] = _relative(project, data["detect"]["training"], chunk_root)
    data["evaluate"]["truth"] = _relative(project, data["evaluate"]["truth"], chunk_root)
    threads = settings.chunks.threads
    # A chunk's results must not depend on the machine it ran on: fixed threads.
    data["reconstruct"]["num_threads"] = threads
    data["ortho"]["workers"] = threads
    data["detect"]["workers"] = threads
    return Settings.model_validate(data)


def _plan_json(plan: ChunkPlan, settings: Settings, videos: list[str]) -> dict[str, Any]:
    out = []
    for c, (t0, t1) in zip(plan.chunks, plan.video_time_s, strict=True):
        d = asdict(c)
        d["name"] = c.name
        d["frames"] = c.frames
        d["video_path"] = videos[c.video] if c.video < len(videos) else None
        d["video_time_s"] = [round(t0, 4), round(t1, 4)]
        for k in ("start_m", "end_m", "cut_before_m", "cut_after_m"):
            v = d[k]
            d[k] = None if v is None or not np.isfinite(v) else round(float(v), 3)
        out.append(d)
    return {
        "settings": settings.chunks.model_dump(mode="json"),
        "path_length_m": round(plan.path.length_m, 3),
        "chunks": out,
    }


def _write_cores(project: Project, plan: ChunkPlan, settings: Settings) -> Any:
    from railsight.io.gpkg import Layer

    cfg = settings.chunks
    polys = core_polygons(plan.path, plan.chunks, cfg.core_half_width_m, extend_m=cfg.core_half_width_m + settings.ortho.max_range_m)
    mapped = [(c, p) for c, p in zip(plan.chunks, polys, strict=True) if p is not None]
    cores = Layer(
        "cores", [p for _, p in mapped],
        {
            "chunk": np.array([c.index for c, _ in mapped], dtype=np.int64),
            "name": np.array([c.name for c, _ in mapped], dtype=object),
            "from_m": np.array([c.start_m for c, _ in mapped], dtype=np.float64),
            "to_m": np.array([c.end_m for c, _ in mapped], dtype=np.float64),
        },
    )
    cores.geometry_type = "Polygon"
    path = plan.path.decimated(0.5)
    path_layer = line_layer("path", [path.xy], {"length_m": np.array([path.length_m])})
    path_layer.geometry_type = "LineString"
    write_gpkg(project.root / CORES, [cores, path_layer], settings.project.crs)
    return polys


def _tasks(project: Project, settings: Settings, plan: ChunkPlan) -> list[ChunkTask]:
    frames_lines = (project.root / FRAMES_CSV).read_bytes().splitlines(keepends=True)
    header, rows = frames_lines[0], frames_lines[1:]
    ingest_json = (project.root / INGEST_JSON).read_bytes() if (project.root / INGEST_JSON).is_file() else b"{}\n"
    tasks = []
    for c, (r0, r1) in zip(plan.chunks, plan.rows, strict=True):
        if c.kind != "track":
            continue
        root = project.stage_dir("chunks") / c.name
        cs = chunk_settings(project, settings, root)
        meta = {"campaign": os.path.relpath(project.root, root), **asdict(c)}
        files = {
            "railsight.yaml": settings_to_yaml(cs).encode(),
            CHUNK_JSON: (json.dumps(meta, indent=2) + "\n").encode(),
            FRAMES_CSV: b"".join([header, *rows[r0 : r1 + 1]]),
            INGEST_JSON: ingest_json,
        }
        summary = {"slice_of": os.path.relpath(project.root / "ingest", root), "frames": [c.first_frame, c.last_frame]}
        tasks.append(ChunkTask(str(root), c.index, c.name, files, summary, settings.chunks.threads))
    return tasks


#: Fewest GCPs along a chunk for its GCP similarity (three points fix a 3-D similarity robustly).
MIN_CHUNK_GCPS = 3


def _thin_control(project: Project, settings: Settings, plan: ChunkPlan) -> list[str]:
    """A warning per chunk with too few GCPs along it: its georeferencing then rests on GNSS."""
    import shapely

    from railsight.io.survey import read_survey_csv

    if not settings.inputs.gcps:
        return []
    pts = read_survey_csv(project.resolve(settings.inputs.gcps))
    gcp = pts.kind == "gcp"
    points = shapely.points(pts.e[gcp], pts.n[gcp])
    # Where the train drove past each GCP, and how far off the path it lies.
    line = shapely.LineString(plan.path.decimated(0.5).xy)
    along = shapely.line_locate_point(line, points) + float(plan.path.chainage[0])
    near = shapely.distance(points, line) <= settings.reconstruct.gcp_max_distance_m
    out = []
    for c in plan.mapped:
        count = int(np.count_nonzero(near & (along >= c.start_m) & (along <= c.end_m)))
        if count < MIN_CHUNK_GCPS:
            out.append(
                f"chunk {c.name} ({c.start_m:.0f}-{c.end_m:.0f} m) has {count} GCP(s) along it: it is tied mainly by GNSS; "
                "longer chunks (chunks.length_m) or more GCPs tie it better"
            )
    return out


def _outcome(result: ChunkOutcome | TaskFailure, task: ChunkTask) -> ChunkOutcome:
    if isinstance(result, TaskFailure):
        return ChunkOutcome(task.index, task.name, "failed", f"internal error: {result.error}")
    return result


def run(project: Project, settings: Settings, progress: Progress) -> StageResult:
    """Plan the chunks, map each on the current scheduler, and write ``chunks/``.

    Raises
    ------
    ProcessingError
        No chunk could be mapped.
    """
    plan = chunk_plan(project, settings)
    if plan is None:  # applies() said otherwise; the frames changed meanwhile
        raise ProcessingError("the corridor fits in one chunk now", hint="rerun 'railsight run'")
    _write_plan(project, settings, plan)
    tasks = _tasks(project, settings, plan)
    warnings: list[str] = _thin_control(project, settings, plan)
    scheduler = current_scheduler()
    log.info("chunks: %d to map (%d not mapped) on %s", len(tasks), len(plan.chunks) - len(tasks), scheduler.describe())
    progress.start(float(len(tasks)), f"{len(tasks)} chunks on {scheduler.describe()}")
    outcomes = _outcomes(plan, _map_chunks(tasks, settings, progress))
    warnings.extend(f"chunk {o.name}: {o.message}" for o in outcomes if o.status != "done")
    summary_json = _summary_json(outcomes)
    write_json_atomic(project.root / SUMMARY, summary_json)
    if summary_json["mapped"] == 0:
        raise ProcessingError(
            f"no chunk could be mapped ({len(outcomes)} chunks; see {project.root / SUMMARY})",
            hint="the first reason: " + next((o.message for o in outcomes if o.message), "unknown"),
        )
    summary = {
        "chunks": len(outcomes), "mapped": summary_json["mapped"], "failed": summary_json["failed"],
        "not_mapped": summary_json["not_mapped"], "scheduler": scheduler.describe(),
        "chunk_seconds": {o.name: round(o.seconds, 2) for o in outcomes if o.seconds},
        "chunk_stages": {o.name: o.ran for o in outcomes if o.ran},
    }
    # The chunks' products are outputs too: one deleted or changed makes this stage rerun (and only that chunk's stages).
    products = [project.stage_dir("chunks") / o.name / rel for o in outcomes if o.status == "done" for rel in o.products]
    outputs = [project.root / PLAN, project.root / CORES, project.root / SUMMARY, *products]
    return StageResult(outputs=outputs, warnings=warnings, summary=summary)


def _write_plan(project: Project, settings: Settings, plan: ChunkPlan) -> None:
    """Write ``plan.json`` and ``cores.gpkg``, and remove the chunk folders (and locks) of an earlier plan."""
    folder = project.stage_dir("chunks")
    folder.mkdir(parents=True, exist_ok=True)
    sweep_temporaries(folder)
    videos = [str(project.resolve(v)) for v in settings.inputs.video]
    write_json_atomic(project.root / PLAN, _plan_json(plan, settings, videos))
    _write_cores(project, plan, settings)
    names = {c.name for c in plan.mapped}
    for entry in folder.iterdir():
        if entry.is_dir() and _CHUNK_DIR.match(entry.name) and entry.name not in names:
            shutil.rmtree(entry)  # a chunk of an earlier plan
        elif entry.name.endswith(".lock") and entry.stem not in names:
            entry.unlink(missing_ok=True)


def _map_chunks(tasks: list[ChunkTask], settings: Settings, progress: Progress) -> dict[int, ChunkOutcome]:
    """Map the chunks on the current scheduler; their outcomes by chunk index."""
    by_index: dict[int, ChunkOutcome] = {}

    def done(i: int, result: ChunkOutcome | TaskFailure) -> None:
        by_index[tasks[i].index] = _outcome(result, tasks[i])
        progress.advance(1.0)

    map_tasks(run_chunk, tasks, threads_per_task=settings.chunks.threads, on_result=done)
    return by_index


def _outcomes(plan: ChunkPlan, by_index: dict[int, ChunkOutcome]) -> list[ChunkOutcome]:
    """Every chunk's outcome in plan order; a failed one's message says where in the video it lies."""
    outcomes: list[ChunkOutcome] = []
    for c, (t0, t1) in zip(plan.chunks, plan.video_time_s, strict=True):
        where = f"frames {c.first_frame}-{c.last_frame} ({t0:.1f}-{t1:.1f} s of video {c.video})"
        if c.kind != "track":
            outcomes.append(ChunkOutcome(c.index, c.name, "not_mapped", f"{where}: no GNSS position; not mapped"))
        else:
            o = by_index[c.index]
            if o.status == "failed":
                o.message = f"{where}: {o.message}"
            outcomes.append(o)
    return outcomes


def _summary_json(outcomes: list[ChunkOutcome]) -> dict[str, Any]:
    """``chunks/summary.json``: each chunk's outcome and products, and the counts."""
    return {
        "chunks": [
            {"index": o.index, "name": o.name, "status": o.status, "message": o.message, "exit_code": o.exit_code, "products": o.products}
            for o in outcomes
        ],
        "mapped": sum(o.status == "done" for o in outcomes),
        "failed": sum(o.status == "failed" for o in outcomes),
        "not_mapped": sum(o.status == "not_mapped" for o in outcomes),
    }


def _inputs(project: Project, settings: Settings) -> list[Path]:
    paths: list[Path] = []
    for name in CHUNK_STAGES:
        paths.extend(stage_by_name(name).inputs(project, settings))
    return list(dict.fromkeys(paths))


def _applies(project: Project, settings: Settings) -> str | None:
    if not (project.root / FRAMES_CSV).is_file():
        return "no ingest/frames.csv (no GNSS, or ingest not run): the video is mapped whole"
    if chunk_plan(project, settings) is None:
        return f"the corridor fits in one chunk (chunks.length_m {settings.chunks.length_m:g} m): mapped whole"
    return None


STAGE = Stage(
    name="chunks",
    folder="chunks",
    section="chunks",
    after=("calibrate", "ingest"),
    reads=("calibration/camera.json", FRAMES_CSV, INGEST_JSON),
    inputs=_inputs,
    run=run,
    applies=_applies,
    sections=CHUNK_STAGES,
)

"""Stage order, ``--from/--until``, skip-if-done and the stage protocol.

A stage is a module in ``railsight.stages`` exposing ``STAGE``, a :class:`Stage`
whose ``run(project, settings, progress)`` writes the stage's folder and returns
a :class:`StageResult`.  The pipeline records every run in the manifest and
skips a stage whose settings, inputs (external files and the outputs of the
stages before it) and outputs are unchanged since its last successful run.

A project whose corridor needs more than one chunk (:func:`chunk_plan`) is
mapped chunk by chunk by the ``chunks`` stage (:mod:`railsight.chunked`);
the stages of :data:`CHUNK_STAGES` then make the project's products from
the chunks' through their ``merge`` hook, and a stage without one does not
apply.
"""

from __future__ import annotations

import importlib
import logging
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Protocol

import numpy as np

from railsight.config import Settings
from railsight.core.chunking import ChunkPlan, plan_corridor
from railsight.errors import ParameterError, ProjectError, RailsightError
from railsight.io.products.chunks import CHUNK_JSON, ChunkedRun, read_chunked_run
from railsight.io.products.frames import FRAMES_CSV, read_frames
from railsight.project import Manifest, Project, StageRecord, fingerprint_paths

log = logging.getLogger(__name__)

#: Stage modules in pipeline order; later issues append theirs.
STAGE_MODULES: tuple[str, ...] = ("calibrate", "ingest", "chunks", "keyframes", "reconstruct", "ortho", "detect", "evaluate", "report")
#: Stages whose module is not ``railsight.stages.<name>``: the chunked layer runs the others per chunk.
_MODULE_PATHS = {"chunks": "railsight.chunked"}
#: The stages run in every chunk of a project mapped in chunks, in order.
CHUNK_STAGES = ("keyframes", "reconstruct", "ortho", "detect")


class Progress(Protocol):
    """What a stage may tell the user about its progress."""

    def start(self, total: float | None, description: str) -> None:
        """Begin a (sub)task of ``total`` units (None: unknown)."""

    def advance(self, amount: float = 1.0) -> None:
        """Report ``amount`` more units done."""


class NullProgress:
    """A progress sink that shows nothing (library use, tests)."""

    def start(self, total: float | None, description: str) -> None:  # noqa: D102
        pass

    def advance(self, amount: float = 1.0) -> None:  # noqa: D102
        pass


@dataclass
class StageResult:
    """What a stage returns: its output files, warnings for the user, a summary."""

    outputs: list[Path]
    warnings: list[str] = field(default_factory=list)
    summary: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class Stage:
    """A pipeline stage.

    Attributes
    ----------
    name
        Stage name = module name = CLI command.
    folder
        Output folder in the project (usually the name; ``calibrate`` writes ``calibration``).
    section
        Name of its settings section in :class:`~railsight.config.Settings`, if any.
    after
        Stages whose outputs it reads.
    inputs
        External input files it reads (fingerprinted for skip-if-unchanged).
    run
        The work: ``run(project, settings, progress) -> StageResult``.
    applies
        Returns None when the stage should run, or why it does not apply
        (e.g. calibrate when a camera.json was given instead of photos).
    reads
        The outputs of the ``after`` stages it reads (project-relative
        paths); only these are fingerprinted. Empty: all of their outputs.
    sections
        Further settings sections its results depend on (``chunks`` runs
        the stages after it in every chunk).
    merge
        For a stage of :data:`CHUNK_STAGES`: its product made from the
        chunks' (``merge(project, settings, progress, chunked_run)``), run
        instead of ``run`` in a project mapped in chunks.  None: the stage
        does not apply there (``in_chunks`` says why).
    in_chunks
        What the chunks do instead of a stage without ``merge``, for its
        "not applicable" message.
    needs
        Stages without which this one does not apply (unless ``present``):
        when one does not apply, neither does this, for the reason
        ``needs_reason`` formats (``{reason}``: the other stage's).
    present
        Whether the stage's input is already in place (e.g. an orthophoto
        from an earlier run), which makes ``needs`` moot.
    needs_reason
        The message of an unmet ``needs``, with ``{reason}`` in it.
    """

    name: str
    folder: str
    section: str | None
    after: tuple[str, ...]
    inputs: Callable[[Project, Settings], list[Path]]
    run: Callable[[Project, Settings, Progress], StageResult]
    applies: Callable[[Project, Settings], str | None] = lambda project, settings: None
    reads: tuple[str, ...] = ()
    sections: tuple[str, ...] = ()
    merge: Callable[[Project, Settings, Progress, ChunkedRun], StageResult] | None = None
    in_chunks: str = "it runs in each chunk (chunks/)"
    needs: tuple[str, ...] = ()
    present: Callable[[Project], bool] | None = None
    needs_reason: str = "{reason}"


def merge_hook(module: str) -> Callable[[Project, Settings, Progress, ChunkedRun], StageResult]:
    """A stage's ``merge`` hook: the function ``merge`` of ``module``, imported when first called.

    A stage names its merge module (``railsight.stages.merge.<name>``)
    instead of importing it, so that no stage module imports another module
    of ``railsight.stages`` and a stage loads no merge code unless the
    project is mapped in chunks.
    """

    def merge(project: Project, settings: Settings, progress: Progress, run: ChunkedRun) -> StageResult:
        hook: Callable[[Project, Settings, Progress, ChunkedRun], StageResult] = importlib.import_module(module).merge
        return hook(project, settings, progress, run)

    merge.__qualname__ = f"merge_hook({module!r})"
    return merge


def stage_module(name: str) -> str:
    """The module that defines the stage ``name`` (its ``STAGE``)."""
    return _MODULE_PATHS.get(name, f"railsight.stages.{name}")


def registered_stages() -> list[Stage]:
    """Return the stages in pipeline order."""
    return [importlib.import_module(stage_module(name)).STAGE for name in STAGE_MODULES]


_PLAN_CACHE: dict[tuple[str, int, int, float, float], ChunkPlan | None] = {}


def chunk_plan(project: Project, settings: Settings) -> ChunkPlan | None:
    """The project's chunks, or None when it is mapped whole (or ingest has not run).

    A project is chunked when its camera path needs more than one chunk of
    ``chunks.length_m`` (:func:`railsight.core.chunking.plan_corridor`).
    """
    path = project.root / FRAMES_CSV
    if not path.is_file() or (project.root / CHUNK_JSON).is_file():
        return None  # no positions yet, or a chunk itself (never cut again)
    st = path.stat()
    cfg = settings.chunks
    key = (str(path), st.st_mtime_ns, st.st_size, cfg.length_m, cfg.overlap_m)
    if key in _PLAN_CACHE:
        return _PLAN_CACHE[key]
    f = read_frames(path)
    video = np.where(f.video < 0, 0, f.video)  # a table without a video column is one video
    plan = plan_corridor(f.frame, video, f.e, f.n, f.gnss_ok, f.video_time_s, cfg.length_m, cfg.overlap_m)
    _PLAN_CACHE.clear()
    _PLAN_CACHE[key] = plan
    return plan


def _merges(stage: Stage, project: Project, settings: Settings) -> bool:
    """Whether ``stage`` is one the chunks run, in a project mapped in chunks."""
    return stage.name in CHUNK_STAGES and chunk_plan(project, settings) is not None


def not_applicable(stage: Stage, project: Project, settings: Settings) -> str | None:
    """Why ``stage`` does not apply to ``project``, or None when it should run.

    In a project mapped in chunks a stage of :data:`CHUNK_STAGES` applies
    when it has a ``merge`` hook; otherwise its own ``applies``, then
    ``present`` and ``needs`` decide.
    """
    if _merges(stage, project, settings):
        return None if stage.merge is not None else f"the corridor is mapped in chunks: {stage.in_chunks}"
    reason = stage.applies(project, settings)
    if reason:
        return reason
    if stage.present is not None and stage.present(project):
        return None
    for name in stage.needs:
        unmet = not_applicable(stage_by_name(name), project, settings)
        if unmet:
            return stage.needs_reason.format(reason=unmet)
    return None


def stage_by_name(name: str) -> Stage:
    """Return the stage called ``name``.

    Raises
    ------
    ParameterError
        If there is no such stage.
    """
    for stage in registered_stages():
        if stage.name == name:
            return stage
    names = ", ".join(s.name for s in registered_stages())
    raise ParameterError(f"unknown stage {name!r}", hint=f"stages are: {names}")


def _settings_hash(stage: Stage, settings: Settings) -> str:
    return settings.section_hash(stage.section or "project", *stage.sections)


def _input_prints(stage: Stage, project: Project, settings: Settings, manifest: Manifest) -> dict[str, str]:
    prints = fingerprint_paths(stage.inputs(project, settings))
    for upstream in stage.after:
        rec = manifest.get(upstream)
        if rec is not None and rec.status == "done":
            prints.update(
                {f"{upstream}:{k}": v for k, v in rec.outputs.items() if not stage.reads or k in stage.reads}
            )
    return prints


def _relative_prints(project: Project, outputs: Sequence[Path]) -> dict[str, str]:
    prints = fingerprint_paths([Path(p) for p in outputs])
    root = str(project.root) + "/"
    return {k[len(root):] if k.startswith(root) else k: v for k, v in prints.items()}


def stale_reason(stage: Stage, project: Project, settings: Settings, manifest: Manifest) -> str | None:
    """Why ``stage`` must run again, or None when its last run is still current."""
    rec = manifest.get(stage.name)
    if rec is None:
        return "never ran"
    if rec.status != "done":
        return f"last run {rec.status}"
    if rec.settings_hash != _settings_hash(stage, settings):
        return "settings changed"
    if rec.inputs != _input_prints(stage, project, settings, manifest):
        return "inputs changed"
    outputs = [project.root / name for name in rec.outputs]
    if _relative_prints(project, outputs) != rec.outputs:
        return "outputs changed or missing"
    return None


StageOutcome = Literal["ran", "skipped", "not applicable"]


@dataclass
class StageReport:
    """How one stage fared in a pipeline run."""

    name: str
    outcome: StageOutcome
    seconds: float = 0.0
    reason: str = ""
    warnings: list[str] = field(default_factory=list)


def run_stage(
    stage: Stage,
    project: Project,
    settings: Settings,
    progress: Progress | None = None,
    force: bool = False,
) -> StageReport:
    """Run one stage unless its last run is current (or ``force``).

    The manifest marks the stage ``running`` first, so an interrupted run is
    never mistaken for a finished one; a user error marks it ``failed`` and is
    re-raised.  The project's lock is held throughout (one railsight process
    per project).
    """
    with project.lock():
        return _run_stage_locked(stage, project, settings, progress or NullProgress(), force)


def _run_stage_locked(stage: Stage, project: Project, settings: Settings, progress: Progress, force: bool) -> StageReport:
    manifest = project.manifest()
    why_not = not_applicable(stage, project, settings)
    if why_not:
        return StageReport(stage.name, "not applicable", reason=why_not)
    missing = [up for up in stage.after if (r := manifest.get(up)) is None or r.status != "done"]
    if missing and not all(not_applicable(stage_by_name(m), project, settings) for m in missing):
        raise ProjectError(
            f"stage '{stage.name}' needs the outputs of {', '.join(missing)}",
            hint=f"run 'railsight run {project.root} --until {stage.name}'",
        )
    reason = "forced" if force else stale_reason(stage, project, settings, manifest)
    if reason is None:
        rec = manifest.get(stage.name)
        return StageReport(stage.name, "skipped", reason="unchanged", warnings=list(rec.warnings) if rec else [])
    inputs = _input_prints(stage, project, settings, manifest)
    _reset_random_state()
    started = time.time()
    record = StageRecord("running", _settings_hash(stage, settings), inputs, started=started)
    manifest.set(stage.name, record)
    log.info("stage %s: running (%s)", stage.name, reason)
    try:
        if stage.merge is not None and _merges(stage, project, settings):
            result = stage.merge(project, settings, progress, read_chunked_run(project.root, settings.project.crs))
        else:
            result = stage.run(project, settings, progress)
    except RailsightError as exc:
        record.status = "failed"
        record.error = str(exc)
        record.seconds = time.time() - started
        manifest.set(stage.name, record)
        raise
    except BaseException:
        record.status = "failed"
        record.error = "interrupted or crashed"
        record.seconds = time.time() - started
        manifest.set(stage.name, record)
        raise
    record.status = "done"
    record.outputs = _relative_prints(project, result.outputs)
    record.seconds = time.time() - started
    record.warnings = list(result.warnings)
    record.summary = dict(result.summary)
    manifest.set(stage.name, record)
    return StageReport(stage.name, "ran", seconds=record.seconds, reason=reason, warnings=list(result.warnings))


def _reset_random_state() -> None:
    """Seed the process-wide generators a stage may draw from (OpenCV's RANSAC above all).

    A stage's results must not depend on what ran before it in the same
    process: a chunk mapped after another in a serial run must come out as
    it does alone on a fresh Dask worker, and a resumed run as an
    uninterrupted one.
    """
    import random

    import cv2

    random.seed(0)
    np.random.seed(0)
    cv2.setRNGSeed(0)  # per thread: the thread that runs the stage


def select_stages(from_stage: str | None = None, until_stage: str | None = None) -> list[Stage]:
    """The registered stages from ``from_stage`` to ``until_stage`` inclusive."""
    stages = registered_stages()
    names = [s.name for s in stages]
    start = names.index(stage_by_name(from_stage).name) if from_stage else 0
    stop = names.index(stage_by_name(until_stage).name) if until_stage else len(stages) - 1
    if start > stop:
        raise ParameterError(f"--from {from_stage} comes after --until {until_stage}", hint=f"stage order: {', '.join(names)}")
    return stages[start : stop + 1]


def run_pipeline(
    project: Project,
    from_stage: str | None = None,
    until_stage: str | None = None,
    force: bool = False,
    progress_for: Callable[[Stage], Progress] | None = None,
) -> list[StageReport]:
    """Run the selected stages in order, skipping those that are current.

    ``force`` reruns the selected stages; a stage rerun makes the stages after
    it stale through their input fingerprints, so they rerun too.
    """
    settings = project.settings()
    reports = []
    with project.lock():
        for stage in select_stages(from_stage, until_stage):
            progress = progress_for(stage) if progress_for else None
            reports.append(run_stage(stage, project, settings, progress, force=force))
    return reports


def adopt_outputs(stage: Stage, project: Project, settings: Settings, outputs: Sequence[Path], summary: dict[str, Any]) -> bool:
    """Record ``outputs``, written by someone else, as ``stage``'s finished run in ``project``.

    A chunk's ``ingest/`` is the campaign's ingest output cut to the chunk's
    frames; recording it as done (with the fingerprints :func:`run_stage`
    would record) lets the chunk's later stages run and skip as usual.

    Returns
    -------
    bool
        Whether the manifest changed (False when the same record was there).
    """
    manifest = project.manifest()
    record = StageRecord(
        "done", _settings_hash(stage, settings), _input_prints(stage, project, settings, manifest),
        outputs=_relative_prints(project, outputs), summary=dict(summary),
    )
    old = manifest.get(stage.name)
    if old is not None and (old.status, old.settings_hash, old.inputs, old.outputs, old.summary) == (
        record.status, record.settings_hash, record.inputs, record.outputs, record.summary
    ):
        return False
    record.started = time.time()
    manifest.set(stage.name, record)
    return True

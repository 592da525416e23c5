"""The reconstruct stage's merge: ``reconstruction/`` of a project mapped in chunks, from the chunks' figures and check points."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from railsight.config import Settings
from railsight.core.checkpoint_merge import owning_chunk
from railsight.core.metrics import pooled_rms, rms_3d
from railsight.errors import InputError, ProjectError
from railsight.io.atomic import atomic_dir
from railsight.io.products.chunks import ChunkedRun
from railsight.io.products.reconstruction import (
    CHECKPOINT_COLUMNS,
    ReconstructionSummary,
    read_checkpoint_rows,
    read_summary,
    summary_number,
    write_summary,
)
from railsight.io.table import csv_text
from railsight.pipeline import Progress, StageResult
from railsight.project import Project

__all__ = ["merge"]


def merge(project: Project, settings: Settings, progress: Progress, run: ChunkedRun) -> StageResult:
    """``reconstruction/`` of a project mapped in chunks: the chunks' figures and check points together.

    Each chunk keeps its own model (``chunks/cNNNN/reconstruction/``), tied
    to the project CRS by its own GNSS positions and GCPs.  A check point
    seen in two chunks (in their overlap) is taken from the chunk whose core
    holds it, so each is counted once.  Writes ``summary.json`` (sums and
    RMS over the chunks, and per chunk its own figures) and
    ``checkpoints.csv`` (with a ``chunk`` column).

    Parameters
    ----------
    project, settings
        The project mapped in chunks and its settings (``inputs.gcps``: where the check points lie).
    progress
        Unused: the merge is quick.
    run
        The chunks, their cores (:func:`railsight.io.products.chunks.read_chunked_run`).

    Returns
    -------
    StageResult
        ``reconstruction/`` and the summary without its per-chunk part.

    Raises
    ------
    ProjectError
        A mapped chunk's ``summary.json`` or ``checkpoints.csv`` is unreadable.
    """
    located = _surveyed_points(project, settings)
    per_chunk, candidates = _read_chunks(project, run)
    merged = _merge_checkpoints(candidates, located, run.cores)
    summary = _summary(per_chunk, merged)
    out_dir = project.stage_dir("reconstruction")
    with atomic_dir(out_dir) as tmp:
        (tmp / "checkpoints.csv").write_text(csv_text((*CHECKPOINT_COLUMNS, "chunk"), merged), encoding="utf-8")
        write_summary(tmp, ReconstructionSummary(summary))
    return StageResult(outputs=[out_dir], warnings=[], summary={k: v for k, v in summary.items() if k != "per_chunk"})


#: The figures of each chunk's ``summary.json`` that the merged one lists per chunk.
PER_CHUNK_KEYS = (
    "registered", "total", "models", "points", "reprojection_px", "gcp_rmse_m", "gcps_used", "checkpoint_rmse_m",
    "checkpoints", "gnss_rmse_m", "georeferenced_by", "seconds",
)


def _surveyed_points(project: Project, settings: Settings) -> dict[str, Any]:
    """The surveyed position (shapely ``Point``) of each ground control and check point, by id; none without ``inputs.gcps``."""
    import shapely

    from railsight.io.survey import read_survey_csv

    if not settings.inputs.gcps:
        return {}
    pts = read_survey_csv(project.resolve(settings.inputs.gcps))
    return {pid: shapely.Point(e, n) for pid, (e, n, _h) in zip(pts.id.tolist(), pts.xyz().tolist(), strict=True)}


def _read_chunks(project: Project, run: ChunkedRun) -> tuple[list[dict[str, Any]], dict[str, list[tuple[int, list[str]]]]]:
    """Each mapped chunk's figures (:data:`PER_CHUNK_KEYS`), and per check point id the chunks' rows of it."""
    per_chunk: list[dict[str, Any]] = []
    candidates: dict[str, list[tuple[int, list[str]]]] = {}
    for res in run.chunks:
        if res.status != "done":
            continue
        folder = res.root / "reconstruction"
        try:
            figures = read_summary(folder).figures
            rows = read_checkpoint_rows(folder / "checkpoints.csv")
        except (InputError, OSError, ValueError, KeyError) as exc:
            # read_summary raises InputError from the error it met: name that one, as for checkpoints.csv.
            cause = exc.__context__ if isinstance(exc, InputError) and exc.__context__ is not None else exc
            raise ProjectError(f"{folder}: unreadable ({cause.__class__.__name__})", hint=f"rerun 'railsight chunks {project.root} --force'") from None
        per_chunk.append({"chunk": res.name, **{k: figures.get(k) for k in PER_CHUNK_KEYS}})
        for row in rows:
            candidates.setdefault(row[0], []).append((res.index, row))
    return per_chunk, candidates


def _merge_checkpoints(candidates: dict[str, list[tuple[int, list[str]]]], located: dict[str, Any], cores: Sequence[Any]) -> list[list[str]]:
    """The merged ``checkpoints.csv`` rows: each point once, from its owning chunk, with a ``chunk`` cell.

    The owner is :func:`railsight.core.checkpoint_merge.owning_chunk`'s.
    """
    merged: list[list[str]] = []
    for pid in sorted(candidates, key=lambda p: (len(p), p)):
        options = candidates[pid]
        k = owning_chunk([i for i, _ in options], [row[4] == "yes" for _, row in options], located.get(pid), cores)
        index, row = options[k]
        merged.append([*row, f"c{index:04d}"])
    return merged


def _rms(rows: list[list[str]]) -> float:
    """RMS length of the differences of ``checkpoints.csv`` rows (NaN when none)."""
    return rms_3d(np.asarray([[float(r[1]), float(r[2]), float(r[3])] for r in rows])) if rows else math.nan


def _pooled(per_chunk: list[dict[str, Any]], key: str, count: str) -> float:
    """The RMS ``key`` over every point of every chunk: the chunks' RMS weighted by their ``count``."""
    with_key = [c for c in per_chunk if c.get(key) is not None]
    return pooled_rms([c[key] or 0.0 for c in with_key], [c[count] or 0 for c in with_key])


def _summary(per_chunk: list[dict[str, Any]], merged: list[list[str]]) -> dict[str, Any]:
    """The merged ``summary.json``: sums and RMS over the chunks, and per chunk its own figures."""
    inside_rows = [r for r in merged if r[4] == "yes"]
    outside_rows = [r for r in merged if r[4] != "yes"]
    registered = sum(c["registered"] or 0 for c in per_chunk)
    total = sum(c["total"] or 0 for c in per_chunk)
    reg_w = [(c["reprojection_px"], c["registered"]) for c in per_chunk if c.get("reprojection_px") is not None]
    return {
        "registered": registered,
        "total": total,
        "registered_fraction": round(registered / total, 4) if total else None,
        "chunks": len(per_chunk),
        "models": [m for c in per_chunk for m in (c["models"] or [])],
        "points": sum(c["points"] or 0 for c in per_chunk),
        "reprojection_px": summary_number(float(np.average([r for r, _ in reg_w], weights=[w for _, w in reg_w]))) if reg_w else None,
        "gcp_rmse_m": summary_number(_pooled(per_chunk, "gcp_rmse_m", "gcps_used")),
        "gcps_used": sum(c["gcps_used"] or 0 for c in per_chunk),
        "checkpoint_rmse_m": summary_number(_rms(inside_rows)),
        "checkpoints": len(inside_rows),
        "checkpoint_rmse_beyond_track_m": summary_number(_rms(outside_rows)),
        "checkpoints_beyond_track": len(outside_rows),
        "gnss_rmse_m": summary_number(_pooled(per_chunk, "gnss_rmse_m", "registered")),
        "georeferenced_by": "per chunk",
        "seconds": round(sum(c["seconds"] or 0.0 for c in per_chunk), 3),
        "per_chunk": per_chunk,
    }

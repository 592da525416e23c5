"""The detect stage's merge: ``detect/`` of a project mapped in chunks, the chunks' rails joined across the seams.

:func:`merge_chunk_detections` joins the chunks' ``rails.gpkg`` into one
with the same layers (:mod:`railsight.core.seams`: clipped to each chunk's
core, tracks matched and rails spliced across the seams, chainage and
defects along the merged centre lines) and records in ``detect.json`` how
far the independently georeferenced chunks' rails lie apart at each seam.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from railsight.config import Settings
from railsight.core import seams as sm
from railsight.errors import InputError, ParameterError
from railsight.io.atomic import atomic_dir, write_bytes_atomic, write_json_atomic
from railsight.io.geotiff import OrthoReader
from railsight.io.gpkg import write_gpkg
from railsight.io.products.chunks import ChunkedRun
from railsight.io.rails_gpkg import line_length, quicklook, rails_layers, read_track_vectors
from railsight.pipeline import Progress, StageResult
from railsight.project import Project

log = logging.getLogger(__name__)

__all__ = ["merge", "merge_chunk_detections"]


def merge(project: Project, settings: Settings, progress: Progress, run: ChunkedRun) -> StageResult:
    """``detect/`` of a project mapped in chunks: the mapped chunks' rails joined (:func:`merge_chunk_detections`).

    The quick look is drawn on the project's merged ``ortho/ortho.tif``.

    Parameters
    ----------
    project, settings
        The project mapped in chunks and its settings.
    progress
        Unused.
    run
        The chunks, their cores and the camera path (:func:`railsight.io.products.chunks.read_chunked_run`).

    Returns
    -------
    StageResult
        As :func:`merge_chunk_detections`.
    """
    done = run.done
    return merge_chunk_detections(
        [r.root / "detect" / "rails.gpkg" for r in done], [run.cores[r.index] for r in done], run.path_xy,
        project.stage_dir("detect"), settings.project.crs, settings, ortho=project.stage_dir("ortho") / "ortho.tif",
    )


def _r(value: float | None, digits: int = 1) -> float | None:
    return None if value is None or not math.isfinite(value) else round(float(value), digits)


def _seam_summary(seam: sm.SeamStats) -> dict[str, Any]:
    offs = np.abs(seam.offsets_mm)
    return {
        "seam": seam.index,
        "chunks": list(seam.chunks),
        "chainage_m": round(seam.chainage_m, 2),
        "tracks_matched": len(seam.matched),
        "tracks_ended": seam.ended,
        "tracks_started": seam.started,
        "offset_median_abs_mm": _r(float(np.median(offs))) if offs.size else None,
        "offset_max_abs_mm": _r(float(offs.max())) if offs.size else None,
        "tracks": [
            {
                "track_id": t.track_id,
                "chunk_track_ids": list(t.tracks),
                "centre_offset_at_cut_mm": _r(t.centre_at_cut_mm),
                "rails": [
                    {
                        "side": s.side, "offset_at_cut_mm": _r(s.at_cut_mm), "overlap_median_mm": _r(s.overlap_median_mm),
                        "overlap_rms_mm": _r(s.overlap_rms_mm), "overlap_m": round(s.overlap_m, 2),
                    }
                    for s in t.sides
                ],
            }
            for t in seam.matched
        ],
    }


def merge_chunk_detections(
    chunk_gpkgs: Sequence[Path],
    cores: Sequence[Any],
    path_xy: NDArray[np.float64],
    out_dir: Path,
    crs: str,
    settings: Settings,
    ortho: Path | None = None,
) -> StageResult:
    """Merge the chunks' ``rails.gpkg`` into one ``rails.gpkg`` in ``out_dir``, rails joined across the seams.

    Parameters
    ----------
    chunk_gpkgs
        Each chunk's ``detect/rails.gpkg``, in travel order (a file without a
        ``rails`` layer: the chunk found nothing).
    cores
        Each chunk's core polygon (shapely, project CRS); neighbours share their cut line.
    path_xy
        ``(n, 2)`` camera path ``(e, n)`` in travel order.
    out_dir
        Folder for ``rails.gpkg``, ``detect.json`` and (with ``ortho``)
        ``quicklook.png``; written whole or not at all (an existing one is replaced).
    crs
        The project CRS; every chunk's layers must be in it.
    settings
        The project settings (``detect``: gauge step, ``seam_tolerance_m``,
        ``seam_taper_m``, ``link_gap_m``; ``project.line_speed_kph``).
    ortho
        The merged orthophoto to draw the quicklook on.

    Returns
    -------
    StageResult
        The written paths, warnings (tracks that end at a seam without a
        partner, defects) and a brief summary.

    Raises
    ------
    ProjectError
        A chunk's ``rails.gpkg`` is missing.
    InputError, FormatError
        A chunk's file is unreadable, in another CRS, or lacks a field; a bad ortho.
    ParameterError
        Chunks and cores differ in number, or neighbouring cores share no edge.
    """
    t0 = time.perf_counter()
    st = settings.detect
    out_dir = Path(out_dir)
    paths = [Path(p) for p in chunk_gpkgs]
    _check_inputs(cores, ortho)
    chunks = [read_track_vectors(p, crs) for p in paths]
    res = sm.merge_detections(
        chunks, cores, path_xy, gauge_step_m=st.gauge_step_m, tolerance_m=st.seam_tolerance_m,
        link_gap_m=st.link_gap_m, taper_m=st.seam_taper_m,
    )
    vec = res.vectors
    summary = _summary(paths, ortho, crs, settings, res)
    outputs = _write(out_dir, vec, crs, ortho, st.reproject_crs, summary, t0)
    tracks = summary["tracks"]
    log.info("merged %d chunk(s): %d track(s), %d rail line(s), %d defect stretch(es)", len(paths), tracks, len(vec.rails), len(vec.defects))
    brief = {"tracks": tracks, "track_length_m": round(summary["track_length_m"], 2), "defects": len(vec.defects), "seconds": summary["timings_s"]["total_s"]}
    return StageResult(outputs, summary["warnings"], brief)


def _write(
    out_dir: Path, vec: sm.TrackVectors, crs: str, ortho: Path | None, reproject_crs: str | None, summary: dict[str, Any], t0: float,
) -> list[Path]:
    """Write ``rails.gpkg``, the quick look on ``ortho`` (if given) and ``detect.json`` (its timings added) into ``out_dir``."""
    with atomic_dir(out_dir) as tmp:
        outputs = [out_dir / "rails.gpkg", out_dir / "detect.json"]
        write_gpkg(tmp / "rails.gpkg", rails_layers(vec), crs)
        if ortho is not None:
            with OrthoReader(ortho, reproject_to=reproject_crs) as reader:
                write_bytes_atomic(tmp / "quicklook.png", quicklook(reader, vec))
            outputs.append(out_dir / "quicklook.png")
        summary["timings_s"] = {"total_s": round(time.perf_counter() - t0, 3)}
        write_json_atomic(tmp / "detect.json", summary)
    return outputs


def _check_inputs(cores: Sequence[Any], ortho: Path | None) -> None:
    """Raise ``ParameterError`` for a core that is no valid polygon, ``InputError`` for a missing ortho."""
    from shapely.geometry import Polygon

    for i, core in enumerate(cores):
        if not isinstance(core, Polygon) or core.is_empty or not core.is_valid:
            raise ParameterError(f"core {i}: not a valid polygon", hint="each chunk's core is a shapely Polygon in the project CRS")
    if ortho is not None and not Path(ortho).is_file():
        raise InputError(f"{ortho}: no such orthophoto", hint="give the merged ortho, or none for no quicklook")


def _summary(paths: list[Path], ortho: Path | None, crs: str, settings: Settings, res: sm.MergeResult) -> dict[str, Any]:
    """``detect.json`` of the merge (without its timings): sources, tracks, gauge, seams, warnings and settings."""
    st = settings.detect
    vec = res.vectors
    warnings = list(res.warnings)
    if vec.defects:
        warnings.append(f"{len(vec.defects)} gauge defect stretch(es) out of tolerance for {settings.project.line_speed_kph:g} km/h")
    dev = np.asarray(vec.gauge.deviation_mm, float)
    offs = sm.seam_offsets_abs_mm(res.seams)
    return {
        "merged_from": [str(p) for p in paths],
        "ortho": str(ortho) if ortho is not None else None,
        "crs": crs,
        "method": st.method,
        "line_speed_kph": settings.project.line_speed_kph,
        "chunks": len(paths),
        "tracks": len(res.members),
        "rail_lines": len(vec.rails),
        "track_length_m": round(float(sum(line_length(c.coords) for c in vec.centerlines)), 3),
        "gauge_points": int(dev.size),
        "gauge_deviation_mean_mm": _r(float(dev.mean()), 2) if dev.size else None,
        "gauge_deviation_max_abs_mm": _r(float(np.abs(dev).max()), 2) if dev.size else None,
        "defects": len(vec.defects),
        "seam_offset_median_abs_mm": _r(float(np.median(offs))) if offs.size else None,
        "seam_offset_max_abs_mm": _r(float(offs.max())) if offs.size else None,
        "seams": [_seam_summary(s) for s in res.seams],
        "track_members": {str(g): [list(n) for n in nodes] for g, nodes in res.members.items()},
        "warnings": warnings,
        "settings": st.model_dump(mode="json"),
    }
